"""The simulated plant's own parameters and their changes during a run.

A simulated plant (the FMU driver, and through it ``tankd emulate``) need not be the
controller's model: ``[driver.fmu.plant]`` overrides any :class:`daemon.model.PlantParams`
field of ``[plant]`` for the plant only, so that a controller designed on ``[plant]`` runs
against a plant that differs from it, as on a real rig. ``[[driver.fmu.changes]]`` then
changes fields during the run, from plant time ``at_s`` on: at once, or over ``ramp_s``
seconds linearly from the value in force to the new one (a drift, set anew each cycle)::

    [driver.fmu.plant]
    kq = 9.4e-5
    [[driver.fmu.changes]]
    at_s = 150.0
    C = [1.1081e-4, 7.6e-5, 8.2107e-5]
    [[driver.fmu.changes]]
    at_s = 100.0
    ramp_s = 60.0
    kq = 6.8e-5

Changes of one field must not overlap (the next starts at or after the previous one's
end); changes of different fields may. Every parameter set the schedule passes through
is checked by :class:`~daemon.model.PlantParams` when the configuration is loaded. An FMU
that tankd did not build may lack the PlantParams names; a change then names the FMU's
own tunable parameters (``gain = 6.8e-5``), which the FMU driver checks against its model
description (:mod:`drivers.fmu_mapping`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from daemon.config import ConfigError, load_section
from daemon.model import PlantParams

__all__ = [
    "PLANT_FIELDS",
    "PlantChange",
    "ChangeSchedule",
    "ChangeProgress",
    "Phase",
    "override_plant",
    "fmu_values",
]

#: the names a plant table may set: the fields of :class:`PlantParams`
PLANT_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PlantParams))
#: fields that hold one value per tank (FMU variables ``alpha1..3``, ``C1..3``)
_TRIPLES = ("alpha", "C")
#: a change is due at the first cycle whose plant time is within this of ``at_s`` or later
_EPS = 1e-9


def override_plant(base: PlantParams, values: Mapping[str, Any], key: str) -> PlantParams:
    """``base`` with the fields in ``values`` replaced; unknown names and bad values raise
    ``ConfigError``.

    ``key`` names the table in the message (``driver.fmu.plant``).
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"[{key}] must be a table of plant parameters, got {values!r}")
    unknown = sorted(set(values) - set(PLANT_FIELDS))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'{key}.{k}' for k in unknown)}; allowed in [{key}]: "
            f"the plant parameters {', '.join(PLANT_FIELDS)}"
        )
    try:
        return dataclasses.replace(base, **dict(values))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[{key}] {exc}") from None


@dataclass(frozen=True)
class _Timing:
    at_s: float
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.at_s >= 0:
            raise ValueError(f"at_s = {self.at_s!r} is not allowed: a plant time in seconds >= 0")
        if not self.ramp_s >= 0:
            raise ValueError(
                f"ramp_s = {self.ramp_s!r} is not allowed: a ramp length in seconds >= 0 (0: at "
                "once)"
            )


@dataclass(frozen=True)
class PlantChange:
    """One ``[[driver.fmu.changes]]`` entry: from plant time ``at_s`` on, ``values`` (over
    ``ramp_s``).
    """

    at_s: float
    ramp_s: float
    values: Mapping[str, Any]

    @classmethod
    def from_table(cls, table: Any, key: str) -> PlantChange:
        """Parse one entry (``key`` names it in errors, e.g. ``driver.fmu.changes[0]``).

        Keys other than ``at_s``, ``ramp_s`` and the PlantParams fields are FMU parameter
        names: numbers here, checked against the FMU by the driver.
        """
        if not isinstance(table, Mapping):
            raise ConfigError(
                f"{key} = {table!r} has the wrong type: expected a table with at_s and plant "
                "parameters"
            )
        if "at_s" not in table:
            raise ConfigError(
                f"{key} has no at_s: give the plant time (s) from which the change applies"
            )
        values = {k: v for k, v in table.items() if k not in ("at_s", "ramp_s")}
        if not values:
            raise ConfigError(
                f"{key} changes nothing: give at least one plant parameter "
                f"({', '.join(PLANT_FIELDS)})"
            )
        for name, value in values.items():
            if name not in PLANT_FIELDS and (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
            ):
                raise ConfigError(
                    f"{key}.{name} = {value!r} is not allowed: an FMU parameter's new value, a "
                    "finite number"
                )
        timing = load_section(
            _Timing, {k: v for k, v in table.items() if k in ("at_s", "ramp_s")}, key
        )
        return cls(timing.at_s, timing.ramp_s, values)

    @property
    def end_s(self) -> float:
        """When the new values are fully in force."""
        return self.at_s + self.ramp_s

    def describe(self) -> dict[str, Any]:
        """Plain data for the log's metadata."""
        return {
            "at_s": self.at_s,
            "ramp_s": self.ramp_s,
            "values": {k: _plain(v) for k, v in self.values.items()},
        }


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _blend(v0: Any, v1: Any, f: float) -> Any:
    if isinstance(v0, tuple):
        return tuple(a + (b - a) * f for a, b in zip(v0, v1))
    return v0 + (v1 - v0) * f


@dataclass(frozen=True)
class _Segment:
    """One field's move from ``v0`` to ``v1`` over ``[t0, t1]`` (a step when ``t0 == t1``)."""

    name: str
    t0: float
    t1: float
    v0: Any
    v1: Any

    def value(self, t: float) -> Any:
        if t + _EPS >= self.t1:
            return self.v1
        return _blend(self.v0, self.v1, (t - self.t0) / (self.t1 - self.t0))


def _check_overlaps(changes: Sequence[PlantChange], order: Sequence[int], key: str) -> None:
    """No change of a field starts while an earlier change still ramps it."""
    busy: dict[str, tuple[float, int]] = {}  # field -> (end of its last change, its index)
    for i in order:
        ch = changes[i]
        for name in ch.values:
            end, j = busy.get(name, (-math.inf, -1))
            if ch.at_s + _EPS < end:
                raise ConfigError(
                    f"{key}[{i}] changes {name} from at_s = {ch.at_s} while {key}[{j}] still "
                    f"ramps it until {end} s: start it at or after {end} s"
                )
            busy[name] = (ch.end_s, i)


class ChangeSchedule:
    """The simulated plant's parameters as a function of plant time, checked at construction.

    ``base`` is the plant at time 0 (``[plant]`` with ``[driver.fmu.plant]``), ``changes``
    the entries of ``[[driver.fmu.changes]]`` (``key`` names them in errors), ``fmu_base``
    the values at time 0 of the FMU parameters that changes name directly.
    """

    def __init__(
        self,
        base: PlantParams,
        changes: tuple[PlantChange, ...],
        key: str = "driver.fmu.changes",
        fmu_base: Mapping[str, float] | None = None,
    ) -> None:
        self.base = base
        self.changes = changes
        order = sorted(range(len(changes)), key=lambda i: changes[i].at_s)
        current = base
        raw = dict(fmu_base or {})  # FMU parameters named directly: the value in force
        _check_overlaps(changes, order, key)
        segments: list[_Segment] = []
        #: per change, the values in force just before it (its fields only)
        self.previous: list[dict[str, Any]] = [{} for _ in changes]
        for i in order:
            ch = changes[i]
            plant = {n: v for n, v in ch.values.items() if n in PLANT_FIELDS}
            target = override_plant(current, plant, f"{key}[{i}]")
            for n, v in ch.values.items():
                if n not in plant and n not in raw:
                    raise ConfigError(
                        f"unknown key {key}[{i}].{n}: not a plant parameter "
                        f"({', '.join(PLANT_FIELDS)})"
                    )
                v0, v1 = (
                    (getattr(current, n), getattr(target, n)) if n in plant else (raw[n], float(v))
                )
                self.previous[i][n] = _plain(v0)
                segments.append(_Segment(n, ch.at_s, ch.end_s, v0, v1))
                if n not in plant:
                    raw[n] = float(v)
            current = target
        self._segments = sorted(segments, key=lambda s: s.t0)
        self.end_s = max((c.end_s for c in changes), default=0.0)
        self._check_breakpoints(key)

    def _check_breakpoints(self, key: str) -> None:
        """Every set of values the schedule passes through is a plant.

        The rules are linear in time, so the breakpoints suffice.
        """
        for t in sorted({c.at_s for c in self.changes} | {c.end_s for c in self.changes}):
            try:
                self.params_at(t)
            except ValueError as exc:
                raise ConfigError(f"[[{key}]] the plant at t = {t} s is not valid: {exc}") from None

    def __bool__(self) -> bool:
        return bool(self.changes)

    def values_at(self, t: float) -> dict[str, Any]:
        """The fields (and FMU parameters) that changes have moved by plant time ``t``, with their
        values.
        """
        out: dict[str, Any] = {}
        for seg in self._segments:
            if t + _EPS < seg.t0:
                break
            out[seg.name] = seg.value(t)
        return out

    def params_at(self, t: float) -> PlantParams:
        """The whole plant at plant time ``t``."""
        return dataclasses.replace(
            self.base, **{n: v for n, v in self.values_at(t).items() if n in PLANT_FIELDS}
        )


def fmu_values(name: str, value: Any) -> dict[str, float]:
    """The project FMU's variables for one plant field: ``C`` -> ``C1..C3``, ``kq`` -> ``kq``."""
    if name in _TRIPLES:
        return {f"{name}{i + 1}": float(v) for i, v in enumerate(value)}
    return {name: float(value)}


class Phase(enum.Enum):
    """What a ``plant_change`` event reports: a change at once, a ramp's start or its end."""

    STEP = "step"
    RAMP = "ramp"
    RAMP_END = "ramp_end"


class ChangeProgress:
    """One run's way through a :class:`ChangeSchedule`: what to set and what to report, when.

    :attr:`due` is the plant time of the next thing to do (``inf``: nothing more;
    ``-inf`` while a ramp moves, i.e. every cycle): the schedule's values are constant
    between these times, so a cycle costs one comparison (``t + 1e-9 >= due``) until then.
    """

    def __init__(self, schedule: ChangeSchedule) -> None:
        self.schedule = schedule
        self._started: set[int] = set()
        self._ended: set[int] = set()
        self._in_force: dict[str, float] = {}
        self.due = self._next_due()

    def advance(
        self, t: float, set_values: Callable[[dict[str, float]], None]
    ) -> list[tuple[str, int, Phase]]:
        """At plant time ``t``: ``set_values`` the FMU values that differ from those in force,
        and return the reports due now (message, the change's index, phase)."""
        values: dict[str, float] = {}
        for name, value in self.schedule.values_at(t).items():
            values.update(fmu_values(name, value) if name in PLANT_FIELDS else {name: float(value)})
        new = {n: v for n, v in values.items() if self._in_force.get(n) != v}
        if new:
            set_values(new)
            self._in_force.update(new)
        reports = []
        for i, ch in enumerate(self.schedule.changes):
            if i not in self._started and t + _EPS >= ch.at_s:
                self._started.add(i)
                what = ", ".join(f"{n} = {_fmt(v)}" for n, v in ch.values.items())
                how = f"over {ch.ramp_s:g} s" if ch.ramp_s else "at once"
                phase = Phase.RAMP if ch.ramp_s else Phase.STEP
                reports.append((f"plant change {i}: {what} from t = {t:.3f} s, {how}", i, phase))
            if ch.ramp_s and i in self._started and i not in self._ended and t + _EPS >= ch.end_s:
                self._ended.add(i)
                reports.append(
                    (f"plant change {i}: ramp complete at t = {t:.3f} s", i, Phase.RAMP_END)
                )
        self.due = self._next_due()
        return reports

    def _next_due(self) -> float:
        due = math.inf
        for i, ch in enumerate(self.schedule.changes):
            if i not in self._started:
                due = min(due, ch.at_s)
            elif ch.ramp_s and i not in self._ended:
                return -math.inf
        return due


def _fmt(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return f"{value:g}"
