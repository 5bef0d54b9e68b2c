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

from daemon.config import Section, setting
from daemon.estimation import _estimator_jit as jit
from daemon.model import Equilibrium, PlantParams
from daemon.model import _jit as _model_jit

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
class EstimatorSettings(Section):
    """The ``[estimator]`` table (see the module docstring for the kinds; one declaration per
    key below)."""

    SECTION = "estimator"

    kind: EstimatorKind = setting(
        EstimatorKind.EKF,
        flag="--estimator",
        doc='"ekf": levels and the relative errors of kq, C2, C3 (every level offset-free); '
        '"lowpass": open-loop model, low-passed output disturbances; "none"',
    )
    r_std: float = setting(
        0.5e-3,
        lo=0,
        lo_open=True,
        unit="m",
        allowed="a noise standard deviation in metres > 0",
        doc="level measurement noise (m): the EKF's measurement covariance is r_std^2",
    )
    q_level: float = setting(
        1e-5,
        lo=0,
        unit="m/sqrt(s)",
        allowed="an intensity in m/sqrt(s) >= 0",
        doc="level process noise (m/sqrt(s)): how far the levels may move beyond the model",
    )
    q_param: float = setting(
        1e-4,
        lo=0,
        unit="1/sqrt(s)",
        allowed="an intensity in 1/sqrt(s) >= 0",
        doc="random walk of each relative parameter error (1/sqrt(s)): faster drift tracking "
        "against a target that the noise moves more",
    )
    p0_param: float = setting(
        0.1,
        lo=0,
        lo_open=True,
        allowed="a relative standard deviation > 0",
        doc="initial standard deviation of each relative parameter error",
    )
    theta_limit: float = setting(
        0.6,
        lo=0,
        hi=1,
        lo_open=True,
        hi_open=True,
        allowed="a relative bound in (0, 1): a parameter must stay positive",
        doc="the relative parameter errors stay within +-theta_limit (a parameter never "
        "reaches zero)",
    )
    tau_s: float = setting(
        20.0,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time constant in seconds > 0",
        doc='"lowpass": time constant of the disturbance filter (s)',
    )
    redesign: bool = setting(
        True,
        doc="re-design the ADP around the moving target (false: shift the set point's design)",
    )
    redesign_du: float = setting(
        0.002,
        lo=0,
        lo_open=True,
        unit="V",
        allowed="a voltage band in V > 0",
        doc="re-design once the target's input is this far from the design's (V) ...",
    )
    redesign_dh: float = setting(
        0.002,
        lo=0,
        lo_open=True,
        unit="m",
        allowed="a level band in m > 0",
        doc="... or one of its levels this far (m)",
    )
    redesign_interval_s: float = setting(
        2.0,
        lo=0,
        unit="s",
        allowed="a time in seconds >= 0",
        doc="at least this long between two re-designs (s): while the estimate is still "
        "settling the shift carries the target",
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
        #: the rehearsal's copy of the state (:meth:`warm`) and the last applied voltage
        self._scratch = np.zeros(size)
        self._u = 0.0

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
        floats) receives the levels for the controller, the target and its input, and the
        corrected state's levels and disturbances. Returns whether the target left the
        re-design band.
        """
        if not self.ready:
            self._initialise(float(y[0]), float(y[1]), float(y[2]))
            self.ready = True
        return self._cycle(self.buf, self.pp, cfg, y, out)

    def predict(self, u: float) -> None:
        """Time update over one period under the applied voltage ``u`` (V)."""
        self._u = u
        if self.ready:
            self._predict(self.buf, u, self.period, self.pp)

    def warm(
        self, cfg: NDArray[np.float64], y: NDArray[np.float64], out: NDArray[np.float64]
    ) -> None:
        """Rehearse :meth:`cycle` and :meth:`predict` on a copy of the state: the same code
        runs on ``y`` and the last applied voltage, ``out`` (scratch) receives the cycle's
        outputs, and the estimator's own state stays as it was (nothing before the first
        measurement)."""
        if not self.ready:
            return
        buf, scratch = self.buf, self._scratch
        scratch[:] = buf
        self.buf = scratch
        try:
            self.cycle(cfg, y, out)
            self.predict(self._u)
        finally:
            self.buf = buf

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
