"""The ``[loop]`` table: the period, the tick source, the scheduling and the interlocks' bounds.

One declaration per key (:func:`daemon.config.setting`), read by the loader, the flags, the
example files and the configuration reference. It lives apart from the loop so that every
part of the loop that is configured by it (the interlocks, the tick sources, the cycle)
takes it as an argument from this one low module, and the service's settings gather it
from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from daemon.config import Section, check, setting

__all__ = ["LoopSettings"]


@dataclass(frozen=True)
class LoopSettings(Section):
    """The ``[loop]`` table: the period, the tick source and the interlocks (one declaration
    per key below: its default, bounds, unit and description)."""

    SECTION = "loop"

    period: float = setting(
        0.01,
        lo=1e-4,
        hi=1.0,
        unit="s",
        doc="Ts (s), 0.0001 .. 1",
        allowed="a period in seconds in [0.0001, 1]",
    )
    fast: bool = setting(
        False,
        flag="--fast",
        doc="no sleeping, virtual time: the FMU, or a lock-step board at loop.period (INFO)",
    )
    tick: Literal["thread", "asyncio"] = setting(
        "thread",
        doc='"thread": absolute clock_nanosleep deadlines in a real-time thread; "asyncio": '
        "naive, for comparison",
    )
    spin_us: float = setting(
        -1.0,
        unit="µs",
        doc="spin before each deadline (µs): -1 = learned from the measured wake-up latency, "
        "or fixed 0 .. period; each 100 µs of spin at 100 Hz costs 1 % of a core",
    )
    process: Literal["auto", "child", "inline"] = setting(
        "auto",
        doc='where the loop runs: "auto" = real time in a process of its own (the loop '
        "process: driver, interlocks, estimator, controller; nothing a client reaches), "
        'virtual time (--fast) in the service\'s; "child" = always the loop process (virtual '
        'time in lock step with the service); "inline" = a thread of the service process',
    )
    warm: bool = setting(
        True,
        doc="rehearse the controller's (and estimator's) compute on the last state just "
        "before each deadline, without its effects, so that its code is warm when the cycle "
        "runs; skipped when it would not end before the deadline (thread tick only)",
    )
    lateness_target_us: float = setting(
        100.0, unit="µs", doc="the learned spin aims at this p99 wake-up lateness (µs)"
    )
    realtime_priority: int = setting(
        0,
        lo=0,
        hi=99,
        allowed="0 (off) or 1..99",
        doc="SCHED_FIFO priority of the loop thread (1..99), 0 = normal scheduler (the "
        "default); needs CAP_SYS_NICE, which deploy/tankd.service grants; without it: a "
        "warning, normal scheduler",
    )
    threads_priority: int = setting(
        -1,
        lo=-1,
        hi=98,
        allowed="-1 (one below loop.realtime_priority), 0 (normal scheduler) or 1..98, below "
        "loop.realtime_priority",
        doc="SCHED_FIFO priority of the daemon's other threads in real time (event loop, "
        "recorder, listeners: holders of the interpreter lock the loop needs, see daemon.sched); "
        "-1 = realtime_priority - 1, 0 = normal scheduler",
    )
    switch_interval_us: float = setting(
        200.0,
        lo=10,
        hi=100_000,
        also=(0,),
        unit="µs",
        allowed="0 (Python's default) or 10 .. 100000 µs",
        doc="Python's thread switch interval in real time (µs): the longest the woken loop "
        "thread waits for the interpreter lock; 0 = Python's 5000",
    )
    high_limit: float = setting(
        0.34,
        lo=0,
        lo_open=True,
        unit="m",
        allowed="a level in metres > 0",
        doc="any level at or above this (m) stops the pump ...",
    )
    hysteresis: float = setting(
        0.01, unit="m", doc="... until every level is below high_limit - hysteresis (m)"
    )
    hold_cycles: int = setting(
        10,
        lo=0,
        allowed="a whole number of cycles >= 0",
        doc="bad readings during which the last valid command is held, then the pump stops",
    )
    fault_timeout_s: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time in seconds > 0",
        doc="bad cycles for this long (s) end the run with exit code 3 (systemd restarts)",
    )
    level_min: float = setting(
        -0.01, unit="m", doc="readings outside [level_min, level_max] (m) are invalid"
    )
    level_max: float = setting(0.40, unit="m", doc="the upper end of the valid readings (m)")
    stuck_cycles: int = setting(
        0,
        lo=0,
        allowed="0 (off) or a number of cycles",
        doc="a channel repeating one value this many cycles is faulty; 0 = off (a quantised "
        "sensor may legitimately repeat)",
    )

    @property
    def in_child(self) -> bool:
        """Whether the loop runs in a process of its own (``process``; the naive asyncio tick
        runs on the service's event loop)."""
        if self.process == "auto":
            return not self.fast and self.tick == "thread"
        return self.process == "child" and (self.fast or self.tick == "thread")

    @property
    def others_priority(self) -> int:
        """The SCHED_FIFO priority of the daemon's other threads (0: normal scheduler)."""
        if self.threads_priority == -1:
            return max(0, self.realtime_priority - 1)
        return self.threads_priority

    def validate(self) -> None:
        """The bounds that depend on the period, the high limit and the level range."""
        check(
            self.threads_priority <= 0 or self.threads_priority < self.realtime_priority,
            "loop.threads_priority",
            self.threads_priority,
            "below loop.realtime_priority (the loop thread must preempt them), or -1 or 0",
        )
        check(
            self.spin_us == -1.0 or 0.0 <= self.spin_us <= self.period * 1e6,
            "loop.spin_us",
            self.spin_us,
            "-1 (adaptive) or a fixed spin of 0 .. the period in µs",
        )
        check(
            1.0 <= self.lateness_target_us <= self.period * 1e6,
            "loop.lateness_target_us",
            self.lateness_target_us,
            "a lateness in µs from 1 to the period",
        )
        check(
            0 <= self.hysteresis < self.high_limit,
            "loop.hysteresis",
            self.hysteresis,
            "0 <= hysteresis < high_limit (m)",
        )
        check(
            self.level_min < self.level_max,
            "loop.level_min",
            self.level_min,
            "below loop.level_max",
        )
        check(
            self.level_max >= self.high_limit,
            "loop.level_max",
            self.level_max,
            "at or above loop.high_limit",
        )
