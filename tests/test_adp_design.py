"""Offline ADP design: the tree against brute force, the ε bound, the two pruning tests, files,
cache, settings.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from daemon.config import ConfigError, load_section
from daemon.control import design as dsg
from daemon.control.adp import AdpController
from daemon.control.adp_settings import AdpSettings
from daemon.control.design import compute_design, get_design
from daemon.control.design_file import Design, DesignError, load_design, save_design
from daemon.model import PlantParams, setpoint_from_spec

P = PlantParams()
REF = setpoint_from_spec("H1=0.10", P)


def _random_deviations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Levels drawn in the state box, as deviations from the set point."""
    return rng.uniform(0.0, P.hmax, (n, 3)) - REF.h_arr


def _sequence_cost(d: Design, x: np.ndarray, seq: tuple[int, ...], terminal: np.ndarray) -> float:
    """J of one input sequence on the linear model, summed step by step (the definition, no
    tree)."""
    J = 0.0
    for s in seq:
        dv = d.u_levels[s] - REF.u
        J += x @ d.Q @ x + d.R * dv * dv
        x = d.Ad @ x + d.Bd * dv
    return J + x @ terminal @ x


@pytest.fixture(scope="module")
def small_unpruned() -> Design:
    s = AdpSettings(levels=3, add_equilibrium=False, horizon=4, prune=False, r=0.05)
    return compute_design(P, REF, s)


def test_unpruned_tree_equals_brute_force(small_unpruned: Design) -> None:
    d = small_unpruned
    assert d.mu == 3**3 and list(d.level_sizes) == [1, 3, 9, 27]
    rng = np.random.default_rng(1)
    for x in _random_deviations(rng, 25):
        brute = min(
            _sequence_cost(d, x, seq, d.QN) for seq in itertools.product(range(3), repeat=3)
        )
        value, i = d.value(x[None])
        assert value[0] == pytest.approx(brute, rel=1e-10, abs=1e-15)
        # the stored sequence of the minimising matrix reproduces its cost
        assert _sequence_cost(d, x, tuple(d.sequences[i[0]]), d.QN) == pytest.approx(
            brute, rel=1e-10
        )


def test_online_cost_with_linear_predictor_equals_brute_force_over_all_m_power_n(
    small_unpruned: Design,
) -> None:
    d = small_unpruned
    ctl = AdpController(
        "ADP-1",
        AdpSettings(**{**d.settings.to_dict(), "q": d.settings.q, "predictor": "linear"}),
        P,
    )
    ctl.use_design(compute_design(P, REF, ctl.settings))
    rng = np.random.default_rng(2)
    X = _random_deviations(rng, 20)
    u, J, _ = ctl.evaluate_batch(X + REF.h_arr, REF)
    for x, uk, Jk in zip(X, u, J):
        costs = {
            seq: _sequence_cost(d, x, seq, d.QN) for seq in itertools.product(range(3), repeat=4)
        }
        best = min(costs, key=costs.get)
        assert Jk == pytest.approx(costs[best], rel=1e-10)
        assert uk == d.u_levels[best[0]]


def test_pruned_value_stays_within_the_epsilon_bound() -> None:
    eps, scale = 1e-3, 0.1
    base = dict(levels=4, add_equilibrium=True, horizon=6, r=0.02, epsilon=eps, state_scale=scale)
    full = compute_design(P, REF, AdpSettings(**base, prune=False))
    pruned = compute_design(P, REF, AdpSettings(**base, prune=True))
    assert pruned.mu < full.mu / 4, "the test needs a design where pruning really removes matrices"
    rng = np.random.default_rng(3)
    X = _random_deviations(rng, 200)
    v_full, i_full = full.value(X)
    v_pr, _ = pruned.value(X)
    assert np.all(v_pr >= v_full - 1e-12 * np.abs(v_full))
    # bound: eps * sum of ||z_l||^2 along the exact optimal trajectory, z = [x / s; 1], one term
    # per pruned level
    for x, vf, vp, i in zip(X, v_full, v_pr, i_full):
        bound, z = 0.0, x.copy()
        for s in full.sequences[i]:
            bound += eps * (np.sum((z / scale) ** 2) + 1.0)
            z = full.Ad @ z + full.Bd * (full.u_levels[s] - REF.u)
        assert vp <= vf + bound + 1e-12
    # and the bound is not vacuous: pruning costs something somewhere but far less than the
    # bound allows
    assert np.max(v_pr - v_full) > 0


def test_structured_and_general_psd_tests_keep_the_same_matrices() -> None:
    base = dict(levels=5, horizon=5, r=0.01, epsilon=1e-4, state_scale=0.1)
    fast = compute_design(P, REF, AdpSettings(**base, prune_test="structured"))
    ref = compute_design(P, REF, AdpSettings(**base, prune_test="general"))
    assert list(fast.level_sizes) == list(ref.level_sizes)
    assert fast.level_sizes[-1] < fast.level_candidates[-1]
    np.testing.assert_array_equal(fast.sequences, ref.sequences)
    np.testing.assert_array_equal(fast.p, ref.p)


def test_general_test_rejects_a_matrix_with_a_different_state_block() -> None:
    # the structured test assumes equal state blocks; the general one does not
    Pbar = np.diag([1.0, 1.0, 1.0, 1.0])
    other = np.diag([1.0, 1.0, 0.5, 1.0])
    assert dsg.redundant_general(Pbar, other[None], eps=0.0, scale=1.0)  # Pbar - other is PSD
    assert not dsg.redundant_general(other, Pbar[None], eps=0.0, scale=1.0)
    assert dsg.redundant_general(other, Pbar[None], eps=0.5, scale=1.0)


def test_adp3_subsets_are_nested_and_optimal_on_the_grid() -> None:
    d = compute_design(P, REF, AdpSettings(horizon=6, grid=9, regions_per_axis=2))
    assert set(d.adp3) <= set(range(d.mu))
    assert len(d.region_ptr) == 2**3 + 1
    for k in range(8):
        sub = d.region_idx[d.region_ptr[k] : d.region_ptr[k + 1]]
        assert set(sub) <= set(d.adp3)
    axis = np.linspace(0, P.hmax, 9)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) - REF.h_arr
    v_all, _ = d.value(grid)
    v_sub, _ = d.value(grid, d.adp3)
    np.testing.assert_array_equal(v_all, v_sub)


def test_design_file_round_trips_bit_for_bit(tmp_path) -> None:
    d = compute_design(P, REF, AdpSettings(horizon=5))
    path = save_design(d, tmp_path / "a.npz")
    back = load_design(path)
    for name, arr in d.arrays().items():
        other = back.arrays()[name]
        assert other.dtype == np.asarray(arr).dtype
        assert np.asarray(arr).tobytes() == other.tobytes(), name
    assert (
        back.meta == d.meta
        and back.settings == d.settings
        and back.params == d.params
        and back.ref == d.ref
    )
    again = save_design(back, tmp_path / "b.npz")
    assert again.read_bytes() == path.read_bytes()
    # np.load reads it too (a plain npz)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["p"], d.p)


def test_corrupt_design_file_is_a_clear_error(tmp_path) -> None:
    import io
    import zipfile

    d = compute_design(P, REF, AdpSettings(horizon=3))
    path = save_design(d, tmp_path / "a.npz")
    flipped = bytearray(path.read_bytes())
    flipped[flipped.find(d.r.tobytes())] ^= 0xFF
    (tmp_path / "crc.npz").write_bytes(bytes(flipped))
    with pytest.raises(DesignError, match="recreate it"):
        load_design(tmp_path / "crc.npz")
    # a consistent zip whose array was changed: caught by the content hash
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(tmp_path / "edit.npz", "w") as zout:
        for name in zin.namelist():
            data = zin.read(name)
            if name == "r.npy":
                buf = io.BytesIO()
                np.lib.format.write_array(buf, d.r + 1.0)
                data = buf.getvalue()
            zout.writestr(name, data)
    with pytest.raises(DesignError, match="content hash"):
        load_design(tmp_path / "edit.npz")
    with pytest.raises(DesignError, match="does not exist"):
        load_design(tmp_path / "missing.npz")


def test_cache_returns_the_same_design_without_recomputing(tmp_path, monkeypatch) -> None:
    s = AdpSettings(horizon=4, cache_dir=str(tmp_path))
    dsg.clear_memory_cache()  # an earlier test in this process may hold the same design in memory
    first = get_design(P, REF, s)
    assert (tmp_path / f"{first.key}.npz").exists()
    assert get_design(P, REF, s) is first  # memory

    def fail(*args, **kwargs):
        raise AssertionError("recomputed a cached design")

    monkeypatch.setattr(dsg, "compute_design", fail)
    dsg.clear_memory_cache()
    second = get_design(P, REF, s)  # from the directory
    assert second is not first and second.meta == first.meta
    np.testing.assert_array_equal(second.p, first.p)
    # another set point is another key
    other = setpoint_from_spec("H1=0.12", P)
    with pytest.raises(AssertionError, match="recomputed"):
        get_design(P, other, s)


@pytest.mark.parametrize(
    "table, key",
    [
        ({"delta": 0.0}, "delta"),
        ({"levels": 1}, "levels"),
        ({"q": [1.0, 1.0]}, "q"),
        ({"q": [0.0, 0.0, 0.0]}, "q"),
        ({"r": 0.0}, "r"),
        ({"horizon": 0}, "horizon"),
        ({"terminal": "riccati"}, "terminal"),
        ({"epsilon": -1.0}, "epsilon"),
        ({"state_scale": 0.0}, "state_scale"),
        ({"prune_test": "lp"}, "prune_test"),
        ({"refine_du": 0.0}, "refine_du"),
        ({"predictor": "neural"}, "predictor"),
        ({"substeps": 0}, "substeps"),
        ({"grid": 1}, "grid"),
        ({"regions_per_axis": 0}, "regions_per_axis"),
        ({"margin": -0.1}, "margin"),
        ({"add_equilibrium": "yes"}, "add_equilibrium"),
        ({"horizn": 10}, "horizn"),
        ({"region_of": "previous"}, "region_of"),
        ({"prune": False, "horizon": 12}, "prune"),
    ],
)
def test_bad_settings_are_rejected_by_key(table: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"controller\.adp\.{key}"):
        load_section(AdpSettings, table, "controller.adp")


def test_design_cli_writes_a_loadable_file_and_prints_json(tmp_path, monkeypatch, capsys) -> None:
    import json

    from daemon.cli import main

    monkeypatch.setenv("TANKD_DESIGN_CACHE", str(tmp_path / "cache"))
    cfg = tmp_path / "tankd.toml"
    cfg.write_text("[controller.adp]\nhorizon = 4\n")
    out = tmp_path / "d.npz"
    assert (
        main(["design", "--config", str(cfg), "--setpoint", "H3=0.20", "-o", str(out), "--json"])
        == 0
    )
    meta = json.loads(capsys.readouterr().out)
    d = load_design(out)
    assert meta["key"] == d.key and meta["mu"] == d.mu and len(meta["level_sizes"]) == 4
    assert d.ref.h[2] == pytest.approx(0.20)
    assert main(["design", "--config", str(cfg), "--setpoint", "H3=0.20"]) == 0
    text = capsys.readouterr().out
    assert "mu" in text and "design time" in text
    cfg.write_text("[controller.adp]\nterminal = 'riccati'\n")
    assert main(["design", "--config", str(cfg)]) == 2
    assert "controller.adp.terminal" in capsys.readouterr().err
    cfg.write_text("[plant]\nhmax = -1\n")
    assert main(["design", "--config", str(cfg)]) == 2
    assert "hmax" in capsys.readouterr().err


def test_lyapunov_terminal_weight_is_the_infinite_free_response_cost() -> None:
    d = compute_design(P, REF, AdpSettings(horizon=4, terminal="lyapunov"))
    np.testing.assert_allclose(d.QN, d.Ad.T @ d.QN @ d.Ad + d.Q, rtol=1e-10, atol=1e-12)
    # then the shared state block is the same at every level: P = Q + Aᵀ QN A = QN
    np.testing.assert_allclose(d.P, d.QN, rtol=1e-10)
    plain = compute_design(P, REF, AdpSettings(horizon=4))
    np.testing.assert_array_equal(plain.QN, plain.Q)


#: a small design's numbers (:func:`_numbers_digest`) by the algorithm version that made them;
#: a change of the design's numbers needs a new ALGORITHM_VERSION and its digest recorded here
KNOWN_DIGESTS = {1: "5a00c2391adbd2c8cd18c80906681b8803827fc37676ad49556dcb0085ecb8e7"}


def _numbers_digest(d: Design) -> str:
    """SHA-256 of a design's arrays written out as text: integers exactly, floats to 10
    significant digits (so the last bits of a platform's rounding do not count)."""
    import hashlib

    h = hashlib.sha256()
    for name, arr in sorted(d.arrays().items()):
        a = np.asarray(arr)
        if a.dtype.kind == "f":
            text = " ".join(f"{v:.9e}" for v in a.ravel())
        else:
            text = " ".join(str(int(v)) for v in a.ravel())
        h.update(f"{name}{a.shape}:{text};".encode())
    return h.hexdigest()


def test_a_change_of_the_designs_numbers_raises_the_algorithm_version() -> None:
    d = compute_design(P, REF, AdpSettings(horizon=4))
    assert list(d.level_sizes) == [1, 3, 7, 11]
    assert dsg.ALGORITHM_VERSION in KNOWN_DIGESTS, (
        f"ALGORITHM_VERSION {dsg.ALGORITHM_VERSION} has no known digest: record "
        f"{_numbers_digest(d)!r} in KNOWN_DIGESTS"
    )
    assert _numbers_digest(d) == KNOWN_DIGESTS[dsg.ALGORITHM_VERSION], (
        "the design's numbers changed: raise daemon.control.design.ALGORITHM_VERSION and "
        "record the new digest"
    )


def test_the_design_key_hashes_the_inputs_and_the_versions_not_the_code(monkeypatch) -> None:
    s = AdpSettings(horizon=4)
    key = dsg.design_key(P, REF, s)
    assert dsg.design_key(P, REF, AdpSettings(horizon=4, cache_dir="/elsewhere")) == key
    assert dsg.design_key(P, REF, AdpSettings(horizon=5)) != key
    assert dsg.design_key(P, setpoint_from_spec("H1=0.12", P), s) != key
    assert dsg.design_key(PlantParams(hmax=0.7), REF, s) != key
    monkeypatch.setattr(dsg, "ALGORITHM_VERSION", dsg.ALGORITHM_VERSION + 1)
    assert dsg.design_key(P, REF, s) != key
