"""Block kernels of the ADP step for the stability certificate: the results of ``_adp_jit.solve``,
faster.

The certificate evaluates the ADP step on 10^9 states. :func:`daemon.control._adp_jit.solve`
does one state after the other, so its RK4 predictions (square roots and divisions, most
of the time) run one double at a time. :func:`solve_block` takes the states in blocks of
up to :data:`BLOCK` and keeps each block's predictions structure-of-arrays (one array per
level, one entry per state), so that every RK4 stage is a loop over the states of the
block that the compiler turns into SIMD instructions.

The tanks form a cascade (tank 1 drains into tank 2, tank 2 into tank 3), so RK4 runs tank
by tank: each tank's four stages, given its inflow at each stage, which is the outflow of
the tank above at that stage. These are the operations of ``step_point`` (the model's own
compiled expressions, ``_outflow``, ``_section``, ``_balance``, in the same order, no
reassociation), only grouped differently. It pays on the grid: the states of a grid row
share levels 1 and 2, so for a block of one row (a run of at least :data:`ROW_MIN`
states) the upper two tanks are integrated once per input and only the bottom tank on
every state (ADP-2's refinement: once per stage-1 winner and offset, and only on the
states where the refined input lies in [u_min, u_max]). Stage 0 of tanks 2 and 3, which
does not depend on the input, is computed once per block for all candidates.

The minimum over the affine parts runs with the states innermost, with the expression and
fast-math flags of ``_adp_jit._affine_min``. The choice among candidates is ``solve``'s,
made of the same compiled pieces (the unpacking, the cost ``_cost``, the affine part
``_affine``, the winner's matrix ``_winner_matrix``), so that only the loop order differs.
The output is bit-identical to ``solve`` (the test suite checks it on random states and
on grid rows). :func:`value_block` is the stage-1 cost of one given input per state, the
certificate's cheap upper bound of ``J*``.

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
from daemon.control._adp_jit import (
    _affine,
    _cost,
    _design,
    _heq,
    _predict,
    _quad,
    _region,
    _unpack_args,
    _winner_matrix,
)
from daemon.control._adp_pack import (
    FX,
    IX_CONSTRAINED,
    IX_LINEAR,
    IX_NAXIS,
    IX_SUBSTEPS,
    SolveArgs,
)
from daemon.model._jit import (
    _OPS,
    _balance,
    _clip,
    _inflow,
    _JitParams,
    _outflow,
    _saturate,
    _section,
    params_tuple,
)

__all__ = ["solve_block", "value_block", "supports", "BLOCK"]

#: states per block: the SoA arrays of one block stay in the L1 cache
BLOCK = 256
#: a run of at least this many states sharing levels 1 and 2 is evaluated as a grid row
ROW_MIN = 16


def supports(iv: NDArray[np.int64]) -> bool:
    """Whether :func:`solve_block` serves the packed controller ``iv`` (nonlinear predictor,
    unconstrained).
    """
    return int(iv[IX_LINEAR]) == 0 and int(iv[IX_CONSTRAINED]) == 0


#: rows of the scratch array of :func:`_predict_lanes`: the first tank's inflow; outflows
#: and rates of tanks 1 and 2 at the four RK4 stages; rates of tank 3; a row for tank 3's
#: outflows, which nothing reads; stage 0 of sub-step 0 of tanks 2 and 3 per state
#: (:func:`_first_stage`); per group, levels 1 and 2 and tank 2's stage 0; per state,
#: tank 3's inflows at the four stages and its stage 0
K_Q, K_O1, K_R1, K_O2, K_R2, K_R3, K_SINK, K_FO2, K_FR2, K_FR3 = 0, 1, 5, 9, 13, 17, 21, 22, 23, 24
K_Y1G, K_Y2G, K_GO2, K_GR2, K_Q3, K_R30, K_ROWS = 25, 26, 27, 28, 29, 33, 34


@numba.njit(inline="always")
def _level_stage(
    y: NDArray[np.float64],
    c: float,
    prev: NDArray[np.float64],
    q_in: NDArray[np.float64],
    n: int,
    i: int,
    o: NDArray[np.float64],
    r: NDArray[np.float64],
    pt: _JitParams,
) -> None:
    """One RK4 stage of tank ``i`` on lanes ``< n``: at ``x = y + c prev``, its outflow ``o`` and
    saturated rate ``r`` for inflow ``q_in``.
    """
    for l in range(n):
        x = y[l] + c * prev[l]
        ol = _outflow(x, i, pt, _OPS)
        o[l] = ol
        r[l] = _saturate(x, _balance(q_in[l], ol, _section(x, i, pt, _OPS)), pt.hmax)


@numba.njit(inline="always")
def _level_substep(
    y: NDArray[np.float64],
    q: tuple,
    n: int,
    hs: float,
    i: int,
    o: tuple,
    r: tuple,
    first: bool,
    pt: _JitParams,
) -> None:
    """One RK4 sub-step of tank ``i`` on lanes ``< n``, given its inflows ``q`` (four arrays) at
    the four stages.

    Stage ``j``'s outflow and rate go to ``o[j]`` and ``r[j]``; stage 0's are computed if
    ``first`` and given otherwise. The update is ``step_point``'s:
    ``y + hs/6 (r0 + 2 r1 + 2 r2 + r3)``, clipped.
    """
    q0, q1, q2, q3 = q
    o0, o1, o2, o3 = o
    r0, r1, r2, r3 = r
    half = 0.5 * hs
    sixth = hs / 6.0
    if first:
        # at y itself, as y + 0 * y: equal for finite y, and non-finite either way otherwise
        _level_stage(y, 0.0, y, q0, n, i, o0, r0, pt)
    _level_stage(y, half, r0, q1, n, i, o1, r1, pt)
    _level_stage(y, half, r1, q2, n, i, o2, r2, pt)
    _level_stage(y, hs, r2, q3, n, i, o3, r3, pt)
    hmax = pt.hmax
    for l in range(n):
        y[l] = _clip(y[l] + sixth * (r0[l] + 2.0 * r1[l] + 2.0 * r2[l] + r3[l]), hmax)


@numba.njit(inline="always")
def _spread(a: NDArray[np.float64], n: int) -> None:
    """Lane 0's value to lanes ``1 .. n-1``.

    A row of states shares the upper tanks' predictions.
    """
    v = a[0]
    for l in range(1, n):
        a[l] = v


@numba.njit(inline="always")
def _first_stage(
    h: NDArray[np.float64], n: int, row: bool, k: NDArray[np.float64], pt: _JitParams
) -> None:
    """Stage 0 of sub-step 0 of tanks 2 and 3 at ``h`` into ``k[K_FO2]``, ``k[K_FR2]``,
    ``k[K_FR3]``.

    It does not depend on the input, so every candidate of a block reuses it.
    """
    m = 1 if row else n
    o1 = k[K_O1]
    for l in range(m):
        o1[l] = _outflow(h[0, l], 0, pt, _OPS)
    _level_stage(h[1], 0.0, h[1], o1, m, 1, k[K_FO2], k[K_FR2], pt)
    if row:  # tank 3's inflow, on every state of the row
        _spread(k[K_FO2], n)
    _level_stage(h[2], 0.0, h[2], k[K_FO2], n, 2, k[K_SINK], k[K_FR3], pt)


@numba.njit(inline="always")
def _gather(
    h: NDArray[np.float64],
    src: NDArray[np.int64],
    ug: NDArray[np.float64],
    G: int,
    act: NDArray[np.int64],
    m: int,
    y: NDArray[np.float64],
    k: NDArray[np.float64],
    pt: _JitParams,
) -> None:
    """The start of :func:`_predict_lanes`: per group, levels 1 and 2 of its state ``src[g]``,
    the pump's inflow at ``ug[g]`` and tank 2's stage 0; per state, level 3 and tank 3's
    stage 0.
    """
    y1, y2, q, go2, gr2 = k[K_Y1G], k[K_Y2G], k[K_Q], k[K_GO2], k[K_GR2]
    fo2, fr2, fr3, r30 = k[K_FO2], k[K_FR2], k[K_FR3], k[K_R30]
    for g in range(G):
        j = src[g]
        y1[g] = h[0, j]
        y2[g] = h[1, j]
        q[g] = _inflow(ug[g], pt, _OPS)
        go2[g] = fo2[j]
        gr2[g] = fr2[j]
    y3 = y[2]
    for l in range(m):
        y3[l] = h[2, act[l]]
        r30[l] = fr3[act[l]]


@numba.njit(inline="always")
def _predict_lanes(
    h: NDArray[np.float64],
    src: NDArray[np.int64],
    ug: NDArray[np.float64],
    G: int,
    act: NDArray[np.int64],
    grp: NDArray[np.int64],
    m: int,
    dt: float,
    substeps: int,
    y: NDArray[np.float64],
    k: NDArray[np.float64],
    pt: _JitParams,
) -> None:
    """``y[:, l] = step_point(h[:, act[l]], ug[grp[l]])`` for ``l < m``; ``k``: (K_ROWS, BLOCK)
    scratch after :func:`_first_stage`.

    The tanks form a cascade (each drains into the next), so RK4 runs tank by tank: the
    same operations as ``step_point``'s, with each tank's outflow at a stage handed to the
    next tank as its inflow at that stage. The states are in ``G`` groups: the states of
    group ``g`` share levels 1 and 2 with state ``src[g]`` and the input ``ug[g]``, so tanks
    1 and 2 are integrated once per group and tank 3 once per state. On a grid row all
    states share levels 1 and 2 (one group per input); otherwise each state is a group.
    """
    hs = dt / substeps
    _gather(h, src, ug, G, act, m, y, k, pt)
    y1, y2, y3, q, sink = k[K_Y1G], k[K_Y2G], y[2], k[K_Q], k[K_SINK]
    O1, R1, O2 = k[K_O1 : K_O1 + 4], k[K_R1 : K_R1 + 4], k[K_O2 : K_O2 + 4]
    R2, R3, Q3 = k[K_R2 : K_R2 + 4], k[K_R3 : K_R3 + 4], k[K_Q3 : K_Q3 + 4]
    for s in range(substeps):
        o1 = (O1[0], O1[1], O1[2], O1[3])
        _level_substep(y1, (q, q, q, q), G, hs, 0, o1, (R1[0], R1[1], R1[2], R1[3]), True, pt)
        o20 = k[K_GO2] if s == 0 else O2[0]
        r20 = k[K_GR2] if s == 0 else R2[0]
        o2, r2 = (o20, O2[1], O2[2], O2[3]), (r20, R2[1], R2[2], R2[3])
        _level_substep(y2, o1, G, hs, 1, o2, r2, s > 0, pt)
        for l in range(m):
            g = grp[l]
            Q3[0, l], Q3[1, l], Q3[2, l], Q3[3, l] = o20[g], O2[1, g], O2[2, g], O2[3, g]
        r3 = (k[K_R30] if s == 0 else R3[0], R3[1], R3[2], R3[3])
        q3, o3 = (Q3[0], Q3[1], Q3[2], Q3[3]), (sink, sink, sink, sink)
        _level_substep(y3, q3, m, hs, 2, o3, r3, s > 0, pt)
    for l in range(m):
        g = grp[l]
        y[0, l] = y1[g]
        y[1, l] = y2[g]


@numba.njit(inline="always")
def _row_run(H: NDArray[np.float64], a: int, cap: int) -> int:
    """How many states from ``H[a]`` on (at most ``cap``) share its levels 1 and 2."""
    h0, h1 = H[a, 0], H[a, 1]
    n = 1
    while n < cap and a + n < H.shape[0] and H[a + n, 0] == h0 and H[a + n, 1] == h1:
        n += 1
    return n


@numba.njit(inline="always")
def _scratch() -> tuple:
    """A block's arrays: levels, predictions, RK4 scratch (:data:`K_ROWS` rows), inputs, deviations,
    minima, ``xᵀQx``.
    """
    B = BLOCK
    return (
        np.empty((3, B)),
        np.empty((3, B)),
        np.empty((K_ROWS, B)),
        np.empty(B),
        np.empty((3, B)),
        np.empty(B),
        np.empty(B),
    )


@numba.njit(inline="always")
def _load(
    H: NDArray[np.float64],
    a: int,
    n: int,
    Q: NDArray[np.float64],
    fx: NDArray[np.float64],
    h: NDArray[np.float64],
    L0: NDArray[np.float64],
) -> None:
    """States ``a .. a+n-1`` of ``H`` into the block's levels ``h`` (one row per level) and their
    ``xᵀQx`` into ``L0``.
    """
    e0, e1, e2 = _heq(fx)
    for i in range(n):
        h0, h1, h2 = H[a + i, 0], H[a + i, 1], H[a + i, 2]
        h[0, i], h[1, i], h[2, i] = h0, h1, h2
        L0[i] = _quad(Q, h0 - e0, h1 - e1, h2 - e2)


@numba.njit(fastmath=True, cache=JIT_CACHE)
def _affine_min_lanes(
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    lo: int,
    hi: int,
    x: NDArray[np.float64],
    n: int,
    m: NDArray[np.float64],
) -> None:
    """``m[i] = _affine_min(pt, r, lo, hi, x[:, i])`` for lanes ``i < n``, the lanes innermost
    (SIMD).
    """
    x0, x1, x2 = x[0], x[1], x[2]
    for i in range(n):
        m[i] = np.inf
    for t in range(lo, hi):
        for i in range(n):
            m[i] = min(m[i], _affine(pt, r, t, x0[i], x1[i], x2[i]))


@numba.njit(inline="always")
def _block_state(nc: int) -> tuple:
    """The arrays of the solve kernel (:func:`_solve_kernel`) besides :func:`_scratch`'s.

    ``best``: per state the best cost, candidate and prediction, the stage-1 matrix column,
    feasibility. ``lanes``: the identity, zeros, the lanes (and their groups) that stage 2
    evaluates, each state's stage-1 group on a row, the groups' candidates, the candidate
    to group map, the inputs of stage 2.
    """
    B = BLOCK
    best = (
        np.empty(B),
        np.empty(B, dtype=np.int64),
        np.empty((3, B)),
        np.empty(B, dtype=np.int64),
        np.empty(B, dtype=np.bool_),
    )
    lanes = (
        np.arange(B),
        np.zeros(B, dtype=np.int64),
        np.empty(B, dtype=np.int64),
        np.empty(B, dtype=np.int64),
        np.empty(B, dtype=np.int64),
        np.empty(nc, dtype=np.int64),
        np.empty(nc, dtype=np.int64),
        np.empty(B),
    )
    return best, lanes


@numba.njit(inline="always")
def _start_block(
    H: NDArray[np.float64], a: int, fx: NDArray[np.float64], sc: tuple, best: tuple
) -> tuple[int, bool]:
    """The block from ``H[a]`` on: a grid row (a run of at least :data:`ROW_MIN` states sharing
    levels 1 and 2) or up to :data:`BLOCK` states, loaded, its best costs reset; its size
    and whether it is a row.
    """
    n = _row_run(H, a, BLOCK)
    in_row = n >= ROW_MIN
    if not in_row:
        n = min(BLOCK, H.shape[0] - a)
    _load(H, a, n, _design(fx)[0], fx, sc[0], sc[6])
    best_J, best_j, bx = best[0], best[1], best[2]
    for i in range(n):
        best_J[i] = np.inf
        best_j[i] = -1
        bx[0, i] = bx[1, i] = bx[2, i] = 0.0
    return n, in_row


@numba.njit(inline="always")
def _candidate_costs(args: SolveArgs, j: int, n: int, sc: tuple, best: tuple) -> None:
    """Stage 1 of candidate ``j`` on the block's ``n`` states, predicted into ``y``: its cost,
    and the best so far (a state whose prediction is not finite skips it).
    """
    fx, cols, r, reg_ptr = args.fx, args.pt, args.r, args.reg_ptr
    e0, e1, e2 = _heq(fx)
    _, R, P, ueq, _, _, _, _ = _design(fx)
    _, y, _, _, xs, mins, L0 = sc
    best_J, best_j, bx, _, _ = best
    dv = args.cand[j] - ueq
    for i in range(n):
        xs[0, i], xs[1, i], xs[2, i] = y[0, i] - e0, y[1, i] - e1, y[2, i] - e2
    # unconstrained: every region entry holds every matrix, so region 0's columns
    _affine_min_lanes(cols, r, reg_ptr[0], reg_ptr[1], xs, n, mins)
    for i in range(n):
        y0, y1, y2 = y[0, i], y[1, i], y[2, i]
        if not (np.isfinite(y0) and np.isfinite(y1) and np.isfinite(y2)):
            continue
        x0, x1, x2 = xs[0, i], xs[1, i], xs[2, i]
        J = _cost(L0[i], R, dv, P, x0, x1, x2, mins[i])
        if best_J[i] > J:
            best_J[i], best_j[i] = J, j
            bx[0, i], bx[1, i], bx[2, i] = y0, y1, y2


@numba.njit(inline="always")
def _stage1_winners(
    args: SolveArgs, a: int, n: int, sc: tuple, best: tuple, out: NDArray[np.float64]
) -> None:
    """The stage-1 winner of each state, its matrix and cost (as in ``solve``): ``out``'s
    input, candidate, matrix, stage and feasibility; the cost and matrix column to ``best``.
    """
    cand, fx, cols, r, reg_ptr, gidx = args.cand, args.fx, args.pt, args.r, args.reg_ptr, args.gidx
    e0, e1, e2 = _heq(fx)
    _, R, P, ueq, _, _, hmax, _ = _design(fx)
    n_axis, substeps = args.ix[IX_NAXIS], args.ix[IX_SUBSTEPS]
    last_lo, last_hi = reg_ptr[reg_ptr.shape[0] - 2], reg_ptr[reg_ptr.shape[0] - 1]
    h, L0 = sc[0], sc[6]
    best_J, best_j, bx, ts, ok = best
    for i in range(n):
        row = out[a + i]
        feasible = 1.0
        if best_j[i] < 0:  # every prediction non-finite: the first candidate, every matrix
            feasible = 0.0
            best_j[i] = 0
            bx[0, i], bx[1, i], bx[2, i] = _predict(
                h[0, i], h[1, i], h[2, i], cand[0], fx, False, substeps
            )
            lo, hi_t = last_lo, last_hi
        else:
            g = _region(bx[0, i], bx[1, i], bx[2, i], hmax, n_axis)
            lo, hi_t = reg_ptr[g], reg_ptr[g + 1]
        x0, x1, x2 = bx[0, i] - e0, bx[1, i] - e1, bx[2, i] - e2
        vmin, t_star = _winner_matrix(cols, r, reg_ptr, lo, hi_t, x0, x1, x2)
        u = cand[best_j[i]]
        best_J[i] = _cost(L0[i], R, u - ueq, P, x0, x1, x2, vmin)
        ts[i] = t_star
        ok[i] = feasible == 1.0
        row[0] = u
        row[5] = best_j[i]
        row[6] = gidx[t_star]
        row[7] = 1.0
        row[8] = feasible


@numba.njit(inline="always")
def _winner_groups(n: int, best: tuple, lanes: tuple) -> int:
    """On a grid row, the states with the same stage-1 winner as one group of stage 2: each
    state's group to ``lane_g``, each group's candidate to ``gj``; the number of groups.
    """
    best_j = best[1]
    lane_g, gj, gmap = lanes[4], lanes[5], lanes[6]
    G = 0
    gmap[:] = -1
    for i in range(n):
        j = best_j[i]
        if gmap[j] < 0:
            gmap[j] = G
            gj[G] = j
            G += 1
        lane_g[i] = gmap[j]
    return G


@numba.njit(inline="always")
def _offset_lanes(args: SolveArgs, t: int, n: int, best: tuple, lanes: tuple) -> int:
    """The states where the stage-1 winner plus offset ``t`` is an input in [u_min, u_max]:
    their lanes to ``act``, the inputs to ``uv``; how many.
    """
    cand, offsets = args.cand, args.offsets
    _, _, _, _, umin, umax, _, _ = _design(args.fx)
    best_j, ok = best[1], best[4]
    act, uv = lanes[2], lanes[7]
    m = 0
    for i in range(n):
        v = cand[best_j[i]] + offsets[t]
        if ok[i] and umin - 1e-12 <= v <= umax + 1e-12:
            act[m] = i
            uv[m] = v
            m += 1
    return m


@numba.njit(inline="always")
def _offset_costs(
    args: SolveArgs,
    a: int,
    m: int,
    sc: tuple,
    best: tuple,
    lanes: tuple,
    out: NDArray[np.float64],
) -> None:
    """Stage 2's costs on the lanes ``act`` of :func:`_offset_lanes`, predicted into ``y``: each
    with its state's stage-1 matrix; a lower cost than the state's best wins (stage 2).
    """
    fx, cols, r = args.fx, args.pt, args.r
    e0, e1, e2 = _heq(fx)
    _, R, P, ueq, _, _, _, _ = _design(fx)
    y, L0 = sc[1], sc[6]
    best_J, _, bx, ts, _ = best
    act, uv = lanes[2], lanes[7]
    for l in range(m):
        i = act[l]
        v = uv[l]
        row = out[a + i]
        z0, z1, z2 = y[0, l] - e0, y[1, l] - e1, y[2, l] - e2
        q = ts[i]
        dv = v - ueq
        J = _cost(L0[i], R, dv, P, z0, z1, z2, _affine(cols, r, q, z0, z1, z2))
        if best_J[i] > J:
            best_J[i] = J
            row[0] = v
            row[7] = 2.0
            bx[0, i], bx[1, i], bx[2, i] = y[0, l], y[1, l], y[2, l]


@numba.njit(inline="always")
def _stage2_block(
    args: SolveArgs,
    a: int,
    n: int,
    in_row: bool,
    sc: tuple,
    best: tuple,
    lanes: tuple,
    out: NDArray[np.float64],
    pt: _JitParams,
) -> None:
    """Stage 2 (ADP-2) on a block: ``v* + w`` with the stage-1 matrix fixed, for the states where
    it is an input; on a row the states with the same stage-1 winner form a group.
    """
    cand, offsets = args.cand, args.offsets
    dt, substeps = _design(args.fx)[7], args.ix[IX_SUBSTEPS]
    h, y, kk, uu = sc[0], sc[1], sc[2], sc[3]
    ident, zeros, act, grp, lane_g, gj, _, uv = lanes
    G = 0
    if in_row and offsets.shape[0] > 0:
        G = _winner_groups(n, best, lanes)
    for t in range(offsets.shape[0]):
        m = _offset_lanes(args, t, n, best, lanes)
        if m == 0:
            continue
        if in_row:
            for g in range(G):
                uu[g] = cand[gj[g]] + offsets[t]
            for l in range(m):
                grp[l] = lane_g[act[l]]
            gsrc, gu, ng, lgrp = zeros, uu, G, grp  # every group's levels 1, 2 are state 0's
        else:  # a group per state
            gsrc, gu, ng, lgrp = act, uv, m, ident
        # one call site: compile time
        _predict_lanes(h, gsrc, gu, ng, act, lgrp, m, dt, substeps, y, kk, pt)
        _offset_costs(args, a, m, sc, best, lanes, out)


@numba.njit(inline="always")
def _store(a: int, n: int, best: tuple, out: NDArray[np.float64]) -> None:
    """The block's best costs and predictions into ``out``'s rows ``a .. a+n-1``."""
    best_J, bx = best[0], best[2]
    for i in range(n):
        row = out[a + i]
        row[1] = best_J[i]
        row[2] = bx[0, i]
        row[3] = bx[1, i]
        row[4] = bx[2, i]


def _solve_kernel(PT: _JitParams) -> Any:
    """The compiled :func:`solve_block` for the plant parameters ``PT`` (see :func:`_kernels`):
    the states in blocks, each through stage 1 (every candidate), the stage-1 winners and
    stage 2.
    """

    @numba.njit(error_model="numpy", cache=JIT_CACHE)
    def _solve_block(
        H: NDArray[np.float64],
        fv: NDArray[np.float64],
        iv: NDArray[np.int64],
        tab: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        args = _unpack_args(fv, iv, tab)
        dt, substeps = _design(args.fx)[7], iv[IX_SUBSTEPS]
        sc = _scratch()
        h, y, kk, uu = sc[0], sc[1], sc[2], sc[3]
        best, lanes = _block_state(args.cand.shape[0])
        ident, zeros = lanes[0], lanes[1]
        a = 0
        while a < H.shape[0]:
            n, in_row = _start_block(H, a, args.fx, sc, best)
            _first_stage(h, n, in_row, kk, PT)
            # a row: one group (lane 0's levels 1 and 2); else a group per state
            ng, grp = (1, zeros) if in_row else (n, ident)
            for j in range(args.cand.shape[0]):  # stage 1: every candidate for every state
                uu[:n] = args.cand[j]
                _predict_lanes(h, ident, uu, ng, ident, grp, n, dt, substeps, y, kk, PT)
                _candidate_costs(args, j, n, sc, best)
            _stage1_winners(args, a, n, sc, best, out)
            _stage2_block(args, a, n, in_row, sc, best, lanes, out, PT)
            _store(a, n, best, out)
            a += n

    return _solve_block


def _value_kernel(PT: _JitParams) -> Any:
    """The compiled :func:`value_block` for the plant parameters ``PT`` (see :func:`_kernels`):
    per block of states, the prediction under ``U`` and its stage-1 cost.
    """

    @numba.njit(error_model="numpy", cache=JIT_CACHE)
    def _value_block(
        H: NDArray[np.float64],
        U: NDArray[np.float64],
        fv: NDArray[np.float64],
        iv: NDArray[np.int64],
        tab: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        args = _unpack_args(fv, iv, tab)
        fx, cols, r, reg_ptr = args.fx, args.pt, args.r, args.reg_ptr
        e0, e1, e2 = _heq(fx)
        substeps = iv[IX_SUBSTEPS]
        Q, R, P, ueq, _, _, _, dt = _design(fx)
        B = BLOCK
        h, y, kk, uu, xs, mins, L0 = _scratch()
        ident = np.arange(B)
        for a in range(0, H.shape[0], B):
            n = min(B, H.shape[0] - a)
            _load(H, a, n, Q, fx, h, L0)
            for i in range(n):
                uu[i] = U[a + i]
            _first_stage(h, n, False, kk, PT)
            _predict_lanes(h, ident, uu, n, ident, ident, n, dt, substeps, y, kk, PT)
            for i in range(n):
                xs[0, i], xs[1, i], xs[2, i] = y[0, i] - e0, y[1, i] - e1, y[2, i] - e2
            _affine_min_lanes(cols, r, reg_ptr[0], reg_ptr[1], xs, n, mins)
            for i in range(n):
                if not (np.isfinite(y[0, i]) and np.isfinite(y[1, i]) and np.isfinite(y[2, i])):
                    out[a + i] = np.inf
                else:
                    out[a + i] = _cost(
                        L0[i], R, uu[i] - ueq, P, xs[0, i], xs[1, i], xs[2, i], mins[i]
                    )

    return _value_block


@functools.lru_cache(maxsize=8)
def _kernels(pp: tuple[float, ...]) -> tuple[Any, Any]:
    """The block kernels (solve, value) compiled for the plant parameters ``pp``
    (:func:`daemon.model._jit.pack`).

    The parameters are compile-time constants of the kernels (their one closure variable;
    the helpers they call take them as an argument and are inlined): the model's choice
    between a square root and a general power (``alpha == 0.5``) is then decided by the
    compiler, and the vectorised loops do not compute the power they do not need. With only
    plain numbers in their closure, the kernels are cached on disk like the module-level
    ones. Each inlined level copies its callees' code at compile time, so the kernels call
    the prediction :func:`_predict_lanes` from as few levels down as they can.
    """
    PT = params_tuple(np.asarray(pp))
    return _solve_kernel(PT), _value_kernel(PT)


def _pp(fv: NDArray[np.float64]) -> tuple[float, ...]:
    return tuple(float(v) for v in fv[FX.span("pp")])


def _check(iv: NDArray[np.int64]) -> None:
    if not supports(iv):
        raise ValueError(
            "the block kernels serve the nonlinear predictor without state constraint"
            " (ADP-1, ADP-2) only"
        )


def value_block(
    H: NDArray[np.float64],
    U: NDArray[np.float64],
    fv: NDArray[np.float64],
    iv: NDArray[np.int64],
    tab: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """``out[i] = L(x_i, U[i]) + V̂(f(x_i, U[i]))``: the stage-1 value of input ``U[i]`` at levels
    ``H[i]``.

    The same floating-point operations as the candidate costs of :func:`solve_block` (``+inf``
    where the prediction is not finite, which the step never chooses), so for ``U[i]`` one of
    the design's candidates it bounds the step's ``J*`` from above up to rounding of the
    minimum (the step's minimum over matrices is the ``fastmath`` one, its final cost the
    strict one). The certificate prunes its grid with this bound.
    """
    _check(iv)
    _kernels(_pp(fv))[1](H, U, fv, iv, tab, out)


def solve_block(
    H: NDArray[np.float64],
    fv: NDArray[np.float64],
    iv: NDArray[np.int64],
    tab: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """:func:`daemon.control._adp_jit.solve` (same arguments, same output) for a controller that
    :func:`supports` accepts.
    """
    _check(iv)
    _kernels(_pp(fv))[0](H, fv, iv, tab, out)
