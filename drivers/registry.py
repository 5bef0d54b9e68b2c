"""Driver names -> constructors, imported lazily (the FMU driver needs fmpy, the board pyserial)."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from daemon.config import ConfigError
from daemon.model import PlantParams
from drivers.base import Driver

__all__ = ["DRIVERS", "make_driver"]

#: driver name -> module providing ``make(table, params) -> Driver``
DRIVERS: dict[str, str] = {
    "fmu": "drivers.fmu",
    "serial": "drivers.serial_board",
}


def make_driver(name: str, table: Mapping[str, Any], params: PlantParams) -> Driver:
    """Build driver ``name`` from its configuration table (``[driver.fmu]`` or ``[driver.serial]``)."""
    if name not in DRIVERS:
        raise ConfigError(f"plant = {name!r} is not allowed: choose one of {', '.join(DRIVERS)}")
    return importlib.import_module(DRIVERS[name]).make(table, params)
