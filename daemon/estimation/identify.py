"""``tankd identify``: fit the plant model's parameters to the levels and inputs of tankd logs.

The fit is an output-error (simulation-error) least-squares problem. Each log is cut into
segments of consecutive valid samples; each segment is simulated from its own start
levels with the logged input held over each cycle (the loop applies ``u`` of step ``k``
from ``t_k`` to ``t_{k+1}``), by the compiled RK4 step of :mod:`daemon._model_jit` (the
model's own functions, so the fitted parameters mean exactly what ``[plant]`` means),
and the residuals are simulated minus measured levels, summed over blocks of
:data:`BLOCK_S` (the simulation itself runs sample by sample).

Samples and gaps:

- a stopped pump (``u`` null: the overflow interlock, or a stop after bad readings) is
  zero inflow; while its readings stay valid (``interlock`` ``ok`` or ``overflow``) the
  segment goes on, draining the tanks;
- a bad reading or a failed write (``interlock`` ``hold`` or ``fault``, a level null), a
  gap in the cycle index ``k`` (dropped records) or a non-increasing time ends the
  segment; the next valid sample starts a new one, simulated again from its measured
  levels;
- segments shorter than :data:`MIN_SEGMENT_S` are left out.

The start levels of every segment are fitted along with the parameters (three nuisance
parameters per segment), so measurement noise on the first sample does not bias the fit.
Several logs are fitted jointly: one parameter set, each log's segments with their own
start levels.

What the data determine. Standard errors come from the Jacobian at the solution and the
residual variance, with the start levels projected out (the marginal covariance of the
parameters). The same projected Jacobian, in relative units, gives the fit's condition
number and its singular directions; a parameter whose relative standard error would
exceed :data:`REL_SD_LIMIT` even at a residual noise of only :data:`NOISE_FLOOR_M` is
not identifiable from these logs, and the fit is refused (:class:`NotIdentifiable`, exit
code 2) naming the parameters, the combination the data leave free, the ``--fit`` that
the data do determine, and the experiment that would excite the rest. The pump gain
``kq`` and dead zone ``u0`` enter only through the inflow ``kq * (u - u0)``: they are told
apart only by an input that takes several values.

Exit codes: 0 done; 2 bad input (flags, a file that is not a tankd log, a log without a
usable segment) or parameters the logs do not identify.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from daemon import _model_jit
from daemon._jitcache import ENABLED as JIT_CACHE
from daemon.config import ConfigError, read_toml
from daemon.figures import save_figure
from daemon.model import PlantParams
from daemon.replay import Log, read_log

__all__ = [
    "FIT_NAMES",
    "DEFAULT_FIT",
    "MIN_SEGMENT_S",
    "BLOCK_S",
    "NOISE_FLOOR_M",
    "REL_SD_LIMIT",
    "NotIdentifiable",
    "Segment",
    "LogData",
    "Fit",
    "parse_fit",
    "log_data",
    "start_plant",
    "simulate",
    "identify",
    "fit_to_json",
    "plant_toml",
    "format_report",
    "plot_fit",
    "add_arguments",
    "main",
]

FloatArray = NDArray[np.float64]

#: the parameters ``--fit`` may name, in their report order
FIT_NAMES = ("C1", "C2", "C3", "kq", "u0", "alpha1", "alpha2", "alpha3")
#: what ``--fit`` fits when not given
DEFAULT_FIT = ("C1", "C2", "C3", "kq", "u0")
#: shortest segment of valid samples that is fitted (s): a shorter one carries less about
#: the parameters than its three fitted start levels take away
MIN_SEGMENT_S = 2.0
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
#: longest RK4 step of the simulation (s): one per 10 ms cycle; the levels' time constants
#: are tens of seconds, so it agrees with the FMU's two sub-steps to rounding
_SUBSTEP_S = 0.01
#: interlock states whose sample is a valid reading followed by a real plant step
_VALID_INTERLOCKS = frozenset({"ok", "overflow"})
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


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Segment:
    """Consecutive valid samples of one log, simulated from their own start levels.

    Attributes:
        log: index of the log in the fit.
        t: sample times (s), shape (n,).
        h: measured levels (m), shape (n, 3).
        u: input held from each sample to the next (V; 0 for a stopped pump), shape (n,).
        h_true: the true levels where the plant knows them (FMU), else NaN, shape (n, 3);
            not fitted, only compared with the fitted model's levels.
    """

    log: int
    t: FloatArray
    h: FloatArray
    u: FloatArray
    h_true: FloatArray

    @property
    def n(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class LogData:
    """One log prepared for the fit: its segments and what was left out of it.

    ``plant`` is the controller's ``[plant]`` of the log's configuration (the default
    start); ``simulated_plant`` the parameters of a simulated plant behind the driver
    when the metadata records them (the FMU's, which ``[driver.fmu.plant]`` may set apart
    from ``[plant]``), else None; ``plant_changes`` the times (s) at which that plant's
    parameters changed during the run (``plant_change`` events).
    """

    path: Path
    plant: dict[str, Any]
    segments: tuple[Segment, ...]
    samples: int
    skipped_invalid: int
    skipped_short: int
    simulated_plant: dict[str, Any] | None = None
    plant_changes: tuple[float, ...] = ()


def _valid(rec: Mapping[str, Any]) -> bool:
    h = rec.get("h")
    return (
        rec.get("interlock") in _VALID_INTERLOCKS
        and isinstance(h, list)
        and len(h) == 3
        and all(isinstance(v, (int, float)) and math.isfinite(v) for v in h)
    )


def _runs(steps: Sequence[Mapping[str, Any]]) -> list[tuple[int, int]]:
    """``(first, end)`` index ranges of consecutive valid samples (no gap in ``k``, time
    increasing).
    """
    runs: list[tuple[int, int]] = []
    first: int | None = None
    for i, rec in enumerate(steps):
        ok = _valid(rec)
        if ok and first is not None:
            prev = steps[i - 1]
            if rec["k"] != prev["k"] + 1 or not rec["t"] > prev["t"]:
                runs.append((first, i))
                first = None
        if ok and first is None:
            first = i
        elif not ok and first is not None:
            runs.append((first, i))
            first = None
    if first is not None:
        runs.append((first, len(steps)))
    return runs


def log_data(log: Log, index: int = 0) -> LogData:
    """Cut one log into the segments the fit uses (see the module docstring for the rules)."""
    steps = log.steps
    segments: list[Segment] = []
    short = 0
    used = 0
    for first, end in _runs(steps):
        recs = steps[first:end]
        t = np.array([r["t"] for r in recs], dtype=float)
        if t[-1] - t[0] < MIN_SEGMENT_S:
            short += len(recs)
            continue
        h = np.array([r["h"] for r in recs], dtype=float)
        u = np.array([0.0 if r["u"] is None else float(r["u"]) for r in recs], dtype=float)
        h_true = np.array([r.get("h_true") or [math.nan] * 3 for r in recs], dtype=float)
        segments.append(Segment(log=index, t=t, h=h, u=u, h_true=h_true))
        used += len(recs)
    driver = log.metadata.get("driver")
    simulated = driver.get("plant") if isinstance(driver, Mapping) else None
    return LogData(
        path=log.path,
        plant=dict((log.metadata.get("config") or {}).get("plant") or {}),
        segments=tuple(segments),
        samples=used,
        skipped_invalid=len(steps) - used - short,
        skipped_short=short,
        simulated_plant=dict(simulated) if isinstance(simulated, Mapping) else None,
        plant_changes=tuple(
            float(ev["t"]) for ev in log.events if ev.get("kind") == "plant_change"
        ),
    )


def parse_fit(text: str) -> tuple[str, ...]:
    """The parameter names of ``--fit`` (comma-separated); unknown or repeated names are refused."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    allowed = ", ".join(FIT_NAMES)
    if not names:
        raise ConfigError(
            f"--fit {text!r} names no parameter; give some of {allowed}, e.g. --fit C1,C2,C3,kq"
        )
    unknown = [n for n in names if n not in FIT_NAMES]
    if unknown:
        raise ConfigError(
            f"--fit {text!r}: unknown parameter(s) {', '.join(map(repr, unknown))}; "
            f"choose from {allowed} (names are case-sensitive)"
        )
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(
            f"--fit {text!r} names {', '.join(repeated)} more than once; name each parameter once"
        )
    return names


def start_plant(config: Path | None, logs: Sequence[LogData]) -> tuple[PlantParams, str]:
    """The starting guess: ``[plant]`` of ``config`` if given, else the plant of the first log's
    metadata.

    Returns the parameters and a description of where they come from. Only the
    ``[plant]`` table of ``config`` is read (a file for ``tankd run`` serves as it is).
    """
    if config is not None:
        table, source = read_toml(config).get("plant", {}), f"[plant] of {config}"
    else:
        table, source = logs[0].plant, f"the plant in the metadata of {logs[0].path}"
    if not isinstance(table, Mapping):
        raise ConfigError(f"[plant] of {config} must be a table, got {table!r}")
    try:
        return PlantParams.from_mapping(table), source
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {exc}") from None


# ----------------------------------------------------------------------------- simulation


@numba.njit(cache=JIT_CACHE)
def _simulate(
    h0: FloatArray,
    starts: NDArray[np.int64],
    t: FloatArray,
    u: FloatArray,
    substep: float,
    pp: FloatArray,
) -> FloatArray:
    """Levels of every segment (rows ``starts[s]:starts[s+1]``), each from its start ``h0[s]``."""
    pt = _model_jit.unpack(pp)
    out = np.empty((t.shape[0], 3))
    for s in range(starts.shape[0] - 1):
        x1, x2, x3 = h0[s, 0], h0[s, 1], h0[s, 2]
        for k in range(starts[s], starts[s + 1]):
            out[k, 0], out[k, 1], out[k, 2] = x1, x2, x3
            if k + 1 < starts[s + 1]:
                dt = t[k + 1] - t[k]
                n = max(1, int(math.ceil(dt / substep - 1e-9)))
                x1, x2, x3 = _model_jit.step_point(x1, x2, x3, u[k], dt, n, pt)
    return out


@dataclass(frozen=True)
class _Stacked:
    """The segments' samples concatenated, in the form the compiled simulation takes."""

    starts: NDArray[np.int64]
    t: FloatArray
    u: FloatArray
    h: FloatArray

    @classmethod
    def of(cls, segments: Sequence[Segment]) -> _Stacked:
        starts = np.cumsum([0, *(s.n for s in segments)]).astype(np.int64)
        return cls(
            starts=starts,
            t=np.ascontiguousarray(np.concatenate([s.t for s in segments])),
            u=np.ascontiguousarray(np.concatenate([s.u for s in segments])),
            h=np.ascontiguousarray(np.concatenate([s.h for s in segments])),
        )

    def part(self, s: int) -> _Stacked:
        a, b = int(self.starts[s]), int(self.starts[s + 1])
        return _Stacked(np.array([0, b - a], dtype=np.int64), self.t[a:b], self.u[a:b], self.h[a:b])


def simulate(
    p: PlantParams, segments: Sequence[Segment], h0: FloatArray | None = None
) -> list[FloatArray]:
    """Simulated levels of each segment under ``p``, from ``h0`` (shape (S, 3); default the measured
    starts).
    """
    st = _Stacked.of(segments)
    starts = np.array([s.h[0] for s in segments]) if h0 is None else np.asarray(h0, dtype=float)
    out = _simulate(
        np.ascontiguousarray(starts), st.starts, st.t, st.u, _SUBSTEP_S, _model_jit.pack(p)
    )
    return [out[a:b] for a, b in zip(st.starts[:-1], st.starts[1:])]


def _get(p: PlantParams, name: str) -> float:
    if name[0] == "C":
        return p.C[int(name[1]) - 1]
    if name.startswith("alpha"):
        return p.alpha[int(name[5]) - 1]
    return float(getattr(p, name))


def _with(
    p: PlantParams, names: Sequence[str], values: Sequence[float] | FloatArray
) -> PlantParams:
    """``p`` with the named parameters replaced (the geometry and the rest unchanged)."""
    C, alpha = list(p.C), list(p.alpha)
    other: dict[str, float] = {}
    for name, v in zip(names, values):
        if name[0] == "C":
            C[int(name[1]) - 1] = float(v)
        elif name.startswith("alpha"):
            alpha[int(name[5]) - 1] = float(v)
        else:
            other[name] = float(v)
    return dataclasses.replace(p, C=tuple(C), alpha=tuple(alpha), **other)  # type: ignore[arg-type]  # C and alpha hold three values; mypy sees tuple[float, ...]


def _bounds(name: str, p: PlantParams, scale: float) -> tuple[float, float]:
    """Bounds of a parameter in the optimiser's units (value / scale): what PlantParams accepts."""
    if name.startswith("alpha"):
        return 1e-3 / scale, 1.0 / scale
    if name == "u0":
        return 0.0, (p.u_max - 1e-3) / scale
    return 1e-6, np.inf  # C and kq: positive


# ----------------------------------------------------------------------------- the fit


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


def identify(
    logs: Sequence[LogData], names: Sequence[str], start: PlantParams, start_source: str = "given"
) -> Fit:
    """Fit the named parameters to the logs' segments jointly, starting from ``start``.

    Raises :class:`NotIdentifiable` when the logs do not determine a named parameter
    (checked at the start point, before fitting, and again at the solution), and
    :class:`~daemon.config.ConfigError` when no log has a usable segment.
    """
    from scipy.optimize import least_squares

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

    def jac(z: FloatArray) -> FloatArray:  # the solver's first Jacobian is the one just checked
        return J0 if np.array_equal(z, prob.z0) else prob.jacobian(z)

    res = least_squares(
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
    z = res.x
    r = prob.residuals(z)
    J = prob.jacobian(z, central=True)
    n_res, n_par = r.size, z.size
    s = math.sqrt(float(r @ r) / max(n_res - n_par, 1))
    _refuse(J, z, prob.names, logs, max(s, NOISE_FLOOR_M), "solution")
    Jp = _projected(J, prob.p)
    cov_z = s**2 * np.linalg.pinv(Jp.T @ Jp)
    values = z[: prob.p] * prob.scale
    stderr = np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * prob.scale
    d = np.sqrt(np.maximum(np.diag(cov_z), 1e-300))
    corr = cov_z / np.outer(d, d)
    sv = np.linalg.svd(Jp * np.abs(z[: prob.p]), compute_uv=False)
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


# ----------------------------------------------------------------------------- output


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def fit_to_json(fit: Fit) -> dict[str, Any]:
    """The JSON document of ``tankd identify --json``.

    ``params`` maps each fitted name to its ``value``, ``stderr`` (the same unit), the
    ``start`` value and the relative standard error; ``correlation`` maps pairs of names
    to the parameters' correlation; ``plant`` is the full ``[plant]`` table written by
    ``--toml``. ``logs`` lists per log the samples and segments used, what was left out,
    and a simulated plant's own parameters and changes when the metadata has them.
    ``residual_rms_m`` is over every sample used; ``true_levels_rms_m``
    compares the fitted model's levels with the plant's true ones (FMU logs; null when
    a log has none); ``iterations`` counts the solver's residual evaluations.
    """
    params = {
        n: {
            "value": float(v),
            "stderr": float(s),
            "start": float(v0),
            "rel_stderr": _finite(s / abs(v)) if v else None,
        }
        for n, v, s, v0 in zip(fit.names, fit.values, fit.stderr, fit.start)
    }
    return {
        "params": params,
        "residual_rms_m": fit.residual_rms_m,
        "residual_rms_start_m": fit.residual_rms_start_m,
        "true_levels_rms_m": fit.true_levels_rms_m,
        "condition": _finite(fit.condition),
        "singular_values": [float(x) for x in fit.singular_values],
        "correlation": {
            a: {b: float(fit.correlation[i, j]) for j, b in enumerate(fit.names)}
            for i, a in enumerate(fit.names)
        },
        "n_samples": fit.n_samples,
        "n_segments": fit.n_segments,
        "iterations": fit.iterations,
        "jacobians": fit.jacobians,
        "time_s": fit.time_s,
        "start_source": fit.start_source,
        "solver": fit.message,
        "logs": [
            {
                "path": str(d.path),
                "samples": d.samples,
                "segments": len(d.segments),
                "skipped_invalid": d.skipped_invalid,
                "skipped_short": d.skipped_short,
                "simulated_plant": d.simulated_plant,
                "plant_changes_t": list(d.plant_changes),
            }
            for d in fit.logs
        ],
        "plant": fit.plant.to_dict(),
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def plant_toml(fit: Fit) -> str:
    """A ``[plant]`` table with the fitted values (the rest from the start), for a configuration
    file.
    """
    lines = [
        f"# fitted by tankd identify from {', '.join(d.path.name for d in fit.logs)}",
        f"# start: {fit.start_source}; residual RMS {fit.residual_rms_m * 1e3:.4g} mm",
        "# standard errors: " + ", ".join(f"{n} {s:.3g}" for n, s in zip(fit.names, fit.stderr)),
        "[plant]",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in fit.plant.to_dict().items()]
    return "\n".join(lines) + "\n"


def format_report(fit: Fit) -> str:
    """The fit for people: one row per parameter, then the fit's figures."""
    rows = [("parameter", "start", "fitted", "std. error", "rel. error", "change")]
    for n, v0, v, s in zip(fit.names, fit.start, fit.values, fit.stderr):
        rows.append(
            (
                n,
                f"{v0:.6g}",
                f"{v:.6g}",
                f"{s:.3g}",
                f"{100 * s / abs(v):.3g} %" if v else "-",
                f"{100 * (v / v0 - 1):+.3f} %" if v0 else "-",
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    corr = np.abs(fit.correlation - np.eye(len(fit.names)))
    i, j = np.unravel_index(int(np.argmax(corr)), corr.shape) if corr.size > 1 else (0, 0)
    lines += [
        "",
        f"residual RMS {fit.residual_rms_m * 1e3:.4g} mm (at the start "
        f"{fit.residual_rms_start_m * 1e3:.4g} mm); "
        f"condition {fit.condition:.3g}",
        f"{fit.n_samples} samples in {fit.n_segments} segment(s) of {len(fit.logs)} log(s); "
        f"{fit.iterations} evaluations in {fit.time_s:.2f} s; start: {fit.start_source}",
    ]
    if corr.size > 1:
        lines.append(
            f"strongest correlation: {fit.names[i]} / {fit.names[j]} {fit.correlation[i, j]:+.3f}"
        )
    return "\n".join(lines)


def plot_fit(fit: Fit, path: Path) -> Path:
    """Measured levels against the levels simulated with the fitted and with the start parameters,
    and the input.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError(
            "--plot needs matplotlib: install it with pip install 'tankd[plot]'"
        ) from None
    segments = [s for d in fit.logs for s in d.segments]
    fitted = simulate(fit.plant, segments, fit.h0)
    started = simulate(fit.start_plant, segments, fit.h0)
    n_logs = len(fit.logs)
    fig, axes = plt.subplots(
        2 * n_logs, 1, figsize=(9, 5.5 * n_logs), constrained_layout=True, squeeze=False
    )
    colours = ["tab:blue", "tab:orange", "tab:green"]
    for li, d in enumerate(fit.logs):
        ax_h, ax_u = axes[2 * li, 0], axes[2 * li + 1, 0]
        ax_u.sharex(ax_h)
        labelled = False
        for seg, lf, ls in zip(segments, fitted, started):
            if seg.log != li:
                continue
            for c in range(3):
                for levels, style, what in (
                    (seg.h, {"lw": 0.6, "alpha": 0.6}, "measured"),
                    (lf, {"lw": 1.2, "ls": "--"}, "fitted"),
                    (ls, {"lw": 0.8, "ls": ":"}, "start"),
                ):
                    ax_h.plot(
                        seg.t,
                        levels[:, c],
                        color=colours[c],
                        label=None if labelled else f"H{c + 1} {what}",
                        **style,
                    )
            labelled = True
            ax_u.step(seg.t, seg.u, where="post", color="k", lw=0.8)
        ax_h.set(
            ylabel="level (m)",
            title=f"{d.path.name}: measured, fitted (--) and start (:) parameters",
        )
        ax_u.set(ylabel="pump (V)", xlabel="t (s)")
        ax_h.legend(fontsize=7, ncol=3)
        for ax in (ax_h, ax_u):
            ax.grid(alpha=0.3)
    return save_figure(fig, path, ConfigError)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``tankd identify``."""
    parser.add_argument(
        "logs", nargs="+", type=Path, metavar="LOG.mcap", help="tankd MCAP log(s), fitted jointly"
    )
    parser.add_argument(
        "--fit",
        default=",".join(DEFAULT_FIT),
        metavar="NAMES",
        help=f"comma-separated parameters to fit, from {', '.join(FIT_NAMES)} "
        f"(default {','.join(DEFAULT_FIT)}); the others stay at their start values",
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="take the starting guess from this file's [plant] (default: the first log's plant)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--toml", type=Path, metavar="OUT", help="write the fitted [plant] table to OUT"
    )
    parser.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="save measured against simulated levels (needs matplotlib)",
    )


def main(args: argparse.Namespace) -> int:
    """Run ``tankd identify``; returns the exit code (bad input and unidentifiable parameters
    raise).
    """
    names = parse_fit(args.fit)
    read = [read_log(p) for p in args.logs]
    for log in read:
        if not log.complete:
            print(log.describe_cut(), file=sys.stderr)
    data = [log_data(log, i) for i, log in enumerate(read)]
    for d in data:
        if d.plant_changes:
            times = ", ".join(f"{t:g}" for t in d.plant_changes)
            print(
                f"{d.path}: warning: the simulated plant's parameters change during this log (at t "
                f"= {times} s): "
                "the fit finds one parameter set for the whole log",
                file=sys.stderr,
            )
    start, source = start_plant(args.config, data)
    try:
        fit = identify(data, names, start, source)
    except NotIdentifiable as exc:
        if args.json:
            print(
                json.dumps(
                    {
                        "error": str(exc),
                        "unidentifiable": list(exc.names),
                        "suggested_fit": list(exc.suggested_fit),
                    },
                    indent=2,
                )
            )
        raise
    if args.toml is not None:
        try:
            args.toml.write_text(plant_toml(fit))
        except OSError as exc:
            raise ConfigError(f"--toml {args.toml}: {exc.strerror or exc}") from None
        print(f"wrote the fitted [plant] table to {args.toml}", file=sys.stderr)
    if args.plot is not None:
        print(f"wrote the figure {plot_fit(fit, args.plot)}", file=sys.stderr)
    print(json.dumps(fit_to_json(fit), indent=2) if args.json else format_report(fit))
    return 0
