"""Driver names -> constructors: tankd's own, imported lazily (the FMU driver needs fmpy, the board
pyserial), and the installed plug-ins (entry point group ``tankd.drivers``), through the one
lookup of :mod:`daemon.plugins`."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from daemon.config import load_section
from daemon.model import PlantParams
from daemon.plugins import Registry
from drivers.base import Driver

__all__ = ["DRIVERS", "drivers", "make_driver", "check_table"]

#: tankd's own drivers: name -> module providing ``make(table, params) -> Driver``
DRIVERS: dict[str, str] = {
    "fmu": "drivers.fmu",
    "serial": "drivers.serial_board",
}
#: driver name -> (module, name) of the settings dataclass of its table
SETTINGS: dict[str, tuple[str, str]] = {
    "fmu": ("drivers.fmu_settings", "FmuSettings"),
    "serial": ("drivers.serial_settings", "SerialSettings"),
}

#: every driver that can be named: the built-ins and the entry points in ``tankd.drivers``
drivers: Registry[Driver] = Registry(
    "driver",
    "tankd.drivers",
    DRIVERS,
    Driver,
    "make(table, params) -> Driver",
    "service.plant",
    passes_name=False,
    specs=False,
)


def make_driver(name: str, table: Mapping[str, Any], params: PlantParams) -> Driver:
    """Build driver ``name`` from its configuration table (``[driver.<name>]``)."""
    return drivers.build(name, table, params)


def check_table(name: str, table: Mapping[str, Any]) -> None:
    """Check ``[driver.<name>]`` by its settings class without building the driver (a table not in
    use).

    Unknown keys, wrong types and bad values raise :class:`ConfigError` as for the driver in use,
    so that a mistake in the other table is found now and not when the plant is switched. A
    plug-in's table is checked by the plug-in when it is built, not here.
    """
    if name not in SETTINGS:
        return
    module, cls = SETTINGS[name]
    settings_cls = getattr(importlib.import_module(module), cls)
    load_section(settings_cls, table, f"driver.{name}")
