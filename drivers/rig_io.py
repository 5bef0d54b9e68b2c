"""The rig's I/O chain around the simulated plant: level sensors and the pump drive.

The plant model (docs/plant.md: ``daemon.model`` and its second implementation, the C FMU of
``plant_fmu/``) is the hydraulics alone. What stands between it and the controller on a
real rig is here, applied by the FMU driver (and so by ``tankd emulate``, whose plant is
that driver):

- :class:`Sensor` (``[driver.fmu.sensor]``): each channel reads the true level plus its
  ``bias_m``, plus the measurement noise (``driver.fmu.noise_std``), then an ADC of ``bits``
  over ``0 .. range_m`` quantises it (mid-tread: the nearest code, clipped to the codes
  there are), and the reading arrives ``delay_cycles`` periods late. Noise goes before the
  quantisation, as on a real sensor, so that it dithers the codes.
- :class:`PumpLag` (``[driver.fmu.pump]``): the pump's speed follows the command through
  a first-order lag of ``tau_s``. For a command ``u`` held over a period ``Ts`` from the
  speed ``v`` the exact response is ``u + (v - u) exp(-t/tau)``; the plant is given its
  mean over the period, ``u + (v - u) tau/Ts (1 - exp(-Ts/tau))``, which pumps exactly the
  volume the lagged speed pumps (the inflow is linear in the voltage above the dead zone).

The lag lives here and not in the FMU so that the plant stays one model with two
implementations that the tests hold equal, and so that it applies to any mapped FMU. The
log's true levels remain the FMU's own.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from daemon.config import Section, setting
from daemon.model.noise import MeasurementNoise

__all__ = ["SensorSettings", "PumpSettings", "Sensor", "PumpLag", "quantise"]

FloatArray = NDArray[np.float64]

#: the widest ADC modelled (bits): beyond this the codes are finer than a double's levels need
MAX_BITS = 24
#: the longest measurement delay (periods)
MAX_DELAY = 1000


@dataclass(frozen=True)
class SensorSettings(Section):
    """``[driver.fmu.sensor]``: the level sensors' ADC, delay and offsets (all off by default)."""

    SECTION = "driver.fmu.sensor"

    bits: int = setting(
        0,
        lo=0,
        hi=MAX_BITS,
        allowed=f"0 (off) or an ADC resolution of 1..{MAX_BITS} bits, e.g. bits = 10",
        doc="ADC resolution over 0 .. range_m (a 10-bit ADC: bits = 10); 0 = no quantisation",
    )
    range_m: float = setting(
        0.0,
        lo=0.0,
        unit="m",
        allowed="0 (the plant's hmax) or a full scale in metres > 0, e.g. range_m = 0.4",
        doc="the ADC's full scale (m); 0 = the simulated plant's hmax",
    )
    delay_cycles: int = setting(
        0,
        lo=0,
        hi=MAX_DELAY,
        allowed=f"a whole number of periods 0..{MAX_DELAY}, e.g. delay_cycles = 2",
        doc="measurement delay in loop periods: a reading shows the levels this many periods "
        "ago; 0 = none",
    )
    bias_m: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0),
        lo=-0.1,
        hi=0.1,
        unit="m",
        allowed="three offsets in metres, each within -0.1 .. 0.1, e.g. bias_m = [0.001, 0, 0]",
        doc="each channel's constant offset (m), top tank first",
    )

    @property
    def active(self) -> bool:
        """Whether any of the sensor's effects is on (off: the readings are the levels plus
        noise, as without this table)."""
        return bool(self.bits or self.delay_cycles or any(self.bias_m))


@dataclass(frozen=True)
class PumpSettings(Section):
    """``[driver.fmu.pump]``: the pump drive's dynamics (none by default)."""

    SECTION = "driver.fmu.pump"

    tau_s: float = setting(
        0.0,
        lo=0.0,
        hi=60.0,
        unit="s",
        allowed="0 (no lag) or a time constant in seconds up to 60, e.g. tau_s = 0.3",
        doc="first-order lag of the pump's speed behind its command (s); 0 = none",
    )
    running_start: bool = setting(
        False,
        doc="the pump runs at the first command's speed from the start, as at a held "
        "equilibrium (S3 starts at one); false: it starts at rest and spins up",
    )


def quantise(h: FloatArray, bits: int, full_scale: float) -> FloatArray:
    """``h`` (m) through an ADC of ``bits`` over ``0 .. full_scale``: the nearest of the
    ``2**bits`` codes ``0 .. 2**bits - 1`` of ``full_scale / 2**bits`` each, in metres."""
    lsb = full_scale / (1 << bits)
    codes = np.clip(np.rint(h / lsb), 0.0, float((1 << bits) - 1))
    return codes * lsb


class Sensor:
    """The three level sensors of :class:`SensorSettings`, with the driver's noise.

    :meth:`sample` measures the true levels once per plant period (and at the start); it
    draws the noise, so the noise stream advances one vector per period. :attr:`reading` is
    the measurement ``delay_cycles`` periods back (the oldest there is, early in a run).
    """

    def __init__(self, settings: SensorSettings, hmax: float, noise: MeasurementNoise) -> None:
        self.settings = settings
        self.full_scale = settings.range_m or hmax
        self._noise = noise
        self._bias = np.asarray(settings.bias_m, dtype=float)
        self._line: deque[FloatArray] = deque(maxlen=settings.delay_cycles + 1)

    def measure(self, h_true: FloatArray) -> FloatArray:
        """One measurement of ``h_true``: offset, noise, then the ADC (a new array)."""
        h = h_true + self._bias
        if self._noise.std:
            h += self._noise.sample()
        bits = self.settings.bits
        return quantise(h, bits, self.full_scale) if bits else h

    def sample(self, h_true: FloatArray) -> None:
        """Measure ``h_true`` now (the start, or the end of a plant period)."""
        self._line.append(self.measure(h_true))

    @property
    def reading(self) -> FloatArray:
        """The measurement of ``delay_cycles`` periods ago (a copy)."""
        return self._line[0].copy()


class PumpLag:
    """The pump's speed (V) behind its command, a first-order lag of ``tau`` (s).

    :meth:`step` holds a command for one period and returns the speed's mean over it (what
    the plant is given); the speed starts at 0 (the pump at rest), or with ``running`` at
    the first command.
    """

    def __init__(self, tau: float, period: float, running: bool = False) -> None:
        self._decay = math.exp(-period / tau)
        #: the mean of ``exp(-t/tau)`` over a period
        self._mean = tau / period * (1.0 - self._decay)
        self.speed = 0.0
        self._running = running

    def step(self, u: float) -> float:
        """Hold ``u`` for one period; the mean speed over it (V)."""
        if self._running:  # the first command: the pump was already running at it
            self._running, self.speed = False, u
        v = self.speed
        self.speed = u + (v - u) * self._decay
        return u + (v - u) * self._mean
