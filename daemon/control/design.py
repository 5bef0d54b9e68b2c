"""Offline design of the ADP-MPC controller: the pruned switching tree of Riccati matrices.

At a set point (an :class:`~daemon.model.Equilibrium`) the plant is linearised exactly and
discretised (ZOH) over the prediction step Δ, in deviation coordinates
``x = h - h_eq``, ``dv = v - u_eq``. With the quantised inputs ``U_v = {v_1..v_M}`` the
linear model becomes a switched affine system on ``x̄ = [x; 1]``::

    x̄+ = Ā_σ x̄,   Ā_σ = [[A, B dv_σ], [0, 1]],   Q̄_σ = blkdiag(Q, R dv_σ²)

and every input sequence σ has the quadratic cost-to-go ``x̄ᵀ P̄ x̄`` with the Riccati
recursion ``P̄ = Q̄_σ + Ā_σᵀ P̄' Ā_σ`` from the terminal ``P̄_N = blkdiag(Q_N, 0)``.

Structure. Write ``P̄ = [[P, p], [pᵀ, r]]``. The recursion splits into::

    P = Q + Aᵀ P' A                       (the same for every sequence of a level)
    p = Aᵀ (P' b_σ + p'),   b_σ = B dv_σ
    r = r' + R dv_σ² + b_σᵀ P' b_σ + 2 p'ᵀ b_σ

so all matrices of one level share their state block ``P``, and a level is stored as one
3x3 matrix plus ``μ`` affine parts ``(p_i, r_i)``. The value is
``V(x) = xᵀ P x + min_i (2 p_iᵀ x + r_i)``.

Pruning (the paper's Lemma 2, applied level by level as in Zhang-Hu-Abate's relaxed
pruning). ``ε`` is relative to a state scale ``s`` (metres): with ``z = [x / s; 1]``,
``P̄_j`` is dropped when a kept ``P̄_i`` satisfies ``x̄ᵀ P̄_i x̄ ≤ x̄ᵀ P̄_j x̄ + ε ‖z‖²`` for
every ``x̄``, i.e. ``D (P̄_j - P̄_i) D + ε I ⪰ 0`` with ``D = diag(s, s, s, 1)``. Because
the state blocks are equal, that matrix is ``[[ε I, s d], [s dᵀ, ε + δr]]`` with
``d = p_j - p_i`` and ``δr = r_j - r_i``, which is PSD iff ``ε + δr ≥ 0`` and
``ε (ε + δr) ≥ s² ‖d‖²``: a test on 4 numbers instead of an eigenvalue problem
(``prune_level(..., test="structured")``, compiled). The general eigenvalue test
(:func:`redundant_general`) stays as the reference. Every dropped matrix is dominated by one
that is kept for good, so pruning one level adds at most ``ε ‖z‖²`` at that level; over the
tree the pruned value exceeds the exact one by at most ``ε Σ_l ‖z_l‖²`` along the exact optimal
trajectory (and is never below it).

ADP-3 (paper section 5). Of the final set, keep the matrices that are optimal at some
point of a grid of the state box ``[0, hmax]³`` (minus the set point), and per region
(the box split into ``regions_per_axis³`` boxes) those optimal on that region's grid.

The result is a :class:`~daemon.control.design_file.Design`, saved as an ``.npz`` with JSON
metadata (:mod:`daemon.control.design_file`) and cached by the hash of its inputs
(:func:`design_key`): the settings (:mod:`daemon.control.adp_settings`), the plant, the set
point, the file layout (:data:`~daemon.control.design_file.FORMAT_VERSION`) and the
algorithm (:data:`ALGORITHM_VERSION`). The code
itself is not hashed, so an edit that leaves the numbers alone keeps every key; an edit
that changes them must raise :data:`ALGORITHM_VERSION` (a known-answer test holds a small
design's numbers to it).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.control.adp_settings import AdpSettings
from daemon.control.design_file import (
    FORMAT_VERSION,
    Design,
    DesignError,
    content_hash,
    load_design,
    save_design,
)
from daemon.model import Equilibrium, PlantParams, discretize, linearize

FloatArray = NDArray[np.float64]

__all__ = [
    "ALGORITHM_VERSION",
    "candidate_inputs",
    "compute_design",
    "design_key",
    "redundant_general",
    "prune_level",
    "default_cache_dir",
    "get_design",
    "clear_memory_cache",
    "MEMO_DESIGNS",
]

#: version of the design's numbers: raise it by hand with any change of this module, its
#: kernels (``_adp_jit``) or the model's linearisation that changes a design computed from
#: the same inputs; part of the cache key, so the cached designs of older versions go unused
ALGORITHM_VERSION = 1


def candidate_inputs(settings: AdpSettings, params: PlantParams, ref: Equilibrium) -> FloatArray:
    """``U_v``: M levels on [u_min, u_max], plus ``u_eq`` if ``add_equilibrium``; ascending."""
    levels = np.linspace(params.u_min, params.u_max, settings.levels)
    if settings.add_equilibrium and not np.any(np.abs(levels - ref.u) < 1e-9):
        levels = np.sort(np.append(levels, ref.u))
    return levels


# --------------------------------------------------------------------------------------
# Pruning


def _full_matrices(P: FloatArray, p: FloatArray, r: FloatArray) -> FloatArray:
    """Stack the augmented matrices ``[[P, p], [pᵀ, r]]`` (shape (k, 4, 4))."""
    k = len(r)
    out = np.empty((k, 4, 4))
    out[:, :3, :3] = P
    out[:, :3, 3] = p
    out[:, 3, :3] = p
    out[:, 3, 3] = r
    return out


def redundant_general(Pbar_j: FloatArray, Pbar_kept: FloatArray, eps: float, scale: float) -> bool:
    """The paper's Lemma 2 test by eigenvalues: ``λ_min(D (P̄_j - P̄_i) D + ε I) ≥ 0``, some kept i.

    Works for any symmetric matrices (no shared block assumed); the reference for
    the structured test. A relative tolerance of 1e-12 absorbs round-off.
    """
    if len(Pbar_kept) == 0:
        return False
    D = np.array([scale, scale, scale, 1.0])
    diff = (Pbar_j[None] - Pbar_kept) * D[None, :, None] * D[None, None, :]
    diff = diff + eps * np.eye(4)[None]
    lam = np.linalg.eigvalsh(diff)[:, 0]
    tol = 1e-12 * max(1.0, float(np.max(np.abs(Pbar_j))))
    return bool(np.any(lam >= -tol))


def prune_level(
    P: FloatArray, p: FloatArray, r: FloatArray, eps: float, scale: float, test: str = "structured"
) -> NDArray[np.intp]:
    """Indices of the matrices kept by relaxed pruning of one level (ascending ``r`` order first).

    Candidates are visited in ascending ``r`` (the cost at the set point), so that cheap
    matrices are kept first; a candidate is dropped if a matrix already kept (and kept for
    good) dominates it within ε. Returns the kept indices into ``p``/``r``, sorted.
    """
    order = np.argsort(r, kind="stable")
    if test == "structured":
        return np.sort(order[_prune_structured(p[order], r[order], float(eps), float(scale))])
    full = _full_matrices(P, p, r)
    kept: list[int] = []
    for j in order:
        if not redundant_general(full[j], full[kept], eps, scale):
            kept.append(int(j))
    return np.sort(np.asarray(kept, dtype=np.intp))


def _prune_structured(p: FloatArray, r: FloatArray, eps: float, scale: float) -> NDArray[np.intp]:
    """Greedy structured pruning of candidates already in visiting order; the kept positions."""
    from daemon.control import _adp_jit

    return _adp_jit.prune_structured(np.ascontiguousarray(p), np.ascontiguousarray(r), eps, scale)


# --------------------------------------------------------------------------------------
# The design


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def design_key(params: PlantParams, ref: Equilibrium, settings: AdpSettings) -> str:
    """SHA-256 of all a design depends on: settings but ``cache_dir``, plant, set point, and
    the versions of the file layout and of the algorithm."""
    s = settings.to_dict()
    s.pop("cache_dir")
    inputs = {
        "format": FORMAT_VERSION,
        "algorithm": ALGORITHM_VERSION,
        "settings": s,
        "plant": params.to_dict(),
        "h": list(ref.h),
        "u": ref.u,
    }
    return hashlib.sha256(_canonical(inputs)).hexdigest()


ProgressFn = Callable[[int, int, int], None]


def _terminal_weight(settings: AdpSettings, Ad: FloatArray, Q: FloatArray) -> FloatArray:
    if settings.terminal == "q":
        return Q.copy()
    from scipy.linalg import solve_discrete_lyapunov

    QN = solve_discrete_lyapunov(Ad.T, Q)  # QN = Adᵀ QN Ad + Q
    return 0.5 * (QN + QN.T)


def _region_subsets(
    p: FloatArray, r: FloatArray, params: PlantParams, ref: Equilibrium, grid: int, n: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """ADP-3 subsets: indices optimal on the grid of the box, and per region (CSR)."""
    axis = np.linspace(0.0, params.hmax, grid)
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    x = g - ref.h_arr
    best = np.empty(len(x), dtype=np.int64)
    for a in range(0, len(x), 4096):
        best[a : a + 4096] = np.argmin(2.0 * x[a : a + 4096] @ p.T + r[None, :], axis=1)
    whole = np.unique(best)
    # closed region boxes: a grid point on a boundary belongs to every region that touches it
    edges = np.linspace(0.0, params.hmax, n + 1)
    tol = 1e-12 * params.hmax
    ptr = [0]
    idx: list[np.ndarray] = []
    for i1 in range(n):
        for i2 in range(n):
            for i3 in range(n):
                lo = edges[[i1, i2, i3]] - tol
                hi = edges[[i1 + 1, i2 + 1, i3 + 1]] + tol
                inside = np.all((g >= lo) & (g <= hi), axis=1)
                sub = np.unique(best[inside])
                idx.append(sub)
                ptr.append(ptr[-1] + len(sub))
    return whole, np.asarray(ptr, dtype=np.int64), np.concatenate(idx).astype(np.int64)


def compute_design(
    params: PlantParams, ref: Equilibrium, settings: AdpSettings, progress: ProgressFn | None = None
) -> Design:
    """Compute the design at set point ``ref`` (no cache; see :func:`get_design`).

    ``progress(level, levels, size)`` is called after each level of the tree.
    """
    t0 = time.perf_counter()
    lin = linearize(params, ref.h, ref.u)
    Ad, Bd, _ = discretize(lin.A, lin.B, settings.delta)
    Bd = Bd[:, 0].copy()
    u_levels = candidate_inputs(settings, params, ref)
    dv = u_levels - ref.u
    Q = np.diag(np.asarray(settings.q, dtype=float))
    R = float(settings.r)
    QN = _terminal_weight(settings, Ad, Q)
    P, p, r, seq, sizes, cands = _tree(settings, Ad, dv[:, None] * Bd[None, :], dv, Q, QN, progress)
    adp3, rptr, ridx = _region_subsets(p, r, params, ref, settings.grid, settings.regions_per_axis)
    elapsed = time.perf_counter() - t0
    design = Design(
        settings=settings,
        params=params,
        ref=ref,
        u_levels=u_levels,
        A=lin.A,
        B=lin.B,
        Ad=Ad,
        Bd=Bd,
        Q=Q,
        QN=QN,
        R=R,
        P=P,
        p=p,
        r=r,
        sequences=seq,
        level_sizes=np.asarray(sizes, dtype=np.int64),
        level_candidates=np.asarray(cands, dtype=np.int64),
        adp3=adp3,
        region_ptr=rptr,
        region_idx=ridx,
    )
    design.meta.update(_metadata(design, sizes, cands, elapsed))
    return design


def _tree(
    settings: AdpSettings,
    Ad: FloatArray,
    b: FloatArray,
    dv: FloatArray,
    Q: FloatArray,
    QN: FloatArray,
    progress: ProgressFn | None,
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.int16], list[int], list[int]]:
    """The pruned tree from the terminal weight back over ``horizon - 1`` levels: the final
    level's state block, affine parts and sequences, and each level's size after and before
    pruning. ``b`` holds ``B dv_σ`` per input."""
    P = QN
    p = np.zeros((1, 3))
    r = np.zeros(1)
    seq = np.zeros((1, 0), dtype=np.int16)
    sizes, cands = [1], [1]
    levels, Rdv2 = settings.horizon - 1, float(settings.r) * dv**2
    for level in range(1, levels + 1):
        p, r, seq = _extend(P, p, r, seq, b, Rdv2, Ad)
        P = Q + Ad.T @ P @ Ad
        P = 0.5 * (P + P.T)
        cands.append(len(r))
        if settings.prune:
            keep = prune_level(P, p, r, settings.epsilon, settings.state_scale, settings.prune_test)
            p, r, seq = p[keep], r[keep], seq[keep]
        p, r, seq = np.ascontiguousarray(p), np.ascontiguousarray(r), np.ascontiguousarray(seq)
        sizes.append(len(r))
        if progress is not None:
            progress(level, levels, len(r))
    return P, p, r, seq, sizes, cands


def _extend(
    P: FloatArray,
    p: FloatArray,
    r: FloatArray,
    seq: NDArray[np.int16],
    b: FloatArray,
    Rdv2: FloatArray,
    Ad: FloatArray,
) -> tuple[FloatArray, FloatArray, NDArray[np.int16]]:
    """One level deeper: every kept sequence preceded by each input (the affine parts of the
    Riccati recursion, before pruning); ``b`` holds ``B dv_σ`` per input, ``Rdv2`` ``R dv_σ²``."""
    n, m = len(r), len(b)
    Pb = b @ P  # (m, 3): (P b_σ)ᵀ
    p_new = (p[:, None, :] + Pb[None, :, :]) @ Ad  # Aᵀ (P' b_σ + p'), rows
    r_new = r[:, None] + (Rdv2 + np.sum(Pb * b, axis=1))[None, :] + 2.0 * (p @ b.T)
    seq_new = np.concatenate(
        [
            np.broadcast_to(np.arange(m, dtype=np.int16)[None, :, None], (n, m, 1)),
            np.broadcast_to(seq[:, None, :], (n, m, seq.shape[1])),
        ],
        axis=2,
    )
    return p_new.reshape(-1, 3), r_new.reshape(-1), seq_new.reshape(-1, seq.shape[1] + 1)


def _metadata(design: Design, sizes: list[int], cands: list[int], elapsed: float) -> dict[str, Any]:
    """The JSON metadata saved with a design (its key, inputs, tree sizes and content hash)."""
    settings, params, ref = design.settings, design.params, design.ref
    return {
        "format": FORMAT_VERSION,
        "algorithm": ALGORITHM_VERSION,
        "key": design_key(params, ref, settings),
        "settings": settings.to_dict(),
        "plant": params.to_dict(),
        "setpoint": {"h": list(ref.h), "u": ref.u, "q": ref.q, "tank": ref.tank},
        "u_levels": [float(v) for v in design.u_levels],
        "level_sizes": [int(v) for v in sizes],
        "level_candidates": [int(v) for v in cands],
        "mu": int(len(design.r)),
        "mu_adp3": int(len(design.adp3)),
        "regions": int(settings.regions_per_axis**3),
        "region_sizes": [int(v) for v in np.diff(design.region_ptr)],
        "design_time_s": elapsed,
        "content_sha256": content_hash(design.arrays()),
    }


# --------------------------------------------------------------------------------------
# Cache by hash


def default_cache_dir() -> Path:
    """The design cache folder.

    ``$TANKD_DESIGN_CACHE``, else ``$XDG_CACHE_HOME/tankd/designs``, else ~/.cache/tankd/designs.
    """
    env = os.environ.get("TANKD_DESIGN_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tankd" / "designs"


#: designs kept in memory, the most recently used (tens of kB each): a speed cache in front
#: of the directory cache, so that a set point used again is not reloaded, bounded so that a
#: service whose set point changes for months does not grow
MEMO_DESIGNS = 32

_memo: OrderedDict[str, Design] = OrderedDict()
_memo_lock = threading.Lock()
_key_locks: dict[str, threading.Lock] = {}


def get_design(
    params: PlantParams, ref: Equilibrium, settings: AdpSettings, progress: ProgressFn | None = None
) -> Design:
    """The design for ``ref``: from memory (the :data:`MEMO_DESIGNS` most recently used), else
    the cache directory, else computed and cached.

    Thread-safe; concurrent requests for the same key compute once. A cache file that
    cannot be read is recomputed and replaced; a cache directory that cannot be written
    only costs the recomputation next time.
    """
    key = design_key(params, ref, settings)
    with _memo_lock:
        hit = _memo_hit(key)
        if hit is not None:
            return hit
        lock = _key_locks.setdefault(key, threading.Lock())
    with lock:
        with _memo_lock:
            hit = _memo_hit(key)
        if hit is not None:
            return hit
        cache = Path(settings.cache_dir) if settings.cache_dir else default_cache_dir()
        path = cache / f"{key}.npz"
        design: Design | None = None
        if path.exists():
            try:
                design = load_design(path)
            except DesignError:
                design = None
        if design is None or design.key != key:
            design = compute_design(params, ref, settings, progress)
            with contextlib.suppress(OSError):  # a read-only cache still gives the design
                save_design(design, path)
        with _memo_lock:
            _memo[key] = design
            while len(_memo) > MEMO_DESIGNS:
                _memo.popitem(last=False)
            _key_locks.pop(key, None)
        return design


def _memo_hit(key: str) -> Design | None:
    """The memoized design of ``key``, now the most recently used (None: not in memory).
    Called with ``_memo_lock`` held."""
    hit = _memo.get(key)
    if hit is not None:
        _memo.move_to_end(key)
    return hit


def clear_memory_cache() -> None:
    """Forget the in-process designs (the directory cache stays)."""
    with _memo_lock:
        _memo.clear()
