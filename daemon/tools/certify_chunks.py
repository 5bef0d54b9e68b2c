"""The certificate's grid, its chunks and their evaluation and merge: what the two executors of
``tankd certify`` share (local processes in :mod:`daemon.tools.certify`, Dask tasks in
:mod:`daemon.tools.certify_dask`).

A chunk is a range of flat grid indices, evaluated in a worker set up once per design
(:func:`init_worker`) with the ADP's vectorised evaluation (bit-identical to the online
step); :func:`reduce_c` computes the step at a successor only where a bound does not settle
the state. Results merge deterministically (ties go to the lowest grid index), so any
number of workers, local or on a cluster, gives the same answer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.config import ConfigError
from daemon.control.adp import AdpController
from daemon.control.design_file import Design
from daemon.model import Equilibrium

__all__ = [
    "CHUNK",
    "Grid",
    "CertificateResult",
    "evaluator",
    "evaluate_c",
    "reduce_c",
    "subgrid_max",
    "init_worker",
    "worker_subgrid_max",
    "evaluate_chunk",
    "new_tally",
    "merge_chunk",
    "certificate_result",
]


#: grid points evaluated per task (per worker call)
CHUNK = 1 << 17
#: states of a chunk whose c is computed first, to set the level below which bounds skip a state
TOP = 64
#: points per axis of the sub-grid whose maximum of c starts the certificate (:func:`subgrid_max`)
SUBGRID = 24
#: grid points this close to the set point (m) count as x = 0 and are excluded
EXCLUDE_M = 1e-9


@dataclass(frozen=True)
class Grid:
    """A regular grid of levels: ``n`` points per axis from ``lo`` to ``hi`` (m), flat index ``(i*n
    + j)*n + k``.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    n: tuple[int, int, int]

    def __post_init__(self) -> None:
        for a in range(3):
            if self.n[a] < 1:
                raise ConfigError(f"grid needs at least 1 point per axis, got {self.n}")
            if not self.hi[a] >= self.lo[a]:
                raise ConfigError(
                    f"grid box axis {a + 1}: upper bound {self.hi[a]} is below lower bound "
                    f"{self.lo[a]}"
                )

    @classmethod
    def from_step(
        cls, lo: tuple[float, float, float], hi: tuple[float, float, float], step: float
    ) -> Grid:
        """Points ``lo, lo + step, ...`` up to ``hi`` on each axis (``--step``)."""
        if not step > 0:
            raise ConfigError(
                f"--step {step!r} is not allowed: a grid step in metres > 0, e.g. 0.001"
            )
        n = tuple(int(math.floor((h - l) / step + 1e-9)) + 1 for l, h in zip(lo, hi))
        hi2 = tuple(min(h, l + (k - 1) * step) for l, h, k in zip(lo, hi, n))  # no rounding past hi
        return cls(lo, hi2, n)  # type: ignore[arg-type]  # three axes; mypy sees tuple[..., ...]

    @classmethod
    def from_points(
        cls, lo: tuple[float, float, float], hi: tuple[float, float, float], points: int
    ) -> Grid:
        """About ``points`` in all: ``round(points^(1/3))`` per axis, ends included
        (``--points``).
        """
        if points < 1:
            raise ConfigError(f"--points {points!r} is not allowed: a number of grid points >= 1")
        k = max(1, int(round(points ** (1.0 / 3.0))))
        return cls(lo, hi, (k, k, k))

    @property
    def size(self) -> int:
        """Number of grid points."""
        return self.n[0] * self.n[1] * self.n[2]

    def axes(self) -> list[NDArray[np.float64]]:
        """The grid's levels on each axis."""
        return [np.linspace(self.lo[a], self.hi[a], self.n[a]) for a in range(3)]

    def points(self, start: int, stop: int) -> NDArray[np.float64]:
        """Levels of flat indices ``start .. stop-1``, shape (stop - start, 3)."""
        return self.at(np.arange(start, stop, dtype=np.int64))

    def at(self, idx: NDArray[np.int64]) -> NDArray[np.float64]:
        """Levels of the flat indices ``idx``, shape (len(idx), 3)."""
        n1, n2 = self.n[1], self.n[2]
        i, rem = np.divmod(idx, n1 * n2)
        j, k = np.divmod(rem, n2)
        ax = self.axes()
        return np.ascontiguousarray(np.stack([ax[0][i], ax[1][j], ax[2][k]], axis=1))

    def chunks(self, size: int = CHUNK) -> Iterator[tuple[int, int]]:
        """Consecutive ``(start, stop)`` ranges of flat indices covering the grid."""
        for a in range(0, self.size, size):
            yield a, min(a + size, self.size)


@dataclass
class CertificateResult:
    """The certificate over a grid. ``max_c`` is ``-c2``: negative means the value decreases
    everywhere.
    """

    method: str
    setpoint: tuple[float, float, float]
    grid_n: tuple[int, int, int]
    grid_lo: tuple[float, float, float]
    grid_hi: tuple[float, float, float]
    points: int
    excluded: int
    max_c: float
    c2: float
    worst_h: tuple[float, float, float]
    worst_x: tuple[float, float, float]
    worst_index: int
    share_negative: float
    seconds: float
    points_per_s: float
    workers: int
    design_key: str

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``--json``."""
        return asdict(self)


# --------------------------------------------------------------------------------------
# Evaluation


def evaluator(design: Design, method: str = "ADP-1") -> AdpController:
    """The ADP controller ``method`` serving ``design``: its vectorised step is the evaluation."""
    ctl = AdpController(method, design.settings, design.params)
    ctl.use_design(design)
    return ctl


def evaluate_c(ctl: AdpController, ref: Equilibrium, H: NDArray[np.float64]) -> NDArray[np.float64]:
    """``c(x)`` at levels ``H`` (K, 3); NaN at the set point (``||x|| <= EXCLUDE_M``, excluded).

    The ADP step is the controller's own batch evaluation (its block kernel where it applies).
    """
    return _c_after(ctl, ref, ctl.evaluate_batch_full(H, ref), _norm2(H, ref))


def _norm2(H: NDArray[np.float64], ref: Equilibrium) -> NDArray[np.float64]:
    x = H - ref.h_arr
    return np.einsum("ki,ki->k", x, x)


def _c_after(
    ctl: AdpController, ref: Equilibrium, now: NDArray[np.float64], n2: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``c`` from the step's rows ``now`` at the states and their ``||x||²`` ``n2``: the step at the
    successors.
    """
    nxt = ctl.evaluate_batch_full(now[:, 2:5], ref)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (nxt[:, 1] - now[:, 1]) / n2
    c[n2 <= EXCLUDE_M**2] = np.nan
    return c


def _exact_states(
    ctl: AdpController,
    ref: Equilibrium,
    now: NDArray[np.float64],
    n2: NDArray[np.float64],
    at_ref: NDArray[np.bool_],
    slack: float,
    reached: float,
) -> NDArray[np.intp]:
    """Positions where :func:`reduce_c` computes ``c`` exactly: its bound not below ``min(0, L)``.

    ``now`` is the step at each state (:meth:`AdpController.evaluate_batch_full`), ``n2``
    its squared distance to the set point; every state off the set point without a bound.
    """
    if not ctl.has_value_bound(ref):
        return np.flatnonzero(~at_ref)
    u_stage1 = ctl.design(ref).u_levels[now[:, 5].astype(np.int64)]
    up = ctl.stage1_values(now[:, 2:5], u_stage1, ref)
    with np.errstate(invalid="ignore", divide="ignore"):
        c_up = (up - now[:, 1] + slack) / n2
    c_up[np.isnan(c_up)] = np.inf
    c_up[at_ref] = -np.inf
    k = min(TOP, len(now))
    top = np.argpartition(c_up, len(now) - k)[len(now) - k :]
    c_top = _c_after(ctl, ref, now[top], n2[top])
    level = min(0.0, max(reached, float(np.max(c_top, initial=-np.inf, where=~np.isnan(c_top)))))
    return np.flatnonzero(~(c_up < level) & ~at_ref)


def reduce_c(
    ctl: AdpController,
    ref: Equilibrium,
    H: NDArray[np.float64],
    slack: float,
    reached: float = -math.inf,
) -> tuple[int, int, float, int]:
    """``(excluded, negatives, max c, position of the max in H)`` of ``c`` over ``H``, doing less
    work.

    ``J*(f(x, v*))`` is the expensive half of ``c(x)`` (the step at a state off the grid),
    and it is at most the stage-1 cost, at the successor, of the candidate chosen at ``x``
    (:meth:`AdpController.stage1_values`, one prediction): that bounds ``c(x)`` from
    above. ``reached`` is a value that the maximum over the whole grid is known to reach
    (an exact ``c`` at one of its points); ``c`` is also computed exactly at the
    :data:`TOP` largest bounds of ``H``, and ``L`` is the larger of the two. Then ``c`` is
    computed exactly at every state whose bound (plus ``slack``) is not below ``min(0, L)``;
    any other state has ``c < min(0, L)``: negative, and not the maximum. So the counts
    are exact, and the maximum is exact wherever it is at least ``reached`` (it is ``-inf``
    with position -1 when every state of ``H`` was skipped). The tests check the result
    against :func:`evaluate_c` on every state. Without a bound (ADP-3, the linear
    predictor) every state is computed.
    """
    now = ctl.evaluate_batch_full(H, ref)
    n2 = _norm2(H, ref)
    at_ref = n2 <= EXCLUDE_M**2
    exact = _exact_states(ctl, ref, now, n2, at_ref, slack, reached)
    c = _c_after(ctl, ref, now[exact], n2[exact])
    valid = ~np.isnan(c)
    skipped = len(H) - int(np.count_nonzero(at_ref)) - len(exact)
    excluded = len(H) - skipped - int(np.count_nonzero(valid))
    negatives = skipped + int(np.count_nonzero(c[valid] < 0.0))
    if not valid.any():
        return excluded, negatives, -math.inf, -1
    cv = np.where(valid, c, -np.inf)
    j = int(np.argmax(cv))  # first maximum: the lowest index wins ties
    return excluded, negatives, float(cv[j]), int(exact[j])


def subgrid_max(ctl: AdpController, ref: Equilibrium, grid: Grid) -> float:
    """The exact maximum of ``c`` over a sub-grid of ``grid`` (every s-th point per axis, about
    :data:`SUBGRID` per axis): a value the maximum over ``grid`` reaches, the ``reached`` of
    :func:`reduce_c`, so that every chunk can skip the states its bound settles."""
    idx = [np.arange(0, n, max(1, n // SUBGRID)) for n in grid.n]
    i, j, k = np.meshgrid(*idx, indexing="ij")
    c = evaluate_c(ctl, ref, grid.at((i * grid.n[1] + j).ravel() * grid.n[2] + k.ravel()))
    return float(np.max(c, initial=-np.inf, where=~np.isnan(c)))


#: this process's evaluator, set by :func:`init_worker`: a chunk carries only its indices
_worker: dict[str, Any] = {}


def init_worker(design: Design, grid: Grid, method: str) -> None:
    """Set this process up to evaluate chunks of ``grid`` for ``design`` with ``method``.

    Idempotent per (design, grid, method): a forked worker inherits the parent's evaluator and a
    Dask worker keeps it between tasks, so only the first call pays for the set-up, which also
    compiles the kernels (chunk times then measure evaluation only).
    """
    if _worker.get("args") == (design.key, grid, method):
        return
    ctl = evaluator(design, method)
    slack = design.rounding_slack()
    _worker.update(ctl=ctl, ref=design.ref, grid=grid, slack=slack, args=(design.key, grid, method))
    reduce_c(ctl, design.ref, grid.points(0, 1), slack)


def worker_subgrid_max() -> float:
    """:func:`subgrid_max` of the grid this process was set up for by :func:`init_worker`."""
    return subgrid_max(_worker["ctl"], _worker["ref"], _worker["grid"])


def evaluate_chunk(task: tuple[int, int, float]) -> tuple[int, int, int, float, int]:
    """``(points, excluded, negatives, max c, flat index of the max)`` of the chunk ``task = (a, b,
    reached)``, flat indices ``a .. b-1``, in this process (set up by :func:`init_worker`); see
    :func:`reduce_c`. One picklable argument, so that a process pool can map it.
    """
    a, b, reached = task
    excluded, negatives, cmax, at = reduce_c(
        _worker["ctl"], _worker["ref"], _worker["grid"].points(a, b), _worker["slack"], reached
    )
    return b - a, excluded, negatives, cmax, (a + at if at >= 0 else -1)


def new_tally() -> list[Any]:
    """An empty tally for :func:`merge_chunk`: points, excluded, negatives, max c, its index."""
    return [0, 0, 0, -math.inf, -1]


def merge_chunk(tally: list[Any], part: tuple[int, int, int, float, int]) -> None:
    """Add the chunk result ``part`` (:func:`evaluate_chunk`) to ``tally`` in place.

    The maximum keeps the lowest flat index on ties, so the result does not depend on the order
    the chunks arrive in, nor on how many workers computed them.
    """
    n, ex, neg, cmax, at = part
    tally[0] += n
    tally[1] += ex
    tally[2] += neg
    if cmax > tally[3] or (cmax == tally[3] and 0 <= at < tally[4]):
        tally[3], tally[4] = cmax, at


def certificate_result(
    design: Design, grid: Grid, method: str, tally: list[Any], seconds: float, workers: int
) -> CertificateResult:
    """The certificate of ``design`` over ``grid`` from the ``tally`` of all its chunks
    (:func:`merge_chunk`), evaluated by ``workers`` in ``seconds``.
    """
    n, ex, neg, cmax, at = tally
    valid = n - ex
    worst_h = tuple(float(v) for v in grid.points(at, at + 1)[0]) if at >= 0 else (math.nan,) * 3
    worst_x = tuple(float(v) for v in np.asarray(worst_h) - design.ref.h_arr)
    return CertificateResult(
        method=method,
        setpoint=tuple(float(v) for v in design.ref.h),  # type: ignore[arg-type]  # three levels; mypy sees tuple[float, ...]
        grid_n=grid.n,
        grid_lo=grid.lo,
        grid_hi=grid.hi,
        points=int(n),
        excluded=int(ex),
        max_c=float(cmax),
        c2=float(-cmax),
        worst_h=worst_h,  # type: ignore[arg-type]  # three levels; mypy sees tuple[float, ...]
        worst_x=worst_x,  # type: ignore[arg-type]  # three levels; mypy sees tuple[float, ...]
        worst_index=int(at),
        share_negative=float(neg / valid) if valid else math.nan,
        seconds=seconds,
        points_per_s=float(n / seconds) if seconds > 0 else math.inf,
        workers=workers,
        design_key=str(design.meta.get("key", "")),
    )
