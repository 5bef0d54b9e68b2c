"""The plants of a campaign: the explicit cases and the Monte Carlo draws, made on demand.

Draw ``j`` of a campaign seeded ``seed`` is a function of ``(seed, j)`` alone, so it need not
be kept: :class:`Lazy` makes it again whenever its run is read, and a campaign of any
number of runs holds one draw at a time (:mod:`daemon.tools.campaign` describes the campaign).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar, overload

import numpy as np

from daemon.config import ConfigError, check, load_section
from daemon.model import PlantParams

__all__ = ["Lazy", "Perturbation", "PLANT_FIELDS", "perturbations", "draw", "case", "plants"]


@dataclass(frozen=True)
class Perturbation:
    """A normal draw of one PlantParams field: ``rel_std`` (of the nominal value) or ``abs_std``."""

    rel_std: float = 0.0
    abs_std: float = 0.0

    def __post_init__(self) -> None:
        if self.rel_std < 0 or self.abs_std < 0:
            raise ValueError(
                f"standard deviations must be >= 0, got rel_std = {self.rel_std}, abs_std = "
                f"{self.abs_std}"
            )
        if (self.rel_std > 0) == (self.abs_std > 0):
            raise ValueError(
                "give exactly one of rel_std (relative, e.g. 0.03) and abs_std (absolute, in the "
                "field's unit) > 0"
            )

    def draw(self, nominal: float, z: float) -> float:
        """The drawn value for a standard normal ``z``."""
        return nominal * (1.0 + self.rel_std * z) if self.rel_std else nominal + self.abs_std * z


T = TypeVar("T")

PLANT_FIELDS = tuple(f.name for f in dataclasses.fields(PlantParams))


def perturbations(table: Mapping[str, Any]) -> dict[str, Perturbation]:
    out = {}
    for name, spec in table.items():
        check(
            name in PLANT_FIELDS,
            f"campaign.perturb.{name}",
            spec,
            f"a PlantParams field: {', '.join(PLANT_FIELDS)}",
        )
        out[name] = load_section(Perturbation, spec, f"campaign.perturb.{name}")
    return {
        name: out[name] for name in PLANT_FIELDS if name in out
    }  # the draw order is the field order


def draw(
    nominal: PlantParams, perturb: Mapping[str, Perturbation], seed: int, j: int
) -> PlantParams:
    """Draw ``j`` of the campaign seeded ``seed``: a function of ``(seed, j)`` alone."""
    rng = np.random.default_rng([seed, j])
    values = nominal.to_dict()
    for name, pert in perturb.items():
        v = values[name]
        if isinstance(v, list):
            values[name] = [pert.draw(x, z) for x, z in zip(v, rng.standard_normal(len(v)))]
        else:
            values[name] = pert.draw(v, float(rng.standard_normal()))
    try:
        return PlantParams.from_mapping(values)
    except ValueError as exc:
        raise ConfigError(
            f"campaign.perturb: draw {j} of seed {seed} is not a valid plant ({exc}); "
            "lower the standard deviations"
        ) from None


def case(nominal: PlantParams, table: Any, i: int) -> tuple[str, PlantParams]:
    key = f"campaign.cases[{i}]"
    check(
        isinstance(table, Mapping),
        key,
        table,
        "a table of PlantParams fields with an optional name",
    )
    values = dict(table)
    name = values.pop("name", f"case {i}")
    check(isinstance(name, str), f"{key}.name", name, "a string")
    for k in values:
        check(
            k in PLANT_FIELDS,
            f"{key}.{k}",
            values[k],
            f"a PlantParams field: {', '.join(PLANT_FIELDS)}",
        )
    try:
        return name, PlantParams.from_mapping({**nominal.to_dict(), **values})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{key}: {exc}") from None


class Lazy(Sequence[T]):
    """A read-only sequence of ``n`` items, item ``i`` made by ``make(i)`` when it is asked for.

    The runs, tasks and draws of a campaign: their number is bounded by :data:`MAX_RUNS`, their
    memory by one item, whatever ``n``.
    """

    def __init__(self, n: int, make: Callable[[int], T]) -> None:
        self._n, self._make = n, make

    def __len__(self) -> int:
        return self._n

    @overload
    def __getitem__(self, i: int) -> T: ...

    @overload
    def __getitem__(self, i: slice) -> list[T]: ...

    def __getitem__(self, i: int | slice) -> T | list[T]:
        if isinstance(i, slice):
            return [self._make(j) for j in range(*i.indices(self._n))]
        j = i + self._n if i < 0 else i
        if not 0 <= j < self._n:
            raise IndexError(f"item {i} of {self._n}")
        return self._make(j)

    def __iter__(self) -> Iterator[T]:
        return map(self._make, range(self._n))


def plants(
    nominal: PlantParams,
    perturb: Mapping[str, Perturbation],
    cases: Sequence[Any],
    runs: int,
    seed: int,
) -> Lazy[tuple[str, int, PlantParams]]:
    """The explicit cases, then the draws: each draw is checked here, one at a time, and made
    again when its run is read (it is a function of the seed and its number alone)."""
    explicit = [(name, -1, p) for name, p in (case(nominal, t, i) for i, t in enumerate(cases))]

    def plant(i: int) -> tuple[str, int, PlantParams]:
        if i < len(explicit):
            return explicit[i]
        j = i - len(explicit)
        return f"draw {j}", j, draw(nominal, perturb, seed, j)

    out = Lazy(len(explicit) + runs, plant)
    if perturb:  # without perturbations every draw is the nominal plant
        for j in range(len(explicit), len(out)):
            out[j]
    return out


# --------------------------------------------------------------------------------------
# Command line
