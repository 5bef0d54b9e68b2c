"""The checks of the plant parameters (:class:`daemon.model.PlantParams`).

Every parameter a finite number (``alpha`` and ``C`` a triple of them, one per tank), on
its physical side of zero, and consistent with the others (the control range, the pump's
dead zone, the geometry). Each error is a :class:`ValueError` that names the parameter and
what it must be.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

__all__ = ["SCALARS", "triple", "number", "check_signs", "check_relations"]

#: the parameters that are one number each (``alpha`` and ``C`` are one per tank)
SCALARS = ("hmax", "a", "b", "c", "w", "R", "kq", "u0", "u_min", "u_max", "beta3_floor_level")


def triple(value: Any, name: str) -> tuple[float, float, float]:
    """``value`` as three floats: a number for all three tanks, or a list of three."""

    def real(v: Any) -> bool:
        return isinstance(v, numbers.Real) and not isinstance(v, bool)

    if real(value):
        value = (value, value, value)
    if not isinstance(value, (list, tuple, np.ndarray)) or not all(real(v) for v in value):
        raise ValueError(
            f"plant parameter {name!r} must be a number or a list of 3 numbers, got {value!r}"
        )
    out = tuple(float(v) for v in value)
    if len(out) != 3:
        raise ValueError(
            f"plant parameter {name!r} needs exactly 3 values (one per tank), got {len(out)}"
        )
    return out[0], out[1], out[2]


def number(value: Any, name: str) -> float:
    """``value`` as a finite float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"plant parameter {name!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"plant parameter {name!r} must be finite, got {value!r}")
    return float(value)


def check_signs(p: Any) -> None:
    """Each parameter of ``p`` (a PlantParams) on its physical side of zero."""
    for name in ("hmax", "a", "c", "w", "R", "kq", "beta3_floor_level"):
        if getattr(p, name) <= 0:
            raise ValueError(f"plant parameter {name!r} must be positive, got {getattr(p, name)!r}")
    if p.b < 0:
        raise ValueError(
            f"plant parameter 'b' must be >= 0 (a negative section widening), got {p.b!r}"
        )
    for i, (al, ci) in enumerate(zip(p.alpha, p.C), start=1):
        if not (0 < al <= 1):
            raise ValueError(f"plant parameter 'alpha' of tank {i} must lie in (0, 1], got {al!r}")
        if not (ci > 0 and math.isfinite(ci)):
            raise ValueError(f"plant parameter 'C' of tank {i} must be positive, got {ci!r}")


def check_relations(p: Any) -> None:
    """The parameters of ``p`` (a PlantParams) consistent with each other (ranges, dead zone,
    geometry)."""
    if p.u0 < 0:
        raise ValueError(f"plant parameter 'u0' (pump dead zone) must be >= 0, got {p.u0!r}")
    if not p.u_min < p.u_max:
        raise ValueError(
            f"plant parameters 'u_min' ({p.u_min}) and 'u_max' ({p.u_max}) are reversed "
            "or equal: "
            "the control range needs u_min < u_max"
        )
    if p.u_max <= p.u0:
        raise ValueError(
            f"plant parameter 'u_max' ({p.u_max}) must exceed the dead zone u0 ({p.u0})"
        )
    if p.hmax >= 2 * p.R:
        raise ValueError(
            f"plant parameter 'hmax' ({p.hmax}) must be below the bottom tank's diameter 2R"
        )
    if p.beta3_floor_level >= p.hmax:
        raise ValueError("plant parameter 'beta3_floor_level' must be below 'hmax'")
