"""The rehearsal of the compute before each deadline (``loop.warm``): it changes no command and
no state, and it is skipped rather than allowed to end past the deadline."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_loop import Sink

from daemon.config import load_section
from daemon.control.adp import AdpController
from daemon.control.base import Controller
from daemon.control.registry import make_controller
from daemon.estimation.estimator import EstimatorKind, EstimatorSettings
from daemon.estimation.offset_free import DesignMode, OffsetFreeController, with_estimator
from daemon.model import Equilibrium, PlantParams, setpoint_from_spec, step
from daemon.rt.loop import ControlLoop
from daemon.rt.result import RunResult
from daemon.rt.settings import LoopSettings
from daemon.rt.sleep import AbsoluteSleeper, Rehearsal
from drivers.fmu import make

P = PlantParams()
TS = 0.01
REF = setpoint_from_spec("H1=0.10", P)
#: a set point change mid-run, so that the rehearsal also meets a new set point and re-designs
SCHEDULE = [(0.0, REF), (8.0, setpoint_from_spec("H1=0.13", P))]
H0 = [0.03, 0.05, 0.05]
#: what every step of the log must repeat bit for bit
KEYS = ("u", "u_cmd", "diag", "h_est", "d_est", "h_target", "u_target")


class RehearsingLoop(ControlLoop):
    """The fast loop with the real-time tick's rehearsal (``_rehearse``: the controller's warm
    on the last computed cycle's input) before every cycle."""

    rehearsed = 0

    def cycle(self, lateness_us: float) -> None:
        if self._last_input is not None:
            self.rehearsed += 1
        self._rehearse()
        super().cycle(lateness_us)


def _controller(kind: str) -> Controller:
    inner = make_controller("ADP-2", {}, P)
    if kind == "none":
        return inner
    settings = EstimatorSettings(kind=EstimatorKind(kind))
    return with_estimator(inner, settings, P, TS, 0.34, DesignMode.NOW)


def _run(
    fmu_path: Path,
    kind: str,
    loop_cls: type[ControlLoop] = ControlLoop,
    duration: float = 16.0,
    realtime: bool = False,
    schedule: list[tuple[float, Equilibrium]] | None = None,
) -> tuple[RunResult, list[dict[str, Any]], ControlLoop]:
    settings = load_section(LoopSettings, {"fast": not realtime, "warm": True}, "loop")
    drv = make({"h0": H0, "noise_std": 5e-4, "noise_seed": 7}, P)
    drv.period = TS
    drv.open()
    ctl = _controller(kind)
    sched = schedule or SCHEDULE
    for _, ref in sched:
        ctl.prepare(ref)
    sink = Sink()
    cl = loop_cls(drv, ctl, P, settings, sched, sink.record, sink.event, duration=duration)
    try:
        result = cl.run_thread() if realtime else cl.run_fast()
    finally:
        drv.close()
    return result, sink.steps, cl


def _commands(steps: list[dict[str, Any]]) -> list[tuple[Any, ...]]:
    return [tuple(r[k] for k in KEYS) for r in steps]


@pytest.mark.parametrize("kind", ["ekf", "lowpass", "none"])
def test_a_rehearsal_before_every_cycle_changes_no_command(fmu_path: Path, kind: str) -> None:
    _, plain, _ = _run(fmu_path, kind)
    _, warmed, loop = _run(fmu_path, kind, RehearsingLoop)
    assert isinstance(loop, RehearsingLoop) and loop.rehearsed == len(plain) - 1
    assert len(plain) == len(warmed) == 1600
    assert _commands(warmed) == _commands(plain)
    if kind != "none":  # the re-design after the set point change happened in both
        assert plain[900]["u_target"] != plain[700]["u_target"]


@pytest.mark.slow
def test_a_real_time_run_with_the_rehearsal_gives_the_fast_runs_commands(fmu_path: Path) -> None:
    """With one set point the real-time run (rehearsing before each deadline) must repeat the
    fast run bit for bit, up to the first overrun: from there on the FMU plant has passed the
    skipped ticks too, as a rig would have, and the runs part."""
    one = [(0.0, REF)]
    _, fast, _ = _run(fmu_path, "ekf", duration=1.0, schedule=one)
    out: list[tuple[RunResult, list[dict[str, Any]], ControlLoop]] = []
    th = threading.Thread(
        target=lambda: out.append(_run(fmu_path, "ekf", realtime=True, duration=1.0, schedule=one))
    )
    th.start()
    th.join(30)
    result, real, _ = out[0]
    assert result.rehearsals is not None and result.rehearsals_skipped is not None
    assert result.rehearsals + result.rehearsals_skipped >= result.steps - 1 > 0
    assert result.rehearsals > 0
    ts = [r["t"] for r in real]  # a record's plant time: an overrun's skipped ticks show in it
    kept = next((i for i in range(1, len(ts)) if ts[i] - ts[i - 1] > 1.5 * TS), len(ts))
    assert kept > 0
    assert _commands(real[:kept]) == _commands(fast[:kept])


def _state(ctl: OffsetFreeController) -> tuple[Any, ...]:
    est, inner = ctl.estimator, ctl.inner
    assert isinstance(inner, AdpController)
    return (
        est.buf.tobytes(),
        est.ready,
        est._u,
        ctl._out.tobytes(),
        ctl._cfg.tobytes(),
        ctl._point,
        ctl._ref,
        ctl._adapted,
        ctl._pending,
        ctl._wait,
        inner._prev,  # the ADP's hysteresis state
        inner._last,
    )


@pytest.mark.parametrize("kind", ["ekf", "lowpass"])
def test_warm_leaves_the_controller_and_estimator_as_they_were(kind: str) -> None:
    ctl = _controller(kind)
    assert isinstance(ctl, OffsetFreeController)
    ctl.prepare(REF)
    x = np.array(H0)
    ctl.warm(x, REF)  # before the first measurement: nothing to rehearse, nothing changed
    assert not ctl.estimator.ready and ctl._point is None
    checked = 0
    for k in range(600):
        before = _state(ctl)
        ctl.warm(x, REF)
        assert _state(ctl) == before, k
        warm_out = ctl._warm_out.copy()
        cmd = ctl.update(x, REF)
        if k > 0:
            # the rehearsal ran the cycle's kernels on the same state and levels: the same
            # outputs as the cycle itself, in its own scratch
            assert warm_out.tobytes() == ctl._out.tobytes(), k
            checked += 1
        ctl.applied(cmd.u)
        x = step(x, min(max(cmd.u, P.u_min), P.u_max), TS, P, 1)
    assert checked == 599


def test_adp_warm_keeps_the_previous_command_and_skips_an_unserved_set_point() -> None:
    ctl = make_controller("ADP-2", {}, P)  # hold_margin 0.01: the hysteresis is on
    assert isinstance(ctl, AdpController)
    other = setpoint_from_spec("H1=0.13", P)
    ctl.prepare(REF)
    h = np.array([0.09, 0.07, 0.06])
    ctl.warm(h, REF)  # nothing served yet
    first = ctl.update(h, REF)
    prev = ctl._prev
    ctl.warm(np.array([0.2, 0.1, 0.1]), REF)
    ctl.warm(h, other)  # not prepared: skipped, no error
    assert ctl._prev == prev
    assert ctl.update(h, REF) == first


def test_the_rehearsal_learns_its_cost_and_is_skipped_when_it_would_end_late() -> None:
    def busy() -> None:  # a rehearsal of at least 2 ms
        end = time.monotonic_ns() + 2_000_000
        while time.monotonic_ns() < end:
            pass

    r = Rehearsal(busy, budget_ns=100_000)
    r.run(time.monotonic_ns() + 50_000_000)
    assert r.runs == 1 and r.budget_ns >= 2_000_000  # raised at once to the cost it saw
    r.run(time.monotonic_ns() + 1_000_000)  # a deadline sooner than its cost: not run
    assert r.runs == 1 and r.skipped == 1
    # through the sleeper: it wakes the budget early, and the rehearsal ends before the deadline
    sleeper = AbsoluteSleeper(0)
    deadline = time.monotonic_ns() + 20_000_000
    sleeper.sleep_until(deadline, r)
    assert r.runs + r.skipped == 3 and time.monotonic_ns() >= deadline


def test_the_early_hook_runs_in_the_spin_before_the_deadline_and_never_after_it() -> None:
    sleeper = AbsoluteSleeper(20_000_000)  # a fixed 20 ms spin: the hook has time to spare
    ran: list[int] = []
    deadline = time.monotonic_ns() + 40_000_000
    sleeper.sleep_until(deadline, None, lambda: ran.append(time.monotonic_ns()))
    assert len(ran) == 1 and ran[0] < deadline <= time.monotonic_ns()
    # a deadline already past leaves no spin: the hook is left to the cycle itself
    sleeper.sleep_until(time.monotonic_ns() - 1, None, lambda: ran.append(0))
    assert len(ran) == 1
