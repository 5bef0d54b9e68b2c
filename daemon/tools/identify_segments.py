"""The samples of tankd logs that ``tankd identify`` fits, and their simulation.

Each log is cut into segments of consecutive valid samples (which samples end a segment:
:mod:`daemon.tools.identify`); this module reads the logs, cuts them, parses the
command's ``--fit`` list and start parameters, and simulates the segments with the
model's compiled RK4 step. It knows nothing of the least-squares fit
(:mod:`daemon.tools.identify_fit`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from daemon._jitcache import ENABLED as JIT_CACHE
from daemon.config import ConfigError, read_toml
from daemon.logs.read import Log
from daemon.model import PlantParams
from daemon.model import _jit as _model_jit
from daemon.tools.identify_timing import LogTiming, log_timing

__all__ = [
    "FIT_NAMES",
    "DEFAULT_FIT",
    "MIN_SEGMENT_S",
    "Segment",
    "LogData",
    "parse_fit",
    "log_data",
    "start_plant",
]

FloatArray = NDArray[np.float64]

#: longest RK4 step of the simulation (s): one per 10 ms cycle; the levels' time constants
#: are tens of seconds, so it agrees with the FMU's two sub-steps to rounding
_SUBSTEP_S = 0.01

#: the parameters ``--fit`` may name, in their report order
FIT_NAMES = ("C1", "C2", "C3", "kq", "u0", "alpha1", "alpha2", "alpha3")
#: what ``--fit`` fits when not given
DEFAULT_FIT = ("C1", "C2", "C3", "kq", "u0")
#: shortest segment of valid samples that is fitted (s): a shorter one carries less about
#: the parameters than its three fitted start levels take away
MIN_SEGMENT_S = 2.0
#: interlock states whose sample is a valid reading followed by a real plant step
_VALID_INTERLOCKS = frozenset({"ok", "overflow"})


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
    #: the log's clock (:mod:`daemon.tools.identify_timing`); None for data not read from a log
    timing: LogTiming | None = None


def _valid(rec: Mapping[str, Any]) -> bool:
    h = rec.get("h")
    return (
        rec.get("interlock") in _VALID_INTERLOCKS
        and isinstance(h, list)
        and len(h) == 3
        and all(isinstance(v, (int, float)) and math.isfinite(v) for v in h)
    )


def _runs(steps: Sequence[Mapping[str, Any]], max_step: float = math.inf) -> list[tuple[int, int]]:
    """``(first, end)`` index ranges of consecutive valid samples (no gap in ``k``, time
    increasing by at most ``max_step``).
    """
    runs: list[tuple[int, int]] = []
    first: int | None = None
    for i, rec in enumerate(steps):
        ok = _valid(rec)
        if ok and first is not None:
            prev = steps[i - 1]
            if rec["k"] != prev["k"] + 1 or not prev["t"] < rec["t"] <= prev["t"] + max_step:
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
    """Cut one log into the segments the fit uses (see the module docstring for the rules).

    A log whose plant was off its clock at skipped ticks is cut there too
    (:class:`~daemon.tools.identify_timing.LogTiming`); one with nothing left is refused, naming
    that cause.
    """
    steps = log.steps
    timing = log_timing(log)
    segments: list[Segment] = []
    short = 0
    used = 0
    for first, end in _runs(steps, timing.max_step_s):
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
    if not segments and timing.cut_at_skips:
        raise ConfigError(f"{log.path}: {timing.refusal()}")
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
        timing=timing,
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
