"""The FMU driver's injected faults over a run (``[[driver.fmu.faults]]``, see :class:`FaultSpec`).

:class:`FaultClock` says which faults are active in a cycle (seeded draws for those with
a probability below 1) and applies the sensor faults to a reading. Its :attr:`~FaultClock.due`
is the next cycle in which a fault may start, be active or end, so that a cycle without
faults costs the driver one comparison.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from drivers.base import Reading, SensorFault, Status

if TYPE_CHECKING:
    from drivers.fmu import FaultSpec

__all__ = ["FaultClock"]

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
