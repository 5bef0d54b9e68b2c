"""The controller interface shared by every control law (ADP-1/2/3, NMPC, fixed voltage).

A public import path, kept stable for plug-ins (docs/plugins.md): :class:`Controller`,
:class:`Command` and :class:`Estimate`, with the types their signatures use
(:class:`~daemon.model.Equilibrium`, :class:`~daemon.model.PlantParams`) and the error a
factory raises for a bad value of its table (:class:`~daemon.config.ConfigError`).
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from daemon.config import ConfigError
from daemon.model import Equilibrium, PlantParams

__all__ = [
    "Command",
    "Controller",
    "Estimate",
    "EventSink",
    "design_hash",
    "ConfigError",
    "Equilibrium",
    "PlantParams",
]


class Command(NamedTuple):
    """A controller's output for one cycle (immutable).

    A named tuple rather than a frozen dataclass: it is built every cycle, and a named tuple
    is the cheaper immutable record to build.

    Attributes:
        u: the commanded pump voltage (V) *before* the loop's clamp to the control range.
        diagnostics: what replay and the log need to explain the choice (chosen candidate,
            cost, matrix index, solver status, ...): JSON-able scalars only.
    """

    u: float
    diagnostics: Mapping[str, Any] = MappingProxyType({})


class Controller(ABC):
    """One control law. Pure computation: no I/O, no clocks, deterministic for its inputs.

    ``prepare(ref)`` does the slow per-set-point work (loading or computing a design,
    building a solver); it may take long and is safe to call from a worker thread while
    ``update`` keeps serving the current set point. ``update(h, ref)`` must then be fast
    for that ``ref``.
    """

    #: short name used in configuration, logs and tables (``ADP-2``, ``NMPC-sqp``, ...)
    name: str = "controller"
    #: whether :meth:`prepare_adapted` can serve a design on other model parameters
    supports_redesign: bool = False

    def prepare(self, ref: Equilibrium) -> None:  # noqa: B027 - optional hook
        """Make ``update(h, ref)`` fast for set point ``ref`` (default: nothing to do)."""

    def is_prepared(self, ref: Equilibrium) -> bool:
        """Whether ``update(h, ref)`` can run now without slow work."""
        return True

    @abstractmethod
    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        """Compute the command for measured levels ``h`` (m, shape (3,)) and set point ``ref``."""

    def warm(self, h: NDArray[np.float64], ref: Equilibrium) -> None:  # noqa: B027 - optional hook
        """Rehearse ``update(h, ref)`` without its effects (default: nothing to rehearse).

        The real-time loop calls it just before a deadline with the last cycle's levels and
        set point: the host lets the code of the compute go cold while the loop thread
        sleeps, and only running that code again warms it. It must leave every state of
        the controller as it was (the next ``update`` gives the same bits with or without
        it), never raise, and return quickly; a controller whose step is not cheap to
        repeat keeps this no-op.
        """

    def design_key(self, ref: Equilibrium) -> str | None:
        """The hash identifying the offline design that serves ``ref`` (None: no design).

        Logged with every set point, so that replay can tell whether a rebuilt controller
        runs the same design as the logged run.
        """
        return None

    def export_design(self, ref: Equilibrium) -> object | None:
        """What :meth:`prepare` made for ``ref`` as picklable data (arrays), or None when this
        controller has nothing to hand over (default).

        The service prepares designs in its own process and sends this to the real-time loop
        process, which serves ``ref`` with :meth:`import_design` at a cycle boundary instead
        of computing it there.
        """
        return None

    def import_design(self, ref: Equilibrium, design: object) -> None:
        """Serve ``ref`` with ``design`` from :meth:`export_design` of a controller of the same
        kind and settings (fast: no computation)."""
        raise NotImplementedError(f"{self.name} cannot take a design computed elsewhere")

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget internal state (warm starts, previous command) before a new run."""

    def prepare_adapted(self, params: PlantParams, ref: Equilibrium) -> None:
        """Make ``update(h, ref)`` fast for ``ref``, an equilibrium of the model ``params`` (slow; a
        worker).

        An offset-free controller re-designs around its moving target on the estimated
        model this way. Only controllers with :attr:`supports_redesign` implement it.
        """
        raise NotImplementedError(f"{self.name} cannot be re-designed on another model")

    def forget(self, ref: Equilibrium) -> None:  # noqa: B027 - optional hook
        """Drop what ``prepare``/``prepare_adapted``/``import_design`` kept for ``ref`` (a
        replaced re-design, a set point replaced by a manual one); ``prepare(ref)`` makes it
        servable again."""

    def applied(self, u: float | None) -> None:  # noqa: B027 - optional hook
        """The loop applied ``u`` (V) this cycle, or stopped the pump (None): for estimators.

        Called once per cycle after the write, whether or not ``update`` ran (a held
        command, a stopped pump), so that a model-based estimator predicts with what the
        plant really received.
        """

    def estimate(self) -> Estimate | None:
        """The state estimate and steady-state target of the last ``update`` (None: no
        estimator).
        """
        return None

    def bind_events(self, sink: EventSink | None) -> None:  # noqa: B027 - optional hook
        """Where to report events of the controller's own (e.g. a re-design swapped in); None:
        nowhere.
        """


class Estimate(NamedTuple):
    """What an offset-free controller estimated in one cycle (logged in ``/tank/step``).

    Attributes:
        h: the estimated levels (m).
        d: the estimated disturbances (their meaning depends on the estimator kind).
        h_target: the steady-state target levels of the estimated model (m).
        u_target: the input (V) that holds the target in the estimated model.
    """

    h: list[float]
    d: list[float]
    h_target: list[float]
    u_target: float


#: ``sink(kind, message, **fields)``: the loop's event callable
EventSink = Callable[..., Any]


def design_hash(controller: Controller, refs: Iterable[Equilibrium]) -> str | None:
    """One hash of the designs that serve ``refs`` (the run's scheduled set points), or None.

    The log's metadata carries it; each set point event also carries its own design key.
    """
    keys = sorted({k for k in (controller.design_key(ref) for ref in refs) if k is not None})
    if not keys:
        return None
    return keys[0] if len(keys) == 1 else hashlib.sha256("\n".join(keys).encode()).hexdigest()
