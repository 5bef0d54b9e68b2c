"""The three-tank plant: parameters, physics, equilibria and linearisation.

This module, with the expressions it shares with the compiled kernels
(:mod:`daemon.model._expr`), is the single source of truth for the plant physics in
Python; their compiled form is :mod:`daemon.model._jit`. The FMU in ``plant_fmu/`` is a
second implementation of the same equations in C, kept in agreement by the tests. Levels
are in metres (top tank first), the pump input in volts.

    dH1/dt = ( q          - C1*H1^a1 ) / beta1(H1)
    dH2/dt = ( C1*H1^a1   - C2*H2^a2 ) / beta2(H2)
    dH3/dt = ( C2*H2^a2   - C3*H3^a3 ) / beta3(H3)

with q = kq * max(u - u0, 0). The circular section ``beta3`` vanishes at an empty tank;
it is evaluated at ``max(H3, beta3_floor_level)`` so the model stays finite there
(default floor 1 mm, where the section is about a tenth of the top tank's). A tank at
``hmax`` overflows: its level saturates and the excess inflow is lost. Levels never go
below zero.

Beside it: the checks of the parameters (:mod:`daemon.model.params_check`), the seeded
measurement noise (:mod:`daemon.model.noise`) and the scenarios S1-S3
(:mod:`daemon.model.scenarios`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from daemon.config import SetpointError
from daemon.model._expr import _derivatives, _inflow, _Ops, _outflow, _sections
from daemon.model.params_check import SCALARS, check_relations, check_signs, number, triple

FloatArray = NDArray[np.float64]

__all__ = [
    "PlantParams",
    "Equilibrium",
    "Linearization",
    "inflow",
    "outflows",
    "sections",
    "rhs",
    "step",
    "volumes",
    "equilibrium",
    "equilibrium_from_levels",
    "setpoint_from_spec",
    "reachable_range",
    "linearize",
    "discretize",
    "casadi_rhs",
    "clamp_command",
]


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the three-tank plant, with the defaults of docs/plant.md.

    Attributes:
        hmax: height of every tank (m); a level at ``hmax`` overflows. Default 0.35.
        a: width of the top tank's constant section (m). Default 0.25.
        b: widening of the middle (trapezoid) tank over its height (m). Default 0.345.
        c: bottom width of the middle tank (m). Default 0.10.
        w: depth of all tanks (m). Default 0.035.
        R: radius of the bottom tank's circular profile (m). Default 0.364.
        alpha: outflow exponents, one per tank, each in (0, 1]. Default 0.5.
        C: outflow coefficients C1..C3 (m^(3-alpha)... per s, m^2.5/s for alpha=0.5).
        kq: pump gain (m^3/(s V)). Default 9.78e-5.
        u0: pump dead zone (V). Default 0.3867.
        u_min, u_max: the control range (V). Default 0.54 .. 1.0.
        beta3_floor_level: level (m) below which the bottom tank's section is held
            constant, so that it never reaches zero. Default 1e-3.
    """

    hmax: float = 0.35
    a: float = 0.25
    b: float = 0.345
    c: float = 0.10
    w: float = 0.035
    R: float = 0.364
    alpha: tuple[float, float, float] = (0.5, 0.5, 0.5)
    C: tuple[float, float, float] = (1.1081e-4, 8.4315e-5, 8.2107e-5)
    kq: float = 9.78e-5
    u0: float = 0.3867
    u_min: float = 0.54
    u_max: float = 1.0
    beta3_floor_level: float = 1e-3

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", triple(self.alpha, "alpha"))
        object.__setattr__(self, "C", triple(self.C, "C"))
        for name in SCALARS:
            object.__setattr__(self, name, number(getattr(self, name), name))
        check_signs(self)
        check_relations(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> PlantParams:
        """Build parameters from a mapping (a TOML table); unknown keys are rejected by name."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown plant parameter(s) {unknown}; allowed: {sorted(names)}")
        return cls(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for logs, design metadata and hashing)."""
        out = dataclasses.asdict(self)
        out["alpha"] = list(self.alpha)
        out["C"] = list(self.C)
        return out


# --------------------------------------------------------------------------------------
# Physics: the expressions of daemon.model._expr, evaluated with numpy's operations

_NP = _Ops(np.sqrt, np.maximum)


def inflow(u: ArrayLike, p: PlantParams) -> FloatArray:
    """Pump inflow q (m^3/s) for input ``u`` (V): ``kq * max(u - u0, 0)``."""
    return _inflow(np.asarray(u, dtype=float), p, _NP)


def outflows(h: ArrayLike, p: PlantParams) -> FloatArray:
    """Valve outflows ``C_i * H_i^alpha_i`` (m^3/s), shape ``(..., 3)``."""
    h = np.asarray(h, dtype=float)
    return np.stack([_outflow(h[..., i], i, p, _NP) for i in range(3)], axis=-1)


def sections(h: ArrayLike, p: PlantParams) -> FloatArray:
    """Cross sections ``beta_i(H_i)`` (m^2), shape ``(..., 3)``."""
    h = np.asarray(h, dtype=float)
    b1, b2, b3 = _sections(h[..., 0], h[..., 1], h[..., 2], p, _NP)
    return np.stack(np.broadcast_arrays(b1, b2, b3), axis=-1)


def _batch(h: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, tuple[int, ...]]:
    """Broadcast ``h`` (..., 3) against ``u`` (...) and flatten to (K, 3), (K,) for the kernels."""
    h = np.asarray(h, dtype=float)
    u = np.asarray(u, dtype=float)
    if h.shape == (3,) and u.ndim == 0:  # one state, the simulation loop's case: skip broadcasting
        return np.ascontiguousarray(h).reshape(1, 3), u.reshape(1), ()
    if h.ndim == 0 or h.shape[-1] != 3:
        raise ValueError(f"levels need a last axis of 3 (one per tank), got shape {h.shape}")
    shape = np.broadcast_shapes(h.shape[:-1], u.shape)
    hb = np.ascontiguousarray(np.broadcast_to(h, (*shape, 3)).reshape(-1, 3))
    ub = np.ascontiguousarray(np.broadcast_to(u, shape).reshape(-1))
    return hb, ub, shape


def rhs(h: ArrayLike, u: ArrayLike, p: PlantParams) -> FloatArray:
    """Level rates dH/dt (m/s) at levels ``h`` (shape ``(..., 3)``) and input ``u`` (shape
    ``(...)``).

    Vectorised over any leading shape (broadcast). Saturation is applied to the rates: a
    tank at ``hmax`` cannot rise (the excess is lost) and an empty tank cannot fall.
    Evaluated by the compiled kernel of :mod:`daemon.model._jit` (the same expressions).
    """
    from daemon.model import _jit as _model_jit

    hb, ub, shape = _batch(h, u)
    return _model_jit.rates_batch(hb, ub, p).reshape((*shape, 3))


def step(h: ArrayLike, u: ArrayLike, dt: float, p: PlantParams, substeps: int = 10) -> FloatArray:
    """Advance levels ``h`` by ``dt`` seconds with ``u`` held (zero-order hold).

    Fixed-step classical RK4 with ``substeps`` sub-steps; after every sub-step the levels
    are clipped to ``[0, hmax]`` (overflow loses the excess, a tank cannot go negative).
    The FMU's Co-Simulation step uses exactly this scheme. Vectorised like :func:`rhs`;
    evaluated by the compiled kernel of :mod:`daemon.model._jit`.
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    from daemon.model import _jit as _model_jit

    hb, ub, shape = _batch(h, u)
    return _model_jit.step_batch(hb, ub, dt, p, substeps).reshape((*shape, 3))


def volumes(h: ArrayLike, p: PlantParams) -> FloatArray:
    """Stored water volume of each tank (m^3) at levels ``h``: the integral of ``beta_i``."""
    hh: FloatArray = np.clip(np.asarray(h, dtype=float), 0.0, p.hmax)
    v1 = p.a * p.w * hh[..., 0]
    v2 = p.w * (p.c * hh[..., 1] + p.b * hh[..., 1] ** 2 / (2 * p.hmax))
    hf = p.beta3_floor_level

    def circ(x: FloatArray) -> FloatArray:
        # integral_0^x sqrt(R^2 - (R - s)^2) ds, with t = R - s
        t = p.R - x

        def prim(t_: FloatArray | float) -> FloatArray:
            return 0.5 * (
                t_ * np.sqrt(np.maximum(p.R**2 - t_**2, 0.0)) + p.R**2 * np.arcsin(t_ / p.R)
            )

        return prim(p.R) - prim(t)

    h3 = hh[..., 2]
    b3f = math.sqrt(p.R**2 - (p.R - hf) ** 2)
    v3 = p.w * np.where(
        h3 <= hf, b3f * h3, b3f * hf + circ(np.maximum(h3, hf)) - circ(np.asarray(hf))
    )
    return np.stack(np.broadcast_arrays(v1, v2, v3), axis=-1)


# --------------------------------------------------------------------------------------
# Equilibria and set points


@dataclass(frozen=True)
class Equilibrium:
    """A reachable set point: the three levels (m), the input (V) and inflow (m^3/s) that hold them.

    ``tank`` is the level the set point names (1..3, as in ``H3=0.20``), or 0 when it
    names all three (a full equilibrium): an offset-free controller holds the named level
    exactly, or the nearest equilibrium to all three in the least-squares sense.
    """

    h: tuple[float, float, float]
    u: float
    q: float
    tank: int = 0

    @property
    def h_arr(self) -> FloatArray:
        return np.asarray(self.h, dtype=float)

    def describe(self) -> str:
        return "H1={:.4f} H2={:.4f} H3={:.4f} m at u={:.4f} V".format(*self.h, self.u)


def _levels_for_inflow(q: float, p: PlantParams) -> tuple[float, float, float]:
    return tuple(float((q / p.C[i]) ** (1.0 / p.alpha[i])) for i in range(3))  # type: ignore[return-value]  # three tanks; mypy sees tuple[float, ...]


def _equilibrium_for_inflow(q: float, p: PlantParams, tank: int = 0) -> Equilibrium:
    return Equilibrium(h=_levels_for_inflow(q, p), u=float(p.u0 + q / p.kq), q=float(q), tank=tank)


#: relative inflow margin kept below the level limit (about 2e-4 of the limiting level)
_Q_MARGIN = 1e-4
#: relative tolerance of the reachability test on the inflow
_Q_ROUND = 1e-9


def _q_range(p: PlantParams, h_limit: float | None) -> tuple[float, float]:
    limit = p.hmax if h_limit is None else h_limit
    q_lo = float(inflow(p.u_min, p))
    q_hi_pump = float(inflow(p.u_max, p))
    # strictly below the limit, by a margin that survives the 4-decimal display of
    # Equilibrium.describe(): a "nearest reachable" level typed back in must be accepted
    q_hi_level = min(p.C[i] * limit ** p.alpha[i] for i in range(3)) * (1 - _Q_MARGIN)
    return q_lo, min(q_hi_pump, q_hi_level)


def reachable_range(
    p: PlantParams, h_limit: float | None = None
) -> tuple[Equilibrium, Equilibrium]:
    """The lowest and highest reachable equilibria (input in range, every level below
    ``h_limit``).
    """
    q_lo, q_hi = _q_range(p, h_limit)
    if q_lo > q_hi:
        raise SetpointError(
            f"no reachable set point: the lowest input u_min={p.u_min} V already fills a tank to "
            "the "
            f"level limit; lower u_min or raise the limit"
        )
    return _equilibrium_for_inflow(q_lo, p), _equilibrium_for_inflow(q_hi, p)


def _check_reachable(
    eq: Equilibrium, p: PlantParams, h_limit: float | None, what: str
) -> Equilibrium:
    lo, hi = reachable_range(p, h_limit)
    # a relative tolerance absorbs the rounding of the level <-> inflow round trip, so the
    # ends of the reachable range are themselves reachable
    if lo.q * (1 - _Q_ROUND) <= eq.q <= hi.q * (1 + _Q_ROUND):
        return eq
    if eq.q < lo.q:
        nearest, reason = lo, f"needs u={eq.u:.4f} V, below u_min={p.u_min} V"
    elif eq.u > p.u_max:
        nearest, reason = hi, f"needs u={eq.u:.4f} V, above u_max={p.u_max} V"
    else:
        nearest = hi
        reason = f"puts a level at or above the limit {p.hmax if h_limit is None else h_limit} m"
    raise SetpointError(
        f"set point {what} is not reachable: it {reason}. Nearest reachable set point: "
        f"{nearest.describe()}"
    )


def equilibrium(
    p: PlantParams, tank: int, level: float, h_limit: float | None = None
) -> Equilibrium:
    """The equilibrium with tank ``tank`` (1, 2 or 3) at ``level`` metres.

    With one pump, choosing one level fixes the inflow and so the other two levels.
    Raises :class:`SetpointError` (naming the nearest reachable set point) when the input
    would leave ``[u_min, u_max]`` or a level would reach ``h_limit`` (default ``hmax``).
    """
    if tank not in (1, 2, 3):
        raise SetpointError(f"set point tank must be 1, 2 or 3, got {tank!r}")
    if not (isinstance(level, (int, float)) and math.isfinite(level) and level > 0):
        raise SetpointError(
            f"set point level of tank {tank} must be a positive number of metres, got {level!r}"
        )
    i = tank - 1
    q = p.C[i] * float(level) ** p.alpha[i]
    return _check_reachable(_equilibrium_for_inflow(q, p, tank), p, h_limit, f"H{tank}={level}")


def equilibrium_from_levels(
    p: PlantParams, h: ArrayLike, tol: float = 1e-3, h_limit: float | None = None
) -> Equilibrium:
    """Accept a full level triple only if it is an equilibrium within ``tol`` metres.

    Otherwise raises :class:`SetpointError` naming the nearest equilibrium (least squares
    over the inflow) that is reachable.
    """
    from scipy.optimize import minimize_scalar

    target = np.asarray(h, dtype=float).reshape(-1)
    if target.shape != (3,) or not np.all(np.isfinite(target)) or np.any(target <= 0):
        raise SetpointError(f"a full set point needs three positive levels in metres, got {h!r}")
    lo, hi = reachable_range(p, h_limit)

    def err(q: float) -> float:
        return float(np.sum((np.asarray(_levels_for_inflow(q, p)) - target) ** 2))

    # widen the search beyond the reachable range so that "not an equilibrium" and
    # "out of range" are told apart
    q_fit = minimize_scalar(
        err, bounds=(1e-12, 4 * hi.q), method="bounded", options={"xatol": 1e-14}
    ).x
    fit = _equilibrium_for_inflow(float(q_fit), p)
    what = "H=({:.4f}, {:.4f}, {:.4f})".format(*target)
    if np.max(np.abs(np.asarray(fit.h) - target)) > tol:
        q_near = min(max(float(q_fit), lo.q), hi.q)
        nearest = _equilibrium_for_inflow(q_near, p)
        raise SetpointError(
            f"set point {what} is not an equilibrium of the plant (off by more than {tol} m); with "
            "one pump "
            f"only equilibria are reachable. Nearest reachable set point: {nearest.describe()}"
        )
    return _check_reachable(fit, p, h_limit, what)


def setpoint_from_spec(
    spec: str, p: PlantParams, h_limit: float | None = None, tol: float = 1e-3
) -> Equilibrium:
    """Parse a set point: ``"H3=0.20"`` (one tank's level) or ``"0.10,0.173,0.182"`` (a full
    equilibrium).
    """
    text = spec.strip()
    if "=" in text:
        key, _, val = text.partition("=")
        key = key.strip().upper()
        if key not in ("H1", "H2", "H3"):
            raise SetpointError(
                f"set point {spec!r}: the tank must be H1, H2 or H3, e.g. 'H3=0.20'"
            )
        try:
            level = float(val)
        except ValueError:
            raise SetpointError(
                f"set point {spec!r}: {val.strip()!r} is not a number of metres"
            ) from None
        return equilibrium(p, int(key[1]), level, h_limit)
    parts = [s for s in text.replace(";", ",").split(",") if s.strip()]
    try:
        values = [float(s) for s in parts]
    except ValueError:
        raise SetpointError(
            f"set point {spec!r} is neither 'H<i>=<level>' nor three comma-separated levels in "
            "metres"
        ) from None
    if len(values) != 3:
        raise SetpointError(
            f"set point {spec!r}: a full set point needs 3 levels, got {len(values)}"
        )
    return equilibrium_from_levels(p, values, tol=tol, h_limit=h_limit)


def clamp_command(u: float, p: PlantParams) -> float:
    """Clamp a control command to the pump's control range ``[u_min, u_max]`` (NaN maps to
    u_min).
    """
    if not math.isfinite(u):
        return p.u_min if math.isnan(u) else (p.u_max if u > 0 else p.u_min)
    return min(max(u, p.u_min), p.u_max)


# --------------------------------------------------------------------------------------
# Linearisation, discretisation and the CasADi twin


def casadi_rhs(p: PlantParams) -> Any:
    """The right-hand side as a CasADi ``Function('f', [h(3), u(1)], [dh(3)])`` (no saturation).

    The same expressions as :func:`rhs` (shared code), without the overflow and empty-tank
    saturation, which is not smooth; used by the NMPC and for exact derivatives.
    """
    import casadi as ca

    h = ca.SX.sym("h", 3)
    u = ca.SX.sym("u")
    d = _derivatives(h[0], h[1], h[2], u, p, _Ops(ca.sqrt, ca.fmax))
    return ca.Function("f", [h, u], [ca.vertcat(*d)], ["h", "u"], ["dh"])


@dataclass(frozen=True)
class Linearization:
    """Continuous linearisation ``dx/dt = A x + B du + f0`` around ``(h0, u0)``."""

    A: FloatArray
    B: FloatArray  # shape (3, 1)
    f0: FloatArray  # rates at the linearisation point (zero at an equilibrium)
    h0: FloatArray = field(repr=False)
    u0: float = 0.0


def linearize(p: PlantParams, h0: ArrayLike, u0: float) -> Linearization:
    """Exact Jacobians of the model at ``(h0, u0)`` by automatic differentiation (CasADi).

    Note the pump dead zone: ``u0`` must be above ``p.u0`` for ``B`` to be non-zero.
    """
    import casadi as ca

    f = casadi_rhs(p)
    h = ca.SX.sym("h", 3)
    u = ca.SX.sym("u")
    jac = ca.Function(
        "linearization", [h, u], [ca.jacobian(f(h, u), h), ca.jacobian(f(h, u), u), f(h, u)]
    )
    h0 = np.asarray(h0, dtype=float).reshape(3)
    A, B, f0 = (np.array(m, dtype=float) for m in jac(h0, float(u0)))
    return Linearization(A=A, B=B.reshape(3, 1), f0=f0.reshape(3), h0=h0, u0=float(u0))


def discretize(
    A: ArrayLike, B: ArrayLike, dt: float, f0: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Zero-order-hold discretisation over ``dt``: ``x+ = Ad x + Bd du + cd``.

    Exact for the linear system (matrix exponential of the augmented matrix).
    """
    from scipy.linalg import expm

    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    c = np.zeros((n, 1)) if f0 is None else np.asarray(f0, dtype=float).reshape(n, 1)
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n] = A
    M[:n, n : n + m] = B
    M[:n, n + m :] = c
    E = expm(M * dt)
    return E[:n, :n], E[:n, n : n + m], E[:n, n + m]
