"""The daemon's whole configuration: a TOML file, then command-line flags on top, checked at start.

Top-level tables (all optional; ``deploy/tankd.toml`` documents every key):

- ``[plant]``: :class:`daemon.model.PlantParams`;
- ``[loop]``: :class:`daemon.rt.settings.LoopSettings` (period, interlocks, tick source);
- ``[controller]``: ``name`` plus one sub-table per controller module (``[controller.adp]``,
  ``[controller.fixed]``, ...), handed to :func:`daemon.control.registry.make_controller`;
- ``[driver.fmu]`` / ``[driver.serial]``: handed to :func:`drivers.registry.make_driver`;
- ``[estimator]``: :class:`daemon.estimation.estimator.EstimatorSettings` (offset-free estimation);
- ``[recorder]``: :class:`daemon.logs.recorder_settings.RecorderSettings`;
- ``[service]``: :class:`ServiceSettings` (plant, scenario, socket, notification, status line);
- ``[live]``: :class:`daemon.service.live.LiveSettings` (Foxglove live view;
  ``--live [HOST:]PORT``);
- ``[metrics]``: :class:`daemon.service.prom.MetricsSettings` (Prometheus ``/metrics``;
  ``--metrics [HOST:]PORT``);
- ``[cluster]``: :class:`daemon.cluster.ClusterSettings`, the Dask cluster of ``tankd campaign``
  and ``tankd certify`` (a run does not use it).

Unknown tables and keys are rejected by name; every value error is a
:class:`daemon.config.ConfigError` naming key, value and what is allowed (exit code 2).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from daemon.cluster import ClusterSettings
from daemon.config import (
    ConfigError,
    Section,
    SetpointError,
    apply_listen_flag,
    check,
    declaration,
    load_section,
    read_toml,
    section_to_dict,
    setting,
)
from daemon.control.registry import controllers
from daemon.estimation.estimator import EstimatorSettings
from daemon.logs.recorder_settings import RecorderSettings
from daemon.model import Equilibrium, PlantParams, setpoint_from_spec
from daemon.model.scenarios import SCENARIOS, Scenario
from daemon.rt.settings import LoopSettings
from daemon.service.client import default_socket_path
from daemon.service.live import LiveSettings, apply_live_flag
from daemon.service.prom import MetricsSettings
from drivers.registry import check_table, drivers

__all__ = [
    "ServiceSettings",
    "Settings",
    "load_settings",
    "DEFAULT_CONTROLLER",
    "MAX_DURATION_S",
]

T = TypeVar("T")

#: the controller used when neither the file nor ``--controller`` names one
DEFAULT_CONTROLLER = "ADP-2"
#: the largest ``service.heap_reserve_kb`` (64 MiB per thread) and ``service.object_reserve_kb``
MAX_HEAP_RESERVE_KB = 65536
#: the longest ``service.duration`` (s, about 31 years): a log's times are nanoseconds in 64 bits
MAX_DURATION_S = 1e9


def _reserve_kb(default: int, doc: str) -> Any:
    """A key for memory touched at start, in kB: 0 (none) to :data:`MAX_HEAP_RESERVE_KB`."""
    allowed = f"a whole number of kB in [0, {MAX_HEAP_RESERVE_KB}]"
    return setting(default, lo=0, hi=MAX_HEAP_RESERVE_KB, unit="kB", allowed=allowed, doc=doc)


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


@dataclass(frozen=True)
class ServiceSettings(Section):
    """The ``[service]`` table: plant, scenario, control socket, notification, status line
    (one declaration per key below)."""

    SECTION = "service"

    plant: str = setting(
        "fmu",
        flag="--plant",
        doc='plant driver: "fmu" (simulated, FMI 2.0), "serial" (MT-BOARD) or an installed '
        "plug-in's name (tankd plugins)",
    )
    scenario: str = setting(
        "S1",
        flag="--scenario",
        doc="S1 step, S2 noisy step, S3 hold: start levels (FMU), schedule, noise (FMU, unless "
        "[driver.fmu] sets its own)",
    )
    setpoint: str = setting(
        "",
        flag="--setpoint",
        doc='a fixed set point ("H3=0.20" or "0.10,0.173,0.182") replacing the schedule',
    )
    duration: float = setting(
        -1.0,
        lo=0,
        hi=MAX_DURATION_S,
        also=(-1.0,),
        unit="s",
        flag="--duration",
        allowed=f"-1 (the scenario's length), 0 (until stopped) or a length in seconds in "
        f"(0, {MAX_DURATION_S:.0e}]",
        doc=f"run length in s: -1 = the scenario's (250 s), 0 = until stopped; at most "
        f"{MAX_DURATION_S:.0e} s (the log's nanosecond times stay within 64 bits)",
    )
    socket: str = setting(
        "",
        flag="--socket",
        doc='control socket; "" = $RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR or /tmp/tankd-<uid>.sock',
    )
    socket_mode: str = setting(
        "0600",
        allowed="an octal permission string such as '0600'",
        doc="permission bits of the control socket (octal string)",
    )
    notify: bool = setting(
        True,
        doc="systemd notifications (READY, WATCHDOG, STATUS, STOPPING) when NOTIFY_SOCKET is set",
    )
    status_line: Literal["auto", "on", "off"] = setting(
        "auto", doc='live status line: "auto" (a terminal, not under systemd), "on", "off"'
    )
    status_interval_s: float = setting(
        0.25,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time in seconds > 0",
        doc="status line refresh period (s)",
    )
    request_rate_hz: float = setting(
        50.0,
        lo=0,
        lo_open=True,
        unit="requests/s",
        allowed="a rate in requests/s > 0",
        doc="control-socket requests/s per connection (token bucket of request_burst); more: "
        '"rate_limited"',
    )
    total_request_rate_hz: float = setting(
        200.0,
        unit="requests/s",
        doc="the same bound over all connections together (bucket of 4 x request_burst)",
    )
    request_burst: int = setting(
        10, lo=1, allowed="a whole number >= 1", doc="requests a connection may make at once"
    )
    heap_reserve_kb: int = _reserve_kb(
        1024,
        "C heap each busy thread of the service (event loop, recorder's writer, work "
        "pool) faults in at start and keeps, so that its warm-up is neither RSS growth "
        "nor page faults for minutes of the run; 0 = none",
    )
    object_reserve_kb: int = _reserve_kb(
        8192,
        "Python objects the service and the loop process each make and free once they "
        "are built (real time only), so that Python's object allocator has touched its "
        "arenas before the run, not a few kB a minute for hours of it; 0 = none",
    )

    def validate(self) -> None:
        """Names that must exist, the scenario's case, the socket mode, the rates' order."""
        check(drivers.knows(self.plant), "service.plant", self.plant, f"one of {drivers.choices()}")
        check(
            self.scenario.upper() in SCENARIOS,
            "service.scenario",
            self.scenario,
            f"one of {', '.join(map(repr, SCENARIOS))}",
        )
        object.__setattr__(self, "scenario", self.scenario.upper())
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
            self.total_request_rate_hz >= self.request_rate_hz,
            "service.total_request_rate_hz",
            self.total_request_rate_hz,
            "a rate in requests/s >= service.request_rate_hz",
        )

    @property
    def socket_path(self) -> Path:
        """The control socket's path (the configured one or the default)."""
        return Path(self.socket) if self.socket else default_socket_path()

    @property
    def heap_reserve(self) -> int:
        """``heap_reserve_kb`` in bytes, as :func:`daemon.sched.reserve_heap` takes it."""
        return self.heap_reserve_kb * 1024

    @property
    def object_reserve(self) -> int:
        """``object_reserve_kb`` in bytes, as :func:`daemon.sched.reserve_objects` takes it."""
        return self.object_reserve_kb * 1024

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


def _flags(table: dict[str, Any], cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """``table`` with the ``tankd run`` flags declared for ``cls``'s keys on top.

    A flag not given (None, or False for a switch such as ``--fast``) leaves the file's value.
    """
    for f in dataclasses.fields(cls):
        decl = declaration(f)
        if decl is None or not decl.flag:
            continue
        value = getattr(args, decl.flag.lstrip("-").replace("-", "_"), None)
        if value is not None and value is not False:
            table[f.name] = value
    return table


def _section(data: Mapping[str, Any], args: argparse.Namespace, name: str, cls: type[T]) -> T:
    """Table ``name`` of ``data`` with its flags, loaded as ``cls``."""
    return load_section(cls, _flags(_table(data, name), cls, args), name)


def _check_tables(data: Mapping[str, Any]) -> None:
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise ConfigError(
            f"unknown table(s) {', '.join(f'[{u}]' for u in unknown)}; allowed: "
            f"{', '.join(f'[{t}]' for t in _TABLES)}"
        )


def _plant(data: Mapping[str, Any]) -> PlantParams:
    try:
        return PlantParams.from_mapping(_table(data, "plant"))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[plant] {exc}") from None


def _loop(data: Mapping[str, Any], args: argparse.Namespace, plant: PlantParams) -> LoopSettings:
    loop = _section(data, args, "loop", LoopSettings)
    check(
        loop.high_limit < plant.hmax,
        "loop.high_limit",
        loop.high_limit,
        f"a level below plant.hmax = {plant.hmax} m (the tanks' height): the pump must stop "
        "before a tank overflows",
    )
    return loop


def _service(data: Mapping[str, Any], args: argparse.Namespace) -> ServiceSettings:
    service = _section(data, args, "service", ServiceSettings)
    # the socket's folder must exist: creating folders for a mistyped path would hide the mistake
    folder = service.socket_path.parent
    check(
        folder.is_dir(),
        "service.socket",
        str(service.socket_path),
        f"a path in an existing folder, and {str(folder)!r} is not one; create it or choose "
        "another path (--socket)",
    )
    return service


def _controller(data: Mapping[str, Any], args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The controller's name and the ``[controller.*]`` tables (checked by the controllers)."""
    ctl_t = _table(data, "controller")
    name = getattr(args, "controller", None) or ctl_t.pop("name", DEFAULT_CONTROLLER)
    ctl_t.pop("name", None)
    check(controllers.knows(name), "controller.name", name, f"one of {controllers.choices()}")
    subtables = controllers.table_keys() | {name}
    for key, value in ctl_t.items():
        if key not in subtables or not isinstance(value, Mapping):
            raise ConfigError(
                f"unknown key controller.{key}; allowed in [controller]: name and the tables "
                f"{', '.join(f'[controller.{s}]' for s in sorted(subtables))}"
            )
    return name, ctl_t


def _driver(
    data: Mapping[str, Any], args: argparse.Namespace, service: ServiceSettings
) -> dict[str, Any]:
    """The table of the driver in use (checked when it is built); the others are checked here."""
    drv_all = _table(data, "driver")
    unknown = sorted(set(drv_all) - set(drivers.names()))
    if unknown:
        raise ConfigError(
            f"unknown table(s) {', '.join(f'[driver.{u}]' for u in unknown)}; allowed: "
            f"{', '.join(f'[driver.{d}]' for d in drivers.names())}"
        )
    for other in sorted(set(drv_all) - {service.plant}):
        check_table(other, _table(drv_all, other))
    drv_t = _table(drv_all, service.plant)
    port = getattr(args, "port", None)
    if service.plant == "serial":
        drv_t.update({"port": port} if port is not None else {})
    elif port:
        raise ConfigError(f"--port {port!r} is only for the serial plant; add --plant serial")
    # loop.fast (virtual time) is the driver's to accept: the FMU always can; the serial driver
    # asks the board (INFO) when it opens it and refuses a board that is not lock-step
    return drv_t


def _recorder(data: Mapping[str, Any], args: argparse.Namespace, fast: bool) -> RecorderSettings:
    recorder = _section(data, args, "recorder", RecorderSettings)
    if fast and "when_full" not in _table(data, "recorder"):
        # virtual time: nothing is late, so the loop may wait for the disk instead of dropping
        recorder = dataclasses.replace(recorder, when_full="wait")
    return recorder


def _metrics(data: Mapping[str, Any], args: argparse.Namespace) -> MetricsSettings:
    metrics_t = _table(data, "metrics")
    apply_listen_flag(metrics_t, "--metrics", getattr(args, "metrics", None), MetricsSettings.port)
    return load_section(MetricsSettings, metrics_t, "metrics")


def _live(data: Mapping[str, Any], args: argparse.Namespace) -> LiveSettings:
    live_t = _table(data, "live")
    apply_live_flag(live_t, getattr(args, "live", None))
    return load_section(LiveSettings, live_t, "live")


def _setpoints(
    service: ServiceSettings, scenario: Scenario, plant: PlantParams, loop: LoopSettings
) -> list[tuple[float, Equilibrium]]:
    """The fixed set point, or the scenario's schedule, each checked against the plant."""
    specs = [(0.0, service.setpoint)] if service.setpoint else scenario.schedule
    try:
        return [(t, setpoint_from_spec(spec, plant, h_limit=loop.high_limit)) for t, spec in specs]
    except SetpointError as exc:
        raise SetpointError(f"service.setpoint: {exc}") from None


def _scenario_driver(
    drv_t: dict[str, Any], service: ServiceSettings, scenario: Scenario, plant: PlantParams
) -> None:
    """The FMU starts at the scenario's levels and measures with its noise unless told otherwise."""
    if service.plant == "fmu":
        drv_t.setdefault("h0", [float(v) for v in scenario.initial_levels(plant)])
        drv_t.setdefault("noise_std", scenario.noise_std)
        drv_t.setdefault("noise_seed", scenario.seed)


def load_settings(args: argparse.Namespace, data: Mapping[str, Any] | None = None) -> Settings:
    """Read ``args.config`` (if given), apply the flags of ``tankd run`` and check everything.

    ``data`` replaces the file's tables when given (a campaign's per-run configuration).
    Raises :class:`ConfigError` (or :class:`SetpointError`) naming the key, the value and
    what is allowed.
    """
    if data is None:
        data = read_toml(args.config) if getattr(args, "config", None) else {}
    _check_tables(data)
    plant = _plant(data)
    loop = _loop(data, args, plant)
    service = _service(data, args)
    name, ctl_t = _controller(data, args)
    estimator = _section(data, args, "estimator", EstimatorSettings)
    drv_t = _driver(data, args, service)
    recorder = _recorder(data, args, loop.fast)
    live = _live(data, args)
    metrics = _metrics(data, args)
    scenario = SCENARIOS[service.scenario]
    _scenario_driver(drv_t, service, scenario, plant)
    setpoints = _setpoints(service, scenario, plant, loop)
    duration = scenario.duration if service.duration == -1.0 else (service.duration or None)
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
