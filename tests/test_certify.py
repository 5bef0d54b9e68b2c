"""The stability certificate: agrees with a direct evaluation of c(x), finds the worst state, any
worker count.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon import cli
from daemon.config import ConfigError
from daemon.control.adp_settings import AdpSettings
from daemon.control.design import get_design
from daemon.control.design_file import Design
from daemon.model import PlantParams, setpoint_from_spec, step
from daemon.tools.certify import certify
from daemon.tools.certify_chunks import Grid, evaluate_c, evaluator

# every test here is slow; one worker runs this module: its fixtures
# (the design, its direct evaluation and the Dask cluster)
# are made once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("certify")]

P = PlantParams()


@pytest.fixture(scope="module")
def design(tmp_path_factory: pytest.TempPathFactory) -> Design:
    settings = AdpSettings(horizon=6, cache_dir=str(tmp_path_factory.mktemp("designs")))
    return get_design(P, setpoint_from_spec("H1=0.10", P), settings)


def direct_c(design: Design, h: np.ndarray) -> float:
    """c(x) for one state from the definition, with numpy and the model's public step only."""
    s, ref = design.settings, design.ref

    def j_star(levels: np.ndarray) -> tuple[float, float]:
        x = levels - ref.h_arr
        best, arg = math.inf, math.nan
        for v in design.u_levels:
            nxt = step(levels, v, s.delta, P, s.substeps)
            value, _ = design.value(nxt - ref.h_arr)
            j = float(x @ design.Q @ x + design.R * (v - ref.u) ** 2 + value[0])
            if j < best:
                best, arg = j, float(v)
        return best, arg

    j0, v_star = j_star(h)
    j1, _ = j_star(step(h, v_star, s.delta, P, s.substeps))
    x = h - ref.h_arr
    return (j1 - j0) / float(x @ x)


@pytest.fixture(scope="module")
def grid() -> Grid:
    return Grid.from_points((0.02, 0.02, 0.02), (0.34, 0.34, 0.34), 6**3)


@pytest.fixture(scope="module")
def direct(design: Design, grid: Grid) -> np.ndarray:
    return np.array([direct_c(design, h) for h in grid.points(0, grid.size)])


def test_certificate_agrees_with_direct_evaluation(
    design: Design, grid: Grid, direct: np.ndarray
) -> None:
    res = certify(design, grid, workers=1, chunk=50)
    assert res.points == grid.size == 216 and res.excluded == 0
    assert res.max_c == pytest.approx(direct.max(), rel=1e-9, abs=1e-12)
    assert res.c2 == -res.max_c
    assert res.share_negative == pytest.approx(np.mean(direct < 0))
    # and pointwise, through the vectorised evaluation
    c = evaluate_c(evaluator(design), design.ref, grid.points(0, grid.size))
    np.testing.assert_allclose(c, direct, rtol=1e-9, atol=1e-12)


def test_worst_state_is_the_argmax(design: Design, grid: Grid, direct: np.ndarray) -> None:
    res = certify(design, grid, workers=1, chunk=37)
    k = int(np.argmax(direct))
    assert res.worst_index == k
    np.testing.assert_array_equal(res.worst_h, grid.points(k, k + 1)[0])
    np.testing.assert_allclose(res.worst_x, np.asarray(res.worst_h) - design.ref.h_arr)
    assert direct_c(design, np.asarray(res.worst_h)) == pytest.approx(res.max_c, rel=1e-9)


def test_one_and_two_workers_agree(design: Design, grid: Grid) -> None:
    one = certify(design, grid, workers=1, chunk=20)
    two = certify(design, grid, workers=2, chunk=20)
    assert (one.max_c, one.worst_index, one.share_negative, one.points) == (
        two.max_c,
        two.worst_index,
        two.share_negative,
        two.points,
    )


def test_set_point_on_the_grid_is_excluded(design: Design) -> None:
    h = design.ref.h_arr
    g = Grid(tuple(h - 0.01), tuple(h + 0.01), (3, 3, 3))  # type: ignore[arg-type]  # three levels
    res = certify(design, g, workers=1)
    assert res.points == 27 and res.excluded == 1
    assert math.isfinite(res.max_c)


def test_grid_from_step_includes_both_ends() -> None:
    g = Grid.from_step((0.0, 0.0, 0.0), (0.35, 0.35, 0.35), 0.05)
    assert g.n == (8, 8, 8) and g.hi[0] == pytest.approx(0.35)
    assert Grid.from_step((0.0,) * 3, (0.35,) * 3, 0.001).hi[0] <= 0.35  # type: ignore[arg-type]  # three axes
    np.testing.assert_allclose(g.axes()[0], np.arange(8) * 0.05)
    with pytest.raises(ConfigError, match="--step"):
        Grid.from_step((0.0,) * 3, (0.35,) * 3, 0.0)  # type: ignore[arg-type]  # three axes


def test_cli_prints_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tankd.toml"
    cfg.write_text(f'[controller.adp]\nhorizon = 4\ncache_dir = "{tmp_path / "designs"}"\n')
    code = cli.main(["certify", "--config", str(cfg), "--points", "64", "--workers", "1", "--json"])
    out: dict[str, Any] = json.loads(capsys.readouterr().out)
    assert code == (0 if out["max_c"] < 0 else 1)
    assert out["points"] == 64 and out["grid_n"] == [4, 4, 4]
    assert set(out) >= {"max_c", "c2", "worst_h", "share_negative", "points_per_s"}


def test_cli_rejects_a_bad_box(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tankd.toml"
    cfg.write_text(f'[controller.adp]\nhorizon = 4\ncache_dir = "{tmp_path / "designs"}"\n')
    assert cli.main(["certify", "--config", str(cfg), "--box", "0.2", "0.5"]) == 2
    assert "--box" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["ADP-1", "ADP-2"])
def test_block_kernel_equals_the_online_step(design: Design, method: str) -> None:
    from daemon.control import _adp_jit, _certify_jit

    args = evaluator(design, method)._get(design.ref).args
    assert _certify_jit.supports(args[1])
    rng = np.random.default_rng(7)
    # random states in and around the box, a length that leaves a partial last block
    H = rng.uniform(-0.02, P.hmax + 0.02, (3 * _certify_jit.BLOCK + 17, 3))
    H[:5] = design.ref.h_arr  # the set point itself
    # then grid rows (states sharing levels 1 and 2: the row path), of several lengths
    g = Grid((0.0, 0.0, 0.0), (P.hmax,) * 3, (3, 4, _certify_jit.BLOCK + 40))
    H = np.concatenate([H, g.points(0, g.size), g.points(7, 7 + _certify_jit.ROW_MIN + 3)])
    one, block = np.empty((len(H), 9)), np.empty((len(H), 9))
    _adp_jit.solve(H, *args, one)
    _certify_jit.solve_block(H, *args, block)
    np.testing.assert_array_equal(block, one)
    if method == "ADP-2":
        assert np.any(one[:, 7] == 2.0)  # the refinement stage did win somewhere
    # the stage-1 value of the chosen candidate: J* itself for ADP-1, an upper bound for ADP-2
    value = np.empty(len(H))
    _certify_jit.value_block(H, design.u_levels[one[:, 5].astype(np.int64)], *args, value)
    if method == "ADP-1":
        np.testing.assert_allclose(value, one[:, 1], rtol=1e-13)
    else:
        assert np.all(value >= one[:, 1] - 1e-12 * np.abs(one[:, 1]))
        assert np.any(value > one[:, 1] * (1 + 1e-9))  # where the refinement won


@pytest.mark.parametrize("method", ["ADP-1", "ADP-2"])
def test_bounded_reduction_equals_the_full_one_and_skips_most_successors(
    design: Design, method: str
) -> None:
    from daemon.tools import certify_chunks as cert

    ctl = evaluator(design, method)
    g = Grid((0.0, 0.0, 0.0), (P.hmax,) * 3, (12, 12, 150))
    H = g.points(0, g.size)
    c = evaluate_c(ctl, design.ref, H)
    reached = cert.subgrid_max(ctl, design.ref, g)
    steps: list[int] = []
    full_step = ctl.evaluate_batch_full
    ctl.evaluate_batch_full = lambda h, ref: (steps.append(len(h)), full_step(h, ref))[1]  # type: ignore[method-assign]  # counts the block sizes the certificate asks for
    excluded, negatives, cmax, at = cert.reduce_c(
        ctl, design.ref, H, design.rounding_slack(), reached
    )
    assert excluded == int(np.isnan(c).sum()) and negatives == int(np.sum(c < 0))
    assert cmax == np.nanmax(c) and at == int(np.nanargmax(c))
    # the states, then successors: of the top states and of the few whose bound reaches the maximum
    assert steps[0] == len(H) and sum(steps[1:]) < 0.1 * len(H)


def test_block_kernel_refuses_adp3(design: Design) -> None:
    from daemon.control import _certify_jit

    args = evaluator(design, "ADP-3")._get(design.ref).args
    assert not _certify_jit.supports(args[1])
    with pytest.raises(ValueError, match="ADP-1, ADP-2"):
        _certify_jit.solve_block(np.zeros((1, 3)), *args, np.empty((1, 9)))


# --------------------------------------------------------------------------------------
# On a real Dask cluster of two worker processes

#: what depends on where and how fast the certificate ran
_TIMING = {"seconds", "points_per_s", "workers"}


def _values(res: Any) -> dict[str, Any]:
    d = res if isinstance(res, dict) else res.to_dict()
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if k not in _TIMING}


@pytest.fixture(scope="module")
def dask_client() -> Any:
    from daemon.cluster import ClusterSettings, open_client

    with open_client(ClusterSettings(workers=2, dashboard=""), announce=False) as c:
        yield c


def test_dask_chunks_equal_the_local_path(design: Design, grid: Grid, dask_client: Any) -> None:
    local = certify(design, grid, workers=1, chunk=50)
    remote = certify(design, grid, chunk=50, client=dask_client)
    assert remote.workers == 2
    assert _values(remote) == _values(local)
    # the same design again on the same client (its first scatter released meanwhile)
    del remote
    again = certify(design, grid, chunk=50, client=dask_client)
    assert _values(again) == _values(local)


def test_envelope_on_dask_equals_certify_per_set_point(
    tmp_path: Path,
    grid: Grid,
    dask_client: Any,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from daemon.tools.certify import setpoint_range
    from daemon.tools.certify_dask import certify_envelope

    specs = setpoint_range("H1=0.09:0.10:0.01")
    assert specs == ["H1=0.09", "H1=0.1"]
    table = {"adp": {"horizon": 4, "cache_dir": str(tmp_path / "designs")}}
    settings = AdpSettings(
        horizon=4, cache_dir=str(tmp_path / "designs-local")
    )  # designs computed here, apart
    single = [
        certify(get_design(P, setpoint_from_spec(s, P), settings), grid, workers=1, chunk=50)
        for s in specs
    ]
    envelope = certify_envelope(dask_client, P, specs, table, grid, chunk=50)
    assert [_values(r) for r in envelope] == [_values(r) for r in single]
    assert single[0].design_key != single[1].design_key
    # the command line: one entry per set point with a single certificate's keys
    cfg = tmp_path / "tankd.toml"
    cfg.write_text(f'[controller.adp]\nhorizon = 4\ncache_dir = "{tmp_path / "designs-cli"}"\n')
    code = cli.main(
        [
            "certify",
            "--config",
            str(cfg),
            "--setpoints",
            "H1=0.09:0.10:0.01",
            "--points",
            "216",
            "--box",
            "0.02",
            "0.34",
            "--scheduler",
            dask_client.scheduler.address,
            "--json",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == (0 if all(s.max_c < 0 for s in single) else 1)
    assert [e["spec"] for e in out["setpoints"]] == specs
    for entry, ref in zip(out["setpoints"], single):
        assert set(entry) == set(ref.to_dict()) | {"spec"}
        assert {k: v for k, v in _values(entry).items() if k != "spec"} == _values(ref)


def test_setpoint_range_rejects_bad_ranges(capsys: pytest.CaptureFixture[str]) -> None:
    from daemon.tools.certify import setpoint_range

    assert setpoint_range("H2=0.10:0.12:0.01") == ["H2=0.1", "H2=0.11", "H2=0.12"]
    for bad in ("H1=0.05:0.18", "H4=0.05:0.18:0.005", "H1=0.18:0.05:0.005", "H1=0.05:0.18:0"):
        with pytest.raises(ConfigError, match="--setpoints"):
            setpoint_range(bad)
    assert cli.main(["certify", "--setpoints", "H1=0.05:0.18:-1"]) == 2
    assert "--setpoints" in capsys.readouterr().err
