"""Compiled (numba) evaluation of the plant model: the backend of :func:`daemon.model.rhs` and
``step``.

The physics is not written again here: the expression functions of :mod:`daemon.model._expr`
(``_inflow``, ``_outflow``, ``_section``, ``_balance``, ``_derivatives``) are compiled as they are,
with scalar math operations in place of numpy's and the parameters packed into a named tuple
with the same attribute names as :class:`~daemon.model.PlantParams`. What this module adds
is the scalar form of the saturation (a full tank cannot rise, an empty one cannot fall)
and of the RK4 step with clipping, which are therefore written exactly once.

Why compiled: a numpy evaluation of the right-hand side on one state is mostly interpreter
and array overhead, paid at every RK4 stage of every prediction; the ADP controller's
online step and the stability certificate's grid make millions of predictions, which only
compiled code makes affordable (``bench/adp_step.py`` and ``bench/certify.py`` measure them).

Kernels are compiled on first use and cached on disk in a directory named by a hash of
the package's sources (:mod:`daemon._jitcache`): numba alone keys its cache on this file,
so an edit of the expressions in _plant_expr.py would otherwise run a stale kernel.
"""

from __future__ import annotations

import functools
import math
import types
import typing
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE
from daemon.model import _expr as _m
from daemon.model._layout import Layout

__all__ = [
    "PP",
    "N_PACKED",
    "pack",
    "params_tuple",
    "rates_batch",
    "step_batch",
    "step_point",
    "rates_point",
]


class _JitParams(NamedTuple):
    """The plant parameters with the attribute names that the model's expression functions read."""

    hmax: float
    a: float
    b: float
    c: float
    w: float
    R: float
    alpha: tuple[float, float, float]
    C: tuple[float, float, float]
    kq: float
    u0: float
    beta3_floor_level: float


@numba.njit(inline="always")
def _sqrt(x: float) -> float:
    return math.sqrt(x)


@numba.njit(inline="always")
def _fmax(x: float, y: float) -> float:
    return x if x > y else y


_OPS = _m._Ops(_sqrt, _fmax)

# compile the model's own expression functions, resolving their calls to each other to
# the compiled versions
_compiled: dict[str, Any] = {}
for _name in ("_inflow", "_outflow", "_section", "_sections", "_balance", "_derivatives"):
    _fn = getattr(_m, _name)
    _compiled[_name] = numba.njit(inline="always")(
        types.FunctionType(_fn.__code__, _compiled, _name)
    )
_derivatives = _compiled["_derivatives"]
_inflow, _outflow, _section, _balance = (
    _compiled[n] for n in ("_inflow", "_outflow", "_section", "_balance")
)


def _field_size(hint: Any) -> int:
    """Entries of one parameter: 1 for a number, the length of a tuple of numbers."""
    return len(typing.get_args(hint)) if typing.get_origin(hint) is tuple else 1


#: layout of a packed parameter vector (:func:`pack`): the fields of :class:`_JitParams`, in
#: their order, with their sizes; the one declaration that the offsets below come from
PP = Layout(*((n, _field_size(t)) for n, t in typing.get_type_hints(_JitParams).items()))
#: number of floats in a packed parameter vector
N_PACKED = PP.size
PP_HMAX, PP_A, PP_B, PP_C, PP_W, PP_R = (PP[n] for n in ("hmax", "a", "b", "c", "w", "R"))
PP_ALPHA, PP_CS, PP_KQ, PP_U0 = (PP[n] for n in ("alpha", "C", "kq", "u0"))
PP_BETA3_FLOOR = PP["beta3_floor_level"]


@functools.lru_cache(maxsize=64)
def _pack_cached(p: _m.Params) -> NDArray[np.float64]:
    out = PP.pack({name: getattr(p, name) for name in PP.names})
    out.setflags(write=False)
    return out


def pack(p: _m.Params) -> NDArray[np.float64]:
    """The parameters as a read-only float vector, the form the compiled kernels take."""
    return _pack_cached(p)


def params_tuple(pp: NDArray[np.float64]) -> _JitParams:
    """The parameter tuple of :func:`pack`'s vector, built in Python by field name.

    The block kernels of the certificate take it as a compile-time constant.
    """
    values: dict[str, Any] = {
        n: tuple(float(x) for x in v) if len(v) > 1 else float(v[0])
        for n, v in PP.unpack(pp).items()
    }
    return _JitParams(**values)


@numba.njit(inline="always")
def unpack(pp: NDArray[np.float64]) -> _JitParams:
    """Rebuild the parameter tuple inside compiled code from :func:`pack`'s vector."""
    return _JitParams(
        pp[PP_HMAX],
        pp[PP_A],
        pp[PP_B],
        pp[PP_C],
        pp[PP_W],
        pp[PP_R],
        (pp[PP_ALPHA], pp[PP_ALPHA + 1], pp[PP_ALPHA + 2]),
        (pp[PP_CS], pp[PP_CS + 1], pp[PP_CS + 2]),
        pp[PP_KQ],
        pp[PP_U0],
        pp[PP_BETA3_FLOOR],
    )


@numba.njit(inline="always")
def _saturate(h: float, d: float, hmax: float) -> float:
    if (h >= hmax and d > 0.0) or (h <= 0.0 and d < 0.0):
        return 0.0
    return d


@numba.njit(cache=JIT_CACHE)
def rates_point(
    h1: float, h2: float, h3: float, u: float, pt: _JitParams
) -> tuple[float, float, float]:
    """Saturated level rates at one state (the semantics of :func:`daemon.model.rhs`)."""
    d1, d2, d3 = _derivatives(h1, h2, h3, u, pt, _OPS)
    return _saturate(h1, d1, pt.hmax), _saturate(h2, d2, pt.hmax), _saturate(h3, d3, pt.hmax)


@numba.njit(inline="always")
def _clip(x: float, hmax: float) -> float:
    if x < 0.0:
        return 0.0
    if x > hmax:
        return hmax
    return x


@numba.njit(cache=JIT_CACHE)
def step_point(
    h1: float, h2: float, h3: float, u: float, dt: float, substeps: int, pt: _JitParams
) -> tuple[float, float, float]:
    """RK4 over ``dt`` with ``substeps`` sub-steps and clipping to [0, hmax] after each (see
    ``model.step``).
    """
    hs = dt / substeps
    half = 0.5 * hs
    sixth = hs / 6.0
    x1, x2, x3 = h1, h2, h3
    for _ in range(substeps):
        a1, a2, a3 = rates_point(x1, x2, x3, u, pt)
        b1, b2, b3 = rates_point(x1 + half * a1, x2 + half * a2, x3 + half * a3, u, pt)
        c1, c2, c3 = rates_point(x1 + half * b1, x2 + half * b2, x3 + half * b3, u, pt)
        d1, d2, d3 = rates_point(x1 + hs * c1, x2 + hs * c2, x3 + hs * c3, u, pt)
        x1 = _clip(x1 + sixth * (a1 + 2.0 * b1 + 2.0 * c1 + d1), pt.hmax)
        x2 = _clip(x2 + sixth * (a2 + 2.0 * b2 + 2.0 * c2 + d2), pt.hmax)
        x3 = _clip(x3 + sixth * (a3 + 2.0 * b3 + 2.0 * c3 + d3), pt.hmax)
    return x1, x2, x3


@numba.njit(cache=JIT_CACHE)
def _rates_batch(
    h: NDArray[np.float64], u: NDArray[np.float64], pp: NDArray[np.float64]
) -> NDArray[np.float64]:
    pt = unpack(pp)
    out = np.empty_like(h)
    for k in range(h.shape[0]):
        out[k, 0], out[k, 1], out[k, 2] = rates_point(h[k, 0], h[k, 1], h[k, 2], u[k], pt)
    return out


@numba.njit(cache=JIT_CACHE)
def _step_batch(
    h: NDArray[np.float64],
    u: NDArray[np.float64],
    dt: float,
    substeps: int,
    pp: NDArray[np.float64],
) -> NDArray[np.float64]:
    pt = unpack(pp)
    out = np.empty_like(h)
    for k in range(h.shape[0]):
        out[k, 0], out[k, 1], out[k, 2] = step_point(
            h[k, 0], h[k, 1], h[k, 2], u[k], dt, substeps, pt
        )
    return out


def rates_batch(
    h: NDArray[np.float64], u: NDArray[np.float64], p: _m.Params
) -> NDArray[np.float64]:
    """Saturated rates for ``h`` of shape (K, 3) and ``u`` of shape (K,) (C-contiguous float64)."""
    return _rates_batch(h, u, pack(p))


def step_batch(
    h: NDArray[np.float64], u: NDArray[np.float64], dt: float, p: _m.Params, substeps: int
) -> NDArray[np.float64]:
    """RK4 steps for ``h`` of shape (K, 3) and ``u`` of shape (K,) (C-contiguous float64)."""
    return _step_batch(h, u, float(dt), int(substeps), pack(p))
