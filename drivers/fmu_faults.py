"""The FMU driver's injected faults over a run (``[[driver.fmu.faults]]``, see :class:`FaultSpec`).

:class:`FaultClock` says which faults are active in a cycle (seeded draws for those with
a probability below 1) and applies the sensor faults to a reading. Its :attr:`~FaultClock.due`
is the next cycle in which a fault may start, be active or end, so that a cycle without
faults costs the driver one comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from daemon.config import Section, check, setting
from drivers.base import Reading, SensorFault, Status

__all__ = ["FaultClock", "FaultKind", "FaultSpec"]

FaultKind = Literal["stuck", "dead", "nan", "bias", "step_fail"]


@dataclass(frozen=True)
class FaultSpec(Section):
    """One injected fault, active from its start for its length (defaults: from cycle 0, forever).

    ``stuck`` freezes a sensor at its value when the fault starts; ``dead`` makes
    ``read()`` raise :class:`SensorFault` naming the channel; ``nan`` returns NaN on the
    channel; ``bias`` adds ``value`` metres to it; ``step_fail`` makes the FMU step fail
    (``write``/``stop`` raise :class:`LinkLost` and the plant does not advance).
    """

    SECTION = "driver.fmu.faults"

    kind: FaultKind = setting(doc="stuck | dead | nan | bias | step_fail", example='kind = "dead"')
    channel: int = setting(
        1,
        lo=1,
        hi=3,
        allowed="a level sensor 1, 2 or 3",
        doc="level sensor 1..3",
        example="channel = 3",
    )
    start_cycle: int | None = setting(
        None,
        lo=0,
        allowed="must be >= 0",
        doc="first cycle of the fault, or start_s",
        example="start_cycle = 1000",
    )
    start_s: float | None = setting(
        None,
        lo=0,
        unit="s",
        allowed="must be >= 0",
        doc="its start in plant time (s)",
        example="start_s = 10.0",
    )
    cycles: int | None = setting(
        None,
        lo=0,
        allowed="must be >= 0",
        doc="its length in cycles, or duration_s",
        example="cycles = 100",
    )
    duration_s: float | None = setting(
        None,
        lo=0,
        unit="s",
        allowed="must be >= 0",
        doc="its length (s); neither: until the end",
        example="duration_s = 1.0",
    )
    probability: float = setting(
        1.0,
        lo=0.0,
        lo_open=True,
        hi=1.0,
        allowed="must lie in (0, 1]",
        doc="chance per cycle while active (seeded by fault_seed)",
    )
    value: float = setting(0.0, unit="m", doc="offset (m) of a bias fault")

    def validate(self) -> None:
        """A start and a length are each given one way at most."""
        check(
            self.start_cycle is None or self.start_s is None,
            f"{self.SECTION}.start_s",
            self.start_s,
            "start_cycle or start_s, not both",
        )
        check(
            self.cycles is None or self.duration_s is None,
            f"{self.SECTION}.duration_s",
            self.duration_s,
            "cycles or duration_s, not both",
        )

    def window(self, period: float) -> tuple[int, float]:
        """First cycle and number of cycles (may be infinite) for loop period ``period``."""
        first = (
            self.start_cycle
            if self.start_cycle is not None
            else round((self.start_s or 0.0) / period)
        )
        if self.cycles is not None:
            n: float = self.cycles
        elif self.duration_s is not None:
            n = round(self.duration_s / period)
        else:
            n = math.inf
        return first, n


_SENSOR_KINDS = ("stuck", "dead", "nan", "bias")
_STEP_KINDS = ("step_fail",)


class FaultClock:
    """The faults of one run, by the driver's cycle counter (cycles attempted)."""

    def __init__(self, faults: tuple[FaultSpec, ...], period: float, seed: int) -> None:
        self._windows = [(f, *f.window(period)) for f in faults]
        self._rng = np.random.default_rng(seed)
        self._stuck: dict[int, float] = {}
        #: the next cycle to look at the faults (``inf``: none ahead)
        self.due: float = self._next_due(0)

    def active(self, cycle: int, kinds: tuple[str, ...]) -> list[FaultSpec]:
        """The faults of ``kinds`` active in ``cycle`` (one seeded draw each where probability <
        1)."""
        out = []
        for spec, first, n in self._windows:
            if (
                spec.kind in kinds
                and first <= cycle < first + n
                and (spec.probability >= 1.0 or self._rng.random() < spec.probability)
            ):
                out.append(spec)
        self.due = self._next_due(cycle)
        return out

    def step_fails(self, cycle: int) -> bool:
        """Whether an injected ``step_fail`` fault fails the FMU step of ``cycle``."""
        return bool(self.active(cycle, _STEP_KINDS))

    def _next_due(self, cycle: int) -> float:
        due = math.inf
        for _, first, n in self._windows:
            if cycle < first:
                due = min(due, first)
            elif cycle < first + n:
                return cycle
        return due

    def apply(self, cycle: int, h: NDArray[np.float64], reading: Reading) -> Reading:
        """``reading`` with the sensor faults of ``cycle`` applied to its levels ``h`` (in place).

        A dead sensor raises :class:`SensorFault` naming it, with the reading (its value NaN).
        """
        dead: list[int] = []
        active_stuck = set()
        for spec in self.active(cycle, _SENSOR_KINDS):
            i = spec.channel - 1
            if spec.kind == "stuck":
                active_stuck.add(i)
                h[i] = self._stuck.setdefault(i, float(h[i]))
            elif spec.kind == "bias":
                h[i] += spec.value
            else:
                h[i] = math.nan
                if spec.kind == "dead":
                    dead.append(spec.channel)
        self._stuck = {i: v for i, v in self._stuck.items() if i in active_stuck}
        if dead:
            names = ", ".join(f"H{c}" for c in dead)
            r = reading
            raise SensorFault(
                f"level sensor {names} is dead at t={r.t:.3f} s",
                channels=tuple(dead),
                reading=Reading(r.t, h, r.status | Status.SENSOR_FAULT, r.seq, r.h_true),
            )
        return reading
