"""Compiled (numba) kernels of the offset-free estimators and of the steady-state target.

The physics is the model's own compiled code (:mod:`daemon.model._jit`): the estimators
predict with its RK4 step and differentiate its rate function, so there is no second copy
of the equations. One cycle of an estimator is two calls: :func:`ekf_cycle` (or
:func:`lowpass_cycle`: the correction with the measured levels, the target and the
shift of the levels for the controller) and :func:`ekf_predict` (or :func:`lowpass_predict`)
with the voltage the loop applied. Both work in place on one float buffer, the estimator's
whole state, so that a cycle allocates nothing but a few
small temporaries. The tiny matrix products are written out: at this size a BLAS call
costs more than the arithmetic.

EKF buffer layout (:data:`N_EKF`): ``z`` (6: three levels and three relative parameter
errors ``theta``), ``P`` (36, row-major), then the settings ``r_var``, ``q_level``,
``q_param``, ``theta_min``, ``theta_max``. ``theta`` scales the pump flow (``kq``) and the
outflow coefficients ``C2`` and ``C3``: three integrating disturbances for three measured
levels, placed where the plant's uncertain parameters act.

Low-pass buffer layout (:data:`N_LOWPASS`): the model's open-loop levels (3), the
low-passed output disturbances (3), then ``dt / tau``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE
from daemon.model._jit import _JitParams, rates_point, step_point, unpack

__all__ = [
    "N_EKF",
    "N_LOWPASS",
    "EKF_SETTINGS",
    "ekf_correct",
    "ekf_cycle",
    "ekf_predict",
    "lowpass_correct",
    "lowpass_cycle",
    "lowpass_predict",
    "scaled",
    "target",
    "N_CFG",
    "N_OUT",
]

N_Z = 6
#: offsets into the EKF buffer
EKF_Z, EKF_P, EKF_SETTINGS = 0, 6, 42
N_EKF = 47
#: offsets into the low-pass buffer
LP_X, LP_D, LP_GAIN = 0, 3, 6
N_LOWPASS = 7
#: finite-difference steps of the EKF's Jacobians (m; relative parameter error)
_EPS_H = 1e-7
_EPS_THETA = 1e-6


@numba.njit(inline="always")
def scaled(pt: _JitParams, t1: float, t2: float, t3: float) -> _JitParams:
    """The parameters with the pump gain and ``C2``, ``C3`` scaled by ``1 + theta``."""
    c = pt.C
    return _JitParams(
        pt.hmax,
        pt.a,
        pt.b,
        pt.c,
        pt.w,
        pt.R,
        pt.alpha,
        (c[0], c[1] * (1.0 + t2), c[2] * (1.0 + t3)),
        pt.kq * (1.0 + t1),
        pt.u0,
        pt.beta3_floor_level,
    )


@numba.njit(inline="always")
def _inv3(S: NDArray[np.float64]) -> NDArray[np.float64]:
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, i = S[2, 0], S[2, 1], S[2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0], out[1, 0], out[2, 0] = A / det, B / det, C / det
    out[0, 1], out[1, 1], out[2, 1] = (
        -(b * i - c * h) / det,
        (a * i - c * g) / det,
        -(a * h - b * g) / det,
    )
    out[0, 2], out[1, 2], out[2, 2] = (
        (b * f - c * e) / det,
        -(a * f - c * d) / det,
        (a * e - b * d) / det,
    )
    return out


@numba.njit(cache=JIT_CACHE)
def ekf_correct(buf: NDArray[np.float64], y1: float, y2: float, y3: float) -> None:
    """Measurement update with the levels ``y`` (m): ``z += K (y - z[:3])``, ``P -= K S K'``."""
    P = buf[EKF_P : EKF_P + 36].reshape(6, 6)
    r_var = buf[EKF_SETTINGS]
    S = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            S[i, j] = P[i, j] + (r_var if i == j else 0.0)
    Si = _inv3(S)
    K = np.empty((N_Z, 3))
    for i in range(N_Z):
        for j in range(3):
            K[i, j] = P[i, 0] * Si[0, j] + P[i, 1] * Si[1, j] + P[i, 2] * Si[2, j]
    e0, e1, e2 = y1 - buf[0], y2 - buf[1], y3 - buf[2]
    for i in range(N_Z):
        buf[EKF_Z + i] += K[i, 0] * e0 + K[i, 1] * e1 + K[i, 2] * e2
    # P - K S K' = P - K P[0:3, :], symmetrised against rounding
    KP = np.empty((N_Z, N_Z))
    for i in range(N_Z):
        for j in range(N_Z):
            KP[i, j] = K[i, 0] * P[0, j] + K[i, 1] * P[1, j] + K[i, 2] * P[2, j]
    for i in range(N_Z):
        for j in range(i, N_Z):
            v = P[i, j] - 0.5 * (KP[i, j] + KP[j, i])
            P[i, j] = v
            P[j, i] = v
    lo, hi = buf[EKF_SETTINGS + 3], buf[EKF_SETTINGS + 4]
    for i in range(3, N_Z):
        buf[EKF_Z + i] = min(max(buf[EKF_Z + i], lo), hi)


@numba.njit(inline="always")
def _transition(
    h1: float,
    h2: float,
    h3: float,
    t1: float,
    t2: float,
    t3: float,
    u: float,
    dt: float,
    pt: _JitParams,
    p0: _JitParams,
) -> NDArray[np.float64]:
    """``F = I + dt J``: ``J`` the Jacobian of the model's rates (parameters ``p0``, scaled by
    ``theta``) in the levels and ``theta``, by forward differences of the compiled rates.
    """
    f0 = rates_point(h1, h2, h3, u, p0)
    F = np.eye(N_Z)
    for j in range(N_Z):
        if j < 3:
            eps = _EPS_H
            fj = rates_point(
                h1 + (eps if j == 0 else 0.0),
                h2 + (eps if j == 1 else 0.0),
                h3 + (eps if j == 2 else 0.0),
                u,
                p0,
            )
        else:
            eps = _EPS_THETA
            pj = scaled(
                pt,
                t1 + (eps if j == 3 else 0.0),
                t2 + (eps if j == 4 else 0.0),
                t3 + (eps if j == 5 else 0.0),
            )
            fj = rates_point(h1, h2, h3, u, pj)
        for i in range(3):
            F[i, j] += dt * (fj[i] - f0[i]) / eps
    return F


@numba.njit(inline="always")
def _propagate(buf: NDArray[np.float64], F: NDArray[np.float64], dt: float) -> None:
    """The covariance in ``buf``: ``P = F P F' + Q dt``, symmetrised against rounding."""
    P = buf[EKF_P : EKF_P + 36].reshape(6, 6)
    FP = np.zeros((N_Z, N_Z))
    for i in range(N_Z):
        for m in range(N_Z):
            f = F[i, m]
            if f != 0.0:
                for j in range(N_Z):
                    FP[i, j] += f * P[m, j]
    Pn = np.zeros((N_Z, N_Z))
    for i in range(N_Z):
        for j in range(i, N_Z):
            acc = 0.0
            for m in range(N_Z):
                acc += FP[i, m] * F[j, m]
            Pn[i, j] = acc
            Pn[j, i] = acc
    ql, qp = buf[EKF_SETTINGS + 1] * dt, buf[EKF_SETTINGS + 2] * dt
    for i in range(N_Z):
        Pn[i, i] += ql if i < 3 else qp
    for i in range(N_Z):
        for j in range(i, N_Z):
            v = 0.5 * (Pn[i, j] + Pn[j, i])
            P[i, j] = v
            P[j, i] = v


@numba.njit(cache=JIT_CACHE)
def ekf_predict(buf: NDArray[np.float64], u: float, dt: float, pp: NDArray[np.float64]) -> None:
    """Time update over ``dt`` under the applied voltage ``u`` (a stopped pump: ``u = 0``).

    The state follows the model's RK4 step with the scaled parameters; the covariance
    ``P = F P F' + Q dt`` with ``F = I + dt J`` (:func:`_transition`, :func:`_propagate`).
    """
    pt = unpack(pp)
    h1, h2, h3 = buf[0], buf[1], buf[2]
    t1, t2, t3 = buf[3], buf[4], buf[5]
    p0 = scaled(pt, t1, t2, t3)
    F = _transition(h1, h2, h3, t1, t2, t3, u, dt, pt, p0)
    x1, x2, x3 = step_point(h1, h2, h3, u, dt, 1, p0)
    buf[0], buf[1], buf[2] = x1, x2, x3
    _propagate(buf, F, dt)


@numba.njit(cache=JIT_CACHE)
def lowpass_correct(buf: NDArray[np.float64], y1: float, y2: float, y3: float) -> None:
    """First-order low pass of the output disturbance ``d = y - x_model`` (gain ``dt / tau``)."""
    g = buf[LP_GAIN]
    buf[LP_D] += g * (y1 - buf[0] - buf[LP_D])
    buf[LP_D + 1] += g * (y2 - buf[1] - buf[LP_D + 1])
    buf[LP_D + 2] += g * (y3 - buf[2] - buf[LP_D + 2])


@numba.njit(cache=JIT_CACHE)
def lowpass_predict(buf: NDArray[np.float64], u: float, dt: float, pp: NDArray[np.float64]) -> None:
    """The model's own levels, open loop under the applied voltage."""
    buf[0], buf[1], buf[2] = step_point(buf[0], buf[1], buf[2], u, dt, 1, unpack(pp))


@numba.njit(inline="always")
def _levels(q: float, pt: _JitParams) -> tuple[float, float, float]:
    c, al = pt.C, pt.alpha
    return (q / c[0]) ** (1.0 / al[0]), (q / c[1]) ** (1.0 / al[1]), (q / c[2]) ** (1.0 / al[2])


@numba.njit(inline="always")
def _q_bounds(pt: _JitParams, u_min: float, u_max: float, h_limit: float) -> tuple[float, float]:
    q_lo = pt.kq * max(u_min - pt.u0, 0.0)
    q_hi = pt.kq * max(u_max - pt.u0, 0.0)
    c, al = pt.C, pt.alpha
    for i in range(3):
        q_hi = min(q_hi, c[i] * h_limit ** al[i] * (1.0 - 1e-4))
    return q_lo, max(q_hi, q_lo)


@numba.njit(inline="always")
def _nearest_inflow(
    pt: _JitParams,
    q_lo: float,
    q_hi: float,
    r1: float,
    r2: float,
    r3: float,
    d1: float,
    d2: float,
    d3: float,
) -> float:
    """The inflow in ``[q_lo, q_hi]`` whose equilibrium is the least-squares nearest to ``r - d``:
    golden section in ``log q``.
    """
    a, b = math.log(max(q_lo, 1e-12)), math.log(max(q_hi, 1e-12))
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    for _ in range(60):
        m1, m2 = b - g * (b - a), a + g * (b - a)
        l1 = _levels(math.exp(m1), pt)
        l2 = _levels(math.exp(m2), pt)
        e1 = (l1[0] - r1 + d1) ** 2 + (l1[1] - r2 + d2) ** 2 + (l1[2] - r3 + d3) ** 2
        e2 = (l2[0] - r1 + d1) ** 2 + (l2[1] - r2 + d2) ** 2 + (l2[2] - r3 + d3) ** 2
        if e1 <= e2:
            b = m2
        else:
            a = m1
    return math.exp(0.5 * (a + b))


@numba.njit(inline="always")
def _target(
    pp: NDArray[np.float64],
    t1: float,
    t2: float,
    t3: float,
    tank: int,
    r1: float,
    r2: float,
    r3: float,
    d1: float,
    d2: float,
    d3: float,
    u_min: float,
    u_max: float,
    h_limit: float,
) -> tuple[float, float, float, float, float]:
    """Steady-state target ``(x1, x2, x3, u, q)`` of the estimated model at the named level(s).

    The model has the parameters scaled by ``theta`` and sees output disturbances ``d``:
    its measured level ``i`` at steady state is ``x_i + d_i``. ``tank`` 1..3 names one
    level: ``x_tank + d_tank = r_tank``; ``tank`` 0 names all three: the least-squares
    nearest equilibrium to ``r - d`` over the inflow (golden section in ``log q``). The
    inflow is kept in the reachable range (inputs in ``[u_min, u_max]``, levels below
    ``h_limit``), so an unreachable level gives the nearest reachable target.
    """
    pt = scaled(unpack(pp), t1, t2, t3)
    q_lo, q_hi = _q_bounds(pt, u_min, u_max, h_limit)
    c, al = pt.C, pt.alpha
    if tank == 1:
        q = c[0] * max(r1 - d1, 1e-9) ** al[0]
    elif tank == 2:
        q = c[1] * max(r2 - d2, 1e-9) ** al[1]
    elif tank == 3:
        q = c[2] * max(r3 - d3, 1e-9) ** al[2]
    else:
        q = _nearest_inflow(pt, q_lo, q_hi, r1, r2, r3, d1, d2, d3)
    q = min(max(q, q_lo), q_hi)
    x1, x2, x3 = _levels(q, pt)
    return x1, x2, x3, pt.u0 + q / pt.kq, q


@numba.njit(cache=JIT_CACHE)
def target(
    pp: NDArray[np.float64],
    t1: float,
    t2: float,
    t3: float,
    tank: int,
    r1: float,
    r2: float,
    r3: float,
    d1: float,
    d2: float,
    d3: float,
    u_min: float,
    u_max: float,
    h_limit: float,
) -> tuple[float, float, float, float, float]:
    """The target alone (see :func:`ekf_cycle`): ``(x1, x2, x3, u, q)``."""
    return _target(pp, t1, t2, t3, tank, r1, r2, r3, d1, d2, d3, u_min, u_max, h_limit)


#: layout of the cycle's settings vector ``cfg``: the set point (named tank, levels), the
#: control range and level limit, the inner controller's design point and the re-design band
CFG_TANK, CFG_R, CFG_UMIN, CFG_UMAX, CFG_HLIM, CFG_D, CFG_UD, CFG_BAND_U, CFG_BAND_H = (
    0,
    1,
    4,
    5,
    6,
    7,
    10,
    11,
    12,
)
N_CFG = 13
#: layout of the cycle's output vector: the shifted levels for the inner controller, the
#: target levels, its input and inflow, then the corrected state's levels and disturbances
#: (the estimate the loop logs, so that one conversion of the vector gives all of it)
OUT_HF, OUT_S, OUT_US, OUT_QS, OUT_X = 0, 3, 6, 7, 8
N_OUT = 14


@numba.njit(inline="always")
def _shift(
    pp: NDArray[np.float64],
    t1: float,
    t2: float,
    t3: float,
    d1: float,
    d2: float,
    d3: float,
    x1: float,
    x2: float,
    x3: float,
    cfg: NDArray[np.float64],
    out: NDArray[np.float64],
) -> bool:
    """Target, shifted levels and the band test of one cycle (see :func:`ekf_cycle`)."""
    s1, s2, s3, us, qs = _target(
        pp,
        t1,
        t2,
        t3,
        int(cfg[CFG_TANK]),
        cfg[CFG_R],
        cfg[CFG_R + 1],
        cfg[CFG_R + 2],
        d1,
        d2,
        d3,
        cfg[CFG_UMIN],
        cfg[CFG_UMAX],
        cfg[CFG_HLIM],
    )
    e1, e2, e3 = cfg[CFG_D], cfg[CFG_D + 1], cfg[CFG_D + 2]
    out[OUT_HF], out[OUT_HF + 1], out[OUT_HF + 2] = x1 - s1 + e1, x2 - s2 + e2, x3 - s3 + e3
    out[OUT_S], out[OUT_S + 1], out[OUT_S + 2] = s1, s2, s3
    out[OUT_US], out[OUT_QS] = us, qs
    dh = max(abs(s1 - e1), abs(s2 - e2), abs(s3 - e3))
    return abs(us - cfg[CFG_UD]) > cfg[CFG_BAND_U] or dh > cfg[CFG_BAND_H]


@numba.njit(cache=JIT_CACHE)
def ekf_cycle(
    buf: NDArray[np.float64],
    pp: NDArray[np.float64],
    cfg: NDArray[np.float64],
    h: NDArray[np.float64],
    out: NDArray[np.float64],
) -> bool:
    """One cycle's correction with the measured levels ``h``, target and shift, in one call.

    Writes into ``out`` the estimated levels shifted from the target to the design point
    ``cfg[CFG_D:]``, the target of the model scaled by the corrected ``theta`` at the set
    point of ``cfg``, its input and inflow, and the corrected levels and ``theta``; returns
    whether the target has left the re-design band around the design point.
    """
    ekf_correct(buf, h[0], h[1], h[2])
    moved = _shift(pp, buf[3], buf[4], buf[5], 0.0, 0.0, 0.0, buf[0], buf[1], buf[2], cfg, out)
    out[OUT_X : OUT_X + 6] = buf[:6]
    return moved


@numba.njit(cache=JIT_CACHE)
def lowpass_cycle(
    buf: NDArray[np.float64],
    pp: NDArray[np.float64],
    cfg: NDArray[np.float64],
    h: NDArray[np.float64],
    out: NDArray[np.float64],
) -> bool:
    """The ``lowpass`` kind's :func:`ekf_cycle`: the model's levels, the target at ``r - d``."""
    lowpass_correct(buf, h[0], h[1], h[2])
    moved = _shift(pp, 0.0, 0.0, 0.0, buf[3], buf[4], buf[5], buf[0], buf[1], buf[2], cfg, out)
    out[OUT_X : OUT_X + 6] = buf[:6]
    return moved
