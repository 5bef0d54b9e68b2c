"""Compiled kernels of the ADP-MPC controller: structured pruning and the online solve.

The online solve is one scalar routine per state, used both by ``update`` (one state) and
by ``evaluate_batch`` (K states, for the stability certificate), so the two can never
disagree. Predictions use the model's own compiled RK4 (:mod:`daemon._model_jit`).

Layout of one output row (:data:`OUT_COLUMNS`): ``u, J, h1+, h2+, h3+, candidate, matrix,
stage, feasible``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._model_jit import step_point, unpack

__all__ = ["prune_structured", "solve", "OUT_COLUMNS"]

OUT_COLUMNS = ("u", "J", "h1_next", "h2_next", "h3_next", "candidate", "matrix", "stage", "feasible")


@numba.njit
def prune_structured(p: NDArray[np.float64], r: NDArray[np.float64], eps: float, scale: float) -> NDArray[np.int64]:
    """Greedy relaxed pruning of matrices sharing their state block (positions kept, in visiting order).

    Candidate j is ε-redundant w.r.t. kept i iff ``ε + δr ≥ 0`` and ``ε (ε + δr) ≥ s² ‖p_j - p_i‖²``.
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
    h0: float, h1: float, h2: float, v: float, linear: bool, heq: NDArray[np.float64], ueq: float,
    Ad: NDArray[np.float64], Bd: NDArray[np.float64], delta: float, substeps: int, pp: NDArray[np.float64],
) -> tuple[float, float, float]:
    if linear:
        x0, x1, x2 = h0 - heq[0], h1 - heq[1], h2 - heq[2]
        dv = v - ueq
        return (
            heq[0] + Ad[0, 0] * x0 + Ad[0, 1] * x1 + Ad[0, 2] * x2 + Bd[0] * dv,
            heq[1] + Ad[1, 0] * x0 + Ad[1, 1] * x1 + Ad[1, 2] * x2 + Bd[1] * dv,
            heq[2] + Ad[2, 0] * x0 + Ad[2, 1] * x1 + Ad[2, 2] * x2 + Bd[2] * dv,
        )
    return step_point(h0, h1, h2, v, delta, substeps, unpack(pp))


@numba.njit(inline="always")
def _quad(M: NDArray[np.float64], x0: float, x1: float, x2: float) -> float:
    return (
        M[0, 0] * x0 * x0 + M[1, 1] * x1 * x1 + M[2, 2] * x2 * x2
        + 2.0 * (M[0, 1] * x0 * x1 + M[0, 2] * x0 * x2 + M[1, 2] * x1 * x2)
    )


@numba.njit
def solve(
    H: NDArray[np.float64],
    cand: NDArray[np.float64],
    offsets: NDArray[np.float64],
    heq: NDArray[np.float64],
    ueq: float,
    Q: NDArray[np.float64],
    R: float,
    P: NDArray[np.float64],
    p: NDArray[np.float64],
    r: NDArray[np.float64],
    reg_ptr: NDArray[np.int64],
    reg_idx: NDArray[np.int64],
    n_axis: int,
    linear: bool,
    Ad: NDArray[np.float64],
    Bd: NDArray[np.float64],
    delta: float,
    substeps: int,
    pp: NDArray[np.float64],
    constrained: bool,
    hi: float,
    umin: float,
    umax: float,
    out: NDArray[np.float64],
) -> None:
    """ADP step for each row of ``H`` (levels, m) into ``out`` (rows of :data:`OUT_COLUMNS`).

    Stage 1: ``argmin_v L(x, v) + min_i x̄₊ᵀ P̄_i x̄₊`` over ``cand``, the matrices ``i`` taken
    from the region of the predicted levels (``n_axis³`` regions; CSR ``reg_ptr/reg_idx``).
    Stage 2 (``offsets`` non-empty): ``v* + w`` for ``w`` in ``offsets`` inside
    [umin, umax], the stage-1 matrix fixed. ``constrained`` rejects predictions outside
    [0, hi]; if no candidate is feasible, the one with the least violation is taken and
    ``feasible`` is 0.
    """
    hmax = pp[0]
    nc = cand.shape[0]
    for k in range(H.shape[0]):
        h0, h1, h2 = H[k, 0], H[k, 1], H[k, 2]
        L0 = _quad(Q, h0 - heq[0], h1 - heq[1], h2 - heq[2])
        best_J = math.inf
        best_j = -1
        best_i = -1
        bx0 = bx1 = bx2 = 0.0
        least_viol = math.inf
        least_j = 0
        for j in range(nc):
            v = cand[j]
            y0, y1, y2 = _predict(h0, h1, h2, v, linear, heq, ueq, Ad, Bd, delta, substeps, pp)
            if constrained:
                viol = max(max(y0, y1, y2) - hi, -min(y0, y1, y2))
                if viol > 0.0:
                    if viol < least_viol:
                        least_viol = viol
                        least_j = j
                    continue
            x0, x1, x2 = y0 - heq[0], y1 - heq[1], y2 - heq[2]
            # region of the predicted levels
            if n_axis == 1:
                reg = 0
            else:
                i0 = min(max(int(y0 / hmax * n_axis), 0), n_axis - 1)
                i1 = min(max(int(y1 / hmax * n_axis), 0), n_axis - 1)
                i2 = min(max(int(y2 / hmax * n_axis), 0), n_axis - 1)
                reg = (i0 * n_axis + i1) * n_axis + i2
            vmin = math.inf
            imin = -1
            for t in range(reg_ptr[reg], reg_ptr[reg + 1]):
                i = reg_idx[t]
                a = 2.0 * (p[i, 0] * x0 + p[i, 1] * x1 + p[i, 2] * x2) + r[i]
                if a < vmin:
                    vmin = a
                    imin = i
            dv = v - ueq
            J = L0 + R * dv * dv + _quad(P, x0, x1, x2) + vmin
            if J < best_J:
                best_J, best_j, best_i = J, j, imin
                bx0, bx1, bx2 = y0, y1, y2
        feasible = 1.0
        if best_j < 0:
            # no feasible candidate: least violation, valued with the full set of its region
            feasible = 0.0
            v = cand[least_j]
            y0, y1, y2 = _predict(h0, h1, h2, v, linear, heq, ueq, Ad, Bd, delta, substeps, pp)
            x0, x1, x2 = y0 - heq[0], y1 - heq[1], y2 - heq[2]
            vmin = math.inf
            imin = -1
            for t in range(reg_ptr[0], reg_ptr[reg_ptr.shape[0] - 1]):
                i = reg_idx[t]
                a = 2.0 * (p[i, 0] * x0 + p[i, 1] * x1 + p[i, 2] * x2) + r[i]
                if a < vmin:
                    vmin = a
                    imin = i
            dv = v - ueq
            best_J = L0 + R * dv * dv + _quad(P, x0, x1, x2) + vmin
            best_j, best_i = least_j, imin
            bx0, bx1, bx2 = y0, y1, y2
        u = cand[best_j]
        stage = 1.0
        if offsets.shape[0] > 0 and feasible == 1.0:
            i = best_i
            v0 = cand[best_j]
            for t in range(offsets.shape[0]):
                v = v0 + offsets[t]
                if v < umin - 1e-12 or v > umax + 1e-12:
                    continue
                y0, y1, y2 = _predict(h0, h1, h2, v, linear, heq, ueq, Ad, Bd, delta, substeps, pp)
                if constrained and (max(y0, y1, y2) > hi or min(y0, y1, y2) < 0.0):
                    continue
                x0, x1, x2 = y0 - heq[0], y1 - heq[1], y2 - heq[2]
                dv = v - ueq
                J = L0 + R * dv * dv + _quad(P, x0, x1, x2) + 2.0 * (p[i, 0] * x0 + p[i, 1] * x1 + p[i, 2] * x2) + r[i]
                if J < best_J:
                    best_J, u, stage = J, v, 2.0
                    bx0, bx1, bx2 = y0, y1, y2
        row = out[k]
        row[0] = u
        row[1] = best_J
        row[2] = bx0
        row[3] = bx1
        row[4] = bx2
        row[5] = best_j
        row[6] = best_i
        row[7] = stage
        row[8] = feasible
