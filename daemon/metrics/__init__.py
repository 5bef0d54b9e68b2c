"""Performance metrics of a run (docs/plant.md): one module for the daemon, replay, tests, benches.

All sums run over control steps. ``h`` are the *true* levels (m), ``h_ref`` the set
point in force at each step, ``u`` the applied voltage (NaN while the pump is stopped).
A row of levels with a NaN (a failed reading in a log without true levels) is left out of
the level sums.

:func:`run_metrics` is the full set of a logged run (replay, the daemon's summary): the
tracking metrics plus ITAE, settling time and overshoot for each set point change,
clamped steps and the timing percentiles; :func:`event_metrics` counts a log's events.

Streaming forms for a service that runs for months (memory independent of the run's
length): :class:`TrackingSums` keeps the sums of :func:`tracking_metrics` step by step and
gives the same numbers; :mod:`daemon.metrics.histogram` holds durations in fixed
log-linear bins (HDR-style) whose percentiles are exact to the bin width.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "tracking_metrics",
    "TrackingSums",
    "steady_state_metrics",
    "named_offset",
    "run_metrics",
    "step_responses",
    "itae",
    "percentiles",
    "event_metrics",
    "INPUT_CHANGE_V",
    "SETTLING_FRACTION",
    "SETTLING_FLOOR_M",
]

#: math.isfinite, looked up once: TrackingSums.add calls it three times a step
_isfinite = math.isfinite

#: an input change is a step with |du| above this (V)
INPUT_CHANGE_V = 1e-3
#: settling band: this fraction of the set point change of each tank ...
SETTLING_FRACTION = 0.02
#: ... but never narrower than this (m), about twice the measurement noise of docs/plant.md
SETTLING_FLOOR_M = 1e-3


def _arrays(
    h: ArrayLike, h_ref: ArrayLike, u: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h = np.asarray(h, dtype=float).reshape(-1, 3)
    h_ref = np.asarray(h_ref, dtype=float).reshape(-1, 3)
    u = np.asarray(u, dtype=float).reshape(-1)
    if not (len(h) == len(h_ref) == len(u)):
        raise ValueError(
            f"h, h_ref and u need one row per step, got {len(h)}, {len(h_ref)}, {len(u)}"
        )
    return h, h_ref, u


def _input_stats(u: np.ndarray) -> tuple[float, int]:
    """Total variation and changes of the applied commands: while the pump is stopped u is
    NaN, a step that applied nothing (the change is from the last applied command to the
    next one, not to and from 0 V)."""
    applied = u[~np.isnan(u)]
    du = np.diff(applied)
    return float(np.sum(np.abs(du))), int(np.count_nonzero(np.abs(du) > INPUT_CHANGE_V))


def tracking_metrics(h: ArrayLike, h_ref: ArrayLike, u: ArrayLike) -> dict[str, Any]:
    """ISE, IAE, total variation of u, input changes, largest level and final offset.

    ``final_offset_m`` is the largest absolute level error over the tanks at the last step.
    """
    h, h_ref, u = _arrays(h, h_ref, u)
    e = h - h_ref
    tv, changes = _input_stats(u)
    valid = np.all(np.isfinite(e), axis=1)
    ev = e[valid]
    return {
        "steps": int(len(h)),
        "ise": float(np.sum(ev**2)),
        "iae": float(np.sum(np.abs(ev))),
        "tv_u": tv,
        "input_changes": changes,
        "max_level_m": float(np.max(h[valid])) if len(ev) else float("nan"),
        "final_offset_m": float(np.max(np.abs(ev[-1]))) if len(ev) else float("nan"),
    }


def steady_state_metrics(
    t: ArrayLike, h: ArrayLike, h_ref: ArrayLike, u: ArrayLike, window_s: float = 50.0
) -> dict[str, Any]:
    """Steady state over the last ``window_s`` seconds: mean offset and ripple per tank, chatter.

    ``mean_offset_m`` is the largest over the tanks of the mean error, ``ripple_m`` the
    largest peak-to-peak level, ``input_changes_per_s`` the chatter of u.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    h, h_ref, u = _arrays(h, h_ref, u)
    sel = t >= t[-1] - window_s
    e = h[sel] - h_ref[sel]
    _, changes = _input_stats(u[sel])
    span = max(float(t[sel][-1] - t[sel][0]), 1e-12)
    return {
        "window_s": float(window_s),
        "mean_offset_m": float(np.max(np.abs(np.mean(e, axis=0)))),
        "ripple_m": float(np.max(np.ptp(h[sel], axis=0))),
        "input_changes_per_s": changes / span,
    }


def named_offset(
    t: ArrayLike, h: ArrayLike, h_ref: ArrayLike, tank: int, window_s: float = 100.0
) -> float:
    """Mean error (m) of the level the set point names, over the last ``window_s`` seconds of
    the last set point.

    ``tank`` 1..3 is the named level (what an offset-free controller holds exactly; the
    other two follow the plant); 0, a full equilibrium, gives the largest mean error over
    the tanks, signed. Only the steps of the last set point are averaged.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    h, h_ref, _ = _arrays(h, h_ref, np.zeros(len(t)))
    start = _segments(h_ref)[-1][0] if len(h_ref) else 0
    sel = np.arange(len(t)) >= start
    sel &= t >= t[-1] - window_s
    e = np.nanmean(h[sel] - h_ref[sel], axis=0)
    if tank in (1, 2, 3):
        return float(e[tank - 1])
    return float(e[np.argmax(np.abs(e))])


def _segments(h_ref: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` index ranges over which the set point is constant."""
    if len(h_ref) == 0:
        return []
    change = np.flatnonzero(np.any(np.diff(h_ref, axis=0) != 0.0, axis=1)) + 1
    bounds = [0, *change.tolist(), len(h_ref)]
    return list(itertools.pairwise(bounds))


def itae(t: ArrayLike, h: ArrayLike, h_ref: ArrayLike) -> float:
    """Integral of time-weighted absolute error, as a sum over steps like ISE.

    ``sum_k (t_k - t_c) * ||h_k - h_ref_k||_1`` where ``t_c`` is the time of the latest set
    point change (the start of the run for the first set point): it penalises slow settling
    after each change, whatever its time in the run.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    h, h_ref, _ = _arrays(h, h_ref, np.zeros(len(t)))
    total = 0.0
    for i0, i1 in _segments(h_ref):
        err = np.sum(np.abs(h[i0:i1] - h_ref[i0:i1]), axis=1)
        total += float(np.nansum((t[i0:i1] - t[i0]) * err))
    return total


def step_responses(t: ArrayLike, h: ArrayLike, h_ref: ArrayLike) -> list[dict[str, Any]]:
    """Settling time and overshoot for each set point change (the first: from the start levels).

    For a change at ``t0`` from ``r_old`` to ``r_new`` (the first segment starts from the
    levels of its first step), each tank's band is ``max(SETTLING_FRACTION*|r_new-r_old|,
    SETTLING_FLOOR_M)``. ``settling_time_s`` is the time from ``t0`` to the first step after
    which every tank stays inside its band until the next change (None if the run or the
    segment ends outside). ``overshoot_m`` is the largest excursion past ``r_new`` in the
    direction of the change over the tanks, ``overshoot_pct`` the largest such excursion
    as a percentage of that tank's change (tanks whose change is below the band floor count
    in ``overshoot_m`` only).
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    h, h_ref, _ = _arrays(h, h_ref, np.zeros(len(t)))
    out: list[dict[str, Any]] = []
    for i0, i1 in _segments(h_ref):
        r_new = h_ref[i0]
        r_old = h_ref[i0 - 1] if i0 > 0 else _first_reading(h[i0:i1], r_new)
        delta = r_new - r_old
        band = np.maximum(SETTLING_FRACTION * np.abs(delta), SETTLING_FLOOR_M)
        e = h[i0:i1] - r_new
        inside = np.all(np.abs(e) <= band, axis=1)  # NaN compares False: outside
        outside = np.flatnonzero(~inside)
        if len(outside) == 0:
            settling: float | None = 0.0
        elif outside[-1] == len(e) - 1:
            settling = None
        else:
            settling = float(t[i0 + outside[-1] + 1] - t[i0])
        signed = np.sign(delta) * e  # NaN where a reading failed: no excursion seen
        past = np.max(np.where(np.isnan(signed), 0.0, signed), axis=0) if len(e) else np.zeros(3)
        past = np.where(delta == 0.0, 0.0, np.maximum(past, 0.0))
        big = np.abs(delta) >= SETTLING_FLOOR_M
        pct = float(np.max(100.0 * past[big] / np.abs(delta[big]))) if np.any(big) else 0.0
        out.append(
            {
                "t": float(t[i0]),
                "from": r_old.tolist(),
                "to": r_new.tolist(),
                "settling_time_s": settling,
                "overshoot_m": float(np.max(past)),
                "overshoot_pct": pct,
            }
        )
    return out


def _first_reading(h: np.ndarray, default: np.ndarray) -> np.ndarray:
    """The first row of ``h`` without NaN (a failed reading has none), else ``default``."""
    valid = np.flatnonzero(np.all(np.isfinite(h), axis=1))
    return h[valid[0]] if len(valid) else default


def percentiles(values: ArrayLike, prefix: str) -> dict[str, float]:
    """``{prefix}_p50``, ``_p99`` and ``_max`` of ``values`` (NaN ignored; NaN when none)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {
            f"{prefix}_p50": float("nan"),
            f"{prefix}_p99": float("nan"),
            f"{prefix}_max": float("nan"),
        }
    p50, p99 = np.percentile(v, [50, 99])
    return {
        f"{prefix}_p50": float(p50),
        f"{prefix}_p99": float(p99),
        f"{prefix}_max": float(np.max(v)),
    }


def run_metrics(
    t: ArrayLike,
    h: ArrayLike,
    h_ref: ArrayLike,
    u: ArrayLike,
    u_cmd: ArrayLike,
    compute_us: ArrayLike,
    lateness_us: ArrayLike,
    ts: float | None = None,
    read_us: ArrayLike = (),
    write_us: ArrayLike = (),
) -> dict[str, Any]:
    """Everything about a run from its per-step arrays (NaN for a missing ``u``/``u_cmd``).

    :func:`tracking_metrics` plus ``duration_s`` (``t[-1] - t[0] + ts``, ``ts`` defaulting
    to the median step), ``itae``, ``responses`` (:func:`step_responses`),
    ``clamped_steps`` (steps whose applied u differs from the controller's u_cmd) and the
    p50/p99/max of compute time, the driver's read and write times (NaN where not logged:
    logs of an older loop) and lateness (µs).
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    h, h_ref, u = _arrays(h, h_ref, u)
    u_cmd = np.asarray(u_cmd, dtype=float).reshape(-1)
    out = tracking_metrics(h, h_ref, u)
    if ts is None:
        ts = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out["duration_s"] = float(t[-1] - t[0] + ts) if len(t) else 0.0
    out["itae"] = itae(t, h, h_ref)
    both = np.isfinite(u) & np.isfinite(u_cmd)
    out["clamped_steps"] = int(np.count_nonzero(u[both] != u_cmd[both]))
    out.update(percentiles(compute_us, "compute_us"))
    out.update(percentiles(read_us, "read_us"))
    out.update(percentiles(write_us, "write_us"))
    out.update(percentiles(lateness_us, "lateness_us"))
    out["responses"] = step_responses(t, h, h_ref)
    return out


def event_metrics(events: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Counts of a log's events: overruns (and ticks they skipped), dropped records,
    interlocks by state (``overflow``, ``hold``, ``fault``; a return to ``ok`` is not
    counted) and faults by problem."""
    overruns = skipped = dropped = 0
    interlocks: Counter[str] = Counter()
    faults: Counter[str] = Counter()
    for ev in events:
        kind = ev.get("kind")
        if kind == "overrun":
            overruns += 1
            skipped += int(ev.get("skipped", 0) or 0)
        elif kind == "dropped":
            dropped += int(ev.get("count", 0) or 0)
        elif kind == "interlock" and ev.get("state", "unknown") != "ok":
            interlocks[str(ev.get("state", "unknown"))] += 1
        elif kind == "fault":
            faults[str(ev.get("problem", "unknown"))] += 1
    return {
        "overruns": overruns,
        "skipped_ticks": skipped,
        "dropped_records": dropped,
        "interlocks": dict(sorted(interlocks.items())),
        "faults": dict(sorted(faults.items())),
    }


class TrackingSums:
    """:func:`tracking_metrics` as running sums: one :meth:`add` per step, constant memory.

    :meth:`metrics` gives what :func:`tracking_metrics` gives on the same rows (up to the
    order of the floating-point additions). Only the loop's thread may call :meth:`add`.
    """

    __slots__ = (
        "_last_abs",
        "_u_prev",
        "iae",
        "input_changes",
        "ise",
        "max_level_m",
        "steps",
        "tv_u",
    )

    def __init__(self) -> None:
        self.steps = 0
        self.ise = 0.0
        self.iae = 0.0
        self.tv_u = 0.0
        self.input_changes = 0
        self.max_level_m = -math.inf
        #: the absolute errors of the last step with finite ones: the final offset is their
        #: largest (taken in :meth:`metrics`, not at every step)
        self._last_abs: tuple[float, ...] = (math.nan,)
        self._u_prev: float | None = None

    def add(self, h: Sequence[float], h_ref: Sequence[float], u: float) -> None:
        """One step: true levels ``h`` (three, NaN allowed), set point ``h_ref`` (three),
        applied ``u`` (NaN: stopped).

        The loop's thread calls it at every cycle: the levels are unpacked once and the
        highest level is compared before it is taken, the same numbers with fewer calls.
        """
        self.steps += 1
        if u == u:  # applied commands only: a stopped pump (NaN) applies none
            prev = self._u_prev
            if prev is not None:
                du = abs(u - prev)
                self.tv_u += du
                if du > INPUT_CHANGE_V:
                    self.input_changes += 1
            self._u_prev = u
        h0, h1, h2 = h
        r0, r1, r2 = h_ref
        e0, e1, e2 = h0 - r0, h1 - r1, h2 - r2
        if _isfinite(e0) and _isfinite(e1) and _isfinite(e2):
            self.ise += e0 * e0 + e1 * e1 + e2 * e2
            a0, a1, a2 = abs(e0), abs(e1), abs(e2)
            self.iae += a0 + a1 + a2
            self._last_abs = (a0, a1, a2)
            top = self.max_level_m
            if h0 > top or h1 > top or h2 > top:
                self.max_level_m = max(h0, h1, h2)

    def metrics(self) -> dict[str, Any]:
        """The :func:`tracking_metrics` keys; ``{}`` before the first step."""
        if not self.steps:
            return {}
        valid = self.max_level_m != -math.inf
        return {
            "steps": self.steps,
            "ise": self.ise,
            "iae": self.iae,
            "tv_u": self.tv_u,
            "input_changes": self.input_changes,
            "max_level_m": self.max_level_m if valid else math.nan,
            "final_offset_m": max(self._last_abs),
        }
