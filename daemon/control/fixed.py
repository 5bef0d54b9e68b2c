"""Configuration entry of the fixed-voltage controller (``[controller.fixed] volts = ...``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from daemon.config import load_section
from daemon.control.base import Controller, FixedVoltage
from daemon.model import PlantParams

__all__ = ["FixedSettings", "make"]


@dataclass(frozen=True)
class FixedSettings:
    """``volts``: the constant command (V), default 0.75 (clamped to the control range by the
    loop).
    """

    volts: float = 0.75


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build the fixed-voltage controller from ``[controller.fixed]``."""
    settings = load_section(FixedSettings, table.get("fixed", {}), "controller.fixed")
    return FixedVoltage(settings.volts)
