"""The plant's physics expressions, written once over a small set of math operations.

numpy (the vectorised helpers of :mod:`daemon.model`), numba (the compiled right-hand side
and RK4 step of :mod:`daemon.model._jit`) and CasADi (the symbolic twin for NMPC and exact
derivatives, in :mod:`daemon.model`) evaluate these same functions, each with its own
:class:`_Ops`. The parameters are anything with the attributes of :class:`Params`:
:class:`daemon.model.PlantParams` in Python, a named tuple in compiled code.

A module of its own below both the model and its kernels, so that neither imports the
other's dependencies in a circle: the kernels compile these functions, the model calls
the kernels. The equations are in :mod:`daemon.model`'s docstring.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, NamedTuple, Protocol

__all__ = ["Params"]


class Params(Hashable, Protocol):
    """The plant parameters the expressions read (see :class:`daemon.model.PlantParams`);
    hashable, so that packed forms can be cached."""

    @property
    def hmax(self) -> float: ...
    @property
    def a(self) -> float: ...
    @property
    def b(self) -> float: ...
    @property
    def c(self) -> float: ...
    @property
    def w(self) -> float: ...
    @property
    def R(self) -> float: ...
    @property
    def alpha(self) -> tuple[float, float, float]: ...
    @property
    def C(self) -> tuple[float, float, float]: ...
    @property
    def kq(self) -> float: ...
    @property
    def u0(self) -> float: ...
    @property
    def beta3_floor_level(self) -> float: ...


class _Ops(NamedTuple):
    sqrt: Callable[[Any], Any]
    fmax: Callable[[Any, Any], Any]


def _inflow(u: Any, p: Params, ops: _Ops) -> Any:
    return p.kq * ops.fmax(u - p.u0, 0.0)


def _outflow(h: Any, i: int, p: Params, ops: _Ops) -> Any:
    x = ops.fmax(h, 0.0)
    # Torricelli's alpha = 0.5 (the default) as a square root: the same function, and in
    # compiled code several times cheaper than a general power (the ADP step and the
    # stability certificate spend most of their time here)
    return p.C[i] * (ops.sqrt(x) if p.alpha[i] == 0.5 else x ** p.alpha[i])


def _section(h: Any, i: int, p: Params, ops: _Ops) -> Any:
    if i == 0:
        return p.a * p.w  # the top tank has a constant section (h unused)
    if i == 1:
        return p.c * p.w + (h / p.hmax) * p.b * p.w
    hf = ops.fmax(h, p.beta3_floor_level)
    return p.w * ops.sqrt(p.R**2 - (p.R - hf) ** 2)


def _sections(h1: Any, h2: Any, h3: Any, p: Params, ops: _Ops) -> tuple[Any, Any, Any]:
    return _section(h1, 0, p, ops), _section(h2, 1, p, ops), _section(h3, 2, p, ops)


def _balance(q_in: Any, q_out: Any, section: Any) -> Any:
    # a tank's level rate: the net inflow over its section (each tank drains into the next)
    return (q_in - q_out) / section


def _derivatives(h1: Any, h2: Any, h3: Any, u: Any, p: Params, ops: _Ops) -> tuple[Any, Any, Any]:
    q = _inflow(u, p, ops)
    o1, o2, o3 = _outflow(h1, 0, p, ops), _outflow(h2, 1, p, ops), _outflow(h3, 2, p, ops)
    b1, b2, b3 = _sections(h1, h2, h3, p, ops)
    return _balance(q, o1, b1), _balance(o1, o2, b2), _balance(o2, o3, b3)
