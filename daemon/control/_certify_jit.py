"""Block kernel of the ADP step for the stability certificate: the results of ``_adp_jit.solve``, faster.

The certificate evaluates the ADP step on 10^9 states. :func:`daemon.control._adp_jit.solve`
does one state after the other, so its RK4 predictions (square roots and divisions, most
of the time) run one double at a time. :func:`solve_block` takes the states in blocks of
:data:`BLOCK` and keeps each block's predictions structure-of-arrays (one array per level,
one entry per state), so that every RK4 stage is a loop over the states of the block that
the compiler turns into SIMD instructions. Each prediction performs the same floating-point
operations in the same order as ``step_point`` (the model's own compiled expressions, no
reassociation); the first stage's rates of levels 2 and 3, which do not depend on the input,
are computed once per state for all candidates. The minimum over the affine parts runs with
the states innermost, with the expression and fast-math flags of ``_adp_jit._affine_min``.
The choice among candidates is ``solve``'s, made of the same compiled pieces (the unpacking,
the cost ``_cost``, the affine part ``_affine``, the winner's matrix ``_winner_matrix``), so
that only the loop order differs.
The output is bit-identical to ``solve`` (the test suite checks it on random states).

Covered: the nonlinear predictor without state constraint (ADP-1, ADP-2). The other cases
(``predictor = "linear"``, ADP-3) are served by ``solve`` itself (:func:`supports`).
"""

from __future__ import annotations

import functools
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE
from daemon._model_jit import _OPS, N_PACKED, _JitParams, _clip, _derivatives, _saturate
from daemon.control._adp_jit import (
    FX_AD, FX_DELTA, FX_P, FX_PP, FX_Q, FX_R, FX_UEQ, FX_UMAX, FX_UMIN, IX_CONSTRAINED, IX_LINEAR,
    IX_NAXIS, IX_SUBSTEPS, _affine, _cost, _predict, _quad, _region, _unpack_args,
    _winner_matrix,
)

__all__ = ["solve_block", "supports", "BLOCK"]

#: states per block: the SoA arrays of one block stay in the L1 cache
BLOCK = 256


def supports(iv: NDArray[np.int64]) -> bool:
    """Whether :func:`solve_block` serves the packed controller ``iv`` (nonlinear predictor, unconstrained)."""
    return int(iv[IX_LINEAR]) == 0 and int(iv[IX_CONSTRAINED]) == 0


@numba.njit(inline="always")
def _rates(h1: float, h2: float, h3: float, u: float, pt: _JitParams) -> tuple[float, float, float]:
    # the expressions of _model_jit.rates_point, inlined so that the lane loops vectorise
    d1, d2, d3 = _derivatives(h1, h2, h3, u, pt, _OPS)
    return _saturate(h1, d1, pt.hmax), _saturate(h2, d2, pt.hmax), _saturate(h3, d3, pt.hmax)


@numba.njit(inline="always")
def _stage(
    x1: NDArray[np.float64], x2: NDArray[np.float64], x3: NDArray[np.float64], c: float,
    p1: NDArray[np.float64], p2: NDArray[np.float64], p3: NDArray[np.float64], u: NDArray[np.float64], n: int,
    o1: NDArray[np.float64], o2: NDArray[np.float64], o3: NDArray[np.float64], pt: _JitParams,
) -> None:
    """One RK4 stage on the lanes: ``o = rates(x + c p, u)``."""
    for i in range(n):
        o1[i], o2[i], o3[i] = _rates(x1[i] + c * p1[i], x2[i] + c * p2[i], x3[i] + c * p3[i], u[i], pt)


@numba.njit(inline="always")
def _stage_u(
    x1: NDArray[np.float64], x2: NDArray[np.float64], x3: NDArray[np.float64], u: NDArray[np.float64], n: int,
    o1: NDArray[np.float64], pt: _JitParams,
) -> None:
    """The first level's rate only: the others do not depend on the input (the compiler drops them)."""
    for i in range(n):
        o1[i] = _rates(x1[i], x2[i], x3[i], u[i], pt)[0]


@numba.njit(inline="always")
def _predict_block(
    h: NDArray[np.float64], u: NDArray[np.float64], n: int, dt: float, substeps: int,
    y: NDArray[np.float64], k: NDArray[np.float64], pt: _JitParams,
) -> None:
    """``y[:, i] = step_point(h[:, i], u[i])`` for lanes ``i < n``; ``k`` is (14, BLOCK) scratch.

    ``k[12:14]`` hold the rates of levels 2 and 3 at ``h`` (:func:`_shared_rates`): they
    do not depend on the input, so the first stage of every candidate reuses them.
    """
    hs = dt / substeps
    half = 0.5 * hs
    sixth = hs / 6.0
    hmax = pt.hmax
    y1, y2, y3 = y[0], y[1], y[2]
    a1, a2, a3, b1, b2, b3, c1, c2, c3, d1, d2, d3 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8], k[9], k[10], k[11]
    y1[:n] = h[0, :n]
    y2[:n] = h[1, :n]
    y3[:n] = h[2, :n]
    for s in range(substeps):
        if s == 0:
            _stage_u(y1, y2, y3, u, n, a1, pt)
            A2, A3 = k[12], k[13]
        else:
            # a = rates(y) as rates(y + 0 * y): x + 0.0 * x == x for finite x, and the
            # rates of a non-finite state are non-finite either way
            _stage(y1, y2, y3, 0.0, y1, y2, y3, u, n, a1, a2, a3, pt)
            A2, A3 = a2, a3
        _stage(y1, y2, y3, half, a1, A2, A3, u, n, b1, b2, b3, pt)
        _stage(y1, y2, y3, half, b1, b2, b3, u, n, c1, c2, c3, pt)
        _stage(y1, y2, y3, hs, c1, c2, c3, u, n, d1, d2, d3, pt)
        for i in range(n):
            y1[i] = _clip(y1[i] + sixth * (a1[i] + 2.0 * b1[i] + 2.0 * c1[i] + d1[i]), hmax)
            y2[i] = _clip(y2[i] + sixth * (A2[i] + 2.0 * b2[i] + 2.0 * c2[i] + d2[i]), hmax)
            y3[i] = _clip(y3[i] + sixth * (A3[i] + 2.0 * b3[i] + 2.0 * c3[i] + d3[i]), hmax)


@numba.njit(inline="always")
def _shared_rates(h: NDArray[np.float64], u: NDArray[np.float64], n: int, k: NDArray[np.float64], pt: _JitParams) -> None:
    """``k[12:14]``: the rates of levels 2 and 3 at ``h`` (any input ``u``) for :func:`_predict_block`."""
    _stage(h[0], h[1], h[2], 0.0, h[0], h[1], h[2], u, n, k[0], k[12], k[13], pt)


@numba.njit(fastmath=True, cache=JIT_CACHE)
def _affine_min_lanes(
    pt: NDArray[np.float64], r: NDArray[np.float64], lo: int, hi: int, x: NDArray[np.float64], n: int,
    m: NDArray[np.float64],
) -> None:
    """``m[i] = _affine_min(pt, r, lo, hi, x[:, i])`` for lanes ``i < n``, the lanes innermost (SIMD)."""
    x0, x1, x2 = x[0], x[1], x[2]
    for i in range(n):
        m[i] = np.inf
    for t in range(lo, hi):
        for i in range(n):
            m[i] = min(m[i], _affine(pt, r, t, x0[i], x1[i], x2[i]))


@functools.lru_cache(maxsize=8)
def _kernel(pp: tuple[float, ...]) -> Any:
    """The block kernel compiled for the plant parameters ``pp`` (:func:`daemon._model_jit.pack`).

    The parameters are compile-time constants of the kernel (its one closure variable; the
    helpers it calls take them as an argument and are inlined): the model's choice between
    a square root and a general power (``alpha == 0.5``) is then decided by the compiler,
    and the vectorised loops do not compute the power they do not need. With only plain
    numbers in its closure, the kernel is cached on disk like the module-level ones.
    """
    PT = _JitParams(pp[0], pp[1], pp[2], pp[3], pp[4], pp[5], tuple(pp[6:9]), tuple(pp[9:12]), pp[12], pp[13], pp[14])

    @numba.njit(error_model="numpy", cache=JIT_CACHE)
    def _solve_block(
        H: NDArray[np.float64], fv: NDArray[np.float64], iv: NDArray[np.int64], tab: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        cand, offsets, fx, _, pt, r, reg_ptr, gidx = _unpack_args(fv, iv, tab)
        nc, nw = cand.shape[0], offsets.shape[0]
        n_axis = iv[IX_NAXIS]
        substeps = iv[IX_SUBSTEPS]
        Q = fx[FX_Q:FX_R]
        R = fx[FX_R]
        P = fx[FX_P:FX_AD]
        ueq = fx[FX_UEQ]
        umin = fx[FX_UMIN]
        umax = fx[FX_UMAX]
        hmax = fx[FX_PP]
        dt = fx[FX_DELTA]
        last_lo, last_hi = reg_ptr[reg_ptr.shape[0] - 2], reg_ptr[reg_ptr.shape[0] - 1]
        B = BLOCK
        h = np.empty((3, B))
        y = np.empty((3, B))
        kk = np.empty((14, B))
        uu = np.empty(B)
        xs = np.empty((3, B))
        mins = np.empty(B)
        L0 = np.empty(B)
        best_J = np.empty(B)
        best_j = np.empty(B, dtype=np.int64)
        bx = np.empty((3, B))
        ts = np.empty(B, dtype=np.int64)
        ok = np.empty(B, dtype=np.bool_)
        for a in range(0, H.shape[0], B):
            n = min(B, H.shape[0] - a)
            for i in range(n):
                h0, h1, h2 = H[a + i, 0], H[a + i, 1], H[a + i, 2]
                h[0, i], h[1, i], h[2, i] = h0, h1, h2
                L0[i] = _quad(Q, h0 - fx[0], h1 - fx[1], h2 - fx[2])
                best_J[i] = np.inf
                best_j[i] = -1
                bx[0, i] = bx[1, i] = bx[2, i] = 0.0
            uu[:n] = cand[0]
            _shared_rates(h, uu, n, kk, PT)
            # stage 1: every candidate for every state of the block
            for j in range(nc):
                v = cand[j]
                uu[:n] = v
                _predict_block(h, uu, n, dt, substeps, y, kk, PT)
                dv = v - ueq
                for i in range(n):
                    xs[0, i], xs[1, i], xs[2, i] = y[0, i] - fx[0], y[1, i] - fx[1], y[2, i] - fx[2]
                # unconstrained: every region entry holds every matrix, so region 0's columns
                _affine_min_lanes(pt, r, reg_ptr[0], reg_ptr[1], xs, n, mins)
                for i in range(n):
                    y0, y1, y2 = y[0, i], y[1, i], y[2, i]
                    if not (np.isfinite(y0) and np.isfinite(y1) and np.isfinite(y2)):
                        continue
                    x0, x1, x2 = xs[0, i], xs[1, i], xs[2, i]
                    J = _cost(L0[i], R, dv, P, x0, x1, x2, mins[i])
                    if J < best_J[i]:
                        best_J[i], best_j[i] = J, j
                        bx[0, i], bx[1, i], bx[2, i] = y0, y1, y2
            # the stage-1 winner, its matrix and cost (as in solve)
            for i in range(n):
                row = out[a + i]
                feasible = 1.0
                if best_j[i] < 0:  # every prediction non-finite: the first candidate, every matrix
                    feasible = 0.0
                    best_j[i] = 0
                    bx[0, i], bx[1, i], bx[2, i] = _predict(h[0, i], h[1, i], h[2, i], cand[0], fx, False, substeps)
                    lo, hi_t = last_lo, last_hi
                else:
                    g = _region(bx[0, i], bx[1, i], bx[2, i], hmax, n_axis)
                    lo, hi_t = reg_ptr[g], reg_ptr[g + 1]
                x0, x1, x2 = bx[0, i] - fx[0], bx[1, i] - fx[1], bx[2, i] - fx[2]
                vmin, t_star = _winner_matrix(pt, r, reg_ptr, lo, hi_t, x0, x1, x2)
                u = cand[best_j[i]]
                best_J[i] = _cost(L0[i], R, u - ueq, P, x0, x1, x2, vmin)
                ts[i] = t_star
                ok[i] = feasible == 1.0
                row[0] = u
                row[5] = best_j[i]
                row[6] = gidx[t_star]
                row[7] = 1.0
                row[8] = feasible
            # stage 2 (ADP-2): v* + w with the stage-1 matrix fixed
            for t in range(nw):
                for i in range(n):
                    uu[i] = cand[best_j[i]] + offsets[t]
                _predict_block(h, uu, n, dt, substeps, y, kk, PT)
                for i in range(n):
                    v = uu[i]
                    if not ok[i] or v < umin - 1e-12 or v > umax + 1e-12:
                        continue
                    row = out[a + i]
                    z0, z1, z2 = y[0, i] - fx[0], y[1, i] - fx[1], y[2, i] - fx[2]
                    q = ts[i]
                    dv = v - ueq
                    J = _cost(L0[i], R, dv, P, z0, z1, z2, _affine(pt, r, q, z0, z1, z2))
                    if J < best_J[i]:
                        best_J[i] = J
                        row[0] = v
                        row[7] = 2.0
                        bx[0, i], bx[1, i], bx[2, i] = y[0, i], y[1, i], y[2, i]
            for i in range(n):
                row = out[a + i]
                row[1] = best_J[i]
                row[2] = bx[0, i]
                row[3] = bx[1, i]
                row[4] = bx[2, i]

    return _solve_block


def solve_block(
    H: NDArray[np.float64], fv: NDArray[np.float64], iv: NDArray[np.int64], tab: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """:func:`daemon.control._adp_jit.solve` (same arguments, same output) for a controller that :func:`supports` accepts."""
    if not supports(iv):
        raise ValueError("solve_block serves the nonlinear predictor without state constraint (ADP-1, ADP-2) only")
    _kernel(tuple(float(v) for v in fv[FX_PP : FX_PP + N_PACKED]))(H, fv, iv, tab, out)
