"""The calibration of an MT-BOARD (``docs/protocol.md``): level counts <-> metres and pump duty
<-> volts.

The codec (:mod:`drivers.mtboard`) carries counts and duties, the numbers on the wire; the
driver and the board emulator turn them into levels and voltages here, with the same rounding
on both ends.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from drivers.mtboard import COUNT_MAX, DUTY_MAX, ValueRangeError, check_range

__all__ = ["Calibration", "volts_to_duty", "duty_to_volts"]


def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


@dataclass(frozen=True)
class Calibration:
    """Level sensor calibration ``H_i = gain_i * (count_i - bias_i)`` (m), per channel.

    Defaults are the reference board's (docs/protocol.md). A count of 0 means a dead
    sensor; it maps to NaN, never to a level.
    """

    gains: tuple[float, float, float] = (1.00e-6, 1.10e-6, 0.95e-6)
    biases: tuple[float, float, float] = (100000.0, 120000.0, 90000.0)
    _g: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _b: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.gains) != 3 or len(self.biases) != 3:
            raise ValueError(
                f"calibration needs 3 gains and 3 biases, got {len(self.gains)} and "
                f"{len(self.biases)}"
            )
        for i, g in enumerate(self.gains, start=1):
            if not (math.isfinite(g) and g > 0):
                raise ValueError(
                    f"gain of channel {i} must be a positive number of metres per count, got {g!r}"
                )
        for i, b in enumerate(self.biases, start=1):
            if not (math.isfinite(b) and 0 <= b <= COUNT_MAX):
                raise ValueError(
                    f"bias of channel {i} must lie in 0..{COUNT_MAX} counts, got {b!r}"
                )
        object.__setattr__(self, "_g", np.asarray(self.gains, dtype=float))
        object.__setattr__(self, "_b", np.asarray(self.biases, dtype=float))

    def to_metres(self, counts: Sequence[int]) -> NDArray[np.float64]:
        """Levels (m) from counts; a count of 0 (dead sensor) gives NaN."""
        c = np.asarray(counts, dtype=float)
        h = self._g * (c - self._b)
        return np.where(c == 0, np.nan, h)

    def to_counts(self, h: Sequence[float] | NDArray[np.float64]) -> tuple[int, int, int]:
        """Counts for levels ``h`` (m), rounded, kept within 1..COUNT_MAX (0 is reserved for a dead
        sensor).
        """
        out = []
        for i in range(3):
            x = float(h[i])
            if math.isnan(x):
                raise ValueRangeError(f"level of channel {i + 1} is NaN: it has no count")
            c = _round_half_up(x / self.gains[i] + self.biases[i])
            out.append(min(max(c, 1), COUNT_MAX))
        return out[0], out[1], out[2]

    def quantise(self, h: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """The levels as the board reports them: through counts and back."""
        return self.to_metres(self.to_counts(h))


def volts_to_duty(u: float) -> int:
    """Pump duty for ``u`` volts: ``round(u * 16383)``; ``u`` must lie in 0..1 V."""
    if not (math.isfinite(u) and 0.0 <= u <= 1.0):
        raise ValueRangeError(f"pump voltage {u!r} V has no duty: allowed 0..1 V")
    return _round_half_up(u * DUTY_MAX)


def duty_to_volts(duty: int) -> float:
    """Control voltage (V) that duty ``duty`` (0..16383) stands for."""
    check_range("pump duty", duty, 0, DUTY_MAX)
    return duty / DUTY_MAX
