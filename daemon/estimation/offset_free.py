"""Offset-free control: any controller run on the estimated state towards the estimated model's
target.

Each cycle (:meth:`OffsetFreeController.update`):

1. a design finished since the last cycle is swapped in (the cycle boundary);
2. the estimator corrects its state with the measured levels;
3. the steady-state target ``(x_s, u_s)`` of the estimated model at the set point's named
   level is computed;
4. the inner controller, prepared around an equilibrium ``(x_d, u_d)`` (its *design
   point*), gets the estimated levels shifted by ``x_d - x_s`` and its command is shifted
   by ``u_s - u_d``: at steady state it sees its own equilibrium and returns ``u_d``, so
   the plant gets ``u_s`` and the named level is where the target puts it, whatever the
   mismatch the estimator absorbed;
5. when the target has moved from the design point by more than the band
   (``redesign_du``, ``redesign_dh``), a design at the target on the estimated model is
   requested: on a worker thread in real time, at once on virtual time (``--fast``,
   simulations: deterministic), and swapped in at the start of the next cycle after it
   is ready. The band is the hysteresis: measurement noise moves the target far less than
   the band, and between re-designs the shift carries the rest.

The loop reports the applied voltage after each write (:meth:`applied`): the estimator
predicts with what the plant really got, a held command or a stopped pump included.
Controllers that cannot be re-designed (the NMPC: its model is built once) keep the set
point's design and run on the shift alone.
"""

from __future__ import annotations

import enum
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon import sched
from daemon.control.base import Command, Controller, Estimate, EventSink
from daemon.control.fixed import FixedVoltage
from daemon.estimation import _estimator_jit as jit
from daemon.estimation.estimator import Estimator, EstimatorSettings, cycle_config, make_estimator
from daemon.model import Equilibrium, PlantParams

__all__ = ["DesignMode", "OffsetFreeController", "with_estimator"]

_US = jit.OUT_US
#: where the estimate's levels, disturbances and target levels are in the output vector (as
#: slices made once, read at every cycle)
_EST_H, _EST_D = slice(jit.OUT_X, jit.OUT_X + 3), slice(jit.OUT_X + 3, jit.OUT_X + 6)
_TARGET_H = slice(jit.OUT_S, jit.OUT_S + 3)
#: builds the Command and the Estimate of every cycle without the named tuples' keyword
#: handling (see daemon.control.adp)
_new_tuple = tuple.__new__


class DesignMode(enum.Enum):
    """Where a re-design is computed."""

    #: at once, in the cycle that asks for it (virtual time: deterministic)
    NOW = "now"
    #: on a worker thread, swapped in at the first cycle boundary after it is ready (real time)
    THREAD = "thread"
    #: never asked for: the caller installs logged designs (replay)
    SCRIPTED = "scripted"
    #: handed to a designer outside the process (the real-time loop process asks the
    #: service, which computes it and sends it back as data); swapped in as for THREAD
    REMOTE = "remote"


class OffsetFreeController(Controller):
    """``inner`` run on ``estimator``'s state and target (see the module docstring)."""

    def __init__(
        self,
        inner: Controller,
        estimator: Estimator,
        settings: EstimatorSettings,
        h_limit: float,
        mode: DesignMode = DesignMode.NOW,
        designer: Any = None,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self.estimator = estimator
        self.settings = settings
        self.h_limit = float(h_limit)
        self._redesign = (
            settings.redesign and inner.supports_redesign and mode is not DesignMode.SCRIPTED
        )
        #: where re-designs run: an object with ``submit(fn, *args) -> Future`` (None: at once)
        self._executor: Any = (
            ThreadPoolExecutor(
                1,
                thread_name_prefix="tankd-design",
                initializer=sched.pool_thread,
                initargs=(True,),
            )
            if mode is DesignMode.THREAD
            else designer
            if mode is DesignMode.REMOTE
            else None
        )
        self._sink: EventSink | None = None
        self._out = np.zeros(jit.N_OUT)
        self._hf = self._out[
            jit.OUT_HF : jit.OUT_HF + 3
        ]  # a view: the levels the inner controller gets
        self._cfg = np.zeros(jit.N_CFG)
        #: ``_out`` as floats after the last update's estimator cycle
        self._outputs: list[float] = self._out.tolist()
        # the rehearsal's outputs (warm), apart from the cycle's own
        self._warm_out = np.zeros(jit.N_OUT)
        self._warm_hf = self._warm_out[jit.OUT_HF : jit.OUT_HF + 3]
        self._interval = round(settings.redesign_interval_s / estimator.period)
        self._pending: tuple[PlantParams, Equilibrium, Any] | None = None
        self.reset()

    # -- the controller interface --------------------------------------------------------

    def prepare(self, ref: Equilibrium) -> None:
        self.inner.prepare(ref)

    def is_prepared(self, ref: Equilibrium) -> bool:
        return self.inner.is_prepared(ref)

    def design_key(self, ref: Equilibrium) -> str | None:
        return self.inner.design_key(ref)

    def export_design(self, ref: Equilibrium) -> object | None:
        return self.inner.export_design(ref)

    def import_design(self, ref: Equilibrium, design: object) -> None:
        self.inner.import_design(ref, design)

    def forget(self, ref: Equilibrium) -> None:
        """The inner controller forgets ``ref`` (a set point no longer served)."""
        self.inner.forget(ref)

    def bind_events(self, sink: EventSink | None) -> None:
        self._sink = sink

    def reset(self) -> None:
        """A new run: no estimate, no adapted design, the set point's own design point."""
        self.inner.reset()
        self.estimator.reset()
        if self._pending is not None:
            self._drop_pending()
        self._ref: Equilibrium | None = None
        self._point: Equilibrium | None = None
        self._adapted: Equilibrium | None = None
        self._wait = 0  # cycles before the next re-design may be asked for

    def estimate(self) -> Estimate | None:
        if self._point is None or not self.estimator.ready:
            return None
        o = self._outputs
        return _new_tuple(Estimate, (o[_EST_H], o[_EST_D], o[_TARGET_H], o[_US]))

    def applied(self, u: float | None) -> None:
        self.estimator.predict(0.0 if u is None else u)
        self.inner.applied(u)

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        if ref is not self._ref:
            self._new_setpoint(ref)
        if self._pending is not None:
            self._swap_if_ready()
        moved = self.estimator.cycle(self._cfg, h, self._out)
        # the outputs as floats, once: the command's shift here, the estimate and a re-design's
        # target after
        self._outputs = o = self._out.tolist()
        point = self._point
        assert point is not None  # set with the set point, before the first update
        cmd = self.inner.update(self._hf, point)
        self._wait -= 1
        if moved and self._redesign and self._pending is None and self._wait <= 0:
            self._request(ref)
        return _new_tuple(Command, (cmd[0] - point.u + o[_US], cmd[1]))

    def warm(self, h: NDArray[np.float64], ref: Equilibrium) -> None:
        """The estimator's kernels on a copy of its state into scratch outputs, then the inner
        controller's rehearsal on the levels they give; nothing is requested or swapped in.
        """
        point = self._point
        if ref is not self._ref or point is None or not self.estimator.ready:
            return
        self.estimator.warm(self._cfg, h, self._warm_out)
        self.inner.warm(self._warm_hf, point)

    # -- re-design --------------------------------------------------------------------------

    def _new_setpoint(self, ref: Equilibrium) -> None:
        """A new set point: its own (prepared) design serves until a re-design is swapped in."""
        self._ref = ref
        self._drop_adapted()
        if self._pending is not None:
            self._drop_pending()  # a design for the previous set point is of no use now
        self._use_point(ref)

    def _drop_pending(self) -> None:
        """Give up the design under way; whatever it prepares is forgotten once it is done."""
        assert self._pending is not None
        _, target, job = self._pending
        self._pending = None
        if isinstance(job, Future):
            job.add_done_callback(lambda _f: self.inner.forget(target))
        else:
            self.inner.forget(target)

    def _use_point(self, point: Equilibrium) -> None:
        """The inner controller serves ``point`` from now on."""
        assert self._ref is not None
        s = self.settings
        self._point = point
        self._cfg = cycle_config(
            self._ref, self.estimator.params, self.h_limit, point, s.redesign_du, s.redesign_dh
        )

    def _drop_adapted(self) -> None:
        if self._adapted is not None:
            self.inner.forget(self._adapted)
            self._adapted = None

    def _request(self, ref: Equilibrium) -> None:
        o = self._outputs
        s = jit.OUT_S
        target = Equilibrium(h=(o[s], o[s + 1], o[s + 2]), u=o[_US], q=o[jit.OUT_QS], tank=ref.tank)
        params = self.estimator.model_params()
        self._emit(
            "redesign",
            f"target moved to {target.describe()}: re-design requested",
            phase="requested",
            h_target=list(target.h),
            u_target=target.u,
        )
        if self._executor is not None:
            job: Any = self._executor.submit(self.inner.prepare_adapted, params, target)
        else:
            self.inner.prepare_adapted(params, target)
            job = None
        self._pending = (params, target, job)

    def _swap_if_ready(self) -> None:
        assert self._pending is not None
        params, target, job = self._pending
        if isinstance(job, Future):
            if not job.done():
                return
            error = job.exception()
            if error is not None:
                self._pending = None
                self._emit(
                    "fault",
                    f"re-design failed, the design in force stays: {type(error).__name__}: {error}",
                    problem="redesign",
                )
                return
        self._pending = None
        self._install(params, target)

    def _install(self, params: PlantParams, target: Equilibrium) -> None:
        self._drop_adapted()
        self._wait = self._interval
        self._adapted = target
        self._use_point(target)
        self._emit(
            "redesign",
            f"design at {target.describe()} swapped in",
            phase="applied",
            h_target=list(target.h),
            u_target=target.u,
            q_target=target.q,
            tank=target.tank,
            params=params.to_dict(),
            design_key=self.inner.design_key(target),
        )

    def install(self, params: PlantParams, target: Equilibrium) -> None:
        """Compute and swap in the design at ``target`` on ``params`` now (replay of a logged
        re-design).
        """
        self.inner.prepare_adapted(params, target)
        self._install(params, target)

    def _emit(self, kind: str, message: str, **fields: Any) -> None:
        if self._sink is not None:
            self._sink(kind, message, **fields)


def with_estimator(
    inner: Controller,
    settings: EstimatorSettings,
    params: PlantParams,
    period: float,
    h_limit: float,
    mode: DesignMode = DesignMode.NOW,
    designer: Any = None,
) -> Controller:
    """``inner`` made offset-free by the estimator of ``settings`` (``inner`` itself for ``kind =
    "none"``).

    An open-loop controller (``fixed``) has no target to hold and is returned as it is.
    """
    if isinstance(inner, FixedVoltage):
        return inner
    estimator = make_estimator(settings, params, period)
    if estimator is None:
        return inner
    return OffsetFreeController(inner, estimator, settings, h_limit, mode, designer)
