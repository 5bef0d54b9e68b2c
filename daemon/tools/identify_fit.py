"""The fit of ``tankd identify``: output-error least squares and what the data determine.

The residuals, the Jacobian with the segments' start levels as nuisance parameters, the
identifiability test that refuses a fit the logs do not determine, and the fit itself
(:func:`identify`); the method is described in :mod:`daemon.tools.identify`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.config import ConfigError
from daemon.model import PlantParams
from daemon.model import _jit as _model_jit
from daemon.tools.identify_segments import (
    _SUBSTEP_S,
    MIN_SEGMENT_S,
    LogData,
    _bounds,
    _get,
    _simulate,
    _Stacked,
    _with,
)

FloatArray = NDArray[np.float64]


#: the residual noise (m) assumed at least when judging identifiability, so that a
#: noise-free log does not make a combination the data barely touch look determined
NOISE_FLOOR_M = 1e-4
#: largest relative standard error (at :data:`NOISE_FLOOR_M` or the fit's own noise, the
#: larger) of an identifiable parameter
REL_SD_LIMIT = 0.1
#: the order in which a parameter is left out of a suggested ``--fit`` when the data do
#: not determine it: the dead zone and the exponents before the gain, the gain before the
#: outflow coefficients
_DROP_ORDER = ("u0", "alpha3", "alpha2", "alpha1", "kq", "C3", "C2", "C1")
#: length of the blocks of samples whose sums are the residuals (s): the levels move over
#: tens of seconds, the inputs may change at every cycle (they are simulated sample by sample)
BLOCK_S = 0.1
#: scale of the fitted start levels in the optimiser's variables (m)
_LEVEL_SCALE = 0.1
#: smallest change of the input (V) counted as a new input value
_INPUT_RESOLUTION_V = 1e-3
#: a level range (m, 1st to 99th percentile) below which a log is taken to sit at one steady state
_STEADY_RANGE_M = 5e-3


class NotIdentifiable(ConfigError):
    """The logs do not excite some parameters enough to fit them (exit code 2).

    Attributes:
        names: the parameters that cannot be identified.
        suggested_fit: the largest subset of the requested parameters the data determine
            (empty when none).
    """

    def __init__(self, message: str, names: Sequence[str], suggested_fit: Sequence[str]) -> None:
        super().__init__(message)
        self.names = tuple(names)
        self.suggested_fit = tuple(suggested_fit)


@dataclass(frozen=True)
class Fit:
    """The result of :func:`identify` (see :func:`fit_to_json` for its JSON form).

    ``stderr`` and ``correlation`` are the marginal statistics of the parameters (the
    segments' fitted start levels projected out); ``singular_values`` and ``condition``
    are those of the projected Jacobian with each column scaled by its parameter's
    value (the levels' sensitivity to a relative change), in metres over all residuals.
    """

    names: tuple[str, ...]
    values: FloatArray
    stderr: FloatArray
    start: FloatArray
    correlation: FloatArray
    singular_values: FloatArray
    condition: float
    residual_rms_m: float
    residual_rms_start_m: float
    true_levels_rms_m: float | None
    n_samples: int
    n_segments: int
    iterations: int
    jacobians: int
    time_s: float
    plant: PlantParams
    start_plant: PlantParams
    start_source: str
    h0: FloatArray
    logs: tuple[LogData, ...]
    message: str


@dataclass(frozen=True)
class _Blocks:
    """Consecutive samples summed into blocks of about :data:`BLOCK_S`, within each segment.

    A residual is a block's summed simulated-minus-measured levels over the square root
    of its sample count: the same sum of squares for the slowly moving levels as sample
    by sample, white measurement noise keeps its per-sample variance, and there are
    fewer rows for the solver.
    """

    idx: NDArray[np.int64]  # first sample of each block (into the stacked samples)
    weight: FloatArray  # 1 / sqrt(samples in the block), shape (B, 1)
    measured: FloatArray  # the blocks' weighted sums of the measured levels, shape (B, 3)

    @classmethod
    def of(cls, st: _Stacked) -> _Blocks:
        idx = []
        for a, b in zip(st.starts[:-1], st.starts[1:]):
            dt = float(np.median(np.diff(st.t[a:b]))) if b - a > 1 else BLOCK_S
            idx.append(np.arange(a, b, max(1, int(round(BLOCK_S / dt)))))
        first = np.concatenate(idx).astype(np.int64)
        weight = 1.0 / np.sqrt(np.diff(np.append(first, st.t.size)).astype(float))[:, None]
        return cls(first, weight, np.add.reduceat(st.h, first, axis=0) * weight)

    def outputs(self, levels: FloatArray) -> FloatArray:
        return np.add.reduceat(levels, self.idx, axis=0) * self.weight

    def part(self, a: int, b: int) -> tuple[_Blocks, slice]:
        """The blocks of samples ``a:b`` (one segment), re-indexed, and their rows in the residual
        vector.
        """
        i, j = np.searchsorted(self.idx, [a, b])
        return _Blocks(self.idx[i:j] - a, self.weight[i:j], self.measured[i:j]), slice(
            3 * int(i), 3 * int(j)
        )


class _Problem:
    """The least-squares problem in the optimiser's variables: parameters over their scale, start
    levels.
    """

    def __init__(self, logs: Sequence[LogData], names: Sequence[str], start: PlantParams) -> None:
        self.segments = [s for d in logs for s in d.segments]
        self.st = _Stacked.of(self.segments)
        self.blocks = _Blocks.of(self.st)
        self.parts = [
            (self.st.part(s), *self.blocks.part(int(a), int(b)))
            for s, (a, b) in enumerate(zip(self.st.starts[:-1], self.st.starts[1:]))
        ]
        self.names = tuple(names)
        self.start = start
        v0 = np.array([_get(start, n) for n in names])
        fallback = np.array(
            [0.1 if n == "u0" else 0.5 if n.startswith("alpha") else 1e-4 for n in names]
        )
        self.scale = np.where(np.abs(v0) > 0, np.abs(v0), fallback)
        self.p = len(names)
        h0 = np.array([s.h[0] for s in self.segments]).clip(0.0, start.hmax)
        lo, hi = zip(*(_bounds(n, start, sc) for n, sc in zip(names, self.scale)))
        self.lower = np.concatenate([lo, np.zeros(h0.size)])
        self.upper = np.concatenate([hi, np.full(h0.size, start.hmax / _LEVEL_SCALE)])
        self.z0 = np.clip(
            np.concatenate([v0 / self.scale, h0.ravel() / _LEVEL_SCALE]), self.lower, self.upper
        )

    def plant(self, z: FloatArray) -> PlantParams:
        return _with(self.start, self.names, z[: self.p] * self.scale)

    def h0(self, z: FloatArray) -> FloatArray:
        return np.ascontiguousarray(z[self.p :].reshape(-1, 3) * _LEVEL_SCALE)

    def levels(
        self, z: FloatArray, st: _Stacked | None = None, h0: FloatArray | None = None
    ) -> FloatArray:
        """Simulated levels at every sample (of ``st``, default all segments)."""
        st = self.st if st is None else st
        h0 = self.h0(z) if h0 is None else h0
        return _simulate(h0, st.starts, st.t, st.u, _SUBSTEP_S, _model_jit.pack(self.plant(z)))

    def sample_residuals(self, z: FloatArray) -> FloatArray:
        """Simulated minus measured levels at every sample, shape (N, 3)."""
        return self.levels(z) - self.st.h

    def true_levels_rms(self, z: FloatArray) -> float | None:
        """RMS of the simulated minus the true levels, when every sample has its true levels."""
        h_true = np.concatenate([s.h_true for s in self.segments])
        if not np.all(np.isfinite(h_true)):
            return None
        return float(np.sqrt(np.mean((self.levels(z) - h_true) ** 2)))

    def residuals(self, z: FloatArray) -> FloatArray:
        return (self.blocks.outputs(self.levels(z)) - self.blocks.measured).ravel()

    def _step(self, z: FloatArray, i: int, rel: float) -> float:
        step = rel * max(1.0, abs(z[i]))
        return -step if z[i] + step > self.upper[i] else step

    def _diff(self, z: FloatArray, i: int, f: Any, base: FloatArray, central: bool) -> FloatArray:
        step = self._step(z, i, 1e-5 if central else 1e-7)
        zz = z.copy()
        zz[i] += step
        if central and z[i] - step >= self.lower[i]:
            zm = z.copy()
            zm[i] -= step
            return (f(zz) - f(zm)) / (2 * step)
        return (f(zz) - base) / step

    def jacobian(self, z: FloatArray, central: bool = False) -> FloatArray:
        """Finite-difference Jacobian; a start-level column simulates only its own segment."""

        def full(zz: FloatArray) -> FloatArray:
            return self.blocks.outputs(self.levels(zz)).ravel()

        base = full(z)
        J = np.zeros((base.size, z.size))
        for i in range(self.p):
            J[:, i] = self._diff(z, i, full, base, central)
        for s, (st, blocks, rows) in enumerate(self.parts):

            def seg(
                zz: FloatArray, s: int = s, st: _Stacked = st, blocks: _Blocks = blocks
            ) -> FloatArray:
                return blocks.outputs(self.levels(zz, st, self.h0(zz)[s : s + 1])).ravel()

            for c in range(3):
                i = self.p + 3 * s + c
                J[rows, i] = self._diff(z, i, seg, base[rows], central)
        return J


def _projected(J: FloatArray, p: int) -> FloatArray:
    """The parameter columns of ``J`` with what the start-level columns can mimic removed."""
    Jp, Jx = J[:, :p], J[:, p:]
    if Jx.shape[1] == 0:
        return Jp
    q, _ = np.linalg.qr(Jx)
    return Jp - q @ (q.T @ Jp)


@dataclass(frozen=True)
class _Identifiability:
    rel_sd: FloatArray  # relative standard error of each parameter at the assumed noise
    sv: FloatArray  # singular values of the relative-unit projected Jacobian
    vt: FloatArray  # its right singular vectors (rows)
    noise: float

    def weak(self) -> list[int]:
        return [i for i, r in enumerate(self.rel_sd) if not r <= REL_SD_LIMIT]


def _identifiability(Jrel: FloatArray, noise: float) -> _Identifiability:
    """Relative standard errors at residual noise ``noise`` (m) from the singular value
    decomposition.

    A parameter's variance is the sum over the directions of its share of each direction
    over that direction's squared singular value; a direction without sensitivity (a
    singular value at rounding level) makes every parameter in it undetermined.
    """
    _, sv, vt = np.linalg.svd(Jrel, full_matrices=False)
    live = sv > (sv[0] if sv.size else 0.0) * 1e-14
    share = vt.T**2  # share[i, j]: parameter i's part of direction j
    with np.errstate(divide="ignore"):
        var = share[:, live] @ (1.0 / sv[live] ** 2)
    var = np.where(np.any(share[:, ~live] > 1e-12, axis=1), np.inf, var)
    return _Identifiability(rel_sd=noise * np.sqrt(var), sv=sv, vt=vt, noise=noise)


def _suggest(Jrel: FloatArray, names: Sequence[str], noise: float) -> list[str]:
    """The largest subset of ``names`` the data determine, dropping parameters in
    :data:`_DROP_ORDER`.
    """
    keep = list(range(len(names)))
    while keep:
        ident = _identifiability(Jrel[:, keep], noise)
        weak = ident.weak()
        if not weak:
            return [names[i] for i in keep]
        keep.remove(min((keep[i] for i in weak), key=lambda i: _DROP_ORDER.index(names[i])))
    return []


def _experiment_hint(logs: Sequence[LogData], weak: Sequence[str]) -> str:
    """What kind of log would excite the weak parameters, judged from the logs' inputs and
    levels.
    """
    segs = [s for d in logs for s in d.segments]
    running = np.concatenate([s.u[s.u > 0] for s in segs]) if segs else np.zeros(0)
    values = (
        np.unique(np.round(running / _INPUT_RESOLUTION_V)) * _INPUT_RESOLUTION_V
        if running.size
        else running
    )
    h = np.concatenate([s.h for s in segs]) if segs else np.zeros((0, 3))
    # the 1-99 % range: measurement noise alone does not make a transient
    spread = float(np.max(np.diff(np.percentile(h, [1, 99], axis=0), axis=0))) if h.size else 0.0
    hints = []
    if {"kq", "u0"} & set(weak) and values.size <= 1:
        u_text = f"u = {values[0]:.4f} V" if values.size else "no running pump"
        hints.append(
            f"the input takes one value ({u_text}), so kq and u0 enter only as the inflow kq*(u - "
            "u0): "
            "record a run whose input takes several values (set point steps, as in scenario S1)"
        )
    if spread < _STEADY_RANGE_M:
        hints.append(
            f"the levels stay within {spread * 1e3:.1f} mm of one steady state: record a transient "
            "(a set point step, or a start away from the equilibrium, as in scenario S1)"
        )
    if not hints:
        hints.append(
            "record a longer run with larger set point steps (several input values, levels moving "
            "over a wider range), or fit several logs jointly"
        )
    return "; ".join(hints)


def _combination(ident: _Identifiability, names: Sequence[str]) -> str:
    """The least determined combination of relative parameter changes, as text."""
    v = ident.vt[-1]
    terms = [
        f"{c:+.2f}*d{n}/{n}"
        for c, n in sorted(zip(v, names), key=lambda cn: -abs(cn[0]))
        if abs(c) >= 0.1
    ]
    sd = ident.noise / ident.sv[-1] if ident.sv[-1] > 0 else math.inf
    return f"{' '.join(terms)} (relative standard error {_pct(sd)})"


def _pct(x: float) -> str:
    return "unbounded" if not math.isfinite(x) or x > 1e4 else f"{100 * x:.3g} %"


def _refuse(
    J: FloatArray,
    z: FloatArray,
    names: Sequence[str],
    logs: Sequence[LogData],
    noise: float,
    when: str,
) -> None:
    """Raise :class:`NotIdentifiable` if some fitted parameter is not determined by the data.

    ``J`` is the Jacobian in the optimiser's variables ``z`` (parameters first); its
    parameter columns are scaled by the parameters' values, so that a unit change is a
    relative change of the parameter.
    """
    p = len(names)
    Jrel = _projected(J, p) * np.abs(z[:p])
    ident = _identifiability(Jrel, noise)
    weak = [names[i] for i in ident.weak()]
    if not weak:
        return
    suggest = _suggest(Jrel, names, noise)
    sds = ", ".join(f"{names[i]} {_pct(ident.rel_sd[i])}" for i in ident.weak())
    fit_text = (
        f"fit only what they determine: --fit {','.join(suggest)} (the others stay at their start "
        "values)"
        if suggest
        else "none of the requested parameters is determined"
    )
    raise NotIdentifiable(
        f"the log(s) do not excite {', '.join(weak)} enough to identify "
        f"{'it' if len(weak) == 1 else 'them'} "
        f"(at the {when} point): relative standard error {sds} at a residual noise of "
        f"{noise * 1e3:.2g} mm "
        f"(limit {_pct(REL_SD_LIMIT)}); the least determined combination is "
        f"{_combination(ident, names)}. "
        f"Either {fit_text}, or {_experiment_hint(logs, weak)}",
        weak,
        suggest,
    )


def _least_squares(prob: _Problem, J0: FloatArray) -> Any:
    """scipy's bounded least squares from ``prob.z0``, whose Jacobian ``J0`` is already known."""
    from scipy.optimize import least_squares

    def jac(z: FloatArray) -> FloatArray:  # the solver's first Jacobian is the one just checked
        return J0 if np.array_equal(z, prob.z0) else prob.jacobian(z)

    return least_squares(
        prob.residuals,
        prob.z0,
        jac=jac,
        bounds=(prob.lower, prob.upper),
        method="trf",
        x_scale=1.0,
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )


def _statistics(
    prob: _Problem, z: FloatArray, J: FloatArray, s: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Values, standard errors, correlation and scaled singular values of the fit at ``z``.

    ``J`` is the Jacobian at ``z`` and ``s`` the residual noise; the parameter columns are
    taken with what the start-level columns can mimic removed (:func:`_projected`).
    """
    Jp = _projected(J, prob.p)
    cov_z = s**2 * np.linalg.pinv(Jp.T @ Jp)
    values = z[: prob.p] * prob.scale
    stderr = np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * prob.scale
    d = np.sqrt(np.maximum(np.diag(cov_z), 1e-300))
    corr = cov_z / np.outer(d, d)
    sv = np.linalg.svd(Jp * np.abs(z[: prob.p]), compute_uv=False)
    f64 = np.float64
    return values, np.asarray(stderr, f64), np.asarray(corr, f64), np.asarray(sv, f64)


def identify(
    logs: Sequence[LogData], names: Sequence[str], start: PlantParams, start_source: str = "given"
) -> Fit:
    """Fit the named parameters to the logs' segments jointly, starting from ``start``.

    Raises :class:`NotIdentifiable` when the logs do not determine a named parameter
    (checked at the start point, before fitting, and again at the solution), and
    :class:`~daemon.config.ConfigError` when no log has a usable segment.
    """
    if not any(d.segments for d in logs):
        raise ConfigError(
            f"no segment of at least {MIN_SEGMENT_S} s of valid readings in "
            f"{', '.join(str(d.path) for d in logs)}: "
            "nothing to fit (every sample had a bad reading or a fault, or the log is too short)"
        )
    t0 = time.perf_counter()
    prob = _Problem(logs, names, start)
    J0 = prob.jacobian(prob.z0)
    _refuse(J0, prob.z0, prob.names, logs, NOISE_FLOOR_M, "start")
    r_start = prob.sample_residuals(prob.z0)
    res = _least_squares(prob, J0)
    z = res.x
    r = prob.residuals(z)
    J = prob.jacobian(z, central=True)
    s = math.sqrt(float(r @ r) / max(r.size - z.size, 1))
    _refuse(J, z, prob.names, logs, max(s, NOISE_FLOOR_M), "solution")
    values, stderr, corr, sv = _statistics(prob, z, J, s)
    return Fit(
        names=tuple(names),
        values=values,
        stderr=stderr,
        start=np.array([_get(start, n) for n in names]),
        correlation=corr,
        singular_values=sv,
        condition=float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
        residual_rms_m=float(np.sqrt(np.mean(prob.sample_residuals(z) ** 2))),
        true_levels_rms_m=prob.true_levels_rms(z),
        residual_rms_start_m=float(np.sqrt(np.mean(r_start**2))),
        n_samples=int(prob.st.t.size),
        n_segments=len(prob.segments),
        iterations=int(res.nfev),
        jacobians=int(res.njev),
        time_s=time.perf_counter() - t0,
        plant=prob.plant(z),
        start_plant=start,
        start_source=start_source,
        h0=prob.h0(z),
        logs=tuple(logs),
        message=str(res.message),
    )
