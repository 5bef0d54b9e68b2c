"""Driver names -> constructors, imported lazily (the FMU driver needs fmpy, the board pyserial)."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from daemon.config import ConfigError, load_section
from daemon.model import PlantParams
from drivers.base import Driver

__all__ = ["DRIVERS", "make_driver", "check_table"]

#: driver name -> module providing ``make(table, params) -> Driver``
DRIVERS: dict[str, str] = {
    "fmu": "drivers.fmu",
    "serial": "drivers.serial_board",
}
#: driver name -> the settings dataclass of its table, in its module
SETTINGS: dict[str, str] = {
    "fmu": "FmuSettings",
    "serial": "SerialSettings",
}


def make_driver(name: str, table: Mapping[str, Any], params: PlantParams) -> Driver:
    """Build driver ``name`` from its configuration table (``[driver.fmu]`` or
    ``[driver.serial]``).
    """
    if name not in DRIVERS:
        raise ConfigError(f"plant = {name!r} is not allowed: choose one of {', '.join(DRIVERS)}")
    return importlib.import_module(DRIVERS[name]).make(table, params)


def check_table(name: str, table: Mapping[str, Any]) -> None:
    """Check ``[driver.<name>]`` by its settings class without building the driver (a table not in
    use).

    Unknown keys, wrong types and bad values raise :class:`ConfigError` as for the driver in use,
    so that a mistake in the other table is found now and not when the plant is switched.
    """
    settings_cls = getattr(importlib.import_module(DRIVERS[name]), SETTINGS[name])
    load_section(settings_cls, table, f"driver.{name}")
