"""Performance metrics of a run (PLANT.md): one module for the daemon, replay, tests and benchmarks.

All sums run over control steps. ``h`` are the *true* levels (m), ``h_ref`` the set
point in force at each step, ``u`` the applied voltage (NaN while the pump is stopped).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["tracking_metrics", "steady_state_metrics", "INPUT_CHANGE_V"]

#: an input change is a step with |du| above this (V)
INPUT_CHANGE_V = 1e-3


def _arrays(h: ArrayLike, h_ref: ArrayLike, u: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h = np.asarray(h, dtype=float).reshape(-1, 3)
    h_ref = np.asarray(h_ref, dtype=float).reshape(-1, 3)
    u = np.asarray(u, dtype=float).reshape(-1)
    if not (len(h) == len(h_ref) == len(u)):
        raise ValueError(f"h, h_ref and u need one row per step, got {len(h)}, {len(h_ref)}, {len(u)}")
    return h, h_ref, u


def _input_stats(u: np.ndarray) -> tuple[float, int]:
    # while the pump is stopped u is NaN: count the applied commands only, as 0 V
    du = np.diff(np.nan_to_num(u, nan=0.0))
    return float(np.sum(np.abs(du))), int(np.count_nonzero(np.abs(du) > INPUT_CHANGE_V))


def tracking_metrics(h: ArrayLike, h_ref: ArrayLike, u: ArrayLike) -> dict[str, Any]:
    """ISE, IAE, total variation of u, input changes, largest level and final offset.

    ``final_offset_m`` is the largest absolute level error over the tanks at the last step.
    """
    h, h_ref, u = _arrays(h, h_ref, u)
    e = h - h_ref
    tv, changes = _input_stats(u)
    return {
        "steps": int(len(h)),
        "ise": float(np.sum(e**2)),
        "iae": float(np.sum(np.abs(e))),
        "tv_u": tv,
        "input_changes": changes,
        "max_level_m": float(np.max(h)) if len(h) else float("nan"),
        "final_offset_m": float(np.max(np.abs(e[-1]))) if len(h) else float("nan"),
    }


def steady_state_metrics(t: ArrayLike, h: ArrayLike, h_ref: ArrayLike, u: ArrayLike, window_s: float = 50.0) -> dict[str, Any]:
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
