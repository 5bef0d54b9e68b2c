"""Measurement noise on the plant's levels: one seeded stream, the same wherever it is used
(the FMU driver's sensors, the simulated rig's, the offline simulation)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["MeasurementNoise"]


class MeasurementNoise:
    """Seeded Gaussian noise on the three measured levels (the same stream wherever it is used:
    the FMU driver's sensors, the offline simulation)."""

    def __init__(self, std: float, seed: int) -> None:
        if std < 0:
            raise ValueError(f"noise standard deviation must be >= 0, got {std}")
        self.std = float(std)
        self._rng = np.random.default_rng(seed)

    def sample(self) -> NDArray[np.float64]:
        """One noise vector (m); zeros without drawing when ``std`` is 0."""
        if self.std == 0.0:
            return np.zeros(3)
        return self._rng.normal(0.0, self.std, 3)
