"""Offset-free estimation: the target against the model's own equilibria, the EKF against known
parameter errors, closed loops on plants that differ from the model, re-design off the loop
thread."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from daemon.config import ConfigError, load_section
from daemon.control.registry import make_controller
from daemon.estimation import _estimator_jit as jit
from daemon.estimation.estimator import (
    EkfEstimator,
    EstimatorKind,
    EstimatorSettings,
    LowpassEstimator,
    cycle_config,
)
from daemon.estimation.offset_free import DesignMode, OffsetFreeController, with_estimator
from daemon.model import PlantParams, equilibrium, setpoint_from_spec, step
from daemon.model.scenarios import Scenario
from daemon.tools.simulate import run_closed_loop

P = PlantParams()
TS = 0.01


def _scaled(p: PlantParams, t1: float, t2: float, t3: float) -> PlantParams:
    return dataclasses.replace(
        p, kq=p.kq * (1 + t1), C=(p.C[0], p.C[1] * (1 + t2), p.C[2] * (1 + t3))
    )


# ------------------------------------------------------------------------------ settings


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"r_std": -1.0}, "estimator.r_std"),
        ({"q_param": -1e-4}, "estimator.q_param"),
        ({"p0_param": 0.0}, "estimator.p0_param"),
        ({"theta_limit": 1.5}, "estimator.theta_limit"),
        ({"kind": "kalman"}, "'ekf', 'lowpass', 'none'"),
        ({"r_std": "small"}, "estimator.r_std"),
        ({"bogus": 1}, "estimator.bogus"),
    ],
)
def test_bad_estimator_settings_are_rejected_by_name(table: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_section(EstimatorSettings, table, "estimator")


def test_estimator_flag_and_table(tmp_path: Path) -> None:
    import argparse

    from daemon.service.run import add_arguments
    from daemon.service.settings import load_settings

    cfg = tmp_path / "t.toml"
    cfg.write_text("[estimator]\nkind = 'lowpass'\ntau_s = 10.0\n")
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    s = load_settings(ap.parse_args(["--config", str(cfg)]))
    assert s.estimator.kind is EstimatorKind.LOWPASS and s.estimator.tau_s == 10.0
    assert s.to_dict()["estimator"]["kind"] == "lowpass"
    s = load_settings(ap.parse_args(["--config", str(cfg), "--estimator", "none"]))
    assert s.estimator.kind is EstimatorKind.NONE
    assert (
        load_settings(ap.parse_args([])).estimator.kind is EstimatorKind.EKF
    )  # offset-free by default
    with pytest.raises(ConfigError, match="estimator.kind"):
        load_settings(ap.parse_args(["--estimator", "magic"]))


# ------------------------------------------------------------------------------ target


@pytest.mark.parametrize("tank", [1, 2, 3])
@pytest.mark.parametrize("theta", [(0.0, 0.0, 0.0), (-0.05, -0.1, 0.04), (0.2, 0.1, -0.2)])
def test_target_is_the_scaled_models_equilibrium(
    tank: int, theta: tuple[float, float, float]
) -> None:
    level = {1: 0.10, 2: 0.15, 3: 0.20}[tank]
    r = [0.0, 0.0, 0.0]
    r[tank - 1] = level
    x1, x2, x3, u, q = jit.target(
        jit_pp(P), *theta, tank, *r, 0.0, 0.0, 0.0, P.u_min, P.u_max, 0.34
    )
    ref = equilibrium(
        _scaled(P, *theta), tank, level
    )  # the model module's own equilibrium: a second implementation
    np.testing.assert_allclose([x1, x2, x3, u, q], [*ref.h, ref.u, ref.q], rtol=1e-12)


def test_target_of_a_full_set_point_is_the_least_squares_equilibrium() -> None:
    theta = (0.03, -0.08, 0.05)
    p = _scaled(P, *theta)
    r = np.array([0.11, 0.17, 0.19])  # not an equilibrium of p

    def err(q: float) -> float:
        h = [(q / p.C[i]) ** (1 / p.alpha[i]) for i in range(3)]
        return float(np.sum((np.array(h) - r) ** 2))

    q_ref = minimize_scalar(err, bounds=(1e-6, 1e-4), method="bounded", options={"xatol": 1e-15}).x
    *_, q = jit.target(jit_pp(P), *theta, 0, *r, 0.0, 0.0, 0.0, P.u_min, P.u_max, 0.34)
    assert q == pytest.approx(q_ref, rel=1e-6)


def test_an_unreachable_target_is_the_nearest_reachable_one() -> None:
    # with the pump 40 % weaker, H1 = 0.19 needs more than u_max: the target is u_max's equilibrium
    x1, _, _, u, q = jit.target(
        jit_pp(P), -0.4, 0.0, 0.0, 1, 0.19, 0, 0, 0, 0, 0, P.u_min, P.u_max, 0.34
    )
    assert u == pytest.approx(P.u_max) and x1 < 0.19
    assert q == pytest.approx(0.6 * P.kq * (P.u_max - P.u0))


def test_lowpass_target_moves_the_named_level_by_the_disturbance() -> None:
    x1, x2, x3, u, _ = jit.target(
        jit_pp(P), 0, 0, 0, 3, 0, 0, 0.20, 0.0, 0.0, 0.004, P.u_min, P.u_max, 0.34
    )
    ref = equilibrium(P, 3, 0.196)
    np.testing.assert_allclose([x1, x2, x3, u], [*ref.h, ref.u], rtol=1e-12)


def jit_pp(p: PlantParams) -> np.ndarray:
    from daemon.model import _jit as _model_jit

    return _model_jit.pack(p)


# ------------------------------------------------------------------------------ the EKF


def test_ekf_recovers_known_parameter_errors_from_an_open_loop_experiment() -> None:
    """The true plant has kq -5 % and C2 -10 %: the EKF's theta converges to (-0.05, -0.10, 0)."""
    true = _scaled(P, -0.05, -0.10, 0.0)
    est = EkfEstimator(P, TS, EstimatorSettings())
    rng = np.random.default_rng(7)
    x = np.array(equilibrium(true, 1, 0.10).h)
    ref = setpoint_from_spec("H1=0.10", P)
    cfg, out = cycle_config(ref, P, 0.34, ref, 1.0, 1.0), np.zeros(jit.N_OUT)
    for k in range(40_000):  # 400 s, the input stepping between three levels every 50 s
        u = (0.70, 0.80, 0.75, 0.85)[(k // 5000) % 4]
        est.cycle(cfg, x + rng.normal(0.0, 0.5e-3, 3), out)
        est.predict(u)
        x = step(x, u, TS, true, 1)
    np.testing.assert_allclose(est.disturbances(), (-0.05, -0.10, 0.0), atol=4e-3)
    np.testing.assert_allclose(est.levels(), x, atol=5e-4)
    p_hat = est.model_params()
    assert p_hat.kq == pytest.approx(true.kq, rel=5e-3) and p_hat.C[1] == pytest.approx(
        true.C[1], rel=5e-3
    )


def test_lowpass_tracks_the_output_disturbance() -> None:
    est = LowpassEstimator(P, TS, EstimatorSettings(tau_s=5.0))
    x = np.array(equilibrium(P, 1, 0.10).h)
    offset = np.array([0.002, -0.001, 0.003])  # a sensor bias from the second sample on
    ref = setpoint_from_spec("H1=0.10", P)
    cfg, out = cycle_config(ref, P, 0.34, ref, 1.0, 1.0), np.zeros(jit.N_OUT)
    est.cycle(cfg, x, out)
    est.predict(equilibrium(P, 1, 0.10).u)
    for _ in range(6000):
        est.cycle(cfg, x + offset, out)
        est.predict(equilibrium(P, 1, 0.10).u)
    np.testing.assert_allclose(est.disturbances(), offset, atol=1e-6)
    # the target moves the named level by the disturbance: H1 + d1 = 0.10
    np.testing.assert_allclose(
        out[jit.OUT_S : jit.OUT_S + 3], equilibrium(P, 1, 0.10 - 0.002).h, rtol=1e-6
    )


# ------------------------------------------------------------------------------ closed loops

HOLD = Scenario("hold", "H1=0.10", ((0.0, "H1=0.10"),), noise_std=0.5e-3, seed=3, duration=400.0)


def _hold(method: str, kind: str, true: PlantParams) -> tuple[float, int, np.ndarray]:
    ctl = make_controller(method, {}, P)
    if kind != "none":
        ctl = with_estimator(ctl, EstimatorSettings(kind=EstimatorKind(kind)), P, TS, 0.34)
    res = run_closed_loop(ctl, HOLD, P, plant=true)
    last = res.t >= HOLD.duration - 100.0
    offset = float(np.mean(res.h[last, 0])) - 0.10
    changes = int(np.count_nonzero(np.abs(np.diff(res.u[last])) > 1e-3))
    return offset, changes, res.h


@pytest.mark.parametrize("method", ["ADP-1", "ADP-2", "ADP-3"])
def test_adp_is_offset_free_on_a_weaker_pump(method: str) -> None:
    true = dataclasses.replace(P, kq=P.kq * 0.95)
    offset, changes, _ = _hold(method, "ekf", true)
    assert abs(offset) < 1e-4 and changes < 100  # < 0.1 mm, < 1 change per second
    plain, _, _ = _hold(method, "none", true)
    assert plain < -1e-3  # without the estimator the same plant leaves more than a millimetre


def test_ekf_absorbs_a_30_percent_pump_drift_without_an_interlock() -> None:
    def plant(t: float) -> PlantParams:
        f = min(max((t - 50.0) / 60.0, 0.0), 1.0)
        return dataclasses.replace(P, kq=P.kq * (1 - 0.3 * round(f * 60) / 60))

    ctl = with_estimator(make_controller("ADP-2", {}, P), EstimatorSettings(), P, TS, 0.34)
    res = run_closed_loop(ctl, HOLD, P, plant=plant)
    last = res.t >= HOLD.duration - 100.0
    assert abs(np.mean(res.h[last, 0]) - 0.10) < 1e-4
    assert res.h.max() < 0.34 and ctl.estimator.disturbances()[0] == pytest.approx(-0.3, abs=0.01)


def test_nominal_plant_keeps_its_s1_tracking() -> None:
    """On the model itself the estimator must not cost tracking: S1's ISE within 1 % of the plain
    law's.
    """
    from daemon.model.scenarios import get_scenario

    s1 = get_scenario("S1")
    plain = run_closed_loop(make_controller("ADP-2", {}, P), s1, P).metrics()["ise"]
    ctl = with_estimator(make_controller("ADP-2", {}, P), EstimatorSettings(), P, TS, 0.34)
    est = run_closed_loop(ctl, s1, P).metrics()["ise"]
    assert est == pytest.approx(plain, rel=0.01)


# ------------------------------------------------------------------------------ re-design


def test_redesign_runs_on_a_worker_thread_and_is_swapped_in_at_a_cycle_boundary() -> None:
    """A design that does not finish: the cycles go on with the design in force until it is
    released.
    """
    inner = make_controller("ADP-2", {}, P)
    threads: list[int] = []
    release = threading.Event()
    prepare = inner.prepare_adapted

    def prepare_when_released(params: PlantParams, ref) -> None:
        threads.append(threading.get_ident())
        release.wait()
        prepare(params, ref)

    inner.prepare_adapted = prepare_when_released  # type: ignore[method-assign]  # holds the re-design until the test releases it
    est = EkfEstimator(P, TS, EstimatorSettings())
    ctl = OffsetFreeController(inner, est, EstimatorSettings(), 0.34, DesignMode.THREAD)
    events: list[tuple[str | None, int]] = []
    k = 0
    ctl.bind_events(lambda kind, msg, **f: events.append((f.get("phase"), k)))
    ref = setpoint_from_spec("H1=0.10", P)
    ctl.prepare(ref)
    true = _scaled(P, 0.0, -0.10, 0.0)
    x = np.array(equilibrium(true, 1, 0.10).h)

    def cycle() -> None:
        nonlocal x, k
        cmd = ctl.update(x, ref)
        ctl.applied(cmd.u)
        x = step(x, cmd.u, TS, true, 1)
        k += 1

    while not events:
        cycle()
    assert events == [("requested", k - 1)]
    for _ in range(500):  # five seconds of cycles while the design is held up
        cycle()
    assert [ph for ph, _ in events] == ["requested"] and ctl._point is ref
    release.set()
    job = ctl._pending[2]
    job.result(timeout=60)
    cycle()
    # swapped in at the start of the first cycle after it was ready, never on the caller's
    # (the loop's) thread
    assert events[-1] == ("applied", k - 1)
    assert threads and threads[0] != threading.get_ident()
    assert ctl._point is not ref and ctl._point.tank == 1 and ctl.design_key(ctl._point) is not None


def test_redesign_now_is_deterministic() -> None:
    def run() -> list[float]:
        ctl = with_estimator(make_controller("ADP-2", {}, P), EstimatorSettings(), P, TS, 0.34)
        res = run_closed_loop(
            ctl, dataclasses.replace(HOLD, duration=60.0), P, plant=_scaled(P, 0, -0.1, 0)
        )
        return res.u.tolist()

    assert run() == run()
