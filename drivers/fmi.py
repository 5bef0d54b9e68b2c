"""FMI 2.0 behind one wrapper: every call checked, a failure a typed exception (as FMPy does).

:class:`Fmi2` holds one instance of an FMU loaded by fmpy and makes every FMI call
itself, on fmpy's ctypes functions: a status of discard, error or fatal (or a NULL
instance) raises :class:`FmiError` naming the function, the status and the FMU's last
log messages. The hot calls (``get_real``, ``set_real``, ``do_step`` and the flag reader)
take value references and buffers prepared once (:class:`Refs`) and call the C functions
without fmpy's argument conversion, and without releasing the interpreter lock: a call of
a few microseconds that releases it lets another thread (the log's writer) take the lock
for its own work, and the cycle then waits for it, once per FMI call. So a cycle costs
the FMU's own work plus little more. (A Co-Simulation cycle makes its calls in one C call
of :mod:`drivers.fmi_cycle`, on the addresses :meth:`Fmi2.address` gives, its failures
raised through :meth:`Fmi2.error`; these calls remain for Model Exchange, for the first
read at open and for ``c_cycle = false``.)

Two ways to advance it by one period: :class:`CoSimulation` (the FMU's ``fmi2DoStep``)
and :class:`ModelExchange`, which integrates an ME-only FMU with fmpy's own solvers
(SUNDIALS CVode, BDF with relative tolerance ``rtol``, restarted at each period since the
input steps there; or fmpy's forward Euler with ``substeps`` steps per period) and handles
its step, state and time events as ``fmpy.simulate_fmu`` does.
"""

from __future__ import annotations

import ctypes
import enum
import math
import pathlib
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from fmpy import calloc, free
from fmpy.fmi2 import (
    FMU2Model,
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2EventInfo,
)
from fmpy.model_description import ModelDescription, ScalarVariable

from drivers.base import LinkLost

__all__ = [
    "Interface",
    "Refs",
    "MeSolver",
    "FmiError",
    "Fmi2",
    "CoSimulation",
    "ModelExchange",
    "Simulation",
]

#: fmi2Status values above this (discard, error, fatal, pending) are failures
_WARNING = 1
_STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")


class Interface(enum.Enum):
    """Which FMI interface runs the plant: ``auto`` is Co-Simulation when the FMU has it."""

    AUTO = "auto"
    CO_SIMULATION = "co-simulation"
    MODEL_EXCHANGE = "model-exchange"


class MeSolver(enum.Enum):
    """fmpy's integrators for a Model Exchange FMU."""

    CVODE = "cvode"
    EULER = "euler"


class FmiError(LinkLost):
    """An FMI call failed: ``function``, ``status`` (None: no instance) and the FMU's messages."""

    def __init__(
        self, function: str, status: int | None, messages: list[str] | None = None
    ) -> None:
        self.function = function
        self.status = status
        self.messages = list(messages or [])
        what = (
            "returned no instance"
            if status is None
            else f"returned {_STATUS[status] if 0 <= status < 6 else status}"
        )
        detail = f": {' / '.join(self.messages[-3:])}" if self.messages else ""
        super().__init__(f"FMU call {function} {what}{detail}")


class Refs:
    """Value references prepared once for the hot calls: the C array and its length."""

    __slots__ = ("n", "vr")

    def __init__(self, refs: Sequence[int]) -> None:
        self.vr = (ctypes.c_uint * len(refs))(*refs)
        self.n = ctypes.c_size_t(len(refs))


def _held(dll: Any, name: str) -> Any:
    """``name`` of the loaded library ``dll`` as a function that keeps the interpreter lock.

    Arguments go as they are (no ``argtypes``): the callers pass the component as a
    ``c_void_p``, lengths as ``c_size_t``, arrays as ctypes arrays or pointers, times as
    ``c_double``.
    """
    fn = ctypes.PyDLL(dll._name, handle=dll._handle)[name]
    fn.restype = ctypes.c_int
    return fn


class Fmi2:
    """One FMU instance; every FMI call goes through here (see the module docstring)."""

    def __init__(
        self,
        md: ModelDescription,
        unzipdir: str,
        interface: Interface,
        instance_name: str = "plant",
    ) -> None:
        me = interface is Interface.MODEL_EXCHANGE
        part = md.modelExchange if me else md.coSimulation
        cls = FMU2Model if me else FMU2Slave
        self._lib = cls(
            guid=md.guid,
            unzipDirectory=unzipdir,
            modelIdentifier=part.modelIdentifier,
            instanceName=instance_name,
        )
        self._fn: dict[str, Any] = self._lib._functions
        self.interface = interface
        self.messages: deque[str] = deque(maxlen=20)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._guid = md.guid.encode()
        self._name = instance_name.encode()
        self._resources = pathlib.Path(unzipdir, "resources").as_uri().encode()
        self.component: Any = None
        self._deferred: FmiError | None = None
        dll = self._lib.dll
        self._c = ctypes.c_void_p()  # the component, as the held calls take it
        self._get_real_fn = _held(dll, "fmi2GetReal")
        self._set_real_fn = _held(dll, "fmi2SetReal")
        self._do_step_fn: Any = _held(dll, "fmi2DoStep") if "fmi2DoStep" in self._fn else None
        self._get_flag_fn = {k: _held(dll, f"fmi2Get{k}") for k in ("Integer", "Boolean")}

    def address(self, function: str) -> int:
        """The address of the FMU's C function ``function`` (for :mod:`drivers.fmi_cycle`)."""
        return int(ctypes.cast(self._fn[function], ctypes.c_void_p).value or 0)

    def _log(self, env: Any, name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.messages.append(message.decode(errors="replace"))

    def error(self, function: str, status: int | None) -> FmiError:
        """The exception for a failed ``function`` (with the FMU's messages so far)."""
        return FmiError(function, status, list(self.messages))

    # ---------------------------------------------------------------- the calls

    def call(self, function: str, *args: Any) -> None:
        """``function(component, *args)``; a failed status raises :class:`FmiError`."""
        status = self._fn[function](self.component, *args)
        if status > _WARNING:
            raise self.error(function, status)

    def instantiate(self) -> None:
        """fmi2Instantiate (Co-Simulation or Model Exchange, as chosen)."""
        kind = 0 if self.interface is Interface.MODEL_EXCHANGE else 1
        self.component = self._fn["fmi2Instantiate"](
            self._name, kind, self._guid, self._resources, ctypes.byref(self._callbacks), 0, 0
        )
        if not self.component:
            self.component = None
            raise self.error("fmi2Instantiate", None)
        self._c.value = self.component

    def get_real(self, refs: Refs, out: Any) -> None:
        """fmi2GetReal of ``refs`` into a prepared buffer (the hot path)."""
        status = self._get_real_fn(self._c, refs.vr, refs.n, out)
        if status > _WARNING:
            raise self.error("fmi2GetReal", status)

    def set_real(self, refs: Refs, values: Any) -> None:
        """fmi2SetReal of ``refs`` from a prepared ctypes array (the hot path)."""
        status = self._set_real_fn(self._c, refs.vr, refs.n, values)
        if status > _WARNING:
            raise self.error("fmi2SetReal", status)

    def do_step(self, t: float, h: float) -> None:
        """fmi2DoStep from ``t`` over ``h`` seconds."""
        status = self._do_step_fn(self._c, ctypes.c_double(t), ctypes.c_double(h), 1)
        if status > _WARNING:
            raise self.error("fmi2DoStep", status)

    def flag_reader(self, var: ScalarVariable) -> Callable[[], bool]:
        """A checked reader of a Boolean or Integer flag (true when non-zero), for the hot path."""
        kind = _TYPES[var.type][0]
        if kind not in self._get_flag_fn:
            raise ValueError(f"{var.name} is of type {var.type}: a flag is Boolean or Integer")
        fn, function = self._get_flag_fn[kind], f"fmi2Get{kind}"
        refs, out, c = Refs([var.valueReference]), (ctypes.c_int * 1)(), self._c

        def read() -> bool:
            status = fn(c, refs.vr, refs.n, out)
            if status > _WARNING:
                raise self.error(function, status)
            return out[0] != 0

        return read

    def set_values(self, values: Mapping[ScalarVariable, Any]) -> None:
        """Set variables of any type (parameters, start values, inputs)."""
        for var, value in values.items():
            kind, ctype = _TYPES[var.type]
            raw = value.encode() if kind == "String" else value
            self.call(
                f"fmi2Set{kind}", (ctypes.c_uint * 1)(var.valueReference), 1, (ctype * 1)(raw)
            )

    def new_discrete_states(self) -> fmi2EventInfo:
        """fmi2NewDiscreteStates until the FMU needs no more (the event iteration)."""
        info = fmi2EventInfo()
        info.newDiscreteStatesNeeded = 1
        while info.newDiscreteStatesNeeded:
            self.call("fmi2NewDiscreteStates", ctypes.byref(info))
            if info.terminateSimulation:
                raise self.error("fmi2NewDiscreteStates (the FMU asks to terminate)", 3)
        return info

    def completed_integrator_step(self) -> bool:
        """fmi2CompletedIntegratorStep: whether the FMU asks for event mode."""
        enter, stop = ctypes.c_int(0), ctypes.c_int(0)
        self.call("fmi2CompletedIntegratorStep", 1, ctypes.byref(enter), ctypes.byref(stop))
        if stop.value:
            raise self.error("fmi2CompletedIntegratorStep (the FMU asks to terminate)", 3)
        return bool(enter.value)

    def solver_callback(self, function: str) -> Callable[..., None]:
        """``function`` for fmpy's solvers, which call it inside ctypes callbacks: a failure is
        kept and raised by :meth:`raise_deferred` once the solver returns."""
        fn = self._fn[function]

        def callback(*args: Any) -> None:
            status = fn(self.component, *args)
            if status > _WARNING and self._deferred is None:
                self._deferred = self.error(function, status)

        return callback

    def raise_deferred(self) -> None:
        """Raise the first failure inside a solver call, if there was one."""
        error, self._deferred = self._deferred, None
        if error is not None:
            raise error

    def free(self) -> None:
        """fmi2Terminate (a failing one is ignored: the instance may be in error),
        fmi2FreeInstance, unload."""
        if self.component is not None:
            self._fn["fmi2Terminate"](self.component)
            self._fn["fmi2FreeInstance"](self.component)
            self.component = None
            self._c.value = None
        self._lib.freeLibrary()


_TYPES: dict[str, tuple[str, Any]] = {
    "Real": ("Real", ctypes.c_double),
    "Integer": ("Integer", ctypes.c_int),
    "Enumeration": ("Integer", ctypes.c_int),
    "Boolean": ("Boolean", ctypes.c_int),
    "String": ("String", ctypes.c_char_p),
}


class Simulation(ABC):
    """An initialised FMU that advances by one period at a time (Co-Simulation or Model
    Exchange)."""

    def __init__(self, fmi: Fmi2) -> None:
        self.fmi = fmi

    def start(self, values: Mapping[ScalarVariable, Any]) -> None:
        """Instantiate, set ``values`` (parameters and start values), initialise."""
        fmi = self.fmi
        fmi.instantiate()
        fmi.call("fmi2SetupExperiment", 0, 0.0, 0.0, 0, 0.0)
        fmi.set_values(values)
        fmi.call("fmi2EnterInitializationMode")
        fmi.call("fmi2ExitInitializationMode")

    def set_input(self, refs: Refs, values: Any) -> None:
        """The input for the coming period (one Real)."""
        self.fmi.set_real(refs, values)

    def set_tunables(self, refs: Refs, values: Any) -> None:
        """Change tunable parameters between two periods."""
        self.fmi.set_real(refs, values)

    @abstractmethod
    def step(self, t: float, h: float) -> None:
        """Advance from ``t`` by ``h`` seconds."""


class CoSimulation(Simulation):
    """The FMU's own ``fmi2DoStep`` per period."""

    def step(self, t: float, h: float) -> None:
        self.fmi.do_step(t, h)


class _NoInput:
    """fmpy's solvers re-apply an input signal; the driver holds the input itself (zero-order
    hold)."""

    def apply(self, *args: Any, **kwargs: Any) -> None:
        pass


class ModelExchange(Simulation):
    """An ME FMU integrated by fmpy's solvers (CVode or forward Euler), events handled as fmpy
    does."""

    def __init__(
        self,
        fmi: Fmi2,
        md: ModelDescription,
        solver: MeSolver,
        rtol: float,
        substeps: int,
        period: float,
    ) -> None:
        super().__init__(fmi)
        self.nx = md.numberOfContinuousStates
        self.nz = md.numberOfEventIndicators
        self.needs_completed = bool(md.modelExchange.needsCompletedIntegratorStep)
        self.kind = solver
        self.rtol = rtol
        self.substeps = substeps
        self.period = period
        self._solver: Any = None
        self._next_event: float = math.inf
        self._restart = True
        self._last_input = math.nan

    def start(self, values: Mapping[ScalarVariable, Any]) -> None:
        super().start(values)
        info = self.fmi.new_discrete_states()
        self._next_event = info.nextEventTime if info.nextEventTimeDefined else math.inf
        self.fmi.call("fmi2EnterContinuousTimeMode")
        f = self.fmi.solver_callback
        args = {
            "nx": self.nx,
            "nz": self.nz,
            "get_x": f("fmi2GetContinuousStates"),
            "set_x": f("fmi2SetContinuousStates"),
            "get_dx": f("fmi2GetDerivatives"),
            "get_z": f("fmi2GetEventIndicators"),
            "input": _NoInput(),
        }
        if self.kind is MeSolver.CVODE:
            from fmpy.sundials import CVodeSolver

            self._solver = CVodeSolver(
                get_nominals=f("fmi2GetNominalsOfContinuousStates"),
                set_time=f("fmi2SetTime"),
                startTime=0.0,
                maxStep=self.period,
                relativeTolerance=self.rtol,
                **args,
            )
        else:
            from fmpy.simulation import ForwardEuler

            self._solver = ForwardEuler(**args)
        self.fmi.raise_deferred()

    def set_input(self, refs: Refs, values: Any) -> None:
        if values[0] != self._last_input:
            super().set_input(refs, values)
            self._last_input = values[0]
            # the input steps here: CVode restarts rather than carry its history across
            self._restart = True

    def set_tunables(self, refs: Refs, values: Any) -> None:
        fmi = self.fmi
        fmi.call("fmi2EnterEventMode")
        fmi.set_real(refs, values)
        self._event_iteration()

    def _event_iteration(self) -> None:
        """From event mode: the discrete states, then continuous time again (and a solver
        restart)."""
        info = self.fmi.new_discrete_states()
        self._next_event = info.nextEventTime if info.nextEventTimeDefined else math.inf
        self.fmi.call("fmi2EnterContinuousTimeMode")
        self._restart = True

    def step(self, t: float, h: float) -> None:
        fmi, solver = self.fmi, self._solver
        end = t + h
        euler = self.kind is MeSolver.EULER
        dt = h / self.substeps
        while end - t > 1e-12 * max(1.0, abs(end)):
            if self._restart:
                solver.reset(t)
                self._restart = False
            target = min(end, t + dt) if euler else end
            time_event = self._next_event < target - 1e-12
            if time_event:
                target = self._next_event
            try:
                state_event, _, t = solver.step(t, target)
            except RuntimeError as exc:  # CVode gave up (fmpy raises a plain RuntimeError)
                fmi.raise_deferred()
                raise LinkLost(f"the Model Exchange solver failed at t={t:.6f} s: {exc}") from exc
            fmi.raise_deferred()
            fmi.call("fmi2SetTime", t)
            step_event = fmi.completed_integrator_step() if self.needs_completed else False
            if time_event or state_event or step_event or abs(t - self._next_event) <= 1e-12:
                fmi.call("fmi2EnterEventMode")
                self._event_iteration()
