"""The control loop against the real FMU: cycle semantics, interlocks and faults injected by
the FMU driver."""

from __future__ import annotations

import itertools
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.config import ConfigError, load_section
from daemon.control.base import Command, Controller
from daemon.control.fixed import FixedVoltage
from daemon.model import Equilibrium, PlantParams, setpoint_from_spec, step
from daemon.rt.loop import ControlLoop
from daemon.rt.result import EXIT_FAULT, EXIT_OK, RunResult
from daemon.rt.settings import LoopSettings
from drivers.base import SensorFault
from drivers.fmu import FmuDriver, make
from drivers.fmu_settings import FmuSettings

P = PlantParams()
REF = setpoint_from_spec("H1=0.10", P)


class Sink:
    """The loop's record and event outputs collected in memory."""

    def __init__(self) -> None:
        self.steps: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []

    def record(self, rec: dict[str, Any]) -> bool:
        self.steps.append(rec)
        return True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        self.events.append({"kind": kind, "message": message, **fields})
        return True

    def kinds(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["kind"] == kind]


def fmu_driver(fmu_path: Path, period: float = 0.01, **table: Any) -> FmuDriver:
    drv = make({"fmu": str(fmu_path), **table}, P)
    drv.period = period
    drv.open()
    return drv


def run_fast(
    fmu_path: Path,
    controller: Controller,
    duration: float,
    loop: dict[str, Any] | None = None,
    setpoints: list[tuple[float, Equilibrium]] | None = None,
    **table: Any,
) -> tuple[RunResult, Sink, FmuDriver]:
    settings = load_section(LoopSettings, {"fast": True, **(loop or {})}, "loop")
    drv = fmu_driver(fmu_path, settings.period, **table)
    sink = Sink()
    cl = ControlLoop(
        drv,
        controller,
        P,
        settings,
        setpoints or [(0.0, REF)],
        sink.record,
        sink.event,
        duration=duration,
    )
    try:
        result = cl.run_fast()
    finally:
        drv.close()
    return result, sink, drv


# ------------------------------------------------------------------------ driver


def test_fmu_driver_follows_the_cycle_semantics_and_matches_the_model(fmu_path: Path) -> None:
    drv = fmu_driver(fmu_path, h0=[0.03, 0.05, 0.05], substeps=10)
    x = np.array([0.03, 0.05, 0.05])
    try:
        first = drv.read()
        assert first.seq == 0 and first.t == 0.0 and np.allclose(first.h, x)
        assert not first.status & first.status.PUMP_ENABLED
        for k in range(200):
            r = drv.read()
            assert r.seq == k and r.t == pytest.approx(k * 0.01)
            np.testing.assert_allclose(r.h, x, atol=1e-12)
            drv.write(0.8)
            x = step(x, 0.8, 0.01, P, 10)
        assert drv.read().status & first.status.PUMP_ENABLED
        drv.stop()
        assert not drv.read().status & first.status.PUMP_ENABLED
    finally:
        drv.close()
        drv.close()  # twice is safe


def test_the_default_fmu_substeps_agree_with_ten(fmu_path: Path) -> None:
    finals = []
    for substeps in (FmuSettings().substeps, 10):
        drv = fmu_driver(fmu_path, h0=[0.03, 0.05, 0.05], substeps=substeps)
        for k in range(3000):
            drv.read()
            drv.write(0.95 if k < 1500 else 0.55)
        finals.append(drv.levels)
        drv.close()
    np.testing.assert_allclose(finals[0], finals[1], rtol=0, atol=1e-10)


def test_fmu_driver_noise_is_seeded_and_h_true_stays_clean(fmu_path: Path) -> None:
    runs = []
    for _ in range(2):
        drv = fmu_driver(fmu_path, h0=[0.1, 0.17, 0.18], noise_std=0.5e-3, noise_seed=7)
        rows = []
        for _ in range(50):
            r = drv.read()
            assert r.h_true is not None  # the FMU knows its true levels
            rows.append((r.h.copy(), r.h_true.copy()))
            drv.write(0.745)
        drv.close()
        runs.append(rows)
    noise = np.array([h - ht for h, ht in runs[0]])
    assert 0.2e-3 < noise.std() < 1e-3
    for (h0, t0), (h1, t1) in zip(*runs):
        np.testing.assert_array_equal(h0, h1)
        np.testing.assert_array_equal(t0, t1)


def test_fmu_dead_sensor_raises_sensor_fault_naming_the_channel(fmu_path: Path) -> None:
    drv = fmu_driver(
        fmu_path, faults=[{"kind": "dead", "channel": 2, "start_cycle": 3, "cycles": 2}]
    )
    try:
        for k in range(7):
            if k in (3, 4):
                with pytest.raises(SensorFault, match="H2") as info:
                    drv.read()
                bad = info.value.reading
                assert bad is not None  # a sensor fault carries the rest of the sample
                assert info.value.channels == (2,) and math.isnan(bad.h[1])
            else:
                assert np.all(np.isfinite(drv.read().h))
            drv.write(0.7)
    finally:
        drv.close()


@pytest.mark.parametrize(
    "table, message",
    [
        ({"substeps": 0}, "driver.fmu.substeps"),
        ({"faults": [{"kind": "melt"}]}, "driver.fmu.faults[0].kind"),
        ({"faults": [{"kind": "nan", "channel": 4}]}, "faults.channel"),
        ({"faults": [{"kind": "nan", "probability": 0.0}]}, "faults.probability = 0.0"),
        ({"faults": [{"kind": "nan", "start_s": 1.0, "start_cycle": 2}]}, "not both"),
        ({"faults": [{"kind": "bias", "cycles": -1}]}, "faults.cycles = -1"),
        ({"noise_std": -1.0}, "driver.fmu.noise_std"),
        ({"fmu": "/nonexistent.fmu"}, "driver.fmu.fmu"),
        ({"sped": 1}, "driver.fmu.sped"),
    ],
)
def test_fmu_settings_reject_bad_values_by_key(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_section(FmuSettings, table, "driver.fmu")


# ------------------------------------------------------------------------ loop


class Proportional(Controller):
    """A small P controller on tank 3 (a control law with feedback, for the loop tests)."""

    name = "P-test"

    def update(self, h: np.ndarray, ref: Equilibrium) -> Command:
        return Command(u=ref.u + 2.0 * (ref.h[2] - h[2]), diagnostics={"e3": ref.h[2] - h[2]})


def test_fast_run_has_consecutive_steps_clamped_commands_and_a_schedule(fmu_path: Path) -> None:
    sched = [(0.0, setpoint_from_spec("H1=0.10", P)), (5.0, setpoint_from_spec("H1=0.15", P))]
    result, sink, _ = run_fast(
        fmu_path, Proportional(), 10.0, setpoints=sched, h0=[0.03, 0.05, 0.05]
    )
    assert result.exit_code == EXIT_OK and result.steps == 1000 == len(sink.steps)
    assert [r["k"] for r in sink.steps] == list(range(1000))
    assert all(P.u_min <= r["u"] <= P.u_max for r in sink.steps)
    assert any(r["u_cmd"] > P.u_max for r in sink.steps)  # the clamp did something
    assert sink.steps[499]["h_ref"] == list(sched[0][1].h) and sink.steps[500]["h_ref"] == list(
        sched[1][1].h
    )
    assert [e["phase"] for e in sink.kinds("setpoint")] == ["applied"]
    assert sink.steps[-1]["t"] == pytest.approx(9.99) and sink.steps[-1]["interlock"] == "ok"
    assert sink.kinds("start") and sink.kinds("stop")[0]["pump"] == "stopped"
    assert result.metrics["steps"] == 1000 and result.metrics["ise"] > 0


def test_fast_mode_is_deterministic(fmu_path: Path) -> None:
    runs = [
        run_fast(
            fmu_path, Proportional(), 3.0, h0=[0.03, 0.05, 0.05], noise_std=5e-4, noise_seed=3
        )[1]
        for _ in range(2)
    ]
    assert [(r["h"], r["u"]) for r in runs[0].steps] == [(r["h"], r["u"]) for r in runs[1].steps]


def test_overflow_interlock_stops_the_pump_and_resumes_below_the_hysteresis(fmu_path: Path) -> None:
    result, sink, _ = run_fast(
        fmu_path,
        FixedVoltage(1.0),
        120.0,
        loop={"high_limit": 0.34, "hysteresis": 0.01},
        h0=[0.25, 0.32, 0.30],
    )
    states = [r["interlock"] for r in sink.steps]
    assert "overflow" in states
    first = states.index("overflow")
    assert "ok" in states[first:], "control never resumed"
    for r in sink.steps:
        if r["interlock"] == "overflow":
            assert r["u"] is None and r["u_cmd"] is None
        else:
            assert r["u"] == 1.0
    trip = sink.steps[first]
    assert max(trip["h"]) >= 0.34 and max(sink.steps[first - 1]["h"]) < 0.34
    resume = next(r for r in sink.steps[first:] if r["interlock"] == "ok")
    assert max(resume["h"]) < 0.33
    assert max(max(r["h_true"]) for r in sink.steps) < P.hmax
    kinds = [e["state"] for e in sink.kinds("interlock")]
    assert kinds[:2] == ["overflow", "ok"]
    assert result.exit_code == EXIT_OK


@pytest.mark.parametrize(
    "fault, loop, problem",
    [
        ({"kind": "dead", "channel": 3}, {}, "sensor_fault"),
        ({"kind": "nan", "channel": 1}, {}, "nan"),
        ({"kind": "bias", "channel": 2, "value": 1.0}, {}, "out_of_range"),
        ({"kind": "stuck", "channel": 2}, {"stuck_cycles": 20}, "stuck"),
    ],
)
def test_bad_readings_hold_the_last_command_then_stop_then_recover(
    fmu_path: Path, fault: dict[str, Any], loop: dict[str, Any], problem: str
) -> None:
    hold = 10
    result, sink, _ = run_fast(
        fmu_path,
        Proportional(),
        4.0,
        loop={"hold_cycles": hold, **loop},
        h0=list(REF.h),
        noise_std=5e-4,
        faults=[{**fault, "start_s": 1.0, "duration_s": 1.0}],
    )
    steps = sink.steps
    states = [r["interlock"] for r in steps]
    first = states.index("hold")
    assert first == (100 + 20 if fault["kind"] == "stuck" else 100)
    held = steps[first : first + hold]
    assert all(r["interlock"] == "hold" for r in held)
    last_good_u = steps[first - 1]["u"]
    assert all(r["u"] == last_good_u and r["u_cmd"] is None for r in held)
    stopped = steps[first + hold]
    assert stopped["interlock"] == "fault" and stopped["u"] is None
    back = next(i for i in range(first, len(steps)) if states[i] == "ok")
    assert 200 <= back <= 203
    assert all(s == "fault" for s in states[first + hold : back])
    assert all(s == "ok" for s in states[back:])
    problems = [e["problem"] for e in sink.kinds("fault")]
    assert problems == [problem]
    assert [e["state"] for e in sink.kinds("interlock")] == ["hold", "fault"]
    hold_event = sink.kinds("interlock")[0]
    assert "holding the last command" in hold_event["message"] and hold_event["u"] == last_good_u
    assert len(sink.kinds("recovered")) == 1
    assert result.exit_code == EXIT_OK


def test_a_lost_link_stops_the_pump_at_once_and_says_so(fmu_path: Path) -> None:
    # a failing FMU step is a lost link: no command can reach the plant, so there is nothing to hold
    result, sink, _ = run_fast(
        fmu_path,
        Proportional(),
        4.0,
        loop={"hold_cycles": 10},
        h0=list(REF.h),
        faults=[{"kind": "step_fail", "start_s": 1.0, "duration_s": 1.0}],
    )
    steps = sink.steps
    first = next(i for i, r in enumerate(steps) if r["interlock"] != "ok")
    assert first == 100 and steps[first]["interlock"] == "fault"
    assert "hold" not in {r["interlock"] for r in steps}
    back = next(i for i in range(first, len(steps)) if steps[i]["interlock"] == "ok")
    assert all(r["u"] is None for r in steps[first:back])  # what the log shows ...
    said = sink.kinds("interlock")
    assert [e["state"] for e in said] == ["fault"] and said[0][
        "k"
    ] == first  # ... is what the event says
    assert "pump stopped (u null)" in said[0]["message"] and "holding" not in said[0]["message"]
    # a failed FMU step leaves the plant where it was: the next readings are stale
    assert [e["problem"] for e in sink.kinds("fault")] == ["link_lost", "stale"]
    assert len(sink.kinds("recovered")) == 1 and result.exit_code == EXIT_OK


def test_a_fault_past_the_timeout_ends_the_run_with_exit_code_3(fmu_path: Path) -> None:
    result, sink, _ = run_fast(
        fmu_path,
        Proportional(),
        100.0,
        loop={"fault_timeout_s": 2.0},
        h0=list(REF.h),
        faults=[{"kind": "dead", "channel": 1, "start_s": 1.0}],
    )
    assert result.exit_code == EXIT_FAULT and "persisted" in result.reason
    assert len(sink.steps) == 100 + 201
    assert sink.steps[-1]["u"] is None
    stop = sink.kinds("stop")[-1]
    assert stop["exit_code"] == EXIT_FAULT and stop["pump"] == "stopped"


def test_a_run_time_setpoint_and_controller_swap_apply_at_the_next_cycle(fmu_path: Path) -> None:
    settings = LoopSettings(fast=True)
    drv = fmu_driver(fmu_path, h0=list(REF.h))
    sink = Sink()
    cl = ControlLoop(
        drv, Proportional(), P, settings, [(0.0, REF)], sink.record, sink.event, duration=1.0
    )
    new = setpoint_from_spec("H3=0.20", P)
    applied: list[int] = []
    seen: list[tuple[str, tuple[float, ...]]] = []

    def swapped(k: int) -> None:  # what a status request answered after the reply would read
        assert cl.snapshot is not None
        applied.append(k)
        seen.append((cl.snapshot.controller, cl.snapshot.ref.h))

    for _ in range(30):
        cl.cycle(0.0)
        cl.tick += 1
    cl.submit_setpoint(new, "H3=0.20", applied.append)
    cl.submit_controller(FixedVoltage(0.7), swapped)
    cl.cycle(0.0)
    drv.close()
    assert applied == [30, 30]
    assert seen == [("fixed", new.h)]  # the reply comes once the status says so
    assert sink.steps[29]["h_ref"] == list(REF.h) and sink.steps[30]["h_ref"] == list(new.h)
    assert sink.steps[30]["controller"] == "fixed" and sink.steps[30]["u"] == 0.7
    assert [e["kind"] for e in sink.events[-2:]] == ["setpoint", "controller"]


class Sleepy(Controller):
    """Takes longer than a period on given cycles (to force overruns)."""

    name = "sleepy"

    def __init__(self, slow: set[int], seconds: float) -> None:
        self.slow, self.seconds, self.k = slow, seconds, 0

    def update(self, h: np.ndarray, ref: Equilibrium) -> Command:
        if self.k in self.slow:
            time.sleep(self.seconds)
        self.k += 1
        return Command(u=0.7)


def test_real_time_overrun_skips_ticks_keeping_the_phase(fmu_path: Path) -> None:
    settings = LoopSettings(period=0.01)
    drv = fmu_driver(fmu_path, h0=list(REF.h))
    sink = Sink()
    cl = ControlLoop(
        drv, Sleepy({20}, 0.035), P, settings, [(0.0, REF)], sink.record, sink.event, duration=0.6
    )
    out: list[RunResult] = []
    th = threading.Thread(target=lambda: out.append(cl.run_thread()))
    th.start()
    th.join(10)
    drv.close()
    result = out[0]
    # what the loop decided, whatever the machine's load did to the other cycles: cycle 20 took
    # 35 ms, so it ended at least three deadlines late, which must be an overrun after it
    # (event k = 21) that skipped at least ticks 21..23; other cycles may overrun on a loaded host
    overruns = {e["k"]: e["skipped"] for e in sink.kinds("overrun")}
    assert overruns.get(21, 0) >= 3
    assert result.overruns == len(overruns) and result.skipped_ticks == sum(overruns.values())
    # each step sits on the tick grid: one tick after the last, plus the ticks skipped in between
    ticks = [round(r["t"] / 0.01) for r in sink.steps]
    assert [r["k"] for r in sink.steps] == list(range(len(sink.steps)))
    assert ticks[0] == 0 and all(abs(r["t"] / 0.01 - n) < 1e-6 for r, n in zip(sink.steps, ticks))
    assert [b - a for a, b in itertools.pairwise(ticks)] == [
        1 + overruns.get(k, 0) for k in range(1, len(ticks))
    ]
    # no burst of catch-up cycles: every tick up to the end ran once or was skipped
    assert result.steps + result.skipped_ticks == round(result.plant_s / 0.01) >= 60


@pytest.mark.parametrize(
    "table, key",
    [
        ({"period": 0.0}, "loop.period"),
        ({"period": "fast"}, "loop.period"),
        ({"hysteresis": 0.5}, "loop.hysteresis"),
        ({"hold_cycles": -1}, "loop.hold_cycles"),
        ({"tick": "epoll"}, "loop.tick"),
        ({"spin_us": 1e9}, "loop.spin_us"),
        ({"realtime_priority": 100}, "loop.realtime_priority"),
        ({"colour": "red"}, "loop.colour"),
    ],
)
def test_loop_settings_reject_bad_values_by_key(table: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        load_section(LoopSettings, table, "loop")


@pytest.mark.slow
def test_the_naive_asyncio_tick_runs_the_same_cycle(fmu_path: Path) -> None:
    import asyncio

    settings = LoopSettings(tick="asyncio")
    drv = fmu_driver(fmu_path, h0=list(REF.h))
    sink = Sink()
    cl = ControlLoop(
        drv, Proportional(), P, settings, [(0.0, REF)], sink.record, sink.event, duration=0.3
    )
    result = asyncio.run(cl.run_asyncio())
    drv.close()
    assert result.exit_code == EXIT_OK
    assert (
        result.steps + result.skipped_ticks == round(result.plant_s / 0.01) >= 30
    )  # each tick ran or was skipped
    assert [r["k"] for r in sink.steps] == list(range(result.steps))
    assert sink.kinds("stop")[0]["pump"] == "stopped"


def test_the_adaptive_spin_covers_the_measured_wake_up_latency_less_the_target() -> None:
    from daemon.rt.sleep import AbsoluteSleeper

    sleeper = AbsoluteSleeper(150_000, target_ns=100_000, max_spin_ns=300_000)
    window = AbsoluteSleeper.LEARN_WINDOW
    for _ in range(window - 1):
        sleeper._learn(250_000)  # every wake-up 250 µs late
    assert sleeper.spin_ns == 150_000  # nothing learned before a full window
    sleeper._learn(250_000)
    assert sleeper.spin_ns == 150_000  # 250 µs late, 100 µs allowed: spin 150 µs
    for _ in range(window):
        sleeper._learn(40_000)  # a quiet host: the target is met without spinning
    assert sleeper.spin_ns == 0
    for i in range(window):
        sleeper._learn(
            5_000_000 if i % 50 == 0 else 200_000
        )  # 2 % of the wake-ups 5 ms late: beyond the cap
    assert sleeper.spin_ns == 300_000
    fixed = AbsoluteSleeper(150_000)
    fixed.sleep_until(time.monotonic_ns() + 1_000_000)
    assert fixed.spin_ns == 150_000 and fixed._n == 0  # a fixed spin learns nothing
