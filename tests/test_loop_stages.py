"""The cycle's stages against the real FMU: the read, compute and write times kept apart,
and the typed states whose values are the strings the logs have always held."""

from __future__ import annotations

import importlib
import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_loop import REF, Proportional, Sink, fmu_driver

from daemon.config import load_section
from daemon.logs.schema import encode_json
from daemon.model import PlantParams
from daemon.rt.interlocks import Fault, FaultKind, Interlock
from daemon.rt.loop import ControlLoop
from daemon.rt.settings import LoopSettings
from daemon.rt.state import ControllerCommand, LoopCommand, SetpointCommand
from drivers.base import Driver, PlantFault, Reading

P = PlantParams()
#: what a slow read or write of the driver below sleeps (s)
SLOW_S = 0.003


class SlowOnAlternateCycles(Driver):
    """The FMU driver whose read sleeps on even cycles and whose write sleeps on odd ones."""

    name = "fmu"

    def __init__(self, inner: Driver) -> None:
        self.inner = inner
        self.cycle = 0

    def open(self) -> None:
        self.inner.open()

    def read(self) -> Reading:
        if self.cycle % 2 == 0:
            time.sleep(SLOW_S)
        return self.inner.read()

    def write(self, u: float) -> None:
        if self.cycle % 2 == 1:
            time.sleep(SLOW_S)
        self.cycle += 1
        self.inner.write(u)

    def stop(self) -> None:
        self.cycle += 1
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


def _brute_percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile as the loop's histograms define it: the value of rank
    ``ceil(q/100 * n)`` (nearest rank)."""
    ordered = sorted(values)
    return ordered[max(1, math.ceil(q / 100.0 * len(ordered))) - 1]


def _within_bin(histogram_value: float, exact: float, top: float) -> bool:
    """A histogram's percentile is the lower edge of the bin holding the exact value (at most
    one bin, 1 µs or 1/256 of the value above 512 µs, below it), or the exact maximum ``top``
    when that bin is the last one. The record's values are rounded to 0.01 µs."""
    width = max(1.0, exact / 256.0)
    if exact - width - 0.01 <= histogram_value <= exact + 0.01:
        return True
    return abs(histogram_value - top) <= 0.01 and top - exact <= width


def test_read_compute_and_write_are_timed_apart(fmu_path: Path) -> None:
    settings = load_section(LoopSettings, {"fast": True}, "loop")
    drv = SlowOnAlternateCycles(fmu_driver(fmu_path, settings.period, h0=[0.03, 0.05, 0.05]))
    sink = Sink()
    cl = ControlLoop(
        drv, Proportional(), P, settings, [(0.0, REF)], sink.record, sink.event, duration=1.0
    )
    try:
        result = cl.run_fast()
    finally:
        drv.close()
    steps = sink.steps
    assert len(steps) == 100 and all(s["interlock"] == "ok" for s in steps)
    # the sleep lands in the stage that slept: a read's time is never booked as a write's
    assert all(s["read_us"] >= SLOW_S * 1e6 for s in steps[0::2])
    assert all(s["write_us"] >= SLOW_S * 1e6 for s in steps[1::2])
    # the loop's histograms hold the records' times (against a sort of the records)
    stats = cl.stats
    assert stats.read.count == stats.write.count == stats.io.count == stats.compute.count == 100
    for name, hist in (("read_us", stats.read), ("write_us", stats.write)):
        values = [s[name] for s in steps]
        assert hist.total_us == pytest.approx(sum(values), abs=0.01 * len(values))
        for q in (50, 99):
            exact = _brute_percentile(values, q)
            assert _within_bin(hist.percentile(q), exact, max(values)), (name, q)
    both = [s["read_us"] + s["write_us"] for s in steps]
    assert stats.io.total_us == pytest.approx(sum(both), abs=0.02 * len(both))
    # ... and the run's result, the status reply and the snapshot report them
    assert result.read is not None and result.write is not None
    reads = [s["read_us"] for s in steps]
    assert _within_bin(result.read["read_us_p50"], _brute_percentile(reads, 50), max(reads))
    assert result.write["write_us_max"] == pytest.approx(
        max(s["write_us"] for s in steps), abs=0.01
    )
    status = stats.stage_percentiles()
    assert set(status) == {f"{n}_us_p{q}" for n in ("read", "compute", "write") for q in (50, 99)}
    assert status["read_us_p99"] == stats.read.percentile(99)
    snap = cl.snapshot
    assert snap is not None and (snap.read_us, snap.write_us) == (
        steps[-1]["read_us"],
        steps[-1]["write_us"],
    )


class FailingWrite(SlowOnAlternateCycles):
    """The FMU driver whose fifth write sleeps and then fails; nothing else is slowed."""

    def read(self) -> Reading:
        return self.inner.read()

    def write(self, u: float) -> None:
        self.cycle += 1
        if self.cycle == 5:
            time.sleep(SLOW_S)
            raise PlantFault("the board refused the command")
        self.inner.write(u)


def test_a_failed_write_is_timed_as_a_write_and_books_a_bad_cycle(fmu_path: Path) -> None:
    settings = load_section(LoopSettings, {"fast": True}, "loop")
    drv = FailingWrite(fmu_driver(fmu_path, settings.period, h0=[0.03, 0.05, 0.05]))
    sink = Sink()
    cl = ControlLoop(
        drv, Proportional(), P, settings, [(0.0, REF)], sink.record, sink.event, duration=0.1
    )
    try:
        cl.run_fast()
    finally:
        drv.close()
    failed = sink.steps[4]
    # the command was computed, the write failed: the pump counts as stopped, the cycle as bad
    assert failed["u"] is None and failed["u_cmd"] is not None and failed["interlock"] == "hold"
    assert failed["write_us"] >= SLOW_S * 1e6
    fault = sink.kinds("fault")[0]
    assert (fault["k"], fault["problem"], fault["message"]) == (
        4,
        "fault",
        "fault: write failed: the board refused the command",
    )
    # the plant did not advance without a write: the next reading is stale, a bad cycle of
    # another kind; the one after is valid again
    stale = sink.kinds("fault")[1]
    assert (stale["k"], stale["problem"]) == (5, "stale")
    assert sink.kinds("recovered")[0]["k"] == 6
    assert all(s["interlock"] == "ok" for s in sink.steps[6:])


def test_typed_states_are_the_strings_of_the_logs() -> None:
    # the values older logs and other programs know: a StrEnum member encodes as its string
    assert [str(s) for s in Interlock] == ["ok", "hold", "fault", "overflow"]
    assert encode_json({"interlock": Interlock.OVERFLOW, "problem": FaultKind.OUT_OF_RANGE}) == (
        b'{"interlock":"overflow","problem":"out_of_range"}'
    )
    assert f"{Interlock.HOLD}" == "hold" and Interlock("fault") is Interlock.FAULT
    assert str(Fault(FaultKind.STALE, "no new sample since seq 4")) == (
        "stale: no new sample since seq 4"
    )
    assert [c.value for c in LoopCommand] == ["setpoint", "controller"]
    cmd = SetpointCommand(REF, "H1=0.10")
    assert cmd.kind is LoopCommand.SETPOINT and ControllerCommand.kind is LoopCommand.CONTROLLER
    with pytest.raises(AttributeError):
        cmd.spec = "H1=0.20"  # type: ignore[misc]  # frozen


def _subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out += [sub, *_subclasses(sub)]
    return out


def test_every_fault_a_driver_raises_has_a_fault_kind() -> None:
    # each kind of the drivers' fault family is a FaultKind, so that the loop logs the
    # driver's own kind, never the catch-all
    for module in ("drivers.fmu", "drivers.fmi", "drivers.serial_board", "drivers.emulator"):
        importlib.import_module(module)
    family = [PlantFault, *_subclasses(PlantFault)]
    assert len({sub.kind for sub in family}) >= 5
    for sub in family:
        assert FaultKind.of(sub.__new__(sub)) == sub.kind, sub  # no __init__: its own arguments
    unknown = PlantFault("x")
    unknown.kind = "melted"
    assert FaultKind.of(unknown) is FaultKind.PLANT_FAULT


def test_the_stages_of_an_empty_run_are_none() -> None:
    from daemon.rt.state import LoopStats

    assert set(LoopStats().stage_percentiles().values()) == {None}
    assert np.isnan(LoopStats().read.percentile(50))
