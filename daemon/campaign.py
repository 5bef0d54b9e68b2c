"""``tankd campaign``: robustness campaigns of many fast closed-loop runs, on a Dask cluster.

A campaign file is a daemon configuration (``[plant]``, ``[controller.adp]``, ``[loop]``,
``[driver.fmu]``, ...: the base of every run; ``[plant]`` is the controllers' model) plus
``[campaign]`` (:class:`CampaignSettings`) and optionally ``[cluster]``. The runs are the
product scenarios x controllers x estimators x noise seeds x fault cases x plants, the plants being
the
explicit ``cases`` and then ``runs`` Monte Carlo draws of ``[campaign.perturb]``. Draw
``j`` is seeded by ``(seed, j)`` alone, so every scenario and controller meets the same
plants (a paired comparison), and each run is a deterministic function of its
description: the results are the same bits whatever the number of workers or machines.

A run is the daemon's own path, not a second implementation: its configuration is the
base with a few tables overridden (:meth:`Campaign.tables`), checked by
:func:`daemon.settings.load_settings`, built by :func:`daemon.service.build` and run by
:class:`daemon.loop.ControlLoop` on virtual time (``plant = "fmu"``); ``plant = "model"``
steps the Python model instead (:func:`daemon.simulate.run_closed_loop`: no interlocks,
no faults, no plant changes). The drawn plant goes into ``[driver.fmu.plant]``, the simulated plant
only.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import enum
import itertools
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from daemon.cluster import ClusterSettings, Progress, open_client, resolve
from daemon.config import ConfigError, check, load_section, read_toml, section_to_dict
from daemon.control.registry import CONTROLLERS
from daemon.estimation.estimator import EstimatorKind
from daemon.metrics import event_metrics, named_offset, steady_state_metrics
from daemon.model import PlantParams
from daemon.scenarios import SCENARIOS
from drivers.fmu import FaultSpec
from drivers.plant_changes import override_plant

__all__ = [
    "PlantKind",
    "Perturbation",
    "FaultCase",
    "CampaignSettings",
    "Run",
    "Campaign",
    "CampaignError",
    "load_campaign",
    "execute",
    "run_sequential",
    "run_on_cluster",
    "summarise",
    "write_csv",
    "write_plot",
    "add_arguments",
    "main",
    "METRICS",
]

#: the per-run metrics that the summary, the CSV and the plot cover
METRICS = (
    "ise",
    "iae",
    "tv_u",
    "input_changes",
    "max_level_m",
    "offset_m",
    "interlocks",
    "overruns",
)


class PlantKind(enum.Enum):
    """What a run's plant is: the FMU driver in fast mode, or the Python model."""

    FMU = "fmu"
    MODEL = "model"


class CampaignError(RuntimeError):
    """A run could not be carried out by the cluster (exit code 1)."""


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


@dataclass(frozen=True)
class FaultCase:
    """One fault case: a name and the ``[[driver.fmu.faults]]`` injected in its runs."""

    name: str
    faults: tuple[FaultSpec, ...] = ()


@dataclass(frozen=True)
class CampaignSettings:
    """The ``[campaign]`` table.

    Attributes:
        runs: Monte Carlo draws of ``perturb`` per (scenario, controller, seed, fault case),
            default 1 (with no ``perturb``: the nominal plant once); 0 with ``cases`` runs
            the explicit cases only.
        seed: seed of the draws, default 1.
        scenarios: scenario names, default ``["S1"]``.
        controllers: controller names, default ``["ADP-2"]``.
        estimators: ``[estimator] kind`` of the runs (``"none"``, ``"ekf"``, ``"lowpass"``);
            empty (default) keeps the file's ``[estimator]`` (the daemon's default without one).
        plant: ``"fmu"`` (default: the FMU driver on virtual time, the daemon's loop) or
            ``"model"`` (the Python model, without the loop's interlocks, faults and plant
            changes).
        duration: plant seconds per run; -1 (default) is each scenario's length.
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
        check(self.runs >= 0, "campaign.runs", self.runs, "a number of draws >= 0")
        check(
            self.duration == -1.0 or self.duration > 0,
            "campaign.duration",
            self.duration,
            "-1 (each scenario's length) or plant seconds > 0",
        )
        check(
            self.offset_tank in (1, 2, 3),
            "campaign.offset_tank",
            self.offset_tank,
            "tank 1, 2 or 3",
        )
        check(self.window_s > 0, "campaign.window_s", self.window_s, "a time in seconds > 0")
        check(
            len(self.scenarios) > 0,
            "campaign.scenarios",
            list(self.scenarios),
            f"a list of {', '.join(SCENARIOS)}",
        )
        for i, name in enumerate(self.scenarios):
            check(
                name.upper() in SCENARIOS,
                f"campaign.scenarios[{i}]",
                name,
                f"one of {', '.join(SCENARIOS)}",
            )
        check(
            len(self.controllers) > 0,
            "campaign.controllers",
            list(self.controllers),
            f"a list of {', '.join(CONTROLLERS)}",
        )
        for i, name in enumerate(self.controllers):
            check(
                name in CONTROLLERS,
                f"campaign.controllers[{i}]",
                name,
                f"one of {', '.join(CONTROLLERS)}",
            )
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


_PLANT_FIELDS = tuple(f.name for f in dataclasses.fields(PlantParams))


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


def _perturbations(table: Mapping[str, Any]) -> dict[str, Perturbation]:
    out = {}
    for name, spec in table.items():
        check(
            name in _PLANT_FIELDS,
            f"campaign.perturb.{name}",
            spec,
            f"a PlantParams field: {', '.join(_PLANT_FIELDS)}",
        )
        out[name] = load_section(Perturbation, spec, f"campaign.perturb.{name}")
    return {
        name: out[name] for name in _PLANT_FIELDS if name in out
    }  # the draw order is the field order


def _draw(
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


def _case(nominal: PlantParams, table: Any, i: int) -> tuple[str, PlantParams]:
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
            k in _PLANT_FIELDS,
            f"{key}.{k}",
            values[k],
            f"a PlantParams field: {', '.join(_PLANT_FIELDS)}",
        )
    try:
        return name, PlantParams.from_mapping({**nominal.to_dict(), **values})
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{key}: {exc}") from None


@dataclass
class Campaign:
    """A loaded, checked campaign: its settings, the base tables, the plants and the cluster."""

    settings: CampaignSettings
    base: dict[str, Any]
    nominal: PlantParams
    perturb: dict[str, Perturbation]
    plants: list[tuple[str, int, PlantParams]]
    cluster: ClusterSettings

    def runs(self) -> list[Run]:
        """Every run, in index order: scenario, controller, estimator, seed, fault case, plant
        (fastest).
        """
        s = self.settings
        seeds: Sequence[int | None] = s.seeds or (None,)
        faults = [f.name for f in s.faults] or ["none"]
        estimators = [e.value for e in s.estimators] or [""]
        combos = itertools.product(
            s.scenarios, s.controllers, estimators, seeds, faults, self.plants
        )
        return [
            Run(i, scenario.upper(), controller, estimator, case, draw, params, seed, fault)
            for i, (
                scenario,
                controller,
                estimator,
                seed,
                fault,
                (case, draw, params),
            ) in enumerate(combos)
        ]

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

    def tasks(self, log_dir: Path | None = None) -> list[Task]:
        """One :class:`Task` per run."""
        s = self.settings
        return [
            Task(
                r, self.tables(r, log_dir), s.plant, s.offset_tank, s.window_s, log_dir is not None
            )
            for r in self.runs()
        ]


def load_campaign(path: str | Path) -> Campaign:
    """Read and check a campaign file; every problem is a :class:`ConfigError` naming the key."""
    from daemon.settings import load_settings

    data = read_toml(path)
    if "campaign" not in data:
        raise ConfigError(
            f"campaign file {str(path)!r} has no [campaign] table; see the README's campaign "
            "section"
        )
    table = data.pop("campaign")
    settings = load_section(CampaignSettings, table, "campaign")
    perturb = _perturbations(settings.perturb)
    base = data
    first = load_settings(argparse.Namespace(), data=base)
    # the draws and cases are around the simulated plant: [plant] with the file's [driver.fmu.plant]
    # over it
    nominal = override_plant(
        first.plant, base.get("driver", {}).get("fmu", {}).get("plant", {}), "driver.fmu.plant"
    )
    plants = [
        (name, -1, p) for name, p in (_case(nominal, t, i) for i, t in enumerate(settings.cases))
    ]
    plants += [
        (f"draw {j}", j, _draw(nominal, perturb, settings.seed, j)) for j in range(settings.runs)
    ]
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
    seen: set[tuple[str, str, str, int | None, str]] = set()
    for run in campaign.runs():
        combo = (run.scenario, run.controller, run.estimator, run.noise_seed, run.fault)
        if combo not in seen:
            seen.add(combo)
            load_settings(argparse.Namespace(), data=campaign.tables(run))
    return campaign


# --------------------------------------------------------------------------------------
# One run (on a worker)


class _Sink:
    """The loop's record and event sink of a run: its records kept for the metrics, its events
    counted.

    A step only keeps a reference to the record (the loop builds it anyway); the arrays are
    made once at the end (:meth:`arrays`), off the cycle.
    """

    def __init__(self, recorder: Any = None) -> None:
        self.records: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.recorder = recorder

    def step(self, rec: dict[str, Any]) -> bool:
        self.records.append(rec)
        return self.recorder.step(rec) if self.recorder is not None else True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        self.events.append({"kind": kind, **fields})
        return self.recorder.event(kind, message, **fields) if self.recorder is not None else True

    def arrays(self) -> tuple[list[float], list[Any], list[Any], list[float]]:
        """``t``, levels (true where known), set point and applied ``u`` (NaN: pump stopped) of the
        valid steps.
        """
        t, h, h_ref, u = [], [], [], []
        for rec in self.records:
            levels = rec["h_true"] if rec["h_true"] is not None else rec["h"]
            if None not in levels:
                t.append(rec["t"])
                h.append(levels)
                h_ref.append(rec["h_ref"])
                u.append(math.nan if rec["u"] is None else rec["u"])
        return t, h, h_ref, u


def _run_fmu(task: Task) -> dict[str, Any]:
    """The daemon's path: settings, build, the ControlLoop on the FMU driver on virtual time."""
    from daemon.loop import ControlLoop
    from daemon.service import build
    from daemon.settings import load_settings

    s = load_settings(argparse.Namespace(), data=task.tables)
    controller, driver, recorder = build(s)
    sink = _Sink(recorder if task.log else None)
    driver.period = s.loop.period
    driver.open()
    try:
        if task.log:
            recorder.open()
        loop = ControlLoop(
            driver,
            controller,
            s.plant,
            s.loop,
            s.setpoints,
            record=sink.step,
            event=sink.event,
            duration=s.duration,
        )
        result = loop.run_fast()
    finally:
        driver.close()
        if task.log:
            recorder.close()
    m = {"estimator": s.estimator.kind.value, **result.metrics}
    t, h, h_ref, u = sink.arrays()
    m.update(steady_state_metrics(t, h, h_ref, u, task.window_s))
    ev = event_metrics(sink.events)
    m["offset_m"] = named_offset(t, h, h_ref, task.offset_tank, task.window_s)
    m["interlocks"] = int(sum(ev["interlocks"].values()))
    m["faults"] = int(sum(ev["faults"].values()))
    m["overruns"] = result.overruns
    m["exit_code"] = result.exit_code
    m["reason"] = result.reason
    m["plant_s"] = result.plant_s
    m["log"] = [str(p) for p in recorder.files] if task.log else []
    return m


def _run_model(task: Task) -> dict[str, Any]:
    """The Python model as the plant: the same settings, controller and scenario, no loop."""
    from daemon.service import make_run_controller
    from daemon.settings import load_settings
    from daemon.simulate import run_closed_loop
    from drivers.fmu import FmuSettings

    s = load_settings(argparse.Namespace(), data=task.tables)
    fmu = load_section(FmuSettings, s.driver_table, "driver.fmu")
    controller = make_run_controller(s.controller_name, s)
    scenario = dataclasses.replace(s.scenario, noise_std=fmu.noise_std, seed=fmu.noise_seed)
    duration = s.duration if s.duration is not None else scenario.duration
    res = run_closed_loop(
        controller,
        scenario,
        s.plant,
        ts=s.loop.period,
        substeps=fmu.substeps,
        duration=duration,
        plant=override_plant(s.plant, fmu.plant, "driver.fmu.plant"),
    )
    m = {"estimator": s.estimator.kind.value, **res.metrics(task.window_s)}
    m["offset_m"] = named_offset(res.t, res.h, res.h_ref, task.offset_tank, task.window_s)
    m.update(
        interlocks=0,
        faults=0,
        overruns=0,
        exit_code=0,
        reason="duration reached",
        plant_s=float(len(res.t) * s.loop.period),
        log=[],
    )
    return m


def execute(task: Task) -> dict[str, Any]:
    """Carry out one run (on a worker, or in this process) and return its row.

    Every value but ``wall_s`` and ``cpu_s`` (this run's own wall and CPU time, the CPU
    time of the whole process) is a function of the task alone.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    metrics = _run_fmu(task) if task.plant is PlantKind.FMU else _run_model(task)
    r = task.run
    row: dict[str, Any] = {
        "index": r.index,
        "scenario": r.scenario,
        "controller": r.controller,
        "case": r.case,
        "draw": r.draw,
        "seed": r.noise_seed,
        "fault": r.fault,
        "params": r.params.to_dict(),
    }
    row.update(metrics)
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    return row


# --------------------------------------------------------------------------------------
# The engine


def run_sequential(campaign: Campaign, log_dir: Path | None = None) -> list[dict[str, Any]]:
    """Every run in this process, one after the other (the reference of the cluster's results)."""
    return [execute(t) for t in campaign.tasks(log_dir)]


def run_on_cluster(
    client: Any, campaign: Campaign, log_dir: Path | None = None, progress: Progress | None = None
) -> list[dict[str, Any]]:
    """Every run as one Dask task on ``client``'s cluster; rows in index order.

    A worker that dies takes its running task with it: the scheduler re-runs it on
    another worker (up to Dask's ``allowed-failures``), which gives the same row.
    """
    from distributed import as_completed

    tasks = campaign.tasks(log_dir)
    futures = client.map(execute, tasks, pure=False)
    where = {f.key: i for i, f in enumerate(futures)}
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    for done, fut in enumerate(as_completed(futures, loop=client.loop), 1):
        i = where[fut.key]
        try:
            rows[i] = fut.result()
        except Exception as exc:
            for f in futures:
                f.cancel()
            raise CampaignError(
                f"run {i} ({tasks[i].run.scenario}, {tasks[i].run.controller}, "
                f"{tasks[i].run.case}) failed on the cluster: {type(exc).__name__}: {exc}"
            ) from exc
        if progress is not None:
            progress.update(done)
    return cast(list[dict[str, Any]], rows)  # every entry is set above, or the loop raised


# --------------------------------------------------------------------------------------
# Outputs


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": math.nan, "p5": math.nan, "p50": math.nan, "p95": math.nan}
    p5, p50, p95 = np.percentile(v, [5, 50, 95])
    return {"mean": float(np.mean(v)), "p5": float(p5), "p50": float(p50), "p95": float(p95)}


def _group(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """Rows per controller, or per controller and estimator (``ADP-2/ekf``) when the estimators
    differ.
    """
    several = len({r["estimator"] for r in rows}) > 1
    out: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        out.setdefault(
            f"{r['controller']}/{r['estimator']}" if several else r["controller"], []
        ).append(r)
    return out


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per controller (and estimator): the statistics of each of :data:`METRICS` and the worst run
    (largest ISE).
    """
    out: dict[str, Any] = {}
    for name, mine in _group(rows).items():
        entry: dict[str, Any] = {
            "runs": len(mine),
            "failed_runs": [r["index"] for r in mine if r["exit_code"] != 0],
        }
        for key in METRICS:
            entry[key] = _stats([r[key] for r in mine])
        finite = [r for r in mine if math.isfinite(r["ise"])]
        worst = max(finite, key=lambda r: (r["ise"], -r["index"])) if finite else mine[0]
        entry["worst"] = {
            "index": worst["index"],
            "scenario": worst["scenario"],
            "case": worst["case"],
            "ise": worst["ise"],
            "offset_m": worst["offset_m"],
            "params": worst["params"],
        }
        out[name] = entry
    return out


def _flat_params(params: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for name, v in params.items():
        if isinstance(v, list):
            out.update({f"{name}{i + 1}": x for i, x in enumerate(v)})
        else:
            out[name] = v
    return out


_CSV_KEYS = (
    "index",
    "scenario",
    "controller",
    "estimator",
    "case",
    "draw",
    "seed",
    "fault",
    "ise",
    "iae",
    "tv_u",
    "input_changes",
    "max_level_m",
    "final_offset_m",
    "mean_offset_m",
    "ripple_m",
    "offset_m",
    "interlocks",
    "faults",
    "overruns",
    "exit_code",
    "plant_s",
    "wall_s",
    "cpu_s",
)


def write_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """One line per run: its description, metrics and every drawn parameter (C1, C2, C3, ...)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        pnames = list(_flat_params(rows[0]["params"])) if rows else []
        w.writerow([*_CSV_KEYS, *pnames])
        for r in rows:
            w.writerow([*(r[k] for k in _CSV_KEYS), *_flat_params(r["params"]).values()])


def write_plot(rows: Sequence[Mapping[str, Any]], campaign: Campaign, path: Path) -> None:
    """Histograms of ISE and offset per controller, and the offset against each drawn parameter's
    error.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nominal = _flat_params(campaign.nominal.to_dict())
    drawn = [
        k
        for k in nominal
        if any(k == f or (k[:-1] == f and k[-1] in "123") for f in campaign.perturb)
    ]
    ncols = 2 + len(drawn)
    fig, axes = plt.subplots(1, ncols, figsize=(4.0 * ncols, 3.6), squeeze=False)
    tank = campaign.settings.offset_tank
    for name, mine in _group(rows).items():
        axes[0][0].hist([r["ise"] for r in mine], bins=20, alpha=0.6, label=name)
        axes[0][1].hist([1e3 * r["offset_m"] for r in mine], bins=20, alpha=0.6, label=name)
        for ax, key in zip(axes[0][2:], drawn):
            err = [
                100.0 * (_flat_params(r["params"])[key] / nominal[key] - 1.0)
                if nominal[key]
                else _flat_params(r["params"])[key]
                for r in mine
            ]
            ax.scatter(err, [1e3 * r["offset_m"] for r in mine], s=10, alpha=0.7, label=name)
    axes[0][0].set(title="ISE", xlabel="ISE (m² steps)", ylabel="runs")
    axes[0][1].set(title=f"offset of tank {tank}", xlabel="offset (mm)", ylabel="runs")
    for ax, key in zip(axes[0][2:], drawn):
        ax.set(
            title=f"offset vs {key}",
            xlabel=f"{key} error (% of nominal)",
            ylabel=f"offset H{tank} (mm)",
        )
        ax.axhline(0.0, color="0.6", lw=0.8)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(summary: Mapping[str, Any]) -> str:
    lines = [
        f"{'controller':<10} {'runs':>5} {'ISE p50':>10} {'ISE p95':>10} {'offset p5':>10} "
        f"{'offset p95':>10} "
        f"{'interlocks':>10}  worst run"
    ]
    for name, e in summary.items():
        w = e["worst"]
        lines.append(
            f"{name:<10} {e['runs']:>5} {e['ise']['p50']:>10.4g} {e['ise']['p95']:>10.4g} "
            f"{e['offset_m']['p5']:>10.3g} {e['offset_m']['p95']:>10.3g} "
            f"{e['interlocks']['mean']:>10.3g}  "
            f"#{w['index']} ({w['scenario']}, {w['case']}) ISE {w['ise']:.4g}"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd campaign``."""
    parser.add_argument(
        "file", type=Path, metavar="FILE.toml", help="campaign file: [campaign] plus daemon tables"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="ADDR", help="address of a running Dask scheduler (tcp://host:8786)"
    )
    where.add_argument(
        "--workers",
        type=int,
        metavar="K",
        help="worker processes of a local cluster (default: one per core)",
    )
    parser.add_argument(
        "--json", type=Path, metavar="OUT", help="write {runs: [...], summary: {...}} here"
    )
    parser.add_argument("--csv", type=Path, metavar="OUT", help="write one line per run here")
    parser.add_argument(
        "--plot", type=Path, metavar="OUT.png", help="histograms and offset vs parameter error"
    )
    parser.add_argument(
        "--logs", type=Path, metavar="DIR", help="an MCAP log per run in DIR/run-NNNNN/"
    )


def main(args: argparse.Namespace) -> int:
    """``tankd campaign``: 0 when every run was carried out (a run's own faults are results), 1
    otherwise.
    """
    campaign = load_campaign(args.file)
    cluster = resolve(campaign.cluster, args.scheduler, args.workers)
    n = len(campaign.runs())
    print(f"tankd campaign: {n} runs ({campaign.settings.plant.value} plant)", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        with open_client(cluster) as client:
            rows = run_on_cluster(client, campaign, args.logs, Progress(n, "runs"))
    except CampaignError as exc:
        print(f"tankd campaign: error: {exc}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - t0
    summary = summarise(rows)
    print(_table(summary))
    plant_s = sum(r["plant_s"] for r in rows)
    print(
        f"{len(rows)} runs, {plant_s:.0f} plant seconds in {wall:.1f} s ({plant_s / wall:.1f}x "
        "real time)"
    )
    if args.json:
        args.json.write_text(json.dumps({"runs": rows, "summary": summary}, indent=1))
    if args.csv:
        write_csv(rows, args.csv)
    if args.plot:
        write_plot(rows, campaign, args.plot)
    return 0
