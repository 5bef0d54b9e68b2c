"""The FMU plant driver: an FMI 2.0 FMU (the project's, or any mapped one), one period per tick.

Configuration: ``[driver.fmu]``, :class:`~drivers.fmu_settings.FmuSettings`, with the
sub-tables ``[[driver.fmu.faults]]`` (:class:`~drivers.fmu_faults.FaultSpec`),
``[driver.fmu.variables]`` (:mod:`drivers.fmu_mapping`), ``[driver.fmu.parameters]``,
``[driver.fmu.plant]``, ``[[driver.fmu.changes]]`` (:mod:`drivers.plant_changes`),
``[driver.fmu.sensor]`` and ``[driver.fmu.pump]`` (the rig's sensors and pump drive,
:mod:`drivers.rig_io`); ``deploy/tankd.toml`` lists every key with its default.

Plant time. Each cycle's ``write`` or ``stop`` advances the plant by one period. The ticks a
real-time overrun skipped (:meth:`~drivers.base.Driver.skip_ticks`) pass too, before the
next reading, one period each with the last command held (or the pump stopped, if it
was) and the changes due in them applied: the plant lives on the loop's tick clock, the
log's ``t``, as a rig does on the wall clock.

The loop period comes from :attr:`drivers.base.Driver.period`, set by the service before
``open``. The :class:`daemon.model.PlantParams` fields of the simulated plant (``[plant]``
with ``[driver.fmu.plant]`` over it) are set as FMU parameters by name where the FMU has
them (the project's has them all), so the FMU runs exactly that plant; changes go
through the FMU's tunable parameters at the start of the cycle they are due in, and each
is reported as a ``plant_change`` event on :attr:`drivers.base.Driver.event_sink` (see
:mod:`drivers.plant_changes`). The FMI instance and its prepared calls are an
:class:`~drivers.fmu_session.FmuSession`; every FMI call goes through :mod:`drivers.fmi`,
but for a Co-Simulation FMU's cycle: its four calls are one C call (:mod:`drivers.fmi_cycle`,
``c_cycle``), whose failure is the same :class:`~drivers.fmi.FmiError`. The levels are read
right after each step, so ``read`` makes no FMI call.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from fmpy.model_description import ScalarVariable
from numpy.typing import NDArray

from daemon.config import ConfigError, load_section, section_to_dict
from daemon.model import PlantParams
from daemon.model.noise import MeasurementNoise
from drivers.base import Driver, LinkLost, Reading, Status
from drivers.fmi import FmiError
from drivers.fmi_cycle import CsCycle
from drivers.fmu_faults import FaultClock
from drivers.fmu_mapping import bind, choose_interface, read_description
from drivers.fmu_session import FmuSession, not_open
from drivers.fmu_settings import FmuSettings
from drivers.plant_changes import ChangeProgress, ChangeSchedule, Phase, PlantChange, override_plant
from drivers.rig_io import PumpLag, Sensor

__all__ = ["FmuDriver", "make"]


#: the status bits without and with overflow, pump off and on, precomputed: IntFlag arithmetic
#: is slow on the hot path
_PUMP_OFF = (Status.NONE, Status.OVERFLOW)
_PUMP_ON = (Status.PUMP_ENABLED, Status.PUMP_ENABLED | Status.OVERFLOW)
#: builds the reading of every cycle without the named tuple's argument handling (all five
#: fields, in their order)
_new_reading = tuple.__new__
#: a start level the FMU cannot take is honoured only if its own initial level is this close (m)
_START_TOL = 1e-9
#: the plant time tolerance of change times (as the schedule's)
_EPS = 1e-9


def _check_start_levels(h0: tuple[float, float, float] | None, hmax: float) -> None:
    """Start levels inside the tanks: a level above ``hmax`` is a configuration error, found
    before the FMU starts (not a plant fault from inside it)."""
    if h0 is not None and not all(0.0 <= h <= hmax for h in h0):
        raise ConfigError(
            f"driver.fmu.h0 = {list(h0)} is not allowed: start levels in [0, {hmax:g}] m, the "
            "simulated plant's tank height (plant.hmax, or driver.fmu.plant.hmax)"
        )


class FmuDriver(Driver):
    """The FMU plant behind the driver lifecycle (see :mod:`drivers.base` for the cycle
    semantics)."""

    name = "fmu"

    def __init__(self, settings: FmuSettings, params: PlantParams) -> None:
        """``params`` is ``[plant]`` (the controller's model); ``settings.plant`` overrides it
        for the plant.

        Reads the FMU's model description and checks the whole table against it: raises
        ``ConfigError`` naming the key for anything the FMU cannot take.
        """
        self.settings = settings
        self.model_params = params
        #: the simulated plant at time 0 (``[plant]`` with ``[driver.fmu.plant]`` over it)
        self.params = override_plant(params, settings.plant, "driver.fmu.plant")
        _check_start_levels(settings.h0, self.params.hmax)
        if settings.fmu is None:
            self.path = _project_fmu()
        else:
            self.path = settings.fmu
        self.md = read_description(self.path)
        self.interface = choose_interface(self.md, self.path, settings.interface)
        self.binding = bind(
            self.md,
            self.path.name,
            settings.variables,
            settings.parameters,
            settings.plant,
            settings.changes,
        )
        #: the plant's parameters over the run
        self.schedule = ChangeSchedule(self.params, settings.changes, fmu_base=self._tunable_base())
        #: the FMI instance while open
        self._session: FmuSession | None = None
        #: the one-call cycle of the open instance (the separate calls: None)
        self._cs: CsCycle | None = None
        #: raised by ``read``: not open, or the levels after the last step could not be read
        self._pending: LinkLost | None = not_open()
        self._cycle = 0  # cycles attempted (the fault schedule's clock)
        self._steps = 0  # periods the plant advanced (the sample sequence)
        self._t = 0.0
        self._status = _PUMP_OFF
        self._u = 0.0  # the command of the last period (0: stopped), held over skipped ticks
        self._behind = 0  # skipped ticks the plant has yet to pass
        self._sensor: Sensor | None = None
        self._lag: PumpLag | None = None

    def _tunable_base(self) -> dict[str, float]:
        """Values at time 0 of the FMU parameters that changes name directly."""
        named = {n for c in self.settings.changes for n in c.values if n in self.binding.tunable}
        out = {}
        for name in named:
            var = self.binding.tunable[name]
            value = self.binding.parameters.get(var, var.start)
            if value is None:
                raise ConfigError(
                    f"driver.fmu.parameters.{name}: {self.path.name} gives {name} no start value, "
                    "so a "
                    "change cannot ramp from it: set it in [driver.fmu.parameters]"
                )
            out[name] = float(value)
        return out

    # ---------------------------------------------------------------- lifecycle

    def _start_values(self) -> dict[ScalarVariable, Any]:
        return self.binding.start_values(self.params, self.settings.h0, self.settings.substeps)

    def open(self) -> None:
        """Load and initialise the FMU with the plant's parameters, the FMU parameters and the
        start levels."""
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"loop period {self.period!r} s is not a positive number")
        session = FmuSession(self.path, self.md, self.interface, self.binding)
        self._session = session
        try:
            session.start(self.settings, self.period, self._start_values())
            self._levels, self._overflow = session.buf.levels, session.buf.flag
            self._pending = None
            self._check_start()
        except (LinkLost, ConfigError):
            self.close()
            raise
        self._reset_run()
        self._cs = session.load_cycle() if self.settings.c_cycle else None

    def _reset_run(self) -> None:
        """The run's counters, noise, fault clock and change schedule back at cycle 0."""
        self._noise = MeasurementNoise(self.settings.noise_std, self.settings.noise_seed)
        self._noisy = bool(self._noise.std)
        self._faults = FaultClock(self.settings.faults, self.period, self.settings.fault_seed)
        self._cycle = 0
        self._steps = 0
        self._t = 0.0
        self._status = _PUMP_OFF
        self._u = 0.0
        self._behind = 0
        self._changes = ChangeProgress(self.schedule)
        s = self.settings
        self._sensor = Sensor(s.sensor, self.params.hmax, self._noise) if s.sensor.active else None
        if self._sensor is not None:
            self._sensor.sample(self._levels)
        pump = s.pump
        self._lag = PumpLag(pump.tau_s, self.period, pump.running_start) if pump.tau_s else None

    def _check_start(self) -> None:
        """Start levels the FMU cannot take (no mapped start variables) must be its own initial
        levels."""
        h0 = self.settings.h0
        if h0 is None or self.binding.start is not None:
            return
        own = self.levels
        if np.max(np.abs(own - np.asarray(h0))) > _START_TOL:
            raise ConfigError(
                f"driver.fmu.h0 = {list(h0)} (or the scenario's start): {self.path.name} has no "
                "start-level variables "
                f"mapped and starts at {[round(float(x), 6) for x in own]} m; map its start values "
                "in "
                "[driver.fmu.variables] start_levels = [...], or start where it starts "
                "(driver.fmu.h0)"
            )

    def describe(self) -> dict[str, Any]:
        """The plant for the log's metadata: the FMU, the values set on it, its plant parameters
        and changes."""
        plant = self.params.to_dict()
        md = self.md
        return {
            "name": self.name,
            "plant": {f: plant[f] for f in self.binding.plant_fields},
            "changes": [c.describe() for c in self.settings.changes],
            # the plant passes every tick of the loop, skipped ones too (identify relies on it)
            "plant_clock": "ticks",
            "sensor": section_to_dict(self.settings.sensor),
            "pump": section_to_dict(self.settings.pump),
            "fmu": {
                "path": str(self.path),
                "model_name": md.modelName,
                "guid": md.guid,
                "generation_tool": md.generationTool,
                "fmi_version": md.fmiVersion,
                "interface": self.interface.value,
                "values_set": {v.name: val for v, val in self._start_values().items()},
            },
        }

    @property
    def one_call(self) -> bool:
        """Whether the cycle runs as one C call (:mod:`drivers.fmi_cycle`), not separate calls."""
        return self._cs is not None

    def close(self) -> None:
        """Terminate and free the FMU instance; safe to call twice."""
        session, self._session, self._cs = self._session, None, None
        self._pending = not_open()
        if session is not None:
            session.close()

    # ---------------------------------------------------------------- cycle

    def read(self) -> Reading:
        """Levels at the current plant time, through the sensors (noise, offsets, ADC, delay)
        with the injected sensor faults applied.

        The FMU was read right after its last step (or at open): here no FMI call is made,
        unless skipped ticks are still to pass (then their steps are made first).
        """
        if self._behind and self._pending is None:
            self._catch_up()
        if self._pending is not None:
            raise self._pending
        h_true = self._levels.copy()
        status = self._status[self._overflow[0]]  # the flag buffer holds 0 or 1
        sensor = self._sensor
        if sensor is not None:
            h = sensor.reading
        else:
            h = h_true + self._noise.sample() if self._noisy else h_true.copy()
        reading = _new_reading(Reading, (self._t, h, status, self._steps, h_true))
        if self._cycle >= self._faults.due:
            return self._faults.apply(self._cycle, h, reading)
        return reading

    # ---------------------------------------------------------------- parameter changes

    def _apply_changes(self) -> None:
        """Set the plant's parameters in force at this cycle's start and report the changes due
        now."""
        for message, index, phase in self._changes.advance(self._t, self._set_parameters):
            self._report(message, index, self.schedule.changes[index], phase)

    def _report(self, message: str, index: int, change: PlantChange, phase: Phase) -> None:
        sink = self.event_sink
        if sink is not None:
            sink(
                "plant_change",
                message,
                t=round(self._t, 9),
                k=self._cycle,
                index=index,
                phase=phase.value,
                at_s=change.at_s,
                ramp_s=change.ramp_s,
                values=change.describe()["values"],
                previous=self.schedule.previous[index],
            )

    def _set_parameters(self, values: Mapping[str, float]) -> None:
        session = self._session
        if session is None:
            raise not_open()
        try:
            session.set_tunables(values)
        except FmiError as exc:
            raise LinkLost(
                f"FMU refused the plant change {dict(values)} at t={self._t:.3f} s: {exc}"
            ) from exc

    # ---------------------------------------------------------------- cycle (continued)

    def _advance(self, u: float, bits: tuple[Status, Status]) -> None:
        """Apply ``u`` volts for one period (after the faults and changes due, if any), then read
        the levels the next ``read`` returns (with the status ``bits``, without and with
        overflow)."""
        session = self._session
        if session is None:
            raise not_open()
        if self._behind:  # a stop without a reading first (the loop's last)
            self._catch_up()
        failing = self._cycle >= self._faults.due and self._faults.step_fails(self._cycle)
        if self._t + _EPS >= self._changes.due:
            self._apply_changes()
        self._cycle += 1
        if failing:
            raise LinkLost(f"FMU doStep failed at t={self._t:.3f} s (injected fault)")
        self._step(session, u)
        self._status = bits
        self._u = u

    def _step(self, session: FmuSession, u: float) -> None:
        """One period of the plant with the command ``u`` (through the pump's lag, if any),
        then the levels read and, with sensors, measured."""
        lag = self._lag
        if lag is not None:
            u = lag.step(u)
        cs = self._cs
        if cs is None:
            self._pending = session.step(u, self._t, self.period)
        else:
            status = cs.call(cs.arg, u, self._t, self.period)  # 0: every call succeeded
            self._pending = cs.failure(status) if status else None
        self._steps += 1
        self._t = self._steps * self.period
        if self._sensor is not None:
            self._sensor.sample(self._levels)

    def skip_ticks(self, ticks: int) -> None:
        """The loop skipped ``ticks`` ticks (an overrun): they pass before the next reading,
        each a period with the last command held (or the pump stopped, if it was)."""
        self._behind += ticks

    def _catch_up(self) -> None:
        """Pass the skipped ticks: a period each, with the changes due in them (a failed step
        raises :class:`~drivers.base.LinkLost`; the ticks after it are dropped)."""
        session = self._session
        n, self._behind = self._behind, 0
        if session is None:
            raise not_open()
        for _ in range(n):
            if self._t + _EPS >= self._changes.due:
                self._apply_changes()
            self._step(session, self._u)
            if self._pending is not None:
                return

    def write(self, u: float) -> None:
        """Apply ``u`` volts (through the pump's lag, if any) and advance the plant by one
        period."""
        self._advance(float(u), _PUMP_ON)

    def stop(self) -> None:
        """Pump off (0 V, below the dead zone) and advance the plant by one period."""
        self._advance(0.0, _PUMP_OFF)

    @property
    def levels(self) -> NDArray[np.float64]:
        """The true levels now (m), without noise or faults (for tests and diagnostics)."""
        if self._pending is not None:
            raise self._pending
        return self._levels.copy()

    @property
    def measured(self) -> NDArray[np.float64]:
        """The levels the sensors show now (m): :attr:`levels` through ``[driver.fmu.sensor]``
        (its offsets, the noise, its ADC and delay) where it is on, else the true levels; no
        injected faults (the board emulator's input)."""
        if self._pending is not None:
            raise self._pending
        return self._levels.copy() if self._sensor is None else self._sensor.reading


def _project_fmu() -> Path:
    """The project's FMU, built from its C sources when missing or stale; a build that fails
    is an error naming ``driver.fmu.fmu`` and the fix (a configuration error: exit 2)."""
    from plant_fmu.build import BuildError, ensure_built

    try:
        return ensure_built()
    except BuildError as exc:
        raise ConfigError(
            f"driver.fmu.fmu is not set, so tankd builds its own FMU, and that failed: {exc}\n"
            "Install a C compiler (gcc or cc; $CC names another), or set driver.fmu.fmu to an "
            "FMU built elsewhere"
        ) from None


def make(table: Mapping[str, Any], params: PlantParams) -> FmuDriver:
    """Build the FMU driver from ``[driver.fmu]`` (bad keys and values raise ``ConfigError``)."""
    return FmuDriver(load_section(FmuSettings, table, "driver.fmu"), params)
