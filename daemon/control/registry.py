"""Controller names -> constructors: tankd's own, imported lazily so that a light controller needs
no CasADi, and the installed plug-ins (entry point group ``tankd.controllers``), through the one
lookup of :mod:`daemon.plugins`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from daemon.control.base import Controller
from daemon.model import PlantParams
from daemon.plugins import Registry

__all__ = ["CONTROLLERS", "controllers", "make_controller"]

#: tankd's own controllers: name -> module providing ``make(name, table, params) -> Controller``
CONTROLLERS: dict[str, str] = {
    "ADP-1": "daemon.control.adp",
    "ADP-2": "daemon.control.adp",
    "ADP-3": "daemon.control.adp",
    "NMPC-ipopt": "daemon.control.nmpc",
    "NMPC-sqp": "daemon.control.nmpc",
    "fixed": "daemon.control.fixed",
}

#: every controller that can be named: the built-ins, entry points in ``tankd.controllers`` and
#: factories given as ``package.module:attr``
controllers: Registry[Controller] = Registry(
    "controller",
    "tankd.controllers",
    CONTROLLERS,
    Controller,
    "make(name, table, params) -> Controller",
    "controller.name",
    passes_name=True,
    specs=True,
)


def make_controller(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build controller ``name`` from the ``[controller]`` configuration table.

    Each controller reads its own sub-table (``[controller.adp]``, ``[controller.nmpc]``,
    ``[controller.fixed]``, a plug-in ``[controller.<name>]``) and rejects bad values by key.
    An unknown name or a plug-in that fails is a :class:`~daemon.config.ConfigError`.
    """
    return controllers.build(name, table, params)
