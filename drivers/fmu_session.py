"""One instance of an FMU, loaded and initialised, with the prepared calls of its cycle.

The FMU driver (:mod:`drivers.fmu`) decides what happens in a cycle: the plant's clock, its
faults, changes, sensors and pump. This module does the FMI side of it: unzip the FMU, load
its binary as FMI 2.0 (:mod:`drivers.fmi`), start it with the start values, make once the
value references and buffers every cycle uses, set an input and step, read the levels back,
set tunable parameters, and free it all again. A Co-Simulation cycle can instead be one C
call (:mod:`drivers.fmi_cycle`), which this module loads and hands to the driver.
"""

from __future__ import annotations

import ctypes
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from fmpy.model_description import ModelDescription, ScalarVariable

from daemon.config import ConfigError
from drivers.base import LinkLost
from drivers.fmi import (
    CoSimulation,
    Fmi2,
    FmiError,
    Interface,
    ModelExchange,
    Refs,
    Simulation,
)
from drivers.fmi_cycle import CsCycle, CycleBuffers, FlagKind, flag_kind, load_cycle
from drivers.fmu_mapping import Binding
from drivers.fmu_settings import FmuSettings

__all__ = ["FmuSession"]


class FmuSession:
    """The FMI instance of one open FMU driver: ``start``, then ``step`` (or the one-call
    cycle :attr:`cs`) and ``set_tunables`` each cycle, and ``close``.

    After :meth:`start`, :attr:`buf` holds the levels (``buf.levels``) and the overflow flag
    (``buf.flag``) read after the last step; each step refills them in place.
    """

    def __init__(
        self, path: Path, md: ModelDescription, interface: Interface, binding: Binding
    ) -> None:
        self.path = path
        self.md = md
        self.interface = interface
        self.binding = binding
        self.fmi: Fmi2 | None = None
        self.sim: Simulation | None = None
        #: the one-call cycle of a Co-Simulation FMU, once :meth:`load_cycle` built it
        self.cs: CsCycle | None = None
        self._unzipdir: str | None = None

    def check_step_size(self, period: float) -> None:
        """A Co-Simulation FMU with a fixed communication step takes only its multiples."""
        cs = self.md.coSimulation
        if (
            self.interface is not Interface.CO_SIMULATION
            or cs.canHandleVariableCommunicationStepSize
        ):
            return
        step = self.md.defaultExperiment.stepSize if self.md.defaultExperiment is not None else None
        if step and abs(period / float(step) - round(period / float(step))) > 1e-9:
            raise ConfigError(
                f"loop.period = {period} s does not suit {self.path.name}: it cannot handle a "
                "variable "
                f"communication step and its step size is {step} s; choose a whole multiple of it"
            )

    def start(
        self, settings: FmuSettings, period: float, values: Mapping[ScalarVariable, Any]
    ) -> None:
        """Load the binary, instantiate and initialise the FMU with ``values`` and the input at
        0 V, then read the levels; a failure closes what was opened and raises
        :class:`~drivers.base.LinkLost` naming the FMU."""
        from fmpy import extract

        self.check_step_size(period)
        self._unzipdir = extract(str(self.path))
        try:
            fmi = Fmi2(self.md, self._unzipdir, self.interface)
        except (OSError, AttributeError) as exc:  # no binary, or one lacking an FMI 2.0 function
            self.close()
            raise LinkLost(f"FMU {self.path}: its binary does not load as FMI 2.0: {exc}") from exc
        s = settings
        sim: Simulation = (
            CoSimulation(fmi)
            if self.interface is Interface.CO_SIMULATION
            else ModelExchange(fmi, self.md, s.me_solver, s.me_rtol, s.substeps, period)
        )
        self.fmi, self.sim = fmi, sim
        self._prepare(fmi)
        try:
            sim.start(values)
            self._val_u[0] = self._u_signal.to_fmu(0.0)
            sim.set_input(self._u_refs, self._val_u)
            self.buf.fetch(fmi)
        except FmiError as exc:
            self.close()
            raise LinkLost(f"FMU {self.path} failed to initialise: {exc}") from exc

    def _prepare(self, fmi: Fmi2) -> None:
        """The value references, buffers and scaling of the cycle's calls, made once.

        The levels (and a Real overflow flag) arrive in one ``fmi2GetReal`` into a numpy
        buffer; a Boolean or Integer flag in one more call.
        """
        b = self.binding
        flag = b.overflow
        kind = flag_kind(flag)
        refs = [v.valueReference for v in b.levels]
        if flag is not None and kind is FlagKind.REAL:
            refs.append(flag.valueReference)
        self.buf = buf = CycleBuffers(
            in_ref=b.input.valueReference,
            in_scale=b.input_signal.scale,
            in_offset=b.input_signal.offset,
            out_refs=Refs(refs),
            scale=np.array([sig.scale for sig in b.level_signals]),
            offset=np.array([sig.offset for sig in b.level_signals]),
            flag_kind=kind,
            flag_ref=0 if flag is None else flag.valueReference,
        )
        buf.reader = fmi.flag_reader(flag) if flag is not None and kind.called else None
        self._u_signal = b.input_signal
        self._u_refs = Refs([b.input.valueReference])
        self._val_u = (ctypes.c_double * 1)()
        self._vr_param = {
            **{n: v.valueReference for n, v in b.plant_vars.items()},
            **{n: v.valueReference for n, v in b.tunable.items()},
        }

    def load_cycle(self) -> CsCycle | None:
        """The one-call cycle of a Co-Simulation FMU, if its C library builds (else None: the
        separate calls of :meth:`step`)."""
        fmi = self.fmi
        if fmi is None or self.interface is not Interface.CO_SIMULATION:
            return None
        fn = load_cycle()
        self.cs = None if fn is None else CsCycle(fn, fmi, self.buf)
        return self.cs

    def step(self, u: float, t: float, period: float) -> FmiError | None:
        """Input ``u`` volts, one step from ``t``, then the levels read into :attr:`buf`, in
        separate FMI calls. A failed step raises; levels the FMU could not give after a step
        that succeeded are returned as the error (the plant did advance)."""
        sim, fmi = self.sim, self.fmi
        if sim is None or fmi is None:
            raise not_open()
        self._val_u[0] = u if self.buf.in_unit else self._u_signal.to_fmu(u)
        sim.set_input(self._u_refs, self._val_u)
        sim.step(t, period)
        try:
            self.buf.fetch(fmi)
        except FmiError as exc:
            return exc
        return None

    def set_tunables(self, values: Mapping[str, float]) -> None:
        """Set plant fields or FMU parameters (by their table names) on the running FMU; raises
        :class:`~drivers.fmi.FmiError` if the FMU refuses."""
        sim = self.sim
        if sim is None:
            raise not_open()
        refs = Refs([self._vr_param[name] for name in values])
        sim.set_tunables(refs, (ctypes.c_double * len(values))(*values.values()))

    def close(self) -> None:
        """Terminate and free the instance and remove the unzipped FMU; safe to call twice."""
        fmi, self.fmi, self.sim, self.cs = self.fmi, None, None, None
        if fmi is not None:
            fmi.free()
        if self._unzipdir:
            shutil.rmtree(self._unzipdir, ignore_errors=True)
            self._unzipdir = None


def not_open() -> LinkLost:
    """The error of a cycle on an FMU that is not open."""
    return LinkLost("the FMU is not open (open() was not called or close() was)")
