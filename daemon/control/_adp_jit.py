"""Compiled kernels of the ADP-MPC controller: structured pruning and the online solve.

The online solve is one scalar routine per state, used both by ``update`` (one state) and
by ``evaluate_batch`` (K states, for the stability certificate), so the two can never
disagree. Predictions use the model's own compiled RK4 (:mod:`daemon.model._jit`).

Layout of one output row (:data:`OUT_COLUMNS`): ``u, J, h1+, h2+, h3+, candidate, matrix,
stage, feasible``. The packed form of a controller (its layouts and packers) is
:mod:`daemon.control._adp_pack`'s.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE
from daemon.control._adp_pack import (
    FV_CAND,
    FX_AD,
    FX_BD,
    FX_DELTA,
    FX_HEQ,
    FX_HI,
    FX_HMAX,
    FX_P,
    FX_P_END,
    FX_PP,
    FX_Q,
    FX_Q_END,
    FX_R,
    FX_SIZE,
    FX_SLACK,
    FX_UEQ,
    FX_UMAX,
    FX_UMIN,
    IX_CONSTRAINED,
    IX_HEADER,
    IX_LINEAR,
    IX_NAXIS,
    IX_NC,
    IX_NPTR,
    IX_NW,
    IX_REGION_CURRENT,
    IX_SUBSTEPS,
    SolveArgs,
)
from daemon.model._jit import step_point, unpack

__all__ = [
    "prune_structured",
    "solve",
    "solve_point",
    "OUT_COLUMNS",
]

OUT_COLUMNS = (
    "u",
    "J",
    "h1_next",
    "h2_next",
    "h3_next",
    "candidate",
    "matrix",
    "stage",
    "feasible",
)


@numba.njit(cache=JIT_CACHE)
def prune_structured(
    p: NDArray[np.float64], r: NDArray[np.float64], eps: float, scale: float
) -> NDArray[np.int64]:
    """Greedy relaxed pruning of matrices sharing their state block (positions kept, in visiting
    order).

    Candidate j is ε-redundant w.r.t. kept i iff ``ε + δr ≥ 0`` and ``ε (ε + δr) ≥ s² ‖p_j -
    p_i‖²``.
    """
    n = r.shape[0]
    kept = np.empty(n, dtype=np.int64)
    nk = 0
    s2 = scale * scale
    for j in range(n):
        redundant = False
        for t in range(nk):
            i = kept[t]
            dr = eps + (r[j] - r[i])
            if dr >= 0.0:
                d0 = p[j, 0] - p[i, 0]
                d1 = p[j, 1] - p[i, 1]
                d2 = p[j, 2] - p[i, 2]
                if eps * dr >= s2 * (d0 * d0 + d1 * d1 + d2 * d2):
                    redundant = True
                    break
        if not redundant:
            kept[nk] = j
            nk += 1
    return kept[:nk]


@numba.njit(inline="always")
def _predict(
    h0: float, h1: float, h2: float, v: float, fx: NDArray[np.float64], linear: bool, substeps: int
) -> tuple[float, float, float]:
    if linear:
        e0, e1, e2 = fx[FX_HEQ], fx[FX_HEQ + 1], fx[FX_HEQ + 2]
        x0, x1, x2 = h0 - e0, h1 - e1, h2 - e2
        dv = v - fx[FX_UEQ]
        A = fx[FX_AD:]
        B = fx[FX_BD:]
        return (
            e0 + A[0] * x0 + A[1] * x1 + A[2] * x2 + B[0] * dv,
            e1 + A[3] * x0 + A[4] * x1 + A[5] * x2 + B[1] * dv,
            e2 + A[6] * x0 + A[7] * x1 + A[8] * x2 + B[2] * dv,
        )
    return step_point(h0, h1, h2, v, fx[FX_DELTA], substeps, unpack(fx[FX_PP:]))


@numba.njit(inline="always")
def _design(fx: NDArray[np.float64]) -> tuple:
    """The design's numbers from ``fx``.

    ``Q`` (flat 3x3), ``R``, ``P`` (flat 3x3), u_eq, u_min, u_max, hmax, Δ.
    """
    return (
        fx[FX_Q:FX_Q_END],
        fx[FX_R],
        fx[FX_P:FX_P_END],
        fx[FX_UEQ],
        fx[FX_UMIN],
        fx[FX_UMAX],
        fx[FX_HMAX],
        fx[FX_DELTA],
    )


@numba.njit(inline="always")
def _heq(fx: NDArray[np.float64]) -> tuple[float, float, float]:
    """The set point's levels from ``fx``."""
    return fx[FX_HEQ], fx[FX_HEQ + 1], fx[FX_HEQ + 2]


@numba.njit(inline="always")
def _quad(M: NDArray[np.float64], x0: float, x1: float, x2: float) -> float:
    """``xᵀ M x`` for a row-major 3x3 ``M`` stored flat."""
    return (
        M[0] * x0 * x0
        + M[4] * x1 * x1
        + M[8] * x2 * x2
        + 2.0 * (M[1] * x0 * x1 + M[2] * x0 * x2 + M[5] * x1 * x2)
    )


@numba.njit(inline="always")
def _affine(
    pt: NDArray[np.float64], r: NDArray[np.float64], t: int, x0: float, x1: float, x2: float
) -> float:
    """``2 p_tᵀ x + r_t``: the affine part of matrix ``t`` (column ``t`` of ``pt``) at ``x``."""
    return 2.0 * (pt[0, t] * x0 + pt[1, t] * x1 + pt[2, t] * x2) + r[t]


@numba.njit(inline="always")
def _cost(
    L0: float,
    R: float,
    dv: float,
    P: NDArray[np.float64],
    x0: float,
    x1: float,
    x2: float,
    vhat: float,
) -> float:
    """``L(x, v) + V̂(x₊)``: stage cost ``L0 + R dv²`` (``L0 = xᵀQx``), then ``x₊ᵀPx₊`` plus the
    affine part ``vhat``.
    """
    return L0 + R * dv * dv + _quad(P, x0, x1, x2) + vhat


@numba.njit(fastmath=True, cache=JIT_CACHE)
def _affine_min(
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    lo: int,
    hi: int,
    x0: float,
    x1: float,
    x2: float,
) -> float:
    """``min_t 2 (p_t · x) + r_t`` over ``t`` in [lo, hi) (columns of ``pt``, shape (3, n)).

    Written for SIMD: fast-math lets the compiler vectorise the minimum.
    """
    m = np.inf
    for t in range(lo, hi):
        a = _affine(pt, r, t, x0, x1, x2)
        m = min(m, a)
    return m


@numba.njit(cache=JIT_CACHE)
def _affine_argmin(
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    lo: int,
    hi: int,
    x0: float,
    x1: float,
    x2: float,
) -> tuple[float, int]:
    m = np.inf
    arg = -1
    for t in range(lo, hi):
        a = _affine(pt, r, t, x0, x1, x2)
        if a < m:
            m = a
            arg = t
    return m, arg


@numba.njit(inline="always")
def _winner_matrix(
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    reg_ptr: NDArray[np.int64],
    lo: int,
    hi: int,
    x0: float,
    x1: float,
    x2: float,
) -> tuple[float, int]:
    """The stage-1 winner's matrix in columns [lo, hi) and its affine part; for a non-finite
    prediction a NaN value and the first column of the full set (the last region entry)."""
    vmin, t_star = _affine_argmin(pt, r, lo, hi, x0, x1, x2)
    if t_star < 0:
        return np.nan, reg_ptr[reg_ptr.shape[0] - 2]
    return vmin, t_star


@numba.njit(inline="always")
def _region(y0: float, y1: float, y2: float, hmax: float, n: int) -> int:
    """Region of predicted levels: ``(i0 * n + i1) * n + i2`` for bins ``i = floor(y / hmax * n)``,
    ``n³`` outside the box.
    """
    if not (0.0 <= y0 <= hmax and 0.0 <= y1 <= hmax and 0.0 <= y2 <= hmax):  # also NaN
        return n * n * n
    i0 = min(int(y0 / hmax * n), n - 1)
    i1 = min(int(y1 / hmax * n), n - 1)
    i2 = min(int(y2 / hmax * n), n - 1)
    return (i0 * n + i1) * n + i2


@numba.njit(inline="always")
def _stage1(
    h: tuple[float, float, float],
    cand: NDArray[np.float64],
    order: NDArray[np.int64],
    fx: NDArray[np.float64],
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    reg_ptr: NDArray[np.int64],
    sw: tuple[int, int, bool, bool, bool],
    L0: float,
    g_now: int,
) -> tuple[int, float, float, float, int]:
    """Stage 1: the best candidate ``best_j`` (-1: none feasible and finite), its predicted
    levels, and the candidate of least constraint violation; ``sw``: regions per axis,
    sub-steps, linear, constrained, matrices of the current region.
    """
    n_axis, substeps, linear, constrained, region_current = sw
    _, R, P, ueq, _, _, hmax, _ = _design(fx)
    e0, e1, e2 = _heq(fx)
    best_J, best_j, bx0, bx1, bx2 = np.inf, -1, 0.0, 0.0, 0.0
    least_viol, least_j = np.inf, 0
    for jj in range(cand.shape[0]):
        j = order[jj]
        v = cand[j]
        dv = v - ueq
        if L0 + R * dv * dv >= best_J + fx[FX_SLACK]:
            break  # this lower bound grows along the order: no later candidate can win
        y0, y1, y2 = _predict(h[0], h[1], h[2], v, fx, linear, substeps)
        if not (np.isfinite(y0) and np.isfinite(y1) and np.isfinite(y2)):
            continue  # the predictor diverged (too few substeps for this state): no use
        if constrained:
            viol = max(max(y0, y1, y2) - fx[FX_HI], -min(y0, y1, y2))
            if viol > 0.0:
                if viol < least_viol:
                    least_viol, least_j = viol, j
                continue
        x0, x1, x2 = y0 - e0, y1 - e1, y2 - e2
        g = g_now if region_current else _region(y0, y1, y2, hmax, n_axis)
        J = _cost(
            L0, R, dv, P, x0, x1, x2, _affine_min(pt, r, reg_ptr[g], reg_ptr[g + 1], x0, x1, x2)
        )
        if best_J > J or (best_J == J and j < best_j):
            best_J, best_j = J, j
            bx0, bx1, bx2 = y0, y1, y2
    return best_j, bx0, bx1, bx2, least_j


@numba.njit(inline="always")
def _stage2(
    h: tuple[float, float, float],
    offsets: NDArray[np.float64],
    fx: NDArray[np.float64],
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    sw: tuple[int, int, bool, bool, bool],
    L0: float,
    t_star: int,
    best: tuple[float, float, float, float, float],
) -> tuple[float, float, int, float, float, float]:
    """Stage 2 (ADP-2): ``v* + w`` for the offsets ``w`` inside [umin, umax], the stage-1 matrix
    ``t_star`` fixed; ``best`` is stage 1's ``u, J, h+ (3)``. Returns ``u, J, stage, h+ (3)``.
    """
    substeps, linear, constrained = sw[1], sw[2], sw[3]
    _, R, P, ueq, umin, umax, _, _ = _design(fx)
    e0, e1, e2 = _heq(fx)
    u, best_J, bx0, bx1, bx2 = best
    stage = 1
    for t in range(offsets.shape[0]):
        v = best[0] + offsets[t]
        if v < umin - 1e-12 or v > umax + 1e-12:
            continue
        dv = v - ueq
        if L0 + R * dv * dv >= best_J + fx[FX_SLACK]:
            continue
        y0, y1, y2 = _predict(h[0], h[1], h[2], v, fx, linear, substeps)
        if constrained and (max(y0, y1, y2) > fx[FX_HI] or min(y0, y1, y2) < 0.0):
            continue
        z0, z1, z2 = y0 - e0, y1 - e1, y2 - e2
        J = _cost(L0, R, dv, P, z0, z1, z2, _affine(pt, r, t_star, z0, z1, z2))
        if best_J > J:
            best_J, u, stage = J, v, 2
            bx0, bx1, bx2 = y0, y1, y2
    return u, best_J, stage, bx0, bx1, bx2


@numba.njit(cache=JIT_CACHE)
def _solve_state(
    h0: float, h1: float, h2: float, a: SolveArgs
) -> tuple[float, float, float, float, float, int, int, int, bool]:
    """ADP step for levels ``(h0, h1, h2)`` (m): ``u, J, h+ (3), candidate, matrix, stage,
    feasible``.

    Stage 1 (:func:`_stage1`): ``argmin_v L(x, v) + min_i x̄₊ᵀ P̄_i x̄₊`` over ``cand``, the
    matrices of the region of the predicted levels (or the current ones, ``IX_REGION_CURRENT``;
    region ``g`` owns columns ``reg_ptr[g]:reg_ptr[g+1]`` of ``pt`` and ``r``, entry ``n³``
    every matrix); ``gidx`` maps a column to the design's matrix. With ``IX_CONSTRAINED``,
    predictions outside [0, hi] are rejected; if none is feasible, the least violation is
    valued with every matrix and ``feasible`` is false. A non-finite prediction is never
    chosen; if every one is, the first candidate comes with a NaN cost. Stage 2
    (:func:`_stage2`, ``offsets`` non-empty): ``v* + w``, the stage-1 matrix fixed.
    Candidates are visited by ``|v - u_eq|``; ``L(x, v)`` bounds a cost from below (``V̂ >=
    0``), so the loop stops once it passes the best by ``fx[FX_SLACK]``: the choice is that
    of visiting every candidate (the lowest index wins a tie), as the block kernel's.
    """
    cand, fx, ix, pt, r, reg_ptr = a.cand, a.fx, a.ix, a.pt, a.r, a.reg_ptr
    sw = (
        ix[IX_NAXIS],
        ix[IX_SUBSTEPS],
        ix[IX_LINEAR] != 0,
        ix[IX_CONSTRAINED] != 0,
        ix[IX_REGION_CURRENT] != 0,
    )
    Q, R, P, ueq, _, _, hmax, _ = _design(fx)
    e0, e1, e2 = _heq(fx)
    L0 = _quad(Q, h0 - e0, h1 - e1, h2 - e2)
    g_now = _region(h0, h1, h2, hmax, sw[0])
    h = (h0, h1, h2)
    best_j, bx0, bx1, bx2, least_j = _stage1(h, cand, a.order, fx, pt, r, reg_ptr, sw, L0, g_now)
    feasible = True
    if best_j < 0:  # no feasible candidate: the least violation, valued with every matrix
        feasible = False
        best_j = least_j
        bx0, bx1, bx2 = _predict(h0, h1, h2, cand[best_j], fx, sw[2], sw[1])
        lo, hi_t = reg_ptr[reg_ptr.shape[0] - 2], reg_ptr[reg_ptr.shape[0] - 1]
    else:
        g = g_now if sw[4] else _region(bx0, bx1, bx2, hmax, sw[0])
        lo, hi_t = reg_ptr[g], reg_ptr[g + 1]
    x0, x1, x2 = bx0 - e0, bx1 - e1, bx2 - e2
    vmin, t_star = _winner_matrix(pt, r, reg_ptr, lo, hi_t, x0, x1, x2)
    u = cand[best_j]
    J = _cost(L0, R, u - ueq, P, x0, x1, x2, vmin)
    stage = 1
    if a.offsets.shape[0] > 0 and feasible:
        best = (u, J, bx0, bx1, bx2)
        u, J, stage, bx0, bx1, bx2 = _stage2(h, a.offsets, fx, pt, r, sw, L0, t_star, best)
    return u, J, bx0, bx1, bx2, best_j, a.gidx[t_star], stage, feasible


@numba.njit(cache=JIT_CACHE)
def _solve(H: NDArray[np.float64], a: SolveArgs, out: NDArray[np.float64]) -> None:
    """:func:`_solve_state` for each row of ``H`` (levels, m) into ``out``.

    One row of :data:`OUT_COLUMNS` per state.
    """
    for k in range(H.shape[0]):
        res = _solve_state(H[k, 0], H[k, 1], H[k, 2], a)
        row = out[k]
        row[0], row[1], row[2], row[3], row[4] = res[0], res[1], res[2], res[3], res[4]
        row[5], row[6], row[7], row[8] = res[5], res[6], res[7], 1.0 if res[8] else 0.0


@numba.njit(inline="always")
def _unpack_args(
    fv: NDArray[np.float64], iv: NDArray[np.int64], tab: NDArray[np.float64]
) -> SolveArgs:
    """The arrays of :func:`_solve_state` from the three vectors of ``_adp_pack.pack``."""
    nc = iv[IX_NC]
    nw = iv[IX_NW]
    nptr = iv[IX_NPTR]
    return SolveArgs(
        fv[FV_CAND : FV_CAND + nc],
        iv[IX_HEADER : IX_HEADER + nc],
        fv[FV_CAND + nc : FV_CAND + nc + nw],
        fv[:FX_SIZE],
        iv,
        tab[:3],
        tab[3],
        iv[IX_HEADER + nc : IX_HEADER + nc + nptr],
        iv[IX_HEADER + nc + nptr :],
    )


@numba.njit(cache=JIT_CACHE)
def solve(
    H: NDArray[np.float64],
    fv: NDArray[np.float64],
    iv: NDArray[np.int64],
    tab: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """The ADP step (:func:`_solve`) on the three vectors of ``_adp_pack.pack``: five
    arguments, a cheap call.
    """
    _solve(H, _unpack_args(fv, iv, tab), out)


@numba.njit(inline="always")
def _point_args(buf: NDArray[np.float64]) -> SolveArgs:
    """The arrays of :func:`_solve_state` from the one vector of ``_adp_pack.pack_point``."""
    nf, ni, nt = int(buf[0]), int(buf[1]), int(buf[2])
    fv = buf[3 : 3 + nf]
    iv = buf[3 + nf : 3 + nf + ni].view(np.int64)
    tab = buf[3 + nf + ni : 3 + nf + ni + 4 * nt].reshape((4, nt))
    return _unpack_args(fv, iv, tab)


@numba.njit(cache=JIT_CACHE)
def solve_point(
    h: NDArray[np.float64],
    buf: NDArray[np.float64],
    prev: float,
    hold: float,
) -> tuple[float, float, float, int, int, int, bool, bool]:
    """The ADP step for one state ``h`` (shape (3,)) with the switching hysteresis.

    Returns ``u, v, J, candidate, matrix, stage, feasible, held``: ``v`` and the rest are
    one row of :func:`solve` (:func:`_solve_state`, the memoryless law); ``u`` is ``v``,
    or the previous command ``prev`` (NaN: none) when ``v`` differs from it and ``prev``'s
    stage-1 value at ``h`` (:func:`_solve_state` with ``prev`` as the only candidate) is
    within ``hold`` x |J| of ``J`` (``held``). Two array arguments, no buffers to fill or
    read, the hold test in the same call: the cheapest form for ``update``.
    """
    if h.shape[0] != 3:
        raise ValueError("levels need shape (3,), one per tank")
    a = _point_args(buf)
    h0, h1, h2 = h[0], h[1], h[2]
    res = _solve_state(h0, h1, h2, a)
    v, J, feasible = res[0], res[1], res[8]
    u, held = v, False
    if hold > 0.0 and feasible and v != prev and not np.isnan(prev):
        one = np.empty(1)
        one[0] = prev
        only = SolveArgs(
            one,
            np.zeros(1, dtype=np.int64),
            a.offsets[:0],
            a.fx,
            a.ix,
            a.pt,
            a.r,
            a.reg_ptr,
            a.gidx,
        )
        alt = _solve_state(h0, h1, h2, only)
        if alt[8] and alt[1] <= J + hold * abs(J):
            u, held = prev, True
    return u, v, J, res[5], res[6], res[7], feasible, held
