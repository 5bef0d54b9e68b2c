"""The fixed-voltage controller and its configuration entry (``[controller.fixed] volts = ...``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.config import Section, load_section, setting
from daemon.control.base import Command, Controller
from daemon.model import Equilibrium, PlantParams

__all__ = ["FixedVoltage", "FixedSettings", "make"]


class FixedVoltage(Controller):
    """Open loop: always command the same voltage (tests, commissioning)."""

    name = "fixed"

    def __init__(self, volts: float) -> None:
        self.volts = float(volts)

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        return Command(u=self.volts)


@dataclass(frozen=True)
class FixedSettings(Section):
    """The ``[controller.fixed]`` table."""

    SECTION = "controller.fixed"

    volts: float = setting(
        0.75,
        unit="V",
        doc="the constant command of the fixed controller (V; the loop clamps it to the "
        "control range)",
    )


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build the fixed-voltage controller from ``[controller.fixed]``."""
    settings = load_section(FixedSettings, table.get("fixed", {}), "controller.fixed")
    return FixedVoltage(settings.volts)
