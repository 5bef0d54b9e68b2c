"""Online ADP-1/2/3: commands in U_v, ADP-3 in the box, batch = update, closed loops on the
model.
"""

from __future__ import annotations

import numpy as np
import pytest

from daemon.control.adp import AdpController, NotPreparedError
from daemon.control.adp_settings import AdpSettings
from daemon.control.registry import make_controller
from daemon.model import PlantParams, setpoint_from_spec, step
from daemon.model.scenarios import get_scenario
from daemon.tools.simulate import run_closed_loop

# one worker runs this module: its fixtures (the three designs of ``controllers``)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("adp_control")

P = PlantParams()
REF = setpoint_from_spec("H1=0.10", P)


@pytest.fixture(scope="module")
def settings(tmp_path_factory) -> AdpSettings:
    return AdpSettings(cache_dir=str(tmp_path_factory.mktemp("designs")))


@pytest.fixture(scope="module")
def controllers(settings: AdpSettings) -> dict[str, AdpController]:
    out = {}
    for name in ("ADP-1", "ADP-2", "ADP-3"):
        c = AdpController(name, settings, P)
        c.prepare(REF)
        out[name] = c
    return out


def _states(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, P.hmax, (n, 3))


def test_commands_lie_in_the_candidate_sets_and_the_control_range(controllers, settings) -> None:
    U = controllers["ADP-1"].design(REF).u_levels
    assert REF.u in U and len(U) == settings.levels + 1
    refined = np.concatenate(
        [U + q * settings.refine_du for q in range(-settings.refine_w, settings.refine_w + 1)]
    )
    for name, c in controllers.items():
        for h in _states(300, 4):
            u = c.update(h, REF).u
            assert P.u_min <= u <= P.u_max
            allowed = refined if name == "ADP-2" else U
            assert np.min(np.abs(allowed - u)) < 1e-12, (name, u)


def test_adp3_never_predicts_a_level_outside_the_box(controllers, settings) -> None:
    c = controllers["ADP-3"]
    U = c.design(REF).u_levels
    hi = P.hmax - settings.margin
    infeasible = 0
    for h in _states(400, 5):
        cmd = c.update(h, REF)
        preds = step(np.broadcast_to(h, (len(U), 3)), U, settings.delta, P, settings.substeps)
        feasible = np.all(preds <= hi, axis=1)
        if feasible.any():
            assert cmd.diagnostics["feasible"]
            nxt = step(h, cmd.u, settings.delta, P, settings.substeps)
            assert np.all(nxt <= hi) and np.all(nxt >= 0.0)
        else:
            infeasible += 1
            assert not cmd.diagnostics["feasible"]
    # the unconstrained ADP-1 does leave the box from some of these states: the constraint is active
    leaves = 0
    for h in _states(400, 5):
        nxt = step(h, controllers["ADP-1"].update(h, REF).u, settings.delta, P, settings.substeps)
        leaves += bool(np.any(nxt > hi))
    assert leaves > 0
    assert infeasible < 400


@pytest.mark.slow
def test_batch_evaluation_matches_update(controllers) -> None:
    H = _states(50, 6)
    for c in controllers.values():
        u, J, hn = c.evaluate_batch(H, REF)
        for k, h in enumerate(H):
            cmd = c.update(h, REF)  # the batch is the memoryless law: update's "v"
            assert cmd.diagnostics["v"] == u[k] and cmd.diagnostics["cost"] == J[k]
            assert cmd.u == u[k] or cmd.diagnostics["held"]
        assert hn.shape == (50, 3)
        full = c.evaluate_batch_full(H, REF)
        for k, h in enumerate(H):
            d = c.update(h, REF).diagnostics
            assert (d["candidate"], d["matrix"], d["stage"], d["feasible"]) == (
                int(full[k, 5]),
                int(full[k, 6]),
                int(full[k, 7]),
                bool(full[k, 8]),
            )
            assert type(d["candidate"]) is int and type(d["feasible"]) is bool


@pytest.mark.slow
def test_a_candidates_cost_is_at_least_its_stage_cost(controllers) -> None:
    # the premise of skipping candidates: V̂ >= 0, so J(v) >= x'Qx + R (v - u_eq)^2
    c = controllers["ADP-1"]
    d = c.design(REF)
    assert d.value_nonnegative()
    H = np.concatenate(
        [_states(300, 11), REF.h_arr + np.random.default_rng(12).normal(0, 1e-3, (300, 3))]
    )
    x = H - REF.h_arr
    for v in d.u_levels:
        J = c.stage1_values(H, np.full(len(H), v), REF)
        lower = np.einsum("ki,ij,kj->k", x, d.Q, x) + d.R * (v - REF.u) ** 2
        assert np.all(lower - d.rounding_slack() <= J)


@pytest.mark.parametrize("name", ["ADP-1", "ADP-2", "ADP-3"])
def test_skipping_candidates_by_that_bound_changes_no_step(controllers, name) -> None:
    from daemon.control import _adp_jit, _adp_pack

    fv, iv, tab = controllers[name]._get(REF).args
    exhaustive = fv.copy()
    exhaustive[_adp_pack.FX_SLACK] = np.inf  # never skip
    # near the set point, where most candidates are skipped, and across the box
    H = np.concatenate(
        [REF.h_arr + np.random.default_rng(13).normal(0, 2e-3, (500, 3)), _states(500, 14)]
    )
    skip, every = np.empty((len(H), 9)), np.empty((len(H), 9))
    _adp_jit.solve(H, fv, iv, tab, skip)
    _adp_jit.solve(H, exhaustive, iv, tab, every)
    np.testing.assert_array_equal(skip, every)


def test_update_takes_lists_and_strided_levels_and_rejects_a_wrong_shape(controllers) -> None:
    c = controllers["ADP-2"]
    H = np.asfortranarray(_states(5, 7))  # rows of a Fortran array are strided views
    for h in H:
        want = c.update(np.ascontiguousarray(h), REF)
        assert c.update(h, REF) == want and c.update(list(h), REF) == want
    with pytest.raises(ValueError):
        c.update(np.zeros(4), REF)


def test_update_returns_a_genuine_immutable_command(controllers) -> None:
    from daemon.control.base import Command

    cmd = controllers["ADP-2"].update(REF.h_arr, REF)
    assert isinstance(cmd, Command) and cmd == Command(cmd.u, dict(cmd.diagnostics))
    assert cmd._asdict()["u"] == cmd.u
    with pytest.raises(AttributeError):
        cmd.u = 0.0  # type: ignore[misc]  # the assignment is the error under test


def test_diagnostics_name_candidate_cost_matrix_and_stage(controllers) -> None:
    d = controllers["ADP-2"].update(np.array([0.05, 0.1, 0.1]), REF).diagnostics
    assert set(d) >= {"candidate", "v", "cost", "matrix", "stage"}
    assert d["stage"] in (1, 2) and 0 <= d["matrix"] < controllers["ADP-2"].design(REF).mu


def test_update_for_an_unprepared_set_point_is_a_clear_error(settings) -> None:
    c = AdpController("ADP-1", settings, P)
    assert not c.is_prepared(REF)
    with pytest.raises(NotPreparedError, match="not prepared"):
        c.update(REF.h_arr, REF)


def test_registry_builds_adp_from_the_controller_table(tmp_path) -> None:
    c = make_controller("ADP-2", {"adp": {"levels": 4, "cache_dir": str(tmp_path)}}, P)
    assert isinstance(c, AdpController) and c.settings.levels == 4 and c.name == "ADP-2"


@pytest.mark.parametrize("name", ["ADP-1", "ADP-2", "ADP-3"])
def test_s1_stays_below_overflow(controllers, name) -> None:
    res = run_closed_loop(controllers[name], get_scenario("S1"), P)
    m = res.metrics()
    assert m["max_level_m"] < 0.34
    # tracking: by the set point step at 125 s the error has shrunk to less than half (tank 3's
    # time constant is about 140 s, so it is not settled yet)
    k = int(120 / 0.01)
    assert np.max(np.abs(res.h[k] - res.h_ref[k])) < 0.5 * np.max(np.abs(res.h[0] - res.h_ref[0]))


@pytest.mark.parametrize("name", ["ADP-1", "ADP-2"])
def test_s3_holds_the_set_point_within_a_tenth_of_a_millimetre(controllers, name) -> None:
    res = run_closed_loop(controllers[name], get_scenario("S3"), P)
    m = res.metrics()
    assert m["mean_offset_m"] < 1e-4


def test_without_the_equilibrium_input_adp1_cannot_hold_s3(tmp_path) -> None:
    c = AdpController("ADP-1", AdpSettings(add_equilibrium=False, cache_dir=str(tmp_path)), P)
    res = run_closed_loop(c, get_scenario("S3"), P, duration=100.0)
    # the plain levels bracket u_eq: the loop switches between them (chatter)
    assert res.metrics()["input_changes_per_s"] > 1.0


def test_a_diverging_prediction_is_never_chosen(tmp_path) -> None:
    # one RK4 step over 20 s can diverge from a nearly empty bottom tank
    s = AdpSettings(substeps=1, cache_dir=str(tmp_path))
    some = np.array([0.05302183, 0.17156696, 0.00149948])  # diverges under high inputs only
    every = np.array([0.327, 0.2855, 0.00096])  # diverges under every input
    U = np.linspace(P.u_min, P.u_max, s.levels)
    ok = np.isfinite(step(np.broadcast_to(some, (len(U), 3)), U, s.delta, P, 1)).all(axis=1)
    assert ok.any() and not ok.all()
    assert (
        not np.isfinite(step(np.broadcast_to(every, (len(U), 3)), U, s.delta, P, 1))
        .all(axis=1)
        .any()
    )
    for name in ("ADP-1", "ADP-2", "ADP-3"):
        c = AdpController(name, s, P)
        c.prepare(REF)
        cmd = c.update(some, REF)
        assert np.all(np.isfinite(step(some, cmd.u, s.delta, P, 1))) and np.isfinite(
            cmd.diagnostics["cost"]
        )
        cmd = c.update(every, REF)  # nothing usable: a command in range, flagged
        assert P.u_min <= cmd.u <= P.u_max and not cmd.diagnostics["feasible"]


def test_adp3_with_the_region_of_the_current_state(tmp_path) -> None:
    s = AdpSettings(region_of="current", regions_per_axis=4, grid=25, cache_dir=str(tmp_path))
    c = AdpController("ADP-3", s, P)
    c.prepare(REF)
    d = c.design(REF)
    for h in _states(100, 8):
        cmd = c.update(h, REF)
        assert np.min(np.abs(d.u_levels - cmd.u)) < 1e-12
        # the matrix comes from the subset of the current state's region
        g = int(np.ravel_multi_index(tuple(np.minimum((h / P.hmax * 4).astype(int), 3)), (4, 4, 4)))
        if cmd.diagnostics["feasible"]:
            assert cmd.diagnostics["matrix"] in set(
                d.region_idx[d.region_ptr[g] : d.region_ptr[g + 1]]
            )


def _value(design, h: np.ndarray, v: float) -> float:
    """``L(x, v) + min_i x̄₊ᵀ P̄_i x̄₊`` in numpy from the design's arrays (the unconstrained
    stage-1 value).
    """
    x, xn = (
        h - REF.h_arr,
        step(h, v, design.settings.delta, P, design.settings.substeps) - REF.h_arr,
    )
    return float(
        x @ design.Q @ x
        + design.R * (v - REF.u) ** 2
        + xn @ design.P @ xn
        + np.min(2.0 * design.p @ xn + design.r)
    )


def test_the_hold_keeps_the_previous_command_only_within_its_margin(settings) -> None:
    c = AdpController("ADP-2", settings, P)
    c.prepare(REF)
    m = settings.hold_margin
    assert m > 0
    # a slow drift with noise, so that the best choice changes now and then and flips on the noise
    rng = np.random.default_rng(11)
    H = np.linspace([0.08, 0.15, 0.16], [0.12, 0.20, 0.20], 600) + rng.normal(0.0, 5e-4, (600, 3))
    prev, held = None, 0
    for h in H:
        cmd = c.update(h, REF)
        d = cmd.diagnostics
        if d["held"]:
            held += 1
            assert prev is not None and cmd.u == prev != d["v"]
            assert _value(c.design(REF), h, prev) <= d["cost"] + m * abs(d["cost"]) + 1e-12
        else:
            assert cmd.u == d["v"]
            if prev is not None and d["v"] != prev:  # the previous command was not good enough
                assert _value(c.design(REF), h, prev) > d["cost"] + m * abs(d["cost"]) - 1e-12
        prev = cmd.u
    assert held > 0
    c.reset()  # forgets the previous command: the first step is the memoryless choice
    first = c.update(H[0], REF)
    assert not first.diagnostics["held"] and first.u == first.diagnostics["v"]


@pytest.mark.slow
def test_without_the_hold_update_is_the_memoryless_law() -> None:
    c = AdpController("ADP-2", AdpSettings(hold_margin=0.0), P)  # the tests' design cache
    c.prepare(REF)
    H = np.linspace([0.08, 0.15, 0.16], [0.12, 0.20, 0.20], 300)
    u = c.evaluate_batch(H, REF)[0]
    assert [c.update(h, REF).u for h in H] == list(u)


def test_the_hold_stops_adp2_chattering_on_noise_in_s2(tmp_path) -> None:
    changes = {}
    for m in (0.0, 0.01):
        c = AdpController("ADP-2", AdpSettings(cache_dir=str(tmp_path), hold_margin=m), P)
        met = run_closed_loop(c, get_scenario("S2"), P).metrics()
        changes[m] = (met["input_changes"], met["ise"])
    assert changes[0.0][0] > 1000 and changes[0.01][0] < 50
    assert changes[0.01][1] <= changes[0.0][1] * 1.02  # and the ISE is no worse than 2 %


def _brute_force(c: AdpController, h: np.ndarray) -> tuple[float, int, bool]:
    """The best cost over every candidate of ``c``'s law at ``h``, in numpy from the design and the
    model.

    Returns the cost (inf when ADP-3 has no feasible candidate), the stage that attains it, and
    whether ADP-3's constraints mattered: the box rejected the candidate that would be best
    without it, or the region's reduced set raised the winner's value.
    Stage 1 values each candidate ``v`` of U_v with ``L(x, v) + x₊ᵀPx₊ + min_i (2 p_iᵀx₊ + r_i)``;
    ADP-3 only candidates predicted inside ``[0, hmax - margin]``, with the matrices of the
    predicted levels' region; ADP-2 then tries ``v* + q Δu`` with the stage-1 matrix fixed.
    """
    d = c.design(REF)
    s = d.settings
    x = h - REF.h_arr
    L0 = float(x @ d.Q @ x)

    def parts(v: float) -> tuple[np.ndarray, float, np.ndarray]:
        y = step(h, v, s.delta, P, s.substeps)
        xn = y - REF.h_arr
        return y, L0 + d.R * (v - REF.u) ** 2 + float(xn @ d.P @ xn), 2.0 * d.p @ xn + d.r

    costs, free = [], []
    for v in d.u_levels:
        y, base, affine = parts(float(v))
        free.append(base + float(np.min(affine)))
        if c.name == "ADP-3":
            n = s.regions_per_axis
            if y.max() > P.hmax - s.margin or y.min() < 0.0:
                costs.append(np.inf)
                continue
            at = (
                h if s.region_of == "current" else y
            )  # whose region's reduced set values the candidate
            g = int(
                np.ravel_multi_index(
                    tuple(np.minimum((at / P.hmax * n).astype(int), n - 1)), (n, n, n)
                )
            )
            affine = affine[d.region_idx[d.region_ptr[g] : d.region_ptr[g + 1]]]
        costs.append(base + float(np.min(affine)))
    j = int(np.argmin(costs))
    best, stage = costs[j], 1
    binding = not np.isfinite(costs[int(np.argmin(free))]) or best > free[j] + 1e-12
    if c.name == "ADP-2":
        v_star = float(d.u_levels[j])
        i_star = int(np.argmin(parts(v_star)[2]))
        for q in range(-s.refine_w, s.refine_w + 1):
            v = v_star + q * s.refine_du
            if q == 0 or not P.u_min - 1e-12 <= v <= P.u_max + 1e-12:
                continue
            _, base, affine = parts(v)
            if base + float(affine[i_star]) < best:
                best, stage = base + float(affine[i_star]), 2
    return best, stage, binding


@pytest.mark.parametrize(
    "name, variant", [("ADP-1", None), ("ADP-2", None), ("ADP-3", None), ("ADP-3", "current")]
)
def test_the_choice_is_the_best_candidate_by_brute_force(
    controllers, settings, name, variant
) -> None:
    if variant is None:
        c = controllers[name]
    else:  # the reduced sets of the current levels' region, 4 per axis: there they often decide
        c = AdpController(
            name,
            AdpSettings(
                region_of="current", regions_per_axis=4, grid=25, cache_dir=settings.cache_dir
            ),
            P,
        )
        c.prepare(REF)
    H = np.concatenate(
        [_states(1000, 21), REF.h_arr + np.random.default_rng(22).normal(0, 5e-3, (100, 3))]
    )
    refined = constrained = 0
    for h in H:
        d = c.update(h, REF).diagnostics  # "v" and "cost": the memoryless law's choice
        best, stage, binding = _brute_force(c, h)
        if not np.isfinite(
            best
        ):  # ADP-3 with no feasible candidate: its own fallback, tested above
            assert name == "ADP-3" and not d["feasible"]
            continue
        assert d["cost"] == pytest.approx(best, rel=1e-9, abs=1e-12), (name, h, d)
        assert d["stage"] == stage
        refined += stage == 2
        constrained += binding
    if name == "ADP-2":
        assert refined > 10  # the refinement did win, so it was checked
    if variant is not None:
        assert (
            constrained >= 20
        )  # the box or the reduced sets did change the choice, so that was checked
