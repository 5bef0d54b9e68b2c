"""Controller names -> constructors, imported lazily so that a light controller needs no CasADi."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from daemon.config import ConfigError
from daemon.control.base import Controller
from daemon.model import PlantParams

__all__ = ["CONTROLLERS", "make_controller"]

#: controller name -> module providing ``make(name, table, params) -> Controller``
CONTROLLERS: dict[str, str] = {
    "ADP-1": "daemon.control.adp",
    "ADP-2": "daemon.control.adp",
    "ADP-3": "daemon.control.adp",
    "NMPC-ipopt": "daemon.control.nmpc",
    "NMPC-sqp": "daemon.control.nmpc",
    "fixed": "daemon.control.fixed",
}


def make_controller(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build controller ``name`` from the ``[controller]`` configuration table.

    Each controller module reads its own sub-table (``[controller.adp]``,
    ``[controller.nmpc]``, ``[controller.fixed]``) and rejects bad values by key.
    """
    if name not in CONTROLLERS:
        raise ConfigError(
            f"controller.name = {name!r} is not allowed: choose one of {', '.join(CONTROLLERS)}"
        )
    module = importlib.import_module(CONTROLLERS[name])
    return module.make(name, table, params)
