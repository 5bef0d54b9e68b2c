"""Helpers of the hardware-in-the-loop tests: a real ``tankd emulate`` process on a real pty or TCP port."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers import mtboard as mb
from drivers.base import Driver, Reading
from drivers.emulator import EmulatorProcess

__all__ = ["Emulator", "tankd", "QuantisedDriver", "CLAMP_DUTIES", "assert_duties_clamped"]

#: a real ``tankd emulate`` process
Emulator = EmulatorProcess

#: the duties a running pump may receive: the 0.54-1 V clamp in board units
CLAMP_DUTIES = (mb.volts_to_duty(0.54), mb.DUTY_MAX)


def tankd(*args: str) -> list[str]:
    """The command line of ``tankd ARGS`` with this interpreter."""
    return [sys.executable, "-m", "daemon", *args]


def assert_duties_clamped(requests: list[dict[str, Any]]) -> int:
    """Every SET/SET_READ is within the clamp with the pump enabled, or 0 with it disabled; returns how many."""
    lo, hi = CLAMP_DUTIES
    n = 0
    for r in requests:
        if r["name"] in ("SET", "SET_READ"):
            n += 1
            assert (r["enable"] and lo <= r["duty"] <= hi) or (not r["enable"] and r["duty"] == 0), r
    return n


class QuantisedDriver(Driver):
    """An FMU driver whose signals pass through the board's quantisation: levels via counts, volts via duty.

    The reference of the serial HIL test: the same plant and the same rounding as the
    emulator applies, without the serial path in between.
    """

    name = "fmu"

    def __init__(self, inner: Driver, cal: mb.Calibration | None = None) -> None:
        self.inner = inner
        self.cal = cal or mb.Calibration()

    def open(self) -> None:
        self.inner.period = self.period
        self.inner.open()

    def read(self) -> Reading:
        r = self.inner.read()
        h: NDArray[np.float64] = self.cal.quantise(r.h)
        return Reading(t=r.t, h=h, status=r.status, seq=r.seq, h_true=r.h_true)

    def write(self, u: float) -> None:
        self.inner.write(mb.duty_to_volts(mb.volts_to_duty(u)))

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()

