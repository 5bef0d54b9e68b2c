"""The parts of a run, built the same way by the service and by the loop process: the
controller (made offset-free by its ``[estimator]`` and prepared for every scheduled set
point), the driver and the recorder."""

from __future__ import annotations

from typing import Any

from daemon.control.base import Controller, design_hash
from daemon.control.registry import make_controller
from daemon.estimation.offset_free import DesignMode, with_estimator
from daemon.logs.recorder import Recorder
from daemon.logs.schema import software_versions
from daemon.model import Equilibrium
from daemon.service.settings import Settings
from drivers.base import Driver
from drivers.registry import make_driver

__all__ = ["build", "make_run_controller", "ready_controller"]


def ready_controller(controller: Controller, refs: list[Equilibrium]) -> None:
    """Prepare ``controller`` for every set point in ``refs`` and run one ``update`` at each.

    The update call is a warm-up: a compiled controller compiles on its first call, and
    that must happen before the loop runs, not in its first cycle. ``reset()`` then
    forgets the warm-up.
    """
    for ref in refs:
        controller.prepare(ref)
        controller.update(ref.h_arr, ref)
        controller.applied(ref.u)
    controller.reset()


def make_run_controller(name: str, settings: Settings, designer: Any = None) -> Controller:
    """Controller ``name`` of the configuration, made offset-free by its ``[estimator]``.

    Re-designs are computed at once on virtual time (deterministic), on a worker thread
    in real time, or, given a ``designer`` (the loop process's link to the service), by
    the service, which sends them back as data.
    """
    s = settings
    inner = make_controller(name, s.controller_table, s.plant)
    if s.loop.fast:
        mode = DesignMode.NOW
    else:
        mode = DesignMode.THREAD if designer is None else DesignMode.REMOTE
    return with_estimator(
        inner, s.estimator, s.plant, s.loop.period, s.loop.high_limit, mode, designer
    )


def build(settings: Settings) -> tuple[Controller, Driver, Recorder]:
    """The run's parts: the controller (prepared for every scheduled set point), the driver and
    the recorder (neither opened: :meth:`Service.run <daemon.service.run.Service.run>` does
    that)."""
    s = settings
    driver = make_driver(
        s.service.plant, s.driver_table, s.plant
    )  # first: it checks its table at once
    controller = make_run_controller(s.controller_name, s)
    ready_controller(controller, [ref for _, ref in s.setpoints])
    metadata = {
        "config": s.to_dict(),
        "design_hash": design_hash(controller, [ref for _, ref in s.setpoints]),
        "versions": software_versions(),
        "scenario": s.scenario.name,
        "controller": controller.name,
        # the plant behind the driver ([plant] in config is the controller's model)
        "driver": driver.describe(),
    }
    return controller, driver, Recorder(s.recorder, metadata, heap_reserve=s.service.heap_reserve)
