"""The FMU plant driver: the project's FMI 2.0 Co-Simulation FMU stepped by fmpy, one period per cycle.

Configuration (``[driver.fmu]``, all optional)::

    fmu = "plant_fmu/build/ThreeTank.fmu"  # default: plant_fmu.build.ensure_built()
    substeps = 2                           # RK4 sub-steps per period inside the FMU
    h0 = [0.03, 0.05, 0.05]                # start levels (m); default: the scenario's
    noise_std = 0.0                        # Gaussian measurement noise (m), seeded
    noise_seed = 0
    fault_seed = 0                         # seeds the random draws of faults with probability < 1
    [[driver.fmu.faults]]                  # fault injection for tests (any number)
    kind = "dead"                          # stuck | dead | nan | bias | step_fail
    channel = 3                            # level sensor 1..3 (not used by step_fail)
    start_s = 10.0                         # or start_cycle = 1000
    duration_s = 1.0                       # or cycles = 100; neither: until the end
    probability = 1.0                      # chance per cycle while active (seeded)
    value = 0.0                            # the offset (m) of a ``bias`` fault
    [driver.fmu.plant]                     # the simulated plant's own parameters (any PlantParams
    kq = 9.4e-5                            # field), over [plant], which stays the controller's model
    [[driver.fmu.changes]]                 # parameter changes during the run (any number)
    at_s = 150.0                           # from this plant time on ...
    ramp_s = 0.0                           # ... over this long, linearly (0: at once)
    C = [1.1081e-4, 7.6e-5, 8.2107e-5]     # any PlantParams fields with their new values

The loop period comes from :attr:`drivers.base.Driver.period`, set by the loop before
``open``. Every :class:`daemon.model.PlantParams` field of the simulated plant (``[plant]``
with ``[driver.fmu.plant]`` over it) is set as an FMU parameter by name, so the FMU runs
exactly that plant; changes go through the FMU's tunable parameters at the start of the
cycle they are due in, and each is reported as a ``plant_change`` event on
:attr:`drivers.base.Driver.event_sink` (see :mod:`drivers.plant_changes`).
"""

from __future__ import annotations

import ctypes
import math
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from daemon.config import load_section
from daemon.model import PlantParams
from daemon.scenarios import MeasurementNoise
from drivers.base import Driver, LinkLost, PlantFault, Reading, SensorFault, Status
from drivers.plant_changes import ChangeSchedule, PlantChange, fmu_values, override_plant

__all__ = ["FaultSpec", "FmuSettings", "FmuDriver", "make"]

FaultKind = Literal["stuck", "dead", "nan", "bias", "step_fail"]


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault, active from its start for its length (defaults: from cycle 0, forever).

    ``stuck`` freezes a sensor at its value when the fault starts; ``dead`` makes
    ``read()`` raise :class:`SensorFault` naming the channel; ``nan`` returns NaN on the
    channel; ``bias`` adds ``value`` metres to it; ``step_fail`` makes the FMU step fail
    (``write``/``stop`` raise :class:`LinkLost` and the plant does not advance).
    """

    kind: FaultKind
    channel: int = 1
    start_cycle: int | None = None
    start_s: float | None = None
    cycles: int | None = None
    duration_s: float | None = None
    probability: float = 1.0
    value: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.channel <= 3:
            raise ValueError(f"faults.channel = {self.channel!r} is not allowed: a level sensor 1, 2 or 3")
        if self.start_cycle is not None and self.start_s is not None:
            raise ValueError("a fault takes start_cycle or start_s, not both")
        if self.cycles is not None and self.duration_s is not None:
            raise ValueError("a fault takes cycles or duration_s, not both")
        for name in ("start_cycle", "start_s", "cycles", "duration_s"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"faults.{name} = {v!r} is not allowed: must be >= 0")
        if not 0.0 < self.probability <= 1.0:
            raise ValueError(f"faults.probability = {self.probability!r} is not allowed: must lie in (0, 1]")

    def window(self, period: float) -> tuple[int, float]:
        """First cycle and number of cycles (may be infinite) for loop period ``period``."""
        first = self.start_cycle if self.start_cycle is not None else round((self.start_s or 0.0) / period)
        if self.cycles is not None:
            n: float = self.cycles
        elif self.duration_s is not None:
            n = round(self.duration_s / period)
        else:
            n = math.inf
        return first, n


@dataclass(frozen=True)
class FmuSettings:
    """``[driver.fmu]``: see the module docstring for every key and its default.

    ``substeps`` defaults to 2 RK4 steps of 5 ms: the plant's time constants are 40-150 s,
    so the levels agree with 10 sub-steps to the last printed digit at half the cost.
    """

    fmu: Path | None = None
    substeps: int = 2
    h0: tuple[float, float, float] | None = None
    noise_std: float = 0.0
    noise_seed: int = 0
    fault_seed: int = 0
    faults: tuple[FaultSpec, ...] = field(default_factory=tuple)
    plant: Mapping[str, Any] = field(default_factory=dict)
    changes: tuple[PlantChange, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not 1 <= self.substeps <= 10000:
            raise ValueError(f"driver.fmu.substeps = {self.substeps!r} is not allowed: a whole number in 1..10000")
        if self.noise_std < 0:
            raise ValueError(f"driver.fmu.noise_std = {self.noise_std!r} is not allowed: must be >= 0 (metres)")
        if self.h0 is not None and any(not (0.0 <= h) for h in self.h0):
            raise ValueError(f"driver.fmu.h0 = {list(self.h0)!r} is not allowed: levels must be >= 0 m")
        if self.fmu is not None and not self.fmu.is_file():
            raise ValueError(f"driver.fmu.fmu = {str(self.fmu)!r} is not allowed: no such file; omit it to build the project's FMU")


_OUTPUTS = ("H1", "H2", "H3", "overflow")
#: (pump on, overflow) -> status bits, precomputed: IntFlag arithmetic is slow on the hot path
_STATUS = {
    (pump, ovf): (Status.PUMP_ENABLED if pump else Status.NONE) | (Status.OVERFLOW if ovf else Status.NONE)
    for pump in (False, True)
    for ovf in (False, True)
}
#: fmi2Status values above this (discard, error, fatal) are failures
_WARNING = 1


class FmuDriver(Driver):
    """The FMU plant behind the driver lifecycle (see :mod:`drivers.base` for the cycle semantics)."""

    name = "fmu"

    def __init__(self, settings: FmuSettings, params: PlantParams) -> None:
        """``params`` is ``[plant]`` (the controller's model); ``settings.plant`` overrides it for the plant.

        Raises ``ConfigError`` naming the key for a bad ``[driver.fmu.plant]`` or change.
        """
        self.settings = settings
        self.model_params = params
        #: the simulated plant at time 0 (``[plant]`` with ``[driver.fmu.plant]`` over it)
        self.params = override_plant(params, settings.plant, "driver.fmu.plant")
        #: the plant's parameters over the run
        self.schedule = ChangeSchedule(self.params, settings.changes)
        self._fmu: Any = None
        self._unzipdir: str | None = None
        self._cycle = 0  # cycles attempted (the fault schedule's clock)
        self._steps = 0  # periods the plant advanced (the sample sequence)
        self._t = 0.0
        self._pump_on = False
        self._stuck: dict[int, float] = {}

    # ---------------------------------------------------------------- lifecycle

    def _parameters(self) -> dict[str, float]:
        p = self.params
        h0 = self.settings.h0 if self.settings.h0 is not None else (0.0, 0.0, 0.0)
        values: dict[str, float] = {}
        for name, value in p.to_dict().items():
            values.update(fmu_values(name, value))
        for i in range(3):
            values[f"H{i + 1}_start"] = h0[i]
        values["nSubsteps"] = self.settings.substeps
        return values

    def open(self) -> None:
        """Load (building if needed) and initialise the FMU with the plant parameters and start levels."""
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"loop period {self.period!r} s is not a positive number")
        path = self.settings.fmu
        if path is None:
            from plant_fmu.build import ensure_built

            path = ensure_built()
        md = read_model_description(str(path))
        if md.coSimulation is None:
            raise PlantFault(f"{path} is not a Co-Simulation FMU")
        variables = {v.name: v for v in md.modelVariables}
        needed = [*self._parameters(), *_OUTPUTS, "u"]
        missing = [n for n in needed if n not in variables]
        if missing:
            raise PlantFault(f"FMU {path} lacks the variable(s) {', '.join(missing)}; rebuild plant_fmu")
        self._unzipdir = extract(str(path))
        fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=self._unzipdir,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="plant",
        )
        try:
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            for name, value in self._parameters().items():
                var = variables[name]
                if var.type == "Integer":
                    fmu.setInteger([var.valueReference], [int(value)])
                else:
                    fmu.setReal([var.valueReference], [float(value)])
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
        except Exception as exc:
            raise LinkLost(f"FMU {path} failed to initialise: {exc}") from exc
        self._fmu = fmu
        self._overflow_type = variables["overflow"].type
        vr_real = [variables[n].valueReference for n in ("H1", "H2", "H3")]
        self._vr_h = (ctypes.c_uint * 3)(*vr_real)
        self._val_h = (ctypes.c_double * 3)()
        self._vr_ovf = (ctypes.c_uint * 1)(variables["overflow"].valueReference)
        self._val_ovf: Any = (ctypes.c_int * 1)() if self._overflow_type in ("Boolean", "Integer") else (ctypes.c_double * 1)()
        self._vr_u = (ctypes.c_uint * 1)(variables["u"].valueReference)
        self._vr_param = {n: variables[n].valueReference for n in self._parameters() if variables[n].type == "Real"}
        self._val_u = (ctypes.c_double * 1)()
        # the raw FMI functions (status checked here): fmpy's wrappers cost more than the model step
        functions = fmu._functions
        self._get_real = functions["fmi2GetReal"]
        self._get_ovf = functions[{"Real": "fmi2GetReal", "Integer": "fmi2GetInteger"}.get(self._overflow_type, "fmi2GetBoolean")]
        self._set_real = functions["fmi2SetReal"]
        self._do_step = functions["fmi2DoStep"]
        self._noise = MeasurementNoise(self.settings.noise_std, self.settings.noise_seed)
        self._fault_rng = np.random.default_rng(self.settings.fault_seed)
        self._windows = [(f, *f.window(self.period)) for f in self.settings.faults]
        self._cycle = 0
        self._steps = 0
        self._t = 0.0
        self._pump_on = False
        self._stuck = {}
        self._changes_done = not self.schedule
        self._started: set[int] = set()
        self._ended: set[int] = set()
        self._in_force: dict[str, float] = {}
        self._write_u(0.0)

    def describe(self) -> dict[str, Any]:
        """The simulated plant for the log's metadata: its parameters at time 0 and its changes."""
        return {
            "name": self.name,
            "plant": self.params.to_dict(),
            "changes": [c.describe() for c in self.settings.changes],
        }

    def close(self) -> None:
        """Terminate and free the FMU instance; safe to call twice."""
        fmu, self._fmu = self._fmu, None
        if fmu is None:
            return
        try:
            fmu.terminate()
        except Exception:  # noqa: BLE001 - an FMU in error state may refuse terminate; free it anyway
            pass
        fmu.freeInstance()
        if self._unzipdir:
            shutil.rmtree(self._unzipdir, ignore_errors=True)
            self._unzipdir = None

    # ---------------------------------------------------------------- faults

    def _active(self, kinds: tuple[str, ...]) -> list[FaultSpec]:
        out = []
        for spec, first, n in self._windows:
            if spec.kind in kinds and first <= self._cycle < first + n:
                if spec.probability >= 1.0 or self._fault_rng.random() < spec.probability:
                    out.append(spec)
        return out

    # ---------------------------------------------------------------- cycle

    def _require(self) -> Any:
        if self._fmu is None:
            raise LinkLost("the FMU is not open (open() was not called or close() was)")
        return self._fmu

    def read(self) -> Reading:
        """Levels at the current plant time, with noise and the injected sensor faults applied."""
        fmu = self._require()
        c = fmu.component
        if self._get_real(c, self._vr_h, 3, self._val_h) > _WARNING or self._get_ovf(c, self._vr_ovf, 1, self._val_ovf) > _WARNING:
            raise LinkLost(f"FMU fmi2GetReal/fmi2GetBoolean failed at t={self._t:.3f} s")
        levels = self._val_h[:]
        h_true = np.array(levels)
        h = h_true + self._noise.sample() if self._noise.std else np.array(levels)
        status = _STATUS[self._pump_on, bool(self._val_ovf[0])]
        dead: list[int] = []
        if self._windows:
            active_stuck = set()
            for spec in self._active(("stuck", "dead", "nan", "bias")):
                i = spec.channel - 1
                if spec.kind == "stuck":
                    active_stuck.add(i)
                    h[i] = self._stuck.setdefault(i, float(h[i]))
                elif spec.kind == "bias":
                    h[i] += spec.value
                else:
                    h[i] = math.nan
                    if spec.kind == "dead":
                        dead.append(spec.channel)
            self._stuck = {i: v for i, v in self._stuck.items() if i in active_stuck}
        reading = Reading(t=self._t, h=h, status=status, seq=self._steps, h_true=h_true)
        if dead:
            names = ", ".join(f"H{c}" for c in dead)
            raise SensorFault(
                f"level sensor {names} is dead at t={self._t:.3f} s",
                channels=tuple(dead),
                reading=Reading(t=self._t, h=h, status=status | Status.SENSOR_FAULT, seq=self._steps, h_true=h_true),
            )
        return reading

    def _write_u(self, u: float) -> None:
        fmu = self._require()
        self._val_u[0] = u
        if self._set_real(fmu.component, self._vr_u, 1, self._val_u) > _WARNING:
            raise LinkLost(f"FMU fmi2SetReal(u={u}) failed at t={self._t:.3f} s")

    # ---------------------------------------------------------------- parameter changes

    def _apply_changes(self) -> None:
        """Set the plant's parameters in force at this cycle's start and report the changes due now."""
        t = self._t
        values: dict[str, float] = {}
        for name, value in self.schedule.values_at(t).items():
            values.update(fmu_values(name, value))
        new = {n: v for n, v in values.items() if self._in_force.get(n) != v}
        if new:
            self._set_parameters(new)
            self._in_force.update(new)
        for i, ch in enumerate(self.schedule.changes):
            if i not in self._started and t + 1e-9 >= ch.at_s:
                self._started.add(i)
                what = ", ".join(f"{n} = {_fmt(v)}" for n, v in ch.values.items())
                how = f"over {ch.ramp_s:g} s" if ch.ramp_s else "at once"
                self._report(f"plant change {i}: {what} from t = {t:.3f} s, {how}", i, ch, "ramp" if ch.ramp_s else "step")
            if ch.ramp_s and i in self._started and i not in self._ended and t + 1e-9 >= ch.end_s:
                self._ended.add(i)
                self._report(f"plant change {i}: ramp complete at t = {t:.3f} s", i, ch, "ramp_end")
        ramps = sum(1 for c in self.schedule.changes if c.ramp_s)
        self._changes_done = len(self._started) == len(self.schedule.changes) and len(self._ended) == ramps

    def _report(self, message: str, index: int, change: PlantChange, phase: str) -> None:
        sink = self.event_sink
        if sink is not None:
            sink("plant_change", message, t=round(self._t, 9), k=self._cycle, index=index, phase=phase,
                 at_s=change.at_s, ramp_s=change.ramp_s, values=change.describe()["values"],
                 previous=self.schedule.previous[index])

    def _set_parameters(self, values: Mapping[str, float]) -> None:
        fmu = self._require()
        vrs = [self._vr_param[n] for n in values]
        try:
            fmu.setReal(vrs, [float(v) for v in values.values()])
        except Exception as exc:  # noqa: BLE001 - fmpy raises its own FMICallException
            raise LinkLost(f"FMU refused the plant change {dict(values)} at t={self._t:.3f} s: {exc}") from exc

    # ---------------------------------------------------------------- cycle (continued)

    def _advance(self, u: float, pump_on: bool) -> None:
        fmu = self._require()
        failing = bool(self._windows and self._active(("step_fail",)))
        if not self._changes_done:
            self._apply_changes()
        self._cycle += 1
        if failing:
            raise LinkLost(f"FMU doStep failed at t={self._t:.3f} s (injected fault)")
        self._write_u(u)
        if self._do_step(fmu.component, self._t, self.period, 1) > _WARNING:
            raise LinkLost(f"FMU fmi2DoStep failed at t={self._t:.3f} s")
        self._pump_on = pump_on
        self._steps += 1
        self._t = self._steps * self.period

    def write(self, u: float) -> None:
        """Apply ``u`` volts and advance the plant by one period."""
        self._advance(float(u), True)

    def stop(self) -> None:
        """Pump off (0 V, below the dead zone) and advance the plant by one period."""
        self._advance(0.0, False)

    @property
    def levels(self) -> NDArray[np.float64]:
        """The true levels now (m), without noise or faults (for tests and diagnostics)."""
        fmu = self._require()
        self._get_real(fmu.component, self._vr_h, 3, self._val_h)
        return np.frombuffer(self._val_h, dtype=np.float64).copy()


def _fmt(value: Any) -> str:
    return "[" + ", ".join(f"{v:g}" for v in value) + "]" if isinstance(value, (list, tuple)) else f"{value:g}"


def make(table: Mapping[str, Any], params: PlantParams) -> FmuDriver:
    """Build the FMU driver from ``[driver.fmu]`` (bad keys and values raise ``ConfigError``)."""
    return FmuDriver(load_section(FmuSettings, table, "driver.fmu"), params)
