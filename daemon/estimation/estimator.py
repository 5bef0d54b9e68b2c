"""Offset-free state estimators: the ``[estimator]`` table and the two estimator kinds.

A model-based controller holds its target without offset on a plant that differs from its
model only if the model is augmented with integrating disturbances and an observer
estimates them (Muske & Badgwell 2002, Pannocchia & Rawlings 2003): at steady state the
observer's innovation is zero, so the target computed from the estimated model is where
the plant's named level really is.

- ``ekf`` (the default): an extended Kalman filter on the levels and three relative
  parameter errors ``theta`` that scale the pump gain ``kq`` and the outflow coefficients
  ``C2`` and ``C3``. Three disturbances for three measured levels make every level
  offset-free; placed on the parameters, they also carry over to another operating point
  (a set point change) and absorb a drifting pump, and the model the re-design uses is
  then the plant's own (:meth:`Estimator.params`). ``theta`` follows a random walk whose
  intensity ``q_param`` sets how fast drift is tracked against how much the measurement
  noise moves the target.
- ``lowpass``: the model run open loop under the applied input, and output disturbances
  ``d = y - x_model`` low-passed with time constant ``tau_s``: the plain baseline the EKF
  is measured against.
- ``none``: no estimator, the controllers see the measured levels (the paper's law).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon import _model_jit
from daemon.config import check
from daemon.estimation import _estimator_jit as jit
from daemon.model import Equilibrium, PlantParams

__all__ = [
    "EstimatorKind",
    "EstimatorSettings",
    "Estimator",
    "EkfEstimator",
    "LowpassEstimator",
    "cycle_config",
    "make_estimator",
]


class EstimatorKind(enum.Enum):
    """The ``[estimator] kind`` values."""

    EKF = "ekf"
    LOWPASS = "lowpass"
    NONE = "none"


@dataclass(frozen=True)
class EstimatorSettings:
    """The ``[estimator]`` table.

    Attributes:
        kind: ``"ekf"`` (default), ``"lowpass"`` or ``"none"`` (see the module docstring).
        r_std: standard deviation of the level measurement noise (m), default 0.5e-3; the
            EKF's measurement covariance is ``r_std**2``.
        q_level: intensity of the level process noise (m/sqrt(s)), default 1e-5: how much
            the EKF lets the levels move beyond the model.
        q_param: intensity of the random walk of each relative parameter error
            (1/sqrt(s)), default 1e-4: larger tracks drift faster and lets the measurement
            noise move the target more.
        p0_param: initial standard deviation of each relative parameter error, default 0.1.
        theta_limit: the relative parameter errors are kept in ``[-theta_limit,
            theta_limit]``, default 0.6 (a parameter never reaches zero).
        tau_s: time constant of the ``lowpass`` kind's disturbance filter (s), default 20.
        redesign: re-design the ADP around the moving target (default true); false keeps
            the set point's design and only shifts it.
        redesign_du: the target's input moves this far from the design's (V) before a
            re-design, default 0.002.
        redesign_dh: ... or one of its levels this far (m), default 0.002.
        redesign_interval_s: at least this long (s) between two re-designs, default 2:
            while the estimate is still settling the shift carries the target.
    """

    kind: EstimatorKind = EstimatorKind.EKF
    r_std: float = 0.5e-3
    q_level: float = 1e-5
    q_param: float = 1e-4
    p0_param: float = 0.1
    theta_limit: float = 0.6
    tau_s: float = 20.0
    redesign: bool = True
    redesign_du: float = 0.002
    redesign_dh: float = 0.002
    redesign_interval_s: float = 2.0

    def __post_init__(self) -> None:
        check(
            self.r_std > 0,
            "estimator.r_std",
            self.r_std,
            "a noise standard deviation in metres > 0",
        )
        check(
            self.q_level >= 0, "estimator.q_level", self.q_level, "an intensity in m/sqrt(s) >= 0"
        )
        check(
            self.q_param >= 0, "estimator.q_param", self.q_param, "an intensity in 1/sqrt(s) >= 0"
        )
        check(
            self.p0_param > 0,
            "estimator.p0_param",
            self.p0_param,
            "a relative standard deviation > 0",
        )
        check(
            0 < self.theta_limit < 1,
            "estimator.theta_limit",
            self.theta_limit,
            "a relative bound in (0, 1): a parameter must stay positive",
        )
        check(self.tau_s > 0, "estimator.tau_s", self.tau_s, "a time constant in seconds > 0")
        check(
            self.redesign_du > 0,
            "estimator.redesign_du",
            self.redesign_du,
            "a voltage band in V > 0",
        )
        check(
            self.redesign_dh > 0, "estimator.redesign_dh", self.redesign_dh, "a level band in m > 0"
        )
        check(
            self.redesign_interval_s >= 0,
            "estimator.redesign_interval_s",
            self.redesign_interval_s,
            "a time in seconds >= 0",
        )


class Estimator(ABC):
    """An estimator of the levels and of integrating disturbances, run once per loop cycle.

    ``cycle(cfg, y, out)`` with each valid measurement (the first one initialises the
    state) corrects it and computes the target; ``predict(u)`` follows with the voltage
    applied over the next period (0 for a stopped pump). All state lives in one
    float buffer worked on by compiled kernels (:mod:`._estimator_jit`), two calls a cycle.
    """

    def __init__(self, params: PlantParams, period: float, size: int) -> None:
        self.params = params
        self.period = float(period)
        self.pp = _model_jit.pack(params)
        self.buf = np.zeros(size)
        self.ready = False
        self._cycle: Any = None
        self._predict: Any = None

    def reset(self) -> None:
        """Forget the estimate; the next ``update`` initialises it from the measurement."""
        self.ready = False

    @abstractmethod
    def _initialise(self, y1: float, y2: float, y3: float) -> None:
        """The state at the first measurement."""

    def cycle(
        self, cfg: NDArray[np.float64], y: NDArray[np.float64], out: NDArray[np.float64]
    ) -> bool:
        """Correct with the measured levels ``y`` (m), then target and shift
        (:func:`._estimator_jit.ekf_cycle`).

        ``cfg`` comes from :func:`cycle_config`; ``out`` (:data:`._estimator_jit.N_OUT`
        floats) receives the levels for the controller, the target and its input. Returns
        whether the target left the re-design band.
        """
        if not self.ready:
            self._initialise(float(y[0]), float(y[1]), float(y[2]))
            self.ready = True
        return self._cycle(self.buf, self.pp, cfg, y, out)

    def predict(self, u: float) -> None:
        """Time update over one period under the applied voltage ``u`` (V)."""
        if self.ready:
            self._predict(self.buf, u, self.period, self.pp)

    def levels(self) -> tuple[float, float, float]:
        """The estimated levels of the model (m)."""
        b = self.buf
        return float(b[0]), float(b[1]), float(b[2])

    def disturbances(self) -> tuple[float, float, float]:
        """The estimated disturbances (the kind's own units; see the module docstring)."""
        b = self.buf
        return float(b[3]), float(b[4]), float(b[5])

    def model_params(self) -> PlantParams:
        """The estimated model's parameters (the design model of a re-design)."""
        return self.params


class EkfEstimator(Estimator):
    """The EKF on the levels and the relative errors of ``kq``, ``C2`` and ``C3`` (module
    docstring).
    """

    def __init__(self, params: PlantParams, period: float, settings: EstimatorSettings) -> None:
        super().__init__(params, period, jit.N_EKF)
        self.settings = s = settings
        self.buf[jit.EKF_SETTINGS :] = (
            s.r_std**2,
            s.q_level**2,
            s.q_param**2,
            -s.theta_limit,
            s.theta_limit,
        )
        self._cycle, self._predict = jit.ekf_cycle, jit.ekf_predict

    def _initialise(self, y1: float, y2: float, y3: float) -> None:
        """The levels as measured, no parameter error, the configured uncertainties."""
        s = self.settings
        self.buf[0:6] = (y1, y2, y3, 0.0, 0.0, 0.0)
        self.buf[jit.EKF_P : jit.EKF_P + 36] = np.diag(
            [s.r_std**2] * 3 + [s.p0_param**2] * 3
        ).ravel()

    def model_params(self) -> PlantParams:
        t1, t2, t3 = self.disturbances()
        p = self.params
        return PlantParams(
            **{
                **p.to_dict(),
                "kq": p.kq * (1.0 + t1),
                "C": [p.C[0], p.C[1] * (1.0 + t2), p.C[2] * (1.0 + t3)],
            }
        )


class LowpassEstimator(Estimator):
    """The open-loop model with low-passed output disturbances (module docstring)."""

    def __init__(self, params: PlantParams, period: float, settings: EstimatorSettings) -> None:
        super().__init__(params, period, jit.N_LOWPASS)
        self.buf[jit.LP_GAIN] = min(1.0, self.period / settings.tau_s)
        self._cycle, self._predict = jit.lowpass_cycle, jit.lowpass_predict

    def _initialise(self, y1: float, y2: float, y3: float) -> None:
        """The model starts at the measured levels, with no disturbance."""
        self.buf[0:6] = (y1, y2, y3, 0.0, 0.0, 0.0)


def cycle_config(
    ref: Equilibrium,
    params: PlantParams,
    h_limit: float,
    point: Equilibrium,
    band_u: float,
    band_h: float,
) -> NDArray[np.float64]:
    """The settings vector of :meth:`Estimator.cycle`: set point ``ref``, limits, design point
    ``point``, band.
    """
    cfg = np.empty(jit.N_CFG)
    cfg[jit.CFG_TANK] = ref.tank
    cfg[jit.CFG_R : jit.CFG_R + 3] = ref.h
    cfg[jit.CFG_UMIN], cfg[jit.CFG_UMAX], cfg[jit.CFG_HLIM] = params.u_min, params.u_max, h_limit
    cfg[jit.CFG_D : jit.CFG_D + 3] = point.h
    cfg[jit.CFG_UD], cfg[jit.CFG_BAND_U], cfg[jit.CFG_BAND_H] = point.u, band_u, band_h
    return cfg


def make_estimator(
    settings: EstimatorSettings, params: PlantParams, period: float
) -> Estimator | None:
    """The estimator of ``settings.kind`` on the model ``params`` at loop period ``period`` (None
    for ``none``).
    """
    if settings.kind is EstimatorKind.EKF:
        return EkfEstimator(params, period, settings)
    if settings.kind is EstimatorKind.LOWPASS:
        return LowpassEstimator(params, period, settings)
    return None
