"""``lab-pi``: a PI law on the top tank's level, tuned from the model at each set point.

The pump feeds the top tank, whose level is a first-order lag of the pump voltage around an
equilibrium: gain ``K = kq / g`` (m/V) and time constant ``tau = A1 / g`` (s), with ``A1`` the
tank's section and ``g = alpha1 * q / H1`` the slope of its outflow. The PI is the
internal-model tuning for a closed loop of time constant ``lambda_s``: ``kp = tau / (K *
lambda_s)``, integral time ``tau``. It holds the set point's ``H1``; the other levels follow
from the equilibrium. Its integral action removes the offset of a plant that differs from the
model; under tankd's offset-free estimator (the default) the estimator's target does that too.

The integrator stops while the command is beyond the control range and the error pushes it
further out (conditional integration), so that a long saturation does not wind it up.
Deterministic for its inputs, as ``tankd replay --verify`` requires.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.control.base import Command, ConfigError, Controller, Equilibrium, PlantParams

__all__ = ["PiController", "make"]

#: the keys of ``[controller.lab-pi]`` and their defaults
DEFAULTS: dict[str, float] = {"lambda_s": 10.0, "period_s": 0.01}


class PiController(Controller):
    """PI on H1 with feedforward of the set point's input (see the module docstring)."""

    name = "lab-pi"

    def __init__(self, params: PlantParams, lambda_s: float, period_s: float) -> None:
        self.params = params
        self.lambda_s = lambda_s
        self.period_s = period_s
        self._gains: dict[tuple[float, ...], tuple[float, float]] = {}
        self.reset()

    def prepare(self, ref: Equilibrium) -> None:
        """The gains at ``ref`` from the model's top tank there."""
        p = self.params
        slope = p.alpha[0] * ref.q / ref.h[0]  # d(outflow)/dH1, m^2/s
        tau = p.a * p.w / slope
        gain = p.kq / slope
        kp = tau / (gain * self.lambda_s)
        self._gains[ref.h] = (kp, kp * self.period_s / tau)

    def is_prepared(self, ref: Equilibrium) -> bool:
        return ref.h in self._gains

    def reset(self) -> None:
        self._integral = 0.0

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        if ref.h not in self._gains:
            self.prepare(ref)
        kp, ki = self._gains[ref.h]
        error = ref.h[0] - float(h[0])
        u = ref.u + kp * error + self._integral
        p = self.params
        saturated = (u > p.u_max and error > 0) or (u < p.u_min and error < 0)
        if not saturated:
            self._integral += ki * error
        return Command(u, {"error_m": error, "integral_v": self._integral})


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """The ``lab-pi`` controller from ``[controller.lab-pi]`` (``lambda_s``, ``period_s``)."""
    own = dict(table.get(name, {}))
    unknown = sorted(set(own) - set(DEFAULTS))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'controller.{name}.{k}' for k in unknown)}; "
            f"allowed: {', '.join(DEFAULTS)}"
        )
    values = {**DEFAULTS, **own}
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
            raise ConfigError(
                f"controller.{name}.{key} = {value!r} is not allowed: a number > 0 (seconds)"
            )
    return PiController(params, float(values["lambda_s"]), float(values["period_s"]))
