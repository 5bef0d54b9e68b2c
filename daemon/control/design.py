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

The result is a :class:`Design`, saved as an ``.npz`` with JSON metadata and cached by the
hash of its inputs (:func:`design_key`): the settings, the plant, the set point, the file
layout (:data:`FORMAT_VERSION`) and the algorithm (:data:`ALGORITHM_VERSION`). The code
itself is not hashed, so an edit that leaves the numbers alone keeps every key; an edit
that changes them must raise :data:`ALGORITHM_VERSION` (a known-answer test holds a small
design's numbers to it).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import threading
import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from daemon.config import Section, check, load_section, section_to_dict, setting
from daemon.model import Equilibrium, PlantParams, discretize, linearize

FloatArray = NDArray[np.float64]

__all__ = [
    "AdpSettings",
    "Design",
    "DesignError",
    "FORMAT_VERSION",
    "ALGORITHM_VERSION",
    "load_settings",
    "candidate_inputs",
    "compute_design",
    "design_key",
    "redundant_general",
    "prune_level",
    "save_design",
    "load_design",
    "default_cache_dir",
    "get_design",
    "clear_memory_cache",
]

#: version of the design file layout; part of the cache key
FORMAT_VERSION = 1

#: version of the design's numbers: raise it by hand with any change of this module, its
#: kernels (``_adp_jit``) or the model's linearisation that changes a design computed from
#: the same inputs; part of the cache key, so the cached designs of older versions go unused
ALGORITHM_VERSION = 1


class DesignError(ValueError):
    """A design file that cannot be used (missing, corrupt, wrong version or content hash)."""


@dataclass(frozen=True)
class AdpSettings(Section):
    """``[controller.adp]``: the ADP-MPC design and its online step (one declaration per key
    below; docs/benchmarks/controllers.md gives the measured effect of each choice).

    Δ is much longer than the loop period because the plant's time constants are 40-150 s:
    over one loop period the input has almost no effect, and the horizon N Δ must cover the
    slowest tank. ``add_equilibrium`` lets the quantised inputs hold the set point without
    chattering between two levels. ``hold_margin`` is a switching hysteresis against
    measurement noise; the stability certificate evaluates the memoryless law.
    """

    SECTION = "controller.adp"

    delta: float = setting(
        20.0,
        lo=0.0,
        lo_open=True,
        hi=600.0,
        unit="s",
        allowed="a prediction step in seconds, 0 < delta <= 600 (e.g. 20)",
        doc="prediction step (s); the loop still calls the controller every period",
    )
    levels: int = setting(
        6,
        lo=2,
        hi=64,
        allowed="a number of quantised inputs from 2 to 64 (the paper uses 6)",
        doc="M quantised inputs, evenly spaced on [u_min, u_max]",
    )
    add_equilibrium: bool = setting(
        True, doc="add the set point's equilibrium input to the candidates"
    )
    q: tuple[float, float, float] = setting(
        (1.0, 1.0, 1.0),
        lo=0.0,
        unit="1/m^2",
        allowed="three weights >= 0, not all zero",
        doc="diagonal of Q, weight of the level deviations (1/m^2)",
    )
    r: float = setting(
        0.01,
        lo=0.0,
        lo_open=True,
        unit="1/V^2",
        allowed="a positive weight of the input deviation (1/V^2), e.g. 0.01",
        doc="R, weight of the input deviation (1/V^2)",
    )
    horizon: int = setting(
        10,
        lo=1,
        hi=200,
        allowed="a horizon from 1 to 200 steps of delta (e.g. 10)",
        doc="N, prediction horizon in steps of delta",
    )
    terminal: Literal["q", "lyapunov"] = setting(
        "q", doc='"q" (Q_N = Q) or "lyapunov" (the cost of the free response to infinity)'
    )
    epsilon: float = setting(
        1e-3,
        lo=0.0,
        allowed="a pruning tolerance >= 0 (relative to state_scale), e.g. 1e-3",
        doc="relaxed pruning tolerance, relative to state_scale",
    )
    state_scale: float = setting(
        0.1,
        lo=0.0,
        lo_open=True,
        unit="m",
        allowed="a positive state scale in metres, e.g. 0.1",
        doc="state scale (m) of the pruning bound",
    )
    prune: bool = setting(
        True, doc="prune the tree level by level (false: all M^(N-1) matrices, small N only)"
    )
    prune_test: Literal["structured", "general"] = setting(
        "structured", doc='"structured" or "general" (the paper\'s eigenvalue test)'
    )
    refine_w: int = setting(
        2,
        lo=0,
        hi=1000,
        allowed="a number of ADP-2 samples per side from 0 to 1000",
        doc="ADP-2: samples on each side of the stage-1 winner",
    )
    refine_du: float = setting(
        0.02,
        lo=0.0,
        lo_open=True,
        unit="V",
        allowed="a positive ADP-2 sample spacing in volts, e.g. 0.02",
        doc="ADP-2: spacing of those samples (V)",
    )
    predictor: Literal["nonlinear", "linear"] = setting(
        "nonlinear", doc='"nonlinear" (RK4 over delta) or "linear" (ZOH model)'
    )
    substeps: int = setting(
        2,
        lo=1,
        hi=1000,
        allowed="RK4 sub-steps over delta from 1 to 1000",
        doc="RK4 sub-steps of the nonlinear predictor",
    )
    grid: int = setting(
        21,
        lo=2,
        hi=201,
        allowed="ADP-3 grid points per axis from 2 to 201",
        doc="ADP-3: grid points per axis of the state box",
    )
    regions_per_axis: int = setting(
        2,
        lo=1,
        hi=10,
        allowed="ADP-3 regions per axis from 1 to 10 (z = n^3)",
        doc="ADP-3: regions per axis (z = n^3)",
    )
    region_of: Literal["next", "current"] = setting(
        "next",
        doc='ADP-3: reduced set of the region of the "next" (predicted) or "current" levels',
    )
    margin: float = setting(
        0.005,
        lo=0.0,
        unit="m",
        allowed="a level margin >= 0 in metres, e.g. 0.005",
        doc="ADP-3: predicted levels stay in [0, hmax - margin] (m)",
    )
    hold_margin: float = setting(
        0.01,
        lo=0.0,
        hi=1.0,
        allowed="a relative cost margin from 0 (no hysteresis) to 1, e.g. 0.01",
        doc="keep the previous command while its cost is within this share of the best (0: off)",
    )
    cache_dir: str = setting(
        "", doc='design cache; "" = $TANKD_DESIGN_CACHE or ~/.cache/tankd/designs'
    )

    def validate(self) -> None:
        """The checks that relate several keys: Q not all zero, the tree size, the grid."""
        check(max(self.q) > 0, "controller.adp.q", self.q, "three weights >= 0, not all zero")
        if not self.prune:
            m = self.levels + int(self.add_equilibrium)
            check(
                m ** (self.horizon - 1) <= 2_000_000,
                "controller.adp.prune",
                self.prune,
                f"false only for small trees: {m}^{self.horizon - 1} matrices is too many; "
                "prune, or lower horizon",
            )
        check(
            self.grid - 1 >= self.regions_per_axis,
            "controller.adp.grid",
            self.grid,
            f"at least regions_per_axis + 1 = {self.regions_per_axis + 1} ADP-3 grid points "
            "per axis, so that every region has some",
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (design metadata, hashing)."""
        return section_to_dict(self)


def load_settings(table: Mapping[str, Any]) -> AdpSettings:
    """``[controller.adp]`` from the whole ``[controller]`` table (missing table: defaults)."""
    return load_section(AdpSettings, table.get("adp", {}), "controller.adp")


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


@dataclass(frozen=True, eq=False)
class Design:
    """A computed ADP-MPC design at one set point (immutable; shared by controllers and threads).

    Attributes:
        settings, params, ref: what it was computed from.
        u_levels: ``U_v`` (V), ascending.
        A, B: continuous linearisation at the set point; ``Ad``, ``Bd`` (shape (3,)) its ZOH at Δ.
        Q, QN: stage and terminal state weights; ``R`` the input weight.
        P: the state block shared by the final level (3x3).
        p, r: the final level's affine parts, shape (μ, 3) and (μ,):
            ``P̄_i = [[P, p_i], [p_iᵀ, r_i]]``.
        sequences: the input sequence (indices into ``u_levels``, in time order) of each P̄_i.
        level_sizes: matrices kept after each level (the terminal level first).
        level_candidates: matrices generated at each level before pruning.
        adp3: indices (into p) optimal somewhere on the ADP-3 grid of the state box.
        region_ptr, region_idx: CSR of the per-region subsets (``regions_per_axis³`` regions,
            region ``(i1 * n + i2) * n + i3`` for level bins ``i_k = floor(h_k / hmax * n)``).
        meta: JSON metadata (settings, plant, set point, sizes, μ, design time, key, hash).
    """

    settings: AdpSettings
    params: PlantParams
    ref: Equilibrium
    u_levels: FloatArray
    A: FloatArray
    B: FloatArray
    Ad: FloatArray
    Bd: FloatArray
    Q: FloatArray
    QN: FloatArray
    R: float
    P: FloatArray
    p: FloatArray
    r: FloatArray
    sequences: NDArray[np.int16]
    level_sizes: NDArray[np.int64]
    level_candidates: NDArray[np.int64]
    adp3: NDArray[np.int64]
    region_ptr: NDArray[np.int64]
    region_idx: NDArray[np.int64]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def mu(self) -> int:
        """μ, the number of matrices of the final (pruned) level."""
        return int(len(self.r))

    @property
    def key(self) -> str:
        """The hash of the design's inputs (the cache key)."""
        return str(self.meta["key"])

    def value(
        self, x: ArrayLike, subset: ArrayLike | None = None
    ) -> tuple[FloatArray, NDArray[np.intp]]:
        """``V̂(x) = min_i x̄ᵀ P̄_i x̄`` and the minimising ``i`` for deviations ``x`` of shape (K, 3).

        ``subset`` restricts ``i`` to those indices (e.g. ``self.adp3``). Vectorised numpy.
        """
        x = np.atleast_2d(np.asarray(x, dtype=float))
        idx = np.arange(self.mu) if subset is None else np.asarray(subset, dtype=np.intp)
        aff = 2.0 * x @ self.p[idx].T + self.r[idx][None, :]
        j = np.argmin(aff, axis=1)
        quad = np.einsum("ki,ij,kj->k", x, self.P, x)
        return quad + aff[np.arange(len(x)), j], idx[j]

    def rounding_slack(self) -> float:
        """Slack for rounding when two sums of the ADP cost's terms are compared.

        It is 1e-12 of a bound on the terms.

        The terms (``xᵀQx``, ``R dv²``, ``xᵀPx``, ``2 pᵀx``, ``r``, levels anywhere in the
        box) round by a few units in the last place of the largest; a thousand times that.
        Used where a bound lets work be skipped without changing the result.
        """
        hmax = self.params.hmax
        span = 3.0 * hmax * hmax
        terms = (
            (np.abs(self.Q).sum() + np.abs(self.P).sum()) * span
            + self.R * (self.params.u_max - self.params.u_min) ** 2
            + 2.0 * float(np.abs(self.p).sum(axis=1).max()) * hmax
            + float(np.abs(self.r).max())
        )
        return 1e-12 * float(terms)

    def value_nonnegative(self) -> bool:
        """Whether every ``P̄_i`` is PSD (to :meth:`rounding_slack`), so that ``V̂ >= 0``."""
        lam = min(
            float(
                np.linalg.eigvalsh(
                    np.block(
                        [[self.P, self.p[i, :, None]], [self.p[i, None, :], self.r[i, None, None]]]
                    )
                )[0]
            )
            for i in range(self.mu)
        )
        return lam >= -self.rounding_slack()

    def arrays(self) -> dict[str, np.ndarray]:
        """The numeric content by name (what the ``.npz`` holds)."""
        return {
            "u_levels": self.u_levels,
            "A": self.A,
            "B": self.B,
            "Ad": self.Ad,
            "Bd": self.Bd,
            "Q": self.Q,
            "QN": self.QN,
            "R": np.array([self.R]),
            "P": self.P,
            "p": self.p,
            "r": self.r,
            "sequences": self.sequences,
            "level_sizes": self.level_sizes,
            "level_candidates": self.level_candidates,
            "adp3": self.adp3,
            "region_ptr": self.region_ptr,
            "region_idx": self.region_idx,
        }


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


def _content_hash(arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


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
        "content_sha256": _content_hash(design.arrays()),
    }


# --------------------------------------------------------------------------------------
# Design files: a deterministic zip of .npy arrays plus meta.json (readable by np.load)

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def save_design(design: Design, path: str | Path) -> Path:
    """Write ``design`` to ``path`` (``.npz``), atomically; the same design gives the same bytes."""
    path = Path(path)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in sorted(design.arrays().items()):
            data = io.BytesIO()
            np.lib.format.write_array(data, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", _ZIP_TIME), data.getvalue())
        zf.writestr(
            zipfile.ZipInfo("meta.json", _ZIP_TIME),
            json.dumps(design.meta, sort_keys=True, indent=1),
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return path


def load_design(path: str | Path) -> Design:
    """Read a design file, checking its format version and content hash (:class:`DesignError`)."""
    path = Path(path)
    meta, arrays = _read_design_file(path)
    try:
        settings = load_section(AdpSettings, meta["settings"], "controller.adp")
        params = PlantParams.from_mapping(meta["plant"])
    except (TypeError, ValueError) as exc:
        raise DesignError(f"design file {str(path)!r} has unusable metadata: {exc}") from None
    sp = meta["setpoint"]
    h1, h2, h3 = (float(v) for v in sp["h"])
    ref = Equilibrium(
        h=(h1, h2, h3),
        u=float(sp["u"]),
        q=float(sp["q"]),
        tank=int(sp.get("tank", 0)),
    )
    return Design(
        settings=settings,
        params=params,
        ref=ref,
        meta=meta,
        R=float(arrays.pop("R")[0]),
        **arrays,
    )


def _read_design_file(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The metadata and the arrays of a design file, its format and content hash checked."""
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("meta.json"))
            arrays = {
                n[:-4]: np.lib.format.read_array(io.BytesIO(zf.read(n)), allow_pickle=False)
                for n in zf.namelist()
                if n.endswith(".npy")
            }
    except FileNotFoundError:
        raise DesignError(
            f"design file {str(path)!r} does not exist; create it with 'tankd design -o {path}'"
        ) from None
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise DesignError(
            f"design file {str(path)!r} is not a tankd design ({exc}); "
            "recreate it with 'tankd design'"
        ) from None
    if meta.get("format") != FORMAT_VERSION:
        raise DesignError(
            f"design file {str(path)!r} has format {meta.get('format')!r}, "
            f"this tankd reads format {FORMAT_VERSION}; "
            "recreate it with 'tankd design'"
        )
    if _content_hash(arrays) != meta.get("content_sha256"):
        raise DesignError(
            f"design file {str(path)!r} is corrupt (content hash mismatch); "
            "recreate it with 'tankd design'"
        )
    return meta, arrays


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


_memo: dict[str, Design] = {}
_memo_lock = threading.Lock()
_key_locks: dict[str, threading.Lock] = {}


def get_design(
    params: PlantParams, ref: Equilibrium, settings: AdpSettings, progress: ProgressFn | None = None
) -> Design:
    """The design for ``ref``: from memory, else the cache directory, else computed and cached.

    Thread-safe; concurrent requests for the same key compute once. A cache file that
    cannot be read is recomputed and replaced; a cache directory that cannot be written
    only costs the recomputation next time.
    """
    key = design_key(params, ref, settings)
    with _memo_lock:
        hit = _memo.get(key)
        if hit is not None:
            return hit
        lock = _key_locks.setdefault(key, threading.Lock())
    with lock:
        with _memo_lock:
            hit = _memo.get(key)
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
        return design


def clear_memory_cache() -> None:
    """Forget the in-process designs (the directory cache stays)."""
    with _memo_lock:
        _memo.clear()
