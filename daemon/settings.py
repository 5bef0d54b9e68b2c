"""The daemon's whole configuration: a TOML file, then command-line flags on top, checked at start.

Top-level tables (all optional; ``deploy/tankd.toml`` documents every key):

- ``[plant]``: :class:`daemon.model.PlantParams`;
- ``[loop]``: :class:`daemon.loop.LoopSettings` (period, interlocks, tick source);
- ``[controller]``: ``name`` plus one sub-table per controller module (``[controller.adp]``,
  ``[controller.fixed]``, ...), handed to :func:`daemon.control.registry.make_controller`;
- ``[driver.fmu]`` / ``[driver.serial]``: handed to :func:`drivers.registry.make_driver`;
- ``[estimator]``: :class:`daemon.estimation.estimator.EstimatorSettings` (offset-free estimation);
- ``[recorder]``: :class:`daemon.recorder.RecorderSettings`;
- ``[service]``: :class:`ServiceSettings` (plant, scenario, socket, notification, status line);
- ``[live]``: :class:`daemon.live.LiveSettings` (Foxglove live view; ``--live [HOST:]PORT``);
- ``[metrics]``: :class:`daemon.prom.MetricsSettings` (Prometheus ``/metrics``);
- ``[cluster]``: :class:`daemon.cluster.ClusterSettings`, the Dask cluster of ``tankd campaign``
  and ``tankd certify`` (a run does not use it).

Unknown tables and keys are rejected by name; every value error is a
:class:`daemon.config.ConfigError` naming key, value and what is allowed (exit code 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from daemon.cluster import ClusterSettings
from daemon.config import ConfigError, check, load_section, read_toml, section_to_dict
from daemon.control.registry import CONTROLLERS
from daemon.estimation.estimator import EstimatorSettings
from daemon.live import LiveSettings, apply_live_flag
from daemon.loop import LoopSettings
from daemon.model import Equilibrium, PlantParams, SetpointError, setpoint_from_spec
from daemon.prom import MetricsSettings
from daemon.recorder import RecorderSettings
from daemon.scenarios import SCENARIOS, Scenario
from drivers.registry import DRIVERS, check_table

__all__ = [
    "ServiceSettings",
    "Settings",
    "load_settings",
    "default_socket_path",
    "DEFAULT_CONTROLLER",
]

#: the controller used when neither the file nor ``--controller`` names one
DEFAULT_CONTROLLER = "ADP-2"

_TABLES = (
    "plant",
    "loop",
    "controller",
    "estimator",
    "driver",
    "recorder",
    "service",
    "live",
    "metrics",
    "cluster",
)


def default_socket_path() -> Path:
    """``$RUNTIME_DIRECTORY/tankd.sock`` under systemd, else ``$XDG_RUNTIME_DIR/tankd.sock``, else ``/tmp/tankd-<uid>.sock``."""
    for var in ("RUNTIME_DIRECTORY", "XDG_RUNTIME_DIR"):
        base = os.environ.get(var, "").split(":")[0]
        if base and os.path.isdir(base):
            return Path(base) / "tankd.sock"
    return Path(f"/tmp/tankd-{os.getuid()}.sock")


@dataclass(frozen=True)
class ServiceSettings:
    """The ``[service]`` table.

    Attributes:
        plant: driver, ``"fmu"`` (default) or ``"serial"``.
        scenario: ``"S1"`` (default), ``"S2"`` or ``"S3"``: start levels (FMU), set point
            schedule and measurement noise (FMU, unless ``[driver.fmu]`` sets its own).
        setpoint: a fixed set point (``"H3=0.20"`` or three levels) replacing the
            scenario's schedule; empty (default) keeps the schedule.
        duration: run length (s); -1 (default) takes the scenario's length, 0 runs until stopped.
        socket: control socket path; empty (default) picks :func:`default_socket_path`.
        socket_mode: permission bits of the socket as an octal string, default ``"0600"``.
        notify: send systemd notifications when ``NOTIFY_SOCKET`` is set, default true.
        status_line: ``"auto"`` (default: on a terminal, off under systemd), ``"on"``, ``"off"``.
        status_interval_s: refresh period of the status line (s), default 0.25.
        request_rate_hz: requests per second one control-socket connection may make
            (a token bucket holding ``request_burst``), default 50; more are answered with
            ``code: "rate_limited"``.
        total_request_rate_hz: the same bound over all connections together, default 200.
        request_burst: requests a connection (and, ×4, all of them) may make at once, default 10.
    """

    plant: str = "fmu"
    scenario: str = "S1"
    setpoint: str = ""
    duration: float = -1.0
    socket: str = ""
    socket_mode: str = "0600"
    notify: bool = True
    status_line: Literal["auto", "on", "off"] = "auto"
    status_interval_s: float = 0.25
    request_rate_hz: float = 50.0
    total_request_rate_hz: float = 200.0
    request_burst: int = 10

    def __post_init__(self) -> None:
        check(
            self.plant in DRIVERS,
            "service.plant",
            self.plant,
            f"one of {', '.join(map(repr, DRIVERS))}",
        )
        check(
            self.scenario.upper() in SCENARIOS,
            "service.scenario",
            self.scenario,
            f"one of {', '.join(map(repr, SCENARIOS))}",
        )
        object.__setattr__(self, "scenario", self.scenario.upper())
        check(
            self.duration == -1.0 or self.duration >= 0,
            "service.duration",
            self.duration,
            "-1 (the scenario's length), 0 (until stopped) or a length in seconds > 0",
        )
        try:
            mode = int(self.socket_mode, 8)
        except ValueError:
            mode = -1
        check(
            0 <= mode <= 0o777,
            "service.socket_mode",
            self.socket_mode,
            "an octal permission string such as '0600'",
        )
        check(
            self.status_interval_s > 0,
            "service.status_interval_s",
            self.status_interval_s,
            "a time in seconds > 0",
        )
        check(
            self.request_rate_hz > 0,
            "service.request_rate_hz",
            self.request_rate_hz,
            "a rate in requests/s > 0",
        )
        check(
            self.total_request_rate_hz >= self.request_rate_hz,
            "service.total_request_rate_hz",
            self.total_request_rate_hz,
            "a rate in requests/s >= service.request_rate_hz",
        )
        check(
            self.request_burst >= 1,
            "service.request_burst",
            self.request_burst,
            "a whole number >= 1",
        )

    @property
    def socket_path(self) -> Path:
        """The control socket's path (the configured one or the default)."""
        return Path(self.socket) if self.socket else default_socket_path()

    @property
    def mode(self) -> int:
        """``socket_mode`` as an integer."""
        return int(self.socket_mode, 8)


@dataclass(frozen=True)
class Settings:
    """Everything a run needs, resolved and checked."""

    plant: PlantParams
    loop: LoopSettings
    controller_name: str
    controller_table: Mapping[str, Any]
    estimator: EstimatorSettings
    driver_table: Mapping[str, Any]
    recorder: RecorderSettings
    service: ServiceSettings
    scenario: Scenario
    setpoints: list[tuple[float, Equilibrium]]
    duration: float | None
    live: LiveSettings = field(default_factory=LiveSettings)
    metrics: MetricsSettings = field(default_factory=MetricsSettings)
    cluster: ClusterSettings = field(default_factory=ClusterSettings)

    def to_dict(self) -> dict[str, Any]:
        """The full resolved configuration (the log's metadata)."""
        return {
            "plant": self.plant.to_dict(),
            "loop": section_to_dict(self.loop),
            "controller": {
                "name": self.controller_name,
                **section_to_dict(dict(self.controller_table)),
            },
            "estimator": section_to_dict(self.estimator),
            "driver": {self.service.plant: section_to_dict(dict(self.driver_table))},
            "recorder": section_to_dict(self.recorder),
            "service": section_to_dict(self.service),
            "duration": self.duration,
            "live": section_to_dict(self.live),
            "metrics": section_to_dict(self.metrics),
        }


def _table(data: Mapping[str, Any], name: str) -> dict[str, Any]:
    value = data.get(name, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"[{name}] must be a table, got {value!r}")
    return dict(value)


def _override(table: dict[str, Any], key: str, value: Any) -> None:
    if value is not None:
        table[key] = value


def load_settings(args: argparse.Namespace, data: Mapping[str, Any] | None = None) -> Settings:
    """Read ``args.config`` (if given), apply the flags of ``tankd run`` and check everything.

    ``data`` replaces the file's tables when given (a campaign's per-run configuration).
    Raises :class:`ConfigError` (or :class:`SetpointError`) naming the key, the value and
    what is allowed.
    """
    if data is None:
        data = read_toml(args.config) if getattr(args, "config", None) else {}
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise ConfigError(
            f"unknown table(s) {', '.join(f'[{u}]' for u in unknown)}; allowed: "
            f"{', '.join(f'[{t}]' for t in _TABLES)}"
        )
    try:
        plant = PlantParams.from_mapping(_table(data, "plant"))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[plant] {exc}") from None

    loop_t = _table(data, "loop")
    if getattr(args, "fast", False):
        loop_t["fast"] = True
    loop = load_section(LoopSettings, loop_t, "loop")
    check(
        loop.high_limit < plant.hmax,
        "loop.high_limit",
        loop.high_limit,
        f"a level below plant.hmax = {plant.hmax} m (the tanks' height): the pump must stop before a tank overflows",
    )

    svc_t = _table(data, "service")
    _override(svc_t, "plant", getattr(args, "plant", None))
    _override(svc_t, "scenario", getattr(args, "scenario", None))
    _override(svc_t, "setpoint", getattr(args, "setpoint", None))
    _override(svc_t, "duration", getattr(args, "duration", None))
    _override(svc_t, "socket", getattr(args, "socket", None))
    service = load_section(ServiceSettings, svc_t, "service")
    # the socket's folder must exist: creating a tree of folders for a mistyped path would hide the mistake
    folder = service.socket_path.parent
    check(
        folder.is_dir(),
        "service.socket",
        str(service.socket_path),
        f"a path in an existing folder, and {str(folder)!r} is not one; create it or choose another path (--socket)",
    )

    ctl_t = _table(data, "controller")
    name = getattr(args, "controller", None) or ctl_t.get("name", DEFAULT_CONTROLLER)
    check(
        isinstance(name, str) and name in CONTROLLERS,
        "controller.name",
        name,
        f"one of {', '.join(map(repr, CONTROLLERS))}",
    )
    subtables = {module.rsplit(".", 1)[-1] for module in CONTROLLERS.values()}
    for key, value in ctl_t.items():
        if key == "name":
            continue
        if key not in subtables or not isinstance(value, Mapping):
            raise ConfigError(
                f"unknown key controller.{key}; allowed in [controller]: name and the tables "
                f"{', '.join(f'[controller.{s}]' for s in sorted(subtables))}"
            )
    ctl_t.pop("name", None)

    est_t = _table(data, "estimator")
    _override(est_t, "kind", getattr(args, "estimator", None))
    estimator = load_section(EstimatorSettings, est_t, "estimator")

    drv_all = _table(data, "driver")
    unknown = sorted(set(drv_all) - set(DRIVERS))
    if unknown:
        raise ConfigError(
            f"unknown table(s) {', '.join(f'[driver.{u}]' for u in unknown)}; allowed: "
            f"{', '.join(f'[driver.{d}]' for d in DRIVERS)}"
        )
    for other in sorted(
        set(drv_all) - {service.plant}
    ):  # the table in use is checked when the driver is built
        check_table(other, _table(drv_all, other))
    drv_t = _table(drv_all, service.plant) if service.plant in drv_all else {}
    if service.plant == "serial":
        _override(drv_t, "port", getattr(args, "port", None))
    elif getattr(args, "port", None):
        raise ConfigError(f"--port {args.port!r} is only for the serial plant; add --plant serial")

    # loop.fast (virtual time) is the driver's to accept: the FMU always can; the serial driver
    # asks the board (INFO) when it opens it and refuses a board that is not lock-step at loop.period

    rec_t = _table(data, "recorder")
    _override(rec_t, "dir", getattr(args, "log_dir", None))
    recorder = load_section(RecorderSettings, rec_t, "recorder")
    if loop.fast and "when_full" not in rec_t:
        # virtual time: nothing is late, so the loop may wait for the disk instead of dropping
        recorder = dataclasses.replace(recorder, when_full="wait")

    live_t = _table(data, "live")
    apply_live_flag(live_t, getattr(args, "live", None))
    live = load_section(LiveSettings, live_t, "live")
    metrics = load_section(MetricsSettings, _table(data, "metrics"), "metrics")

    scenario = SCENARIOS[service.scenario]
    if service.plant == "fmu":
        # the FMU starts at the scenario's levels and measures with its noise unless told otherwise
        drv_t.setdefault("h0", [float(v) for v in scenario.initial_levels(plant)])
        drv_t.setdefault("noise_std", scenario.noise_std)
        drv_t.setdefault("noise_seed", scenario.seed)
    try:
        if service.setpoint:
            setpoints = [
                (0.0, setpoint_from_spec(service.setpoint, plant, h_limit=loop.high_limit))
            ]
        else:
            setpoints = [
                (t, setpoint_from_spec(spec, plant, h_limit=loop.high_limit))
                for t, spec in scenario.schedule
            ]
    except SetpointError as exc:
        raise SetpointError(f"service.setpoint: {exc}") from None
    if service.duration == -1.0:
        duration: float | None = scenario.duration
    else:
        duration = service.duration or None
    return Settings(
        plant=plant,
        loop=loop,
        controller_name=name,
        controller_table=ctl_t,
        estimator=estimator,
        driver_table=drv_t,
        recorder=recorder,
        service=service,
        scenario=scenario,
        setpoints=setpoints,
        duration=duration,
        live=live,
        metrics=metrics,
        cluster=load_section(ClusterSettings, _table(data, "cluster"), "cluster"),
    )
