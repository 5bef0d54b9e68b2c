"""Whether a log's clock supports a fit: ``tankd identify``'s check of the samples' times.

The fit simulates the model over the log's own times ``t``, holding each record's ``u``
until the next record (:mod:`daemon.tools.identify_segments`). That is what the plant did
when the plant lived on the loop's ticks:

- a rig does: its time passes by itself, and while the loop skips ticks after an overrun
  the board holds the last command;
- the FMU plant does since it passes skipped ticks (``plant_clock = "ticks"`` in the log's
  driver metadata); a fast run never skips.

An older real-time FMU log with skipped ticks is off the log's clock: its plant advanced
one period per cycle, so after each overrun the levels lag the log's ``t`` by the skipped
ticks. Its segments are cut at every skip (each piece is on a clock of its own, one period
per record), with a warning; if no piece is long enough the fit is refused naming the
cause. On a rig an overrun's own command reached the pump late, by the cycle's length:
a warning gives how many and the worst, which the fit cannot see.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from daemon.logs.read import Log

__all__ = ["LogTiming", "log_timing"]

#: a record this much later than a period after the last (in periods) follows skipped ticks
_GAP_PERIODS = 1.5


@dataclass(frozen=True)
class LogTiming:
    """The clock of one log, as its metadata and events tell it.

    Attributes:
        period: the loop period (s) of the log's configuration.
        real_time: the run slept to its deadlines (``loop.fast`` false).
        simulated: the plant behind the driver was a simulation (the FMU).
        on_ticks: the plant passed every tick of the loop, skipped ones too (a rig, or an
            FMU that records ``plant_clock = "ticks"``); False: one period per cycle.
        overruns, skipped_ticks: from the log's ``overrun`` events.
        late_commands: records whose command reached the plant more than half a period after
            their ``t`` (lateness, read and compute), and ``latest_s`` the worst of them;
            only counted where the plant lives on the wall clock (a rig).
    """

    period: float
    real_time: bool
    simulated: bool
    on_ticks: bool
    overruns: int
    skipped_ticks: int
    late_commands: int = 0
    latest_s: float = 0.0

    @property
    def cut_at_skips(self) -> bool:
        """Whether the segments must end at every skipped tick (the plant is off the log's
        clock there)."""
        return self.skipped_ticks > 0 and not self.on_ticks

    @property
    def max_step_s(self) -> float:
        """The longest time between consecutive records of one segment (s)."""
        return self.period * _GAP_PERIODS if self.cut_at_skips else math.inf

    def notes(self) -> list[str]:
        """What the report says about the log's clock (empty: nothing to say)."""
        out = []
        if self.skipped_ticks and self.on_ticks:
            out.append(
                f"{self.skipped_ticks} tick(s) skipped in {self.overruns} overrun(s); the plant "
                "passed them with the last command held, and the fit uses the log's times"
            )
        return out

    def warnings(self) -> list[str]:
        """Why the log's timing weakens the fit (empty: it does not)."""
        out = []
        if self.cut_at_skips:
            out.append(
                f"{self.skipped_ticks} tick(s) skipped in {self.overruns} overrun(s), and this "
                "log's FMU plant advanced one period per cycle, not per tick, so after each "
                "overrun its levels lag the log's time: the log is cut at every skip; record "
                "again with this version of tankd (its FMU passes skipped ticks) or in --fast"
            )
        if self.late_commands:
            out.append(
                f"{self.late_commands} command(s) reached the plant more than half a period "
                f"after their record's time (the latest {self.latest_s * 1e3:.1f} ms: overruns "
                "or late wake-ups); the fit takes every command from its record's time"
            )
        return out

    def refusal(self) -> str:
        """The message when no segment is left: the cause and the fix."""
        return (
            f"the log's timing cannot support a fit: {self.skipped_ticks} tick(s) skipped in "
            f"{self.overruns} overrun(s) by a plant that advanced one period per cycle leave "
            "no stretch on the log's clock long enough to fit; record again with this version "
            "of tankd (its FMU passes skipped ticks), in --fast, or with fewer overruns"
        )


def _late(steps: Sequence[Mapping[str, Any]], period: float) -> tuple[int, float]:
    """Records whose command reached the plant late: their count and the worst delay (s)."""
    n, worst = 0, 0.0
    for rec in steps:
        if rec.get("u") is None:
            continue
        parts = (rec.get("lateness_us"), rec.get("read_us"), rec.get("compute_us"))
        delay = sum(float(x) for x in parts if isinstance(x, (int, float))) / 1e6
        if delay > period / 2:
            n += 1
            worst = max(worst, delay)
    return n, worst


def log_timing(log: Log) -> LogTiming:
    """The clock of ``log``, from its configuration, driver metadata and events."""
    config = log.metadata.get("config") or {}
    loop = config.get("loop") if isinstance(config, Mapping) else None
    loop = loop if isinstance(loop, Mapping) else {}
    period = float(loop.get("period", 0.01))
    real_time = not loop.get("fast", False)
    driver = log.metadata.get("driver")
    driver = driver if isinstance(driver, Mapping) else {}
    simulated = driver.get("name") == "fmu"
    overruns = [ev for ev in log.events if ev.get("kind") == "overrun"]
    skipped = sum(int(ev.get("skipped", 0) or 0) for ev in overruns)
    late, worst = (0, 0.0)
    if real_time and not simulated:
        late, worst = _late(log.steps, period)
    return LogTiming(
        period=period,
        real_time=real_time,
        simulated=simulated,
        on_ticks=not simulated or driver.get("plant_clock") == "ticks",
        overruns=len(overruns),
        skipped_ticks=skipped,
        late_commands=late,
        latest_s=worst,
    )
