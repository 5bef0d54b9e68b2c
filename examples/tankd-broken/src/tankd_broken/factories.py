"""Factories that break the plug-in contract, each in one way."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from daemon.control.base import Controller, PlantParams
from daemon.control.fixed import FixedVoltage


def make_wrong_type(name: str, table: Mapping[str, Any], params: PlantParams) -> Any:
    """Returns a string where a Controller is due."""
    return "not a controller"


def make_raises(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Raises while building, as a factory with a bug does."""
    raise RuntimeError("the gain table is empty")


def make_not_a_driver(table: Mapping[str, Any], params: PlantParams) -> Any:
    """Returns a Controller where a Driver is due."""
    return FixedVoltage(0.7)
