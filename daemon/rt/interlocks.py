"""The loop's interlocks: the validity of each reading, bad-cycle episodes and the high limit.

:class:`Interlocks` is the state machine one :class:`~daemon.rt.loop.ControlLoop` consults
every cycle (each transition logged as an ``interlock``/``fault``/``recovered`` event):

- a level at or above ``high_limit`` (or the driver's overflow flag) stops the pump until
  every level is below ``high_limit - hysteresis``; then control resumes;
- a bad reading (a fault of the plant, NaN, out of ``[level_min, level_max]``, stale, or
  stuck for ``stuck_cycles``) or a failed write holds the last valid command for at most
  ``hold_cycles`` cycles, then stops the pump and keeps trying; a lost link carries no
  command, so it stops the pump at once;
- bad cycles that persist ``fault_timeout_s`` end the run (:attr:`Interlocks.fatal`).

States, fault kinds and faults are typed (:class:`Interlock`, :class:`FaultKind`,
:class:`Fault`); their values are the strings the logs have always held.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from daemon.rt.settings import LoopSettings
from drivers.base import (
    LinkLost,
    PlantFault,
    PlantTimeout,
    ProtocolError,
    Reading,
    SensorFault,
    Status,
)

__all__ = ["Interlock", "FaultKind", "Fault", "Interlocks"]

_OVERFLOW = int(Status.OVERFLOW)


class Interlock(StrEnum):
    """The interlock state of the loop (the ``/tank/step`` field ``interlock``)."""

    #: controlling
    OK = "ok"
    #: a bad cycle: the last valid command is held for at most ``hold_cycles``
    HOLD = "hold"
    #: bad cycles past the hold (or a lost link): pump stopped, retrying
    FAULT = "fault"
    #: a level at or above ``high_limit`` (or the overflow switch): pump stopped
    OVERFLOW = "overflow"


#: the state each valid cycle compares with, as a module constant (a global is found faster
#: than an enum's member)
_OVERFLOWING = Interlock.OVERFLOW


class FaultKind(StrEnum):
    """What made a cycle bad (the ``problem`` of a ``fault`` event).

    The loop's own checks of a reading, the kinds of the driver's
    :class:`~drivers.base.PlantFault` family, and the two ways a run ends in a fault.
    """

    STALE = "stale"
    NAN = "nan"
    OUT_OF_RANGE = "out_of_range"
    STUCK = "stuck"
    PLANT_FAULT = PlantFault.kind
    TIMEOUT = PlantTimeout.kind
    SENSOR_FAULT = SensorFault.kind
    LINK_LOST = LinkLost.kind
    PROTOCOL_ERROR = ProtocolError.kind
    #: the run ended on an unexpected error (a controller or driver bug)
    ERROR = "error"

    @classmethod
    def of(cls, exc: PlantFault) -> FaultKind:
        """The kind of a driver's fault; a kind this loop does not know counts as a plant fault."""
        try:
            return cls(exc.kind)
        except ValueError:
            return cls.PLANT_FAULT


@dataclass(frozen=True)
class Fault:
    """Why a cycle is bad: its kind and what happened (logged as ``"kind: detail"``)."""

    kind: FaultKind
    detail: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}"


class Interlocks:
    """The interlocks of one run; only the loop's thread calls them.

    Attributes:
        state: the interlock state in force.
        last_u: the last valid command (what a hold applies), None before the first.
        fatal: why the run must end (a fault past ``fault_timeout_s``), else None.
    """

    def __init__(self, settings: LoopSettings, emit: Callable[..., Any]) -> None:
        self.settings = settings
        self._emit = emit
        self.state = Interlock.OK
        self.last_u: float | None = None
        self.fatal: str | None = None
        self._bad_cycles = 0
        self._bad_since: float | None = None
        self._bad_kind: FaultKind | None = None
        self._last_seq: int | None = None
        self._same = [0, 0, 0]
        self._prev_h: list[float] | None = None

    def check(
        self, reading: Reading | None, h: list[Any], fault: Fault | None, t: float
    ) -> tuple[Fault | None, float | None]:
        """One cycle's reading (levels ``h``; ``fault``: the read's own) at plant time ``t``.

        A bad cycle is booked: returns its fault and the voltage to apply (the held command,
        or None to stop). A valid one ends a bad episode and is held against the high limit:
        returns (None, None); the controller computes when :attr:`state` is then ``ok``.
        """
        if fault is None and reading is not None:
            fault = self._validate(reading, h)
        if fault is not None or reading is None:
            assert fault is not None
            return fault, self.bad(fault, t)
        if self._bad_since is not None:
            self._emit(
                "recovered",
                f"readings valid again after {self._bad_cycles} bad cycle(s)",
                cycles=self._bad_cycles,
            )
            self._bad_since, self._bad_cycles, self._bad_kind = None, 0, None
            if self.state in (Interlock.HOLD, Interlock.FAULT):
                self.state = Interlock.OK
        overflow = int(reading.status) & _OVERFLOW
        high = self.settings.high_limit
        h0, h1, h2 = h  # a valid reading has no NaN: these tests are max(h) >= high
        if self.state is _OVERFLOWING or overflow or h0 >= high or h1 >= high or h2 >= high:
            self._high_limit(max(h), overflow)
        return None, None

    def _high_limit(self, hmax: float, overflow: int) -> None:
        """Enter the overflow interlock at the high limit; leave it below the hysteresis."""
        s = self.settings
        if self.state is Interlock.OVERFLOW:
            if hmax < s.high_limit - s.hysteresis and not overflow:
                self.state = Interlock.OK
                self._emit(
                    "interlock",
                    f"levels below {s.high_limit - s.hysteresis:.3f} m again: control resumes",
                    state=Interlock.OK,
                )
        elif hmax >= s.high_limit or overflow:
            self.state = Interlock.OVERFLOW
            why = (
                f"level {hmax:.4f} m at or above the high limit {s.high_limit} m"
                if hmax >= s.high_limit
                else f"the plant's overflow switch is on (highest level read {hmax:.4f} m)"
            )
            self._emit("interlock", f"{why}: pump stopped", state=Interlock.OVERFLOW, level=hmax)

    def _validate(self, reading: Reading, h: list[float]) -> Fault | None:
        """Why the reading (levels ``h``) is not valid, or None."""
        s = self.settings
        seq = reading.seq
        if seq == self._last_seq:  # None before the first reading
            return Fault(FaultKind.STALE, f"no new sample since seq {seq}")
        self._last_seq = seq
        lo, hi = s.level_min, s.level_max
        h0, h1, h2 = h
        if lo <= h0 <= hi and lo <= h1 <= hi and lo <= h2 <= hi:  # valid (NaN compares False)
            return self._stuck(h) if s.stuck_cycles else None
        for i, v in enumerate(h):
            if v != v:
                return Fault(FaultKind.NAN, f"level sensor H{i + 1} reads NaN")
            if not s.level_min <= v <= s.level_max:
                return Fault(
                    FaultKind.OUT_OF_RANGE,
                    f"H{i + 1} = {v:.4f} m is outside [{s.level_min}, {s.level_max}] m",
                )
        return None  # not reached: one of the levels was NaN or out of range

    def _stuck(self, h: list[float]) -> Fault | None:
        """A channel that repeated one value ``loop.stuck_cycles`` cycles, or None."""
        prev = self._prev_h
        self._prev_h = h
        if prev is not None:
            for i in range(3):
                self._same[i] = self._same[i] + 1 if h[i] == prev[i] else 0
                if self._same[i] >= self.settings.stuck_cycles:
                    return Fault(
                        FaultKind.STUCK,
                        f"H{i + 1} repeated {h[i]:.5f} m for {self._same[i]} cycles",
                    )
        return None

    def bad(self, fault: Fault, t: float) -> float | None:
        """Book one bad cycle (a bad reading, or a failed write); returns the voltage to apply
        (None: stop) and moves :attr:`state` to hold, fault or (staying) overflow."""
        s = self.settings
        self._bad_cycles += 1
        if self._bad_since is None:
            self._bad_since = t
        if fault.kind != self._bad_kind:  # one event per episode and per change of the problem
            self._bad_kind = fault.kind
            self._emit("fault", str(fault), problem=fault.kind)
        if t - self._bad_since >= s.fault_timeout_s - 1e-9:
            self.fatal = (
                f"fault persisted {t - self._bad_since:.2f} s (timeout {s.fault_timeout_s} s): "
                f"{fault}"
            )
            self.state = Interlock.FAULT
            return None
        link_lost = fault.kind is FaultKind.LINK_LOST  # nothing reaches the plant: nothing to hold
        # once stopped in this episode (a lost link, or the hold ran out) the pump stays off
        # until readings are valid
        stopped = self.state in (Interlock.OVERFLOW, Interlock.FAULT)
        if (
            not stopped
            and not link_lost
            and self.last_u is not None
            and self._bad_cycles <= s.hold_cycles
        ):
            self._hold(fault)
            return self.last_u
        if not stopped:
            self._emit("interlock", self._stop_message(fault, link_lost), state=Interlock.FAULT)
        if self.state is not Interlock.OVERFLOW:
            self.state = Interlock.FAULT
        return None

    def _hold(self, fault: Fault) -> None:
        """Hold the last valid command; the hold is logged when it starts."""
        if self.state is not Interlock.HOLD:
            self._emit(
                "interlock",
                f"holding the last command {self.last_u:.4f} V for at most "
                f"{self.settings.hold_cycles} cycles: {fault}",
                state=Interlock.HOLD,
                u=self.last_u,
            )
        self.state = Interlock.HOLD

    def _stop_message(self, fault: Fault, link_lost: bool) -> str:
        if link_lost:
            return (
                f"pump stopped (u null): {fault}; a lost link carries no command, control "
                "resumes once readings are valid again"
            )
        return f"pump stopped after {self._bad_cycles} bad cycle(s), retrying: {fault}"
