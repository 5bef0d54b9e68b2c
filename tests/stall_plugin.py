"""A plug-in-style controller that stalls, for the tests of the plant's clock in real time.

``StallingSteps`` is a controller as a lab would write one (:class:`daemon.control.base.Controller`
with a factory ``make(name, table, params)``): an open-loop staircase of pump voltages (one
step every ``hold`` updates, which excites every parameter ``tankd identify`` fits) whose
update sleeps ``stall_s`` every ``every`` updates, as a controller that now and then takes
too long. Its keys live in its own table, ``[controller."stall_plugin:make"]`` when it is
named by its module, as a lab's plug-in reads ``[controller.<name>]``.

The tests run the real daemon with it as ``--controller stall_plugin:make``, found as a lab's
factory is found.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.control.base import Command, Controller
from daemon.model import Equilibrium, PlantParams

__all__ = ["StallingSteps", "make", "STEPS_V"]

#: the staircase (V): high and low inputs in turn, within the control range
STEPS_V = (0.95, 0.62, 0.86, 0.70, 0.92, 0.58)


class StallingSteps(Controller):
    """The staircase :data:`STEPS_V`, ``hold`` updates per step; every ``every``-th update
    sleeps ``stall_s`` first."""

    name = "stall"

    def __init__(self, every: int = 150, stall_s: float = 0.045, hold: int = 1500) -> None:
        self.every, self.stall_s, self.hold = every, stall_s, hold
        self.updates = 0

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        """The staircase's voltage; a stall on every ``every``-th update."""
        k = self.updates
        self.updates += 1
        if k % self.every == self.every - 1:
            time.sleep(self.stall_s)
        return Command(u=STEPS_V[(k // self.hold) % len(STEPS_V)], diagnostics={"update": k})

    def reset(self) -> None:
        """Back to the first step."""
        self.updates = 0


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """The factory: ``every``, ``stall_s`` and ``hold`` from ``[controller.<name>]``."""
    own = dict(table.get(name, {}))
    return StallingSteps(
        int(own.get("every", 150)), float(own.get("stall_s", 0.045)), int(own.get("hold", 1500))
    )
