"""Robustness campaigns of many fast closed-loop runs, on a Dask cluster: what a campaign is.

A campaign file is a daemon configuration (``[plant]``, ``[controller.adp]``, ``[loop]``,
``[driver.fmu]``, ...: the base of every run; ``[plant]`` is the controllers' model) plus
``[campaign]`` (:class:`CampaignSettings`) and optionally ``[cluster]``. The runs are the
product scenarios x controllers x estimators x noise seeds x fault cases x plants, the
plants being the explicit ``cases`` and then ``runs`` Monte Carlo draws of
``[campaign.perturb]``. Draw
``j`` is seeded by ``(seed, j)`` alone, so every scenario and controller meets the same
plants (a paired comparison), and each run is a deterministic function of its
description: the results are the same bits whatever the number of workers or machines.

A run is the daemon's own path, not a second implementation: its configuration is the
base with a few tables overridden (:meth:`Campaign.tables`), checked by
:func:`daemon.service.settings.load_settings`, built by :func:`daemon.service.parts.build` and
run by :class:`daemon.rt.loop.ControlLoop` on virtual time (``plant = "fmu"``); ``plant = "model"``
steps the Python model instead (:func:`daemon.tools.simulate.run_closed_loop`: no interlocks,
no faults, no plant changes). The drawn plant goes into ``[driver.fmu.plant]``, the
simulated plant only.

The runs are carried out by :mod:`daemon.tools.campaign_runs`, their outputs made by
:mod:`daemon.tools.campaign_report`, and the command, ``tankd campaign``, is
:mod:`daemon.tools.campaign_cli` on top of the three.
"""

from __future__ import annotations

import argparse
import copy
import enum
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.cluster import ClusterSettings
from daemon.config import ConfigError, check, load_section, read_toml, section_to_dict
from daemon.control.registry import controllers
from daemon.estimation.estimator import EstimatorKind
from daemon.model import PlantParams
from daemon.model.scenarios import SCENARIOS
from daemon.tools.campaign_plants import Lazy, Perturbation, perturbations
from daemon.tools.campaign_plants import plants as make_plants
from drivers.fmu_faults import FaultSpec
from drivers.plant_changes import override_plant

__all__ = [
    "PlantKind",
    "FaultCase",
    "CampaignSettings",
    "Run",
    "Campaign",
    "CampaignError",
    "MAX_RUNS",
    "MAX_RUN_DURATION_S",
    "load_campaign",
]


#: the most runs a campaign may have (``campaign.runs`` draws per combination, and all runs
#: together): the draws and the tasks are made one at a time, but every run leaves a row
MAX_RUNS = 1_000_000
#: the longest ``campaign.duration`` (plant seconds): a run keeps its records for the metrics
MAX_RUN_DURATION_S = 86_400.0


class PlantKind(enum.Enum):
    """What a run's plant is: the FMU driver in fast mode, or the Python model."""

    FMU = "fmu"
    MODEL = "model"


class CampaignError(RuntimeError):
    """A run could not be carried out by the cluster (exit code 1)."""


@dataclass(frozen=True)
class FaultCase:
    """One fault case: a name and the ``[[driver.fmu.faults]]`` injected in its runs."""

    name: str
    faults: tuple[FaultSpec, ...] = ()


def _check_names(
    key: str, names: Sequence[str], allowed: Collection[str], norm: Callable[[str], str]
) -> None:
    """A non-empty list whose every entry (as ``norm`` spells it) is one of ``allowed``."""
    listed = ", ".join(allowed)
    check(len(names) > 0, key, list(names), f"a list of {listed}")
    for i, name in enumerate(names):
        check(norm(name) in allowed, f"{key}[{i}]", name, f"one of {listed}")


@dataclass(frozen=True)
class CampaignSettings:
    """The ``[campaign]`` table.

    Attributes:
        runs: Monte Carlo draws of ``perturb`` per (scenario, controller, seed, fault case),
            default 1 (with no ``perturb``: the nominal plant once); 0 with ``cases`` runs
            the explicit cases only; at most :data:`MAX_RUNS`, which also bounds the
            campaign's runs in all. Draws are made when a run needs them, so a long campaign
            holds one draw at a time (and a result row per run).
        seed: seed of the draws, default 1.
        scenarios: scenario names, default ``["S1"]``.
        controllers: controller names, default ``["ADP-2"]``.
        estimators: ``[estimator] kind`` of the runs (``"none"``, ``"ekf"``, ``"lowpass"``);
            empty (default) keeps the file's ``[estimator]`` (the daemon's default without one).
        plant: ``"fmu"`` (default: the FMU driver on virtual time, the daemon's loop) or
            ``"model"`` (the Python model, without the loop's interlocks, faults and plant
            changes).
        duration: plant seconds per run; -1 (default) is each scenario's length; at most
            :data:`MAX_RUN_DURATION_S` (a run keeps its records for the metrics).
        seeds: measurement noise seeds (``[driver.fmu] noise_seed``); empty (default) keeps
            each scenario's own; a scenario without noise gives the same run for each.
        offset_tank: the tank (1..3) whose steady-state offset is ``offset_m``, default 1
            (the tank the scenarios' set points name).
        window_s: the steady-state window of ``offset_m`` (s, the run's end), default 50.
        perturb: ``{field = {rel_std = ...} | {abs_std = ...}}`` per PlantParams field; the
            three entries of ``C`` and ``alpha`` are drawn independently.
        cases: explicit plants, each a table of PlantParams fields replacing the nominal
            ones, with an optional ``name``; they come before the draws. The nominal plant
            is ``[plant]`` with the file's ``[driver.fmu.plant]`` over it.
        faults: fault cases ``{name = "...", faults = [{kind = "bias", channel = 3, ...}]}``
            (the keys of ``[[driver.fmu.faults]]``); empty (default) is one case without
            faults. FMU plant only.
    """

    runs: int = 1
    seed: int = 1
    scenarios: tuple[str, ...] = ("S1",)
    controllers: tuple[str, ...] = ("ADP-2",)
    estimators: tuple[EstimatorKind, ...] = ()
    plant: PlantKind = PlantKind.FMU
    duration: float = -1.0
    seeds: tuple[int, ...] = ()
    offset_tank: int = 1
    window_s: float = 50.0
    perturb: Any = field(default_factory=dict)
    cases: tuple[Any, ...] = ()
    faults: tuple[FaultCase, ...] = ()

    def __post_init__(self) -> None:
        check(
            0 <= self.runs <= MAX_RUNS,
            "campaign.runs",
            self.runs,
            f"a number of draws in [0, {MAX_RUNS}]",
        )
        check(
            self.duration == -1.0 or 0 < self.duration <= MAX_RUN_DURATION_S,
            "campaign.duration",
            self.duration,
            f"-1 (each scenario's length) or plant seconds in (0, {MAX_RUN_DURATION_S:.0f}]",
        )
        check(
            self.offset_tank in (1, 2, 3),
            "campaign.offset_tank",
            self.offset_tank,
            "tank 1, 2 or 3",
        )
        check(self.window_s > 0, "campaign.window_s", self.window_s, "a time in seconds > 0")
        _check_names("campaign.scenarios", self.scenarios, SCENARIOS, str.upper)
        _check_names("campaign.controllers", self.controllers, controllers, str)
        check(
            isinstance(self.perturb, Mapping),
            "campaign.perturb",
            self.perturb,
            "a table {field = {rel_std = ...}} of PlantParams fields",
        )
        check(
            self.runs > 0 or len(self.cases) > 0,
            "campaign.runs",
            self.runs,
            "at least 1 draw, or explicit campaign.cases: the campaign has no plant to run",
        )
        check(
            not self.faults or self.plant is PlantKind.FMU,
            "campaign.faults",
            [f.name for f in self.faults],
            'only with plant = "fmu" (the model has no sensors to fault)',
        )
        check(
            len({f.name for f in self.faults}) == len(self.faults),
            "campaign.faults",
            [f.name for f in self.faults],
            "distinct names",
        )


@dataclass(frozen=True)
class Run:
    """One run of a campaign: which scenario, controller, seed, fault case and true plant."""

    index: int
    scenario: str
    controller: str
    estimator: str  # the [estimator] kind, "" for the file's
    case: str
    draw: int  # the Monte Carlo draw, -1 for an explicit case
    params: PlantParams
    noise_seed: int | None
    fault: str


@dataclass(frozen=True)
class Task:
    """What a worker needs for one run: the run, its full configuration tables and the output
    options.
    """

    run: Run
    tables: dict[str, Any]
    plant: PlantKind
    offset_tank: int
    window_s: float
    log: bool


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in, table by table (``over``'s values win); neither is
    changed.
    """
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


@dataclass
class Campaign:
    """A loaded, checked campaign: its settings, the base tables, the plants and the cluster."""

    settings: CampaignSettings
    base: dict[str, Any]
    nominal: PlantParams
    perturb: dict[str, Perturbation]
    plants: Sequence[tuple[str, int, PlantParams]]
    cluster: ClusterSettings

    def _axes(self) -> tuple[Sequence[Any], ...]:
        """The product's axes, slowest first: scenario, controller, estimator, seed, fault
        case, plant."""
        s = self.settings
        seeds: Sequence[int | None] = s.seeds or (None,)
        faults = [f.name for f in s.faults] or ["none"]
        estimators = [e.value for e in s.estimators] or [""]
        return s.scenarios, s.controllers, estimators, seeds, faults, self.plants

    def runs(self) -> Lazy[Run]:
        """Every run, in index order: scenario, controller, estimator, seed, fault case, plant
        (fastest); each made when it is read."""
        axes = self._axes()
        return Lazy(math.prod(len(a) for a in axes), lambda i: self._run(axes, i))

    @staticmethod
    def _run(axes: tuple[Sequence[Any], ...], i: int) -> Run:
        """Run ``i``: its place on each axis, as ``itertools.product`` orders them."""
        picks: list[Any] = []
        rest = i
        for axis in reversed(axes):
            rest, j = divmod(rest, len(axis))
            picks.append(axis[j])
        plant, fault, seed, estimator, controller, scenario = picks
        case, draw, params = plant
        return Run(i, scenario.upper(), controller, estimator, case, draw, params, seed, fault)

    def tables(self, run: Run, log_dir: Path | None = None) -> dict[str, Any]:
        """The full daemon configuration of ``run``: the base with the run's tables overridden."""
        s = self.settings
        service: dict[str, Any] = {"plant": "fmu", "scenario": run.scenario}
        if s.duration > 0:
            service["duration"] = s.duration
        fmu: dict[str, Any] = {"plant": run.params.to_dict()}
        if run.noise_seed is not None:
            fmu["noise_seed"] = run.noise_seed
        if s.faults:
            case = next(f for f in s.faults if f.name == run.fault)
            fmu["faults"] = [section_to_dict(f) for f in case.faults]
        over: dict[str, Any] = {
            "service": service,
            "controller": {"name": run.controller},
            "loop": {"fast": True},
            "driver": {"fmu": fmu},
        }
        if run.estimator:
            over["estimator"] = {"kind": run.estimator}
        if log_dir is not None:
            over["recorder"] = {"dir": str(log_dir / f"run-{run.index:05d}")}
        return _deep_merge(self.base, over)

    def tasks(self, log_dir: Path | None = None) -> Lazy[Task]:
        """One :class:`Task` per run, each made when it is read."""
        s, runs = self.settings, self.runs()

        def task(i: int) -> Task:
            r = runs[i]
            return Task(
                r, self.tables(r, log_dir), s.plant, s.offset_tank, s.window_s, log_dir is not None
            )

        return Lazy(len(runs), task)


def _check_total(s: CampaignSettings) -> None:
    """At most :data:`MAX_RUNS` runs in all, checked before any draw is made."""
    combos = len(s.scenarios) * len(s.controllers) * max(1, len(s.estimators))
    combos *= max(1, len(s.seeds)) * max(1, len(s.faults))
    total = combos * (len(s.cases) + s.runs)
    check(
        total <= MAX_RUNS,
        "campaign.runs",
        s.runs,
        f"at most {MAX_RUNS} runs in all, and this campaign has {total} (the product of the "
        "scenarios, controllers, estimators, seeds, fault cases and plants); fewer draws",
    )


def load_campaign(path: str | Path) -> Campaign:
    """Read and check a campaign file; every problem is a :class:`ConfigError` naming the key."""
    from daemon.service.settings import load_settings

    data = read_toml(path)
    if "campaign" not in data:
        raise ConfigError(
            f"campaign file {str(path)!r} has no [campaign] table; see docs/tools.md, "
            "section Campaigns"
        )
    table = data.pop("campaign")
    settings = load_section(CampaignSettings, table, "campaign")
    _check_total(settings)
    perturb = perturbations(settings.perturb)
    base = data
    first = load_settings(argparse.Namespace(), data=base)
    # the draws and cases are around the simulated plant: [plant] with the file's [driver.fmu.plant]
    # over it
    nominal = override_plant(
        first.plant, base.get("driver", {}).get("fmu", {}).get("plant", {}), "driver.fmu.plant"
    )
    plants = make_plants(nominal, perturb, settings.cases, settings.runs, settings.seed)
    fmu_table = base.get("driver", {}).get("fmu", {})
    check(
        settings.plant is PlantKind.FMU or not fmu_table.get("changes"),
        "campaign.plant",
        settings.plant.value,
        '"fmu" with [[driver.fmu.changes]] (the model plant does not change its parameters during '
        "a run)",
    )
    campaign = Campaign(settings, base, nominal, perturb, plants, first.cluster)
    # check every combination's configuration here, before a cluster starts (the plant varies only
    # in
    # [driver.fmu.plant], checked by the draws above)
    runs = campaign.runs()
    for i in range(0, len(runs), len(plants)):  # the first plant of each combination
        load_settings(argparse.Namespace(), data=campaign.tables(runs[i]))
    return campaign
