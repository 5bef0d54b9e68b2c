"""Online ADP-MPC controllers ADP-1, ADP-2 and ADP-3 (the paper's Algorithm 1, eq. 24, section 5).

Every variant minimises ``L(x, v) + V̂(x₊)`` with ``V̂(x₊) = min_i x̄₊ᵀ P̄_i x̄₊`` over
candidate inputs ``v``, where ``x = h - h_eq`` and ``x₊`` is predicted over the design's Δ
(nonlinear model by default, or the linear ZOH model):

- **ADP-1**: single stage over ``U_v``.
- **ADP-2**: then ``v* + q Δu`` for ``q = -W..W`` (inside [u_min, u_max]) with the stage-1
  matrix ``i*`` kept fixed (paper eq. 24).
- **ADP-3**: single stage with the reduced set of the design's region, rejecting candidates
  whose prediction leaves ``[0, hmax - margin]``. The region is by default that of the
  *predicted* levels, where ``V̂`` is evaluated and so where the region's subset was
  chosen; ``region_of = "current"`` takes the region of the current levels for every
  candidate, the paper's literal wording.

All three keep their previous command while its value at the current state is within
``hold_margin`` x |J*| of the best (switching hysteresis; 0: the memoryless law above,
which :meth:`AdpController.evaluate_batch` and so the certificate evaluate).

The online step is one compiled routine (:mod:`daemon.control._adp_jit`) shared by
:meth:`AdpController.update` and :meth:`AdpController.evaluate_batch`, using the shared
state block ``P`` of the design (``V̂(x) = xᵀPx + min_i (2 p_iᵀx + r_i)``).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from daemon.control import _adp_jit, _adp_pack, _certify_jit
from daemon.control.adp_settings import AdpSettings, load_settings
from daemon.control.base import Command, Controller
from daemon.control.design import compute_design, get_design
from daemon.control.design_file import Design
from daemon.model import Equilibrium, PlantParams
from daemon.model import _jit as _model_jit

__all__ = ["AdpController", "NotPreparedError", "make", "VARIANTS"]

_solve_point = _adp_jit.solve_point
_ndarray = np.ndarray
_F64 = np.dtype(np.float64)
#: builds a Command without the named tuple's ``__new__`` (its keyword handling costs 0.3 µs)
_new_command = tuple.__new__

#: controller name -> (refinement stage, state constraint and reduced set)
VARIANTS: dict[str, tuple[bool, bool]] = {
    "ADP-1": (False, False),
    "ADP-2": (True, False),
    "ADP-3": (False, True),
}


class NotPreparedError(RuntimeError):
    """``update`` was called for a set point whose design was not prepared."""


@dataclass(frozen=True, eq=False)
class _Online:
    """Everything the compiled step needs for one design, precomputed (never written after)."""

    design: Design
    # (fv, iv, tab) of _adp_jit.solve, between the states and `out`
    args: tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]
    point: NDArray[np.float64]  # the same as one vector, for _adp_jit.solve_point


class AdpController(Controller):
    """ADP-1/2/3 on designs prepared per set point (see the module docstring).

    ``prepare(ref)`` loads or computes the design (cache by hash; slow only the first
    time, thread-safe); ``update(h, ref)`` is the fast online step and raises
    :class:`NotPreparedError` for a set point that was not prepared.
    """

    supports_redesign = True

    def __init__(self, name: str, settings: AdpSettings, params: PlantParams) -> None:
        if name not in VARIANTS:
            raise ValueError(f"unknown ADP variant {name!r}; choose one of {', '.join(VARIANTS)}")
        self.name = name
        self.settings = settings
        self.params = params
        self._refine, self._constrained = VARIANTS[name]
        self._online: dict[Equilibrium, _Online] = {}
        self._lock = threading.Lock()
        self._last: tuple[Equilibrium, _Online] | None = None
        self._hold = settings.hold_margin
        self._prev = np.nan  # the previous command (NaN: none), for the switching hysteresis

    # -- preparation ------------------------------------------------------------------

    def prepare(self, ref: Equilibrium) -> None:
        """Load or compute the design for ``ref`` and precompute the online arrays."""
        if ref in self._online:
            return
        design = get_design(self.params, ref, self.settings)
        online = self._build(design)
        with self._lock:
            self._online = {**self._online, ref: online}  # swap: readers see old or new dict

    def use_design(self, design: Design) -> None:
        """Serve ``design.ref`` with a given design (e.g. loaded from a file by the daemon)."""
        if design.params != self.params:
            raise ValueError(
                "the design was computed for other plant parameters than this controller's"
            )
        self._serve(design)

    def prepare_adapted(self, params: PlantParams, ref: Equilibrium) -> None:
        """Compute the design at ``ref`` on the model ``params`` (an estimated model) and serve
        ``ref`` with it.

        Neither cache is used: an estimated model is seen once, and a service that
        re-designs for months must not fill memory or the disk with designs.
        """
        self._serve(compute_design(params, ref, self.settings))

    def export_design(self, ref: Equilibrium) -> object | None:
        """The design serving ``ref`` with its precomputed online arrays (None: not prepared)."""
        return self._online.get(ref)

    def import_design(self, ref: Equilibrium, design: object) -> None:
        """Serve ``ref`` with an exported design (no recomputation of its arrays)."""
        if not isinstance(design, _Online):
            raise TypeError(f"{self.name}: not an ADP design: {type(design).__name__}")
        with self._lock:
            self._online = {**self._online, ref: design}

    def forget(self, ref: Equilibrium) -> None:
        """Stop serving ``ref`` (its design is released)."""
        with self._lock:
            self._online = {k: v for k, v in self._online.items() if k != ref}
        last = self._last
        if last is not None and last[0] == ref:  # the design in use stays at hand
            self._last = None

    def _serve(self, design: Design) -> None:
        online = self._build(design)
        with self._lock:
            self._online = {**self._online, design.ref: online}

    def reset(self) -> None:
        """Forget the previous command (the switching hysteresis starts afresh)."""
        self._prev = np.nan

    def is_prepared(self, ref: Equilibrium) -> bool:
        return ref in self._online

    def design(self, ref: Equilibrium) -> Design:
        """The design serving ``ref`` (raises :class:`NotPreparedError` if not prepared)."""
        return self._get(ref).design

    def design_key(self, ref: Equilibrium) -> str | None:
        """The cache key (hash of settings, plant, set point and algorithm version) of ``ref``'s
        design.
        """
        online = self._online.get(ref)
        return None if online is None else online.design.key

    def _build(self, d: Design) -> _Online:
        s, p = (
            d.settings,
            d.params,
        )  # online settings and the predictor's model travel with the design
        if self._constrained:  # the paper's reduced sets, one per region of the box
            n_axis = d.settings.regions_per_axis
            ptr, idx = d.region_ptr, d.region_idx
        else:
            n_axis = 1
            ptr, idx = np.array([0, d.mu], dtype=np.int64), np.arange(d.mu, dtype=np.int64)
        # one more entry, every matrix, for predictions outside the box (linear predictor)
        ptr = np.append(ptr, ptr[-1] + d.mu).astype(np.int64)
        idx = np.concatenate([idx, np.arange(d.mu)]).astype(np.int64)
        w = s.refine_w if self._refine else 0
        offsets = np.array([q * s.refine_du for q in range(-w, w + 1) if q != 0], dtype=float)
        fx = _adp_pack.pack_fx(
            d.ref.h_arr,
            d.ref.u,
            d.Q,
            d.R,
            d.P,
            d.Ad,
            d.Bd,
            s.delta,
            p.hmax - s.margin,
            p.u_min,
            p.u_max,
            d.rounding_slack() if d.value_nonnegative() else np.inf,
            _model_jit.pack(p),
        )
        # each region's matrices contiguous, as columns (3, total), for the SIMD minimum
        args = _adp_pack.pack(
            fx,
            d.u_levels,
            offsets,
            n_axis,
            s.substeps,
            s.predictor == "linear",
            self._constrained,
            d.p[idx].T,
            d.r[idx],
            ptr,
            idx,
            self._constrained and s.region_of == "current",
        )
        return _Online(design=d, args=args, point=_adp_pack.pack_point(*args))

    def _get(self, ref: Equilibrium) -> _Online:
        last = self._last
        if last is not None and last[0] is ref:
            return last[1]
        online = self._online.get(ref)
        if online is None:
            raise NotPreparedError(
                f"{self.name}: set point {ref.describe()} is not prepared; call prepare(ref) first "
                "(the daemon designs in the background before switching)"
            )
        self._last = (ref, online)
        return online

    # -- online -----------------------------------------------------------------------

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        """One ADP step for measured levels ``h`` (m). Diagnostics: candidate, v, J, matrix, stage,
        held.

        The compiled call takes ``h`` itself and returns the result as a tuple (no buffers,
        no conversions): at a few microseconds per step, every interpreter operation counts.
        With ``hold_margin`` > 0 a new choice replaces the previous command only if that
        one's value at ``h`` is worse than the best by more than ``hold_margin`` x |J*|
        (one more prediction in the same compiled call, only on the cycles where the choice
        differs); ``v`` is then still the memoryless law's choice and ``held`` is true.
        """
        last = self._last
        buf = (last[1] if last is not None and last[0] is ref else self._get(ref)).point
        if type(h) is not _ndarray or h.dtype is not _F64 or h.ndim != 1:
            h = np.asarray(h, dtype=np.float64).reshape(3)
        u, v, cost, cand, matrix, stage, feasible, held = _solve_point(
            h, buf, self._prev, self._hold
        )
        self._prev = u
        return _new_command(
            Command,
            (
                u,
                {
                    "candidate": cand,
                    "v": v,
                    "cost": cost,
                    "matrix": matrix,
                    "stage": stage,
                    "feasible": feasible,
                    "held": held,
                },
            ),
        )

    def warm(self, h: NDArray[np.float64], ref: Equilibrium) -> None:
        """The compiled step of :meth:`update` on ``h`` for the design in use, its result thrown
        away: the previous command (the hysteresis) stays as it was. A set point other than
        the last one served is not rehearsed (its design may not be prepared)."""
        last = self._last
        if last is None or last[0] is not ref:
            return
        prev = self._prev
        self.update(h, ref)
        self._prev = prev

    def evaluate_batch(
        self, h_batch: ArrayLike, ref: Equilibrium
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The online step on K states at once: ``(u_star (K,), J_star (K,), h_next (K, 3))``.

        The memoryless law (no switching hysteresis, whatever ``hold_margin``): each row is
        what :meth:`update` chooses as ``v``, the law the stability certificate evaluates.

        ``h_batch`` are levels (m), shape (K, 3); ``h_next`` is the prediction over Δ
        under ``u_star`` (the design's predictor). For the certificate,
        ``c(x) = (J*(h_next) - J*(h)) / ||h - h_eq||²`` is::

            u, J, hn = ctl.evaluate_batch(H, ref)
            _, Jn, _ = ctl.evaluate_batch(hn, ref)
            c = (Jn - J) / np.sum((H - ref.h_arr) ** 2, axis=1)
        """
        out = self.evaluate_batch_full(h_batch, ref)
        return out[:, 0].copy(), out[:, 1].copy(), out[:, 2:5].copy()

    def evaluate_batch_full(self, h_batch: ArrayLike, ref: Equilibrium) -> NDArray[np.float64]:
        """Like :meth:`evaluate_batch`, all columns of :data:`daemon.control._adp_jit.OUT_COLUMNS`.

        Where it applies (ADP-1, ADP-2 with the nonlinear predictor) the block kernel of
        :mod:`daemon.control._certify_jit` runs: bit-identical to the online step, in SIMD
        lanes, and faster still on grid rows; otherwise the online step's own ``solve``.
        """
        online = self._get(ref)
        H = np.ascontiguousarray(np.asarray(h_batch, dtype=float).reshape(-1, 3))
        out = np.empty((len(H), len(_adp_jit.OUT_COLUMNS)))
        kernel = (
            _certify_jit.solve_block if _certify_jit.supports(online.args[1]) else _adp_jit.solve
        )
        kernel(H, *online.args, out)
        return out

    def has_value_bound(self, ref: Equilibrium) -> bool:
        """Whether :meth:`stage1_values` serves ``ref``'s design (ADP-1, ADP-2 with the nonlinear
        predictor).
        """
        return _certify_jit.supports(self._get(ref).args[1])

    def stage1_values(
        self, h_batch: ArrayLike, u: ArrayLike, ref: Equilibrium
    ) -> NDArray[np.float64]:
        """``L(x, u) + V̂(f(x, u))`` at K states for K given inputs (``+inf`` where the prediction
        diverges).

        With ``u`` among the design's levels this is the stage-1 cost of that candidate,
        so it bounds :meth:`evaluate_batch`'s ``J*`` from above (to rounding) with one
        prediction instead of one per candidate: the stability certificate uses it to skip
        states that cannot be the worst. Raises ``ValueError`` unless :meth:`has_value_bound`.
        """
        online = self._get(ref)
        H = np.ascontiguousarray(np.asarray(h_batch, dtype=float).reshape(-1, 3))
        U = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(-1))
        if len(U) != len(H):
            raise ValueError(
                f"stage1_values needs one input per state, got {len(U)} inputs for {len(H)} states"
            )
        out = np.empty(len(H))
        _certify_jit.value_block(H, U, *online.args, out)
        return out


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build ADP-1, ADP-2 or ADP-3 from the ``[controller]`` table (reads ``[controller.adp]``)."""
    return AdpController(name, load_settings(table), params)
