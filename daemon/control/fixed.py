"""Configuration entry of the fixed-voltage controller (``[controller.fixed] volts = ...``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from daemon.config import Section, load_section, setting
from daemon.control.base import Controller, FixedVoltage
from daemon.model import PlantParams

__all__ = ["FixedSettings", "make"]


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
