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
(:func:`redundant_general`) stays as the reference. Every dropped matrix is dominated by one that is kept for good,
so pruning one level adds at most ``ε ‖z‖²`` at that level; over the tree the pruned
value exceeds the exact one by at most ``ε Σ_l ‖z_l‖²`` along the exact optimal
trajectory (and is never below it).

ADP-3 (paper section 5). Of the final set, keep the matrices that are optimal at some
point of a grid of the state box ``[0, hmax]³`` (minus the set point), and per region
(the box split into ``regions_per_axis³`` boxes) those optimal on that region's grid.

The result is a :class:`Design`, saved as an ``.npz`` with JSON metadata and cached by the
hash of its inputs (:func:`get_design`).
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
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

from daemon.config import ConfigError, load_section, section_to_dict
from daemon.model import Equilibrium, PlantParams, discretize, linearize

FloatArray = NDArray[np.float64]

__all__ = [
    "AdpSettings",
    "Design",
    "DesignError",
    "FORMAT_VERSION",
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


class DesignError(ValueError):
    """A design file that cannot be used (missing, corrupt, wrong version or content hash)."""


@dataclass(frozen=True)
class AdpSettings:
    """``[controller.adp]``: the ADP-MPC design and online settings (defaults in brackets).

    Attributes:
        delta: prediction step Δ in seconds [20.0]; the tree and the predictor step over Δ,
            the loop still calls the controller every 10 ms. The plant's time constants are
            40-150 s: a Δ of the loop period sees almost no effect of the input. Measured
            (S1 ISE of ADP-2, N = 10): Δ = 2 s 398, 5 s 366, 10 s 353, 20 s 352.5; at 20 s
            the horizon N Δ = 200 s covers the slowest tank and S3 has no chatter.
        levels: M, the number of quantised inputs, evenly spaced on [u_min, u_max] [6].
        add_equilibrium: add the set point's equilibrium input u_eq to U_v [true]; without it
            the plain levels cannot hold the set point: S3 then has a 3.8 mm mean offset and
            30 (ADP-1) to 59 (ADP-2) input changes per second; with it, none.
        q: diagonal of Q, weight of the level deviations (1/m²) [(1, 1, 1)].
        r: R, weight of the input deviation v - u_eq (1/V²) [0.01]; Q = I weighs the levels
            as the ISE does, and R = 0.01 makes 0.1 V of input cost as much as 1 cm of
            level: larger R slows S1 (R = 0.1: ISE +3.5 % at Δ = 20 s), smaller R gains nothing.
        horizon: N, prediction horizon in steps of Δ [10]; the tree has N - 1 levels.
        terminal: ``"q"`` (Q_N = Q, the paper) or ``"lyapunov"`` (Q_N solves
            Q_N = AᵀQ_N A + Q: the cost of the free response to infinity) ["q"]; the
            Lyapunov weight lowers S1 ISE by 0.4 % but raises TV(u) from 3 to 82 V.
        epsilon: ε of the relaxed pruning, relative to ``state_scale`` [1e-3]; measured at
            Δ = 20 s: ε = 1e-4 keeps μ = 356, 3e-4 118, 1e-3 35 matrices, with S1 ISE
            within 0.1 % of each other.
        state_scale: s (m), the scale of x in ‖[x / s; 1]‖² of the ε bound [0.1].
        prune: prune level by level [true]; false keeps all M^(N-1) matrices (small N only).
        prune_test: ``"structured"`` (shared state block, exact and fast) or ``"general"``
            (the paper's eigenvalue test; the reference) ["structured"].
        refine_w: W, ADP-2 samples on each side of the stage-1 winner [2].
        refine_du: Δu (V), spacing of the ADP-2 samples [0.02]; W Δu = 0.04 V spans most of
            half the spacing of the paper's 6 levels (0.092 V). A finer Δu = 0.01 with
            W = 5 chatters on measurement noise in S3 (7 changes/s at Δ = 20 s).
        predictor: ``"nonlinear"`` (RK4 of the model over Δ) or ``"linear"`` (the ZOH model)
            ["nonlinear"]; measured: linear gives a 0.9 % lower S1 ISE (the tree is linear
            too) and the same S3.
        substeps: RK4 sub-steps of the nonlinear predictor over Δ [2]; at Δ = 20 s the
            prediction error against 200 sub-steps is below 1.1 mm at the 99th percentile
            of the box (largest near empty tanks); 1 or 2 give the same closed loop.
        grid: ADP-3 grid points per axis of the state box [21].
        regions_per_axis: ADP-3 region split; z = regions_per_axis³ boxes [2].
        region_of: ADP-3 subset of the region of the ``"next"`` (predicted) levels, where
            the value is evaluated, or of the ``"current"`` levels (the paper) ["next"].
        margin: ADP-3 keeps predicted levels in [0, hmax - margin] (m) [0.005].
        hold_margin: switching hysteresis, relative [0.01]: the command stays at the
            previous one while that one's cost ``L(x, v) + V̂(f(x, v))`` at the current
            state is within ``hold_margin`` x |J*| of the best; 0 is the paper's memoryless
            law. Measured (ADP-2): S2 goes from 3162 input changes (20.7/s over the last
            50 s, flipping between u_eq and u_eq + Δu on the noise) to 8, S1 from 122 to 7,
            with ISE 1.0–1.2 % lower; S3 is unchanged (no change, no offset). The stability
            certificate evaluates the memoryless law.
        cache_dir: design cache directory; "" means ``$TANKD_DESIGN_CACHE`` or the user
            cache (``$XDG_CACHE_HOME`` or ~/.cache)/tankd/designs [""].
    """

    delta: float = 20.0
    levels: int = 6
    add_equilibrium: bool = True
    q: tuple[float, float, float] = (1.0, 1.0, 1.0)
    r: float = 0.01
    horizon: int = 10
    terminal: Literal["q", "lyapunov"] = "q"
    epsilon: float = 1e-3
    state_scale: float = 0.1
    prune: bool = True
    prune_test: Literal["structured", "general"] = "structured"
    refine_w: int = 2
    refine_du: float = 0.02
    predictor: Literal["nonlinear", "linear"] = "nonlinear"
    substeps: int = 2
    grid: int = 21
    regions_per_axis: int = 2
    region_of: Literal["next", "current"] = "next"
    margin: float = 0.005
    hold_margin: float = 0.01
    cache_dir: str = ""

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise ConfigError(
                    f"controller.adp.{key} = {getattr(self, key)!r} is not allowed: {allowed}"
                )

        # frozen dataclass built directly (not only through load_section): coerce and check
        for key in ("delta", "r", "epsilon", "state_scale", "refine_du", "margin", "hold_margin"):
            v = getattr(self, key)
            need(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                key,
                "a finite number",
            )
            object.__setattr__(self, key, float(v))
        for key in ("levels", "horizon", "refine_w", "substeps", "grid", "regions_per_axis"):
            v = getattr(self, key)
            need(isinstance(v, int) and not isinstance(v, bool), key, "a whole number")
        need(
            0.0 < self.delta <= 600.0,
            "delta",
            "a prediction step in seconds, 0 < delta <= 600 (e.g. 20)",
        )
        need(
            2 <= self.levels <= 64,
            "levels",
            "a number of quantised inputs from 2 to 64 (the paper uses 6)",
        )
        need(isinstance(self.add_equilibrium, bool), "add_equilibrium", "true or false")
        q = self.q
        need(
            isinstance(q, (tuple, list))
            and len(q) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in q),
            "q",
            "three numbers, the diagonal of Q (1/m^2)",
        )
        object.__setattr__(self, "q", tuple(float(v) for v in q))
        need(
            all(math.isfinite(v) and v >= 0 for v in self.q) and max(self.q) > 0,
            "q",
            "three weights >= 0, not all zero",
        )
        need(self.r > 0, "r", "a positive weight of the input deviation (1/V^2), e.g. 0.01")
        need(
            1 <= self.horizon <= 200, "horizon", "a horizon from 1 to 200 steps of delta (e.g. 10)"
        )
        need(self.terminal in ("q", "lyapunov"), "terminal", "choose one of 'q', 'lyapunov'")
        need(
            self.epsilon >= 0,
            "epsilon",
            "a pruning tolerance >= 0 (relative to state_scale), e.g. 1e-3",
        )
        need(self.state_scale > 0, "state_scale", "a positive state scale in metres, e.g. 0.1")
        need(isinstance(self.prune, bool), "prune", "true or false")
        if not self.prune:
            m = self.levels + int(self.add_equilibrium)
            need(
                m ** (self.horizon - 1) <= 2_000_000,
                "prune",
                f"false only for small trees: {m}^{self.horizon - 1} matrices is too many; prune, or lower horizon",
            )
        need(
            self.prune_test in ("structured", "general"),
            "prune_test",
            "choose one of 'structured', 'general'",
        )
        need(
            0 <= self.refine_w <= 1000,
            "refine_w",
            "a number of ADP-2 samples per side from 0 to 1000",
        )
        need(self.refine_du > 0, "refine_du", "a positive ADP-2 sample spacing in volts, e.g. 0.02")
        need(
            self.predictor in ("nonlinear", "linear"),
            "predictor",
            "choose one of 'nonlinear', 'linear'",
        )
        need(1 <= self.substeps <= 1000, "substeps", "RK4 sub-steps over delta from 1 to 1000")
        need(2 <= self.grid <= 201, "grid", "ADP-3 grid points per axis from 2 to 201")
        need(
            1 <= self.regions_per_axis <= 10,
            "regions_per_axis",
            "ADP-3 regions per axis from 1 to 10 (z = n^3)",
        )
        need(
            self.grid - 1 >= self.regions_per_axis,
            "grid",
            f"at least regions_per_axis + 1 = {self.regions_per_axis + 1} ADP-3 grid points per axis, so that every region has some",
        )
        need(self.region_of in ("next", "current"), "region_of", "choose one of 'next', 'current'")
        need(self.margin >= 0, "margin", "a level margin >= 0 in metres, e.g. 0.005")
        need(
            0.0 <= self.hold_margin <= 1.0,
            "hold_margin",
            "a relative cost margin from 0 (no hysteresis) to 1, e.g. 0.01",
        )
        need(
            isinstance(self.cache_dir, str),
            "cache_dir",
            "a directory path string ('' for the default)",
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
    """The paper's Lemma 2 test by eigenvalues: ``λ_min(D (P̄_j - P̄_i) D + ε I) ≥ 0`` for some kept i.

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
    """Greedy structured pruning over candidates already in visiting order; returns kept positions."""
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
        p, r: the final level's affine parts, shape (μ, 3) and (μ,): ``P̄_i = [[P, p_i], [p_iᵀ, r_i]]``.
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
        """Slack for rounding when two sums of the ADP cost's terms are compared: 1e-12 of a bound on the terms.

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
        """Whether every ``P̄_i`` is positive semidefinite (to :meth:`rounding_slack`), so that ``V̂ >= 0``."""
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


@functools.lru_cache(maxsize=1)
def _code_hash() -> str:
    """Hash of the code a design comes from (this module, its kernels, the model): an edit invalidates the cache."""
    import daemon.model
    from daemon.control import _adp_jit

    h = hashlib.sha256()
    for mod_file in (__file__, _adp_jit.__file__, daemon.model.__file__):
        h.update(Path(mod_file).read_bytes())
    return h.hexdigest()


def design_key(params: PlantParams, ref: Equilibrium, settings: AdpSettings) -> str:
    """SHA-256 of everything a design depends on: settings but ``cache_dir``, plant, set point, code."""
    s = settings.to_dict()
    s.pop("cache_dir")
    inputs = {
        "format": FORMAT_VERSION,
        "code": _code_hash(),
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
    m = len(u_levels)
    Q = np.diag(np.asarray(settings.q, dtype=float))
    R = float(settings.r)
    QN = _terminal_weight(settings, Ad, Q)
    b = dv[:, None] * Bd[None, :]  # (m, 3): B dv_σ
    P = QN
    p = np.zeros((1, 3))
    r = np.zeros(1)
    seq = np.zeros((1, 0), dtype=np.int16)
    sizes = [1]
    cands = [1]
    levels = settings.horizon - 1
    for level in range(1, levels + 1):
        Pb = b @ P  # (m, 3): (P b_σ)ᵀ
        p_new = (p[:, None, :] + Pb[None, :, :]) @ Ad  # Aᵀ (P' b_σ + p'), rows
        r_new = r[:, None] + (R * dv**2 + np.sum(Pb * b, axis=1))[None, :] + 2.0 * (p @ b.T)
        seq_new = np.concatenate(
            [
                np.broadcast_to(np.arange(m, dtype=np.int16)[None, :, None], (len(r), m, 1)),
                np.broadcast_to(seq[:, None, :], (len(r), m, seq.shape[1])),
            ],
            axis=2,
        )
        P = Q + Ad.T @ P @ Ad
        P = 0.5 * (P + P.T)
        p, r, seq = p_new.reshape(-1, 3), r_new.reshape(-1), seq_new.reshape(-1, level)
        cands.append(len(r))
        if settings.prune:
            keep = prune_level(P, p, r, settings.epsilon, settings.state_scale, settings.prune_test)
            p, r, seq = p[keep], r[keep], seq[keep]
        p, r, seq = np.ascontiguousarray(p), np.ascontiguousarray(r), np.ascontiguousarray(seq)
        sizes.append(len(r))
        if progress is not None:
            progress(level, levels, len(r))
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
    region_sizes = np.diff(rptr)
    meta = {
        "format": FORMAT_VERSION,
        "key": design_key(params, ref, settings),
        "settings": settings.to_dict(),
        "plant": params.to_dict(),
        "setpoint": {"h": list(ref.h), "u": ref.u, "q": ref.q, "tank": ref.tank},
        "u_levels": [float(v) for v in u_levels],
        "level_sizes": [int(v) for v in sizes],
        "level_candidates": [int(v) for v in cands],
        "mu": int(len(r)),
        "mu_adp3": int(len(adp3)),
        "regions": int(settings.regions_per_axis**3),
        "region_sizes": [int(v) for v in region_sizes],
        "design_time_s": elapsed,
    }
    meta["content_sha256"] = _content_hash(design.arrays())
    design.meta.update(meta)
    return design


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
            f"design file {str(path)!r} is not a tankd design ({exc}); recreate it with 'tankd design'"
        ) from None
    if meta.get("format") != FORMAT_VERSION:
        raise DesignError(
            f"design file {str(path)!r} has format {meta.get('format')!r}, this tankd reads format {FORMAT_VERSION}; "
            "recreate it with 'tankd design'"
        )
    if _content_hash(arrays) != meta.get("content_sha256"):
        raise DesignError(
            f"design file {str(path)!r} is corrupt (content hash mismatch); recreate it with 'tankd design'"
        )
    try:
        settings = AdpSettings(**{**meta["settings"], "q": tuple(meta["settings"]["q"])})
        params = PlantParams.from_mapping(meta["plant"])
    except (TypeError, ValueError) as exc:
        raise DesignError(f"design file {str(path)!r} has unusable metadata: {exc}") from None
    sp = meta["setpoint"]
    ref = Equilibrium(
        h=tuple(float(v) for v in sp["h"]),
        u=float(sp["u"]),
        q=float(sp["q"]),  # type: ignore[arg-type]
        tank=int(sp.get("tank", 0)),
    )
    return Design(
        settings=settings,
        params=params,
        ref=ref,
        meta=meta,
        R=float(arrays.pop("R")[0]),
        **arrays,  # type: ignore[arg-type]
    )


# --------------------------------------------------------------------------------------
# Cache by hash


def default_cache_dir() -> Path:
    """``$TANKD_DESIGN_CACHE``, else ``$XDG_CACHE_HOME/tankd/designs``, else ``~/.cache/tankd/designs``."""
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
            try:
                save_design(design, path)
            except OSError:
                pass
        with _memo_lock:
            _memo[key] = design
        return design


def clear_memory_cache() -> None:
    """Forget the in-process designs (the directory cache stays)."""
    with _memo_lock:
        _memo.clear()
