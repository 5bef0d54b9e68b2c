"""Running a campaign: one run on a worker (:func:`execute`) and the engine that maps the
runs over a Dask cluster or runs them in this process.

A run is the daemon's own path (:mod:`daemon.tools.campaign` describes what a campaign is);
this module only carries it out and returns its result row.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import itertools
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from daemon.cluster import Progress
from daemon.config import load_section
from daemon.metrics import event_metrics, named_offset, steady_state_metrics
from daemon.tools.campaign import Campaign, CampaignError, PlantKind, Task
from drivers.plant_changes import override_plant

if TYPE_CHECKING:
    from daemon.logs.recorder import Recorder
    from daemon.rt.loop import ControlLoop
    from daemon.rt.stages import EventSink
    from daemon.service.settings import Settings

__all__ = ["execute", "fast_loop", "run_sequential", "run_on_cluster"]

# --------------------------------------------------------------------------------------
# One run (on a worker)


class _Sink:
    """The loop's record and event sink of a run: its records kept for the metrics, its events
    counted.

    A step only keeps a reference to the record (the loop builds it anyway); the arrays are
    made once at the end (:meth:`arrays`), off the cycle.
    """

    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        #: the open recorder that also takes every record and event (None: none)
        self.recorder: Any = None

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


@contextmanager
def fast_loop(
    settings: Settings, record: Callable[[dict[str, Any]], bool], event: EventSink
) -> Iterator[tuple[ControlLoop, Recorder]]:
    """The daemon's path for a fast run: ``build``, the driver opened on the loop's period, and
    the :class:`~daemon.rt.loop.ControlLoop` of the settings with the sinks ``record`` and
    ``event``, ready for ``run_fast``; the driver is closed at the end.

    The recorder comes back unopened: the caller opens and closes it (or not) itself.

    Everything the process holds at the start is frozen out of the cyclic collector's scans
    for the run (``gc.freeze``, as the service does): a run keeps every record for its
    metrics, so the collector's full scans come due during the run, and without the freeze
    each one walked the whole heap of the imported libraries again.
    """
    from daemon.rt.loop import ControlLoop
    from daemon.service.parts import build

    s = settings
    controller, driver, recorder = build(s)
    driver.period = s.loop.period
    driver.open()
    gc.freeze()
    try:
        loop = ControlLoop(
            driver,
            controller,
            s.plant,
            s.loop,
            s.setpoints,
            record=record,
            event=event,
            duration=s.duration,
        )
        yield loop, recorder
    finally:
        gc.unfreeze()
        driver.close()


def _run_fmu(task: Task) -> dict[str, Any]:
    """The daemon's path: settings, build, the ControlLoop on the FMU driver on virtual time."""
    from daemon.service.settings import load_settings

    s = load_settings(argparse.Namespace(), data=task.tables)
    sink = _Sink()
    with fast_loop(s, sink.step, sink.event) as (loop, recorder):
        if task.log:
            sink.recorder = recorder
            recorder.open(inline=True)  # virtual time waits for the writer anyway
        try:
            result = loop.run_fast()
        finally:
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
    from daemon.service.parts import make_run_controller
    from daemon.service.settings import load_settings
    from daemon.tools.simulate import run_closed_loop
    from drivers.fmu_settings import FmuSettings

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
    client: Any,
    campaign: Campaign,
    log_dir: Path | None = None,
    progress: Progress | None = None,
    window: int | None = None,
) -> list[dict[str, Any]]:
    """Every run as one Dask task on ``client``'s cluster; rows in index order.

    At most ``window`` runs (default: four per worker, at least 16) are on the cluster at a
    time, the next submitted as one finishes: the tasks are made one at a time, so neither
    this process nor the scheduler holds a task per run of a long campaign.

    A worker that dies takes its running task with it: the scheduler re-runs it on
    another worker (up to Dask's ``allowed-failures``), which gives the same row.
    """
    from distributed import as_completed

    tasks = campaign.tasks(log_dir)
    if window is None:
        window = max(16, 4 * len(client.scheduler_info()["workers"]))
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    inflight: dict[str, tuple[int, Any]] = {}
    todo = iter(range(len(tasks)))

    def submit(i: int) -> Any:
        fut = client.submit(execute, tasks[i], pure=False)
        inflight[fut.key] = (i, fut)
        return fut

    pending = as_completed([submit(i) for i in itertools.islice(todo, window)], loop=client.loop)
    for done, fut in enumerate(pending, 1):
        i, _ = inflight.pop(fut.key)
        try:
            rows[i] = fut.result()
        except Exception as exc:
            for _, f in inflight.values():
                f.cancel()
            raise CampaignError(
                f"run {i} ({tasks[i].run.scenario}, {tasks[i].run.controller}, "
                f"{tasks[i].run.case}) failed on the cluster: {type(exc).__name__}: {exc}"
            ) from exc
        nxt = next(todo, None)
        if nxt is not None:
            pending.add(submit(nxt))
        if progress is not None:
            progress.update(done)
    return cast(list[dict[str, Any]], rows)  # every entry is set above, or the loop raised
