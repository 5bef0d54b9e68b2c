"""The standard scenarios S1-S3 (docs/plant.md), as data shared by the daemon, tests and benches."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from daemon.model import Equilibrium, PlantParams, setpoint_from_spec

__all__ = ["Scenario", "SCENARIOS", "get_scenario"]


@dataclass(frozen=True)
class Scenario:
    """A reproducible experiment.

    Attributes:
        name: ``S1``, ``S2`` or ``S3``.
        start: initial levels, either three numbers (m) or a set point spec (``"H1=0.10"``)
            whose equilibrium is the start.
        schedule: ``(t_from, setpoint_spec)`` pairs, ascending, the first at t = 0.
        noise_std: standard deviation (m) of Gaussian noise on each measured level.
        seed: seed of the noise generator.
        duration: length in seconds.
    """

    name: str
    start: tuple[float, float, float] | str
    schedule: tuple[tuple[float, str], ...]
    noise_std: float = 0.0
    seed: int = 0
    duration: float = 250.0

    def initial_levels(self, p: PlantParams) -> NDArray[np.float64]:
        """The start levels (m)."""
        if isinstance(self.start, str):
            return setpoint_from_spec(self.start, p).h_arr
        return np.asarray(self.start, dtype=float)

    def setpoints(self, p: PlantParams) -> list[tuple[float, Equilibrium]]:
        """The schedule resolved to equilibria (raises ``SetpointError`` if one is unreachable)."""
        return [(t, setpoint_from_spec(spec, p)) for t, spec in self.schedule]

    def setpoint_at(self, t: float, resolved: list[tuple[float, Equilibrium]]) -> Equilibrium:
        """The set point in force at time ``t`` from the resolved schedule."""
        current = resolved[0][1]
        for t_from, eq in resolved:
            if t + 1e-9 >= t_from:
                current = eq
        return current


_STEP = ((0.0, "H1=0.10"), (125.0, "H1=0.15"))

SCENARIOS: dict[str, Scenario] = {
    "S1": Scenario("S1", (0.03, 0.05, 0.05), _STEP),
    "S2": Scenario("S2", (0.03, 0.05, 0.05), _STEP, noise_std=0.5e-3, seed=2),
    "S3": Scenario("S3", "H1=0.10", ((0.0, "H1=0.10"),), noise_std=0.5e-3, seed=3),
}


def get_scenario(name: str) -> Scenario:
    """Look a scenario up by name, with an error that lists the choices."""
    try:
        return SCENARIOS[name.upper()]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}"
        ) from None
