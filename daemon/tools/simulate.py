"""Closed loop of a controller on the Python plant model (no I/O): for controller tests and
benchmarks.

The daemon's loop runs controllers against real drivers (FMU, serial board) with timing,
interlocks and logging; this is the bare computation of the same cycle on the model, so
that controllers can be compared in one process without any of that.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.control.base import Controller
from daemon.metrics import steady_state_metrics, tracking_metrics
from daemon.model import PlantParams, clamp_command, step
from daemon.model.noise import MeasurementNoise
from daemon.model.scenarios import Scenario

__all__ = ["SimResult", "run_closed_loop"]


@dataclass
class SimResult:
    """The trajectory of one closed-loop run, one row per control step."""

    t: NDArray[np.float64]
    h: NDArray[np.float64]  # true levels at the start of each step
    h_ref: NDArray[np.float64]
    u: NDArray[np.float64]  # applied (clamped) voltage
    u_cmd: NDArray[np.float64]  # controller output before the clamp
    compute_s: NDArray[np.float64]  # time spent in controller.update
    diagnostics: list[dict[str, Any]] = field(default_factory=list)

    def metrics(self, window_s: float = 50.0) -> dict[str, Any]:
        """Tracking and steady-state metrics (see :mod:`daemon.metrics`)."""
        out = tracking_metrics(self.h, self.h_ref, self.u)
        out.update(steady_state_metrics(self.t, self.h, self.h_ref, self.u, window_s))
        return out


def _constant(params: PlantParams) -> Callable[[float], PlantParams]:
    """The plant of a run without drift: ``params`` at every time."""

    def at(_t: float) -> PlantParams:
        return params

    return at


def run_closed_loop(
    controller: Controller,
    scenario: Scenario,
    p: PlantParams,
    ts: float = 0.01,
    substeps: int = 1,
    duration: float | None = None,
    keep_diagnostics: bool = False,
    plant: PlantParams | Callable[[float], PlantParams] | None = None,
) -> SimResult:
    """Run ``controller`` (designed on the model ``p``) through ``scenario`` with loop period
    ``ts``.

    Each step: measure (true levels plus the scenario's seeded noise), look up the set
    point, ``update``, clamp to the control range, report the applied input to the
    controller, advance the plant by ``ts``. The plant is the model with ``plant``'s
    parameters (default ``p``: no mismatch), or with ``plant(t)``'s at time ``t`` (a
    drift); set points and their equilibria are ``p``'s, as in the daemon.
    """
    true = plant if callable(plant) else _constant(plant or p)
    n = int(round((scenario.duration if duration is None else duration) / ts))
    schedule = scenario.setpoints(p)
    for _, ref in schedule:
        controller.prepare(ref)
    controller.reset()
    noise = MeasurementNoise(scenario.noise_std, scenario.seed)
    x = scenario.initial_levels(p)
    t = np.arange(n, dtype=np.float64) * np.float64(ts)
    H = np.empty((n, 3))
    R = np.empty((n, 3))
    U = np.empty(n)
    UC = np.empty(n)
    CS = np.empty(n)
    diags: list[dict[str, Any]] = []
    for k in range(n):
        ref = scenario.setpoint_at(t[k], schedule)
        meas = x + noise.sample()
        t0 = time.perf_counter()
        cmd = controller.update(meas, ref)
        CS[k] = time.perf_counter() - t0
        u = clamp_command(cmd.u, p)
        controller.applied(u)
        H[k], R[k], U[k], UC[k] = x, ref.h, u, cmd.u
        if keep_diagnostics:
            diags.append(dict(cmd.diagnostics))
        x = step(x, u, ts, true(t[k]), substeps)
    return SimResult(t=t, h=H, h_ref=R, u=U, u_cmd=UC, compute_s=CS, diagnostics=diags)
