"""The board emulator's fault plan: the ``--faults`` spec parsed into windows and seeded coins.

The board (:mod:`drivers.emulator_board`) asks the plan, at each reply and sample, which
faults fire now. The spec is comma-separated; each item is switchable and seeded::

    seed=N            seed of every random fault (default 0; each kind has its own stream)
    garbage=P         before a reply, with probability P, 1-8 random bytes
    checksum=P        corrupt a reply's checksum with probability P
    drop=P            lose a reply with probability P (the request is still carried out)
    delay=P:MS        send a reply MS ms late with probability P
    dead=CH           level sensor CH (1-3) reads count 0 (status bit 3)
    deaf              the board hears nothing (requests are lost, traced as ``unheard``; its
                      watchdog trips)
    unplug            the port disappears (pty closed, link removed; TCP closed) and returns

Every item takes an optional window ``@T+D``: active from board time T for D seconds
(no ``+D``: until the end; no ``@``: from the start). For ``unplug`` and ``deaf``, D is
wall-clock time, since a lock-step board's clock stands still while nothing reaches it.
Example: ``--faults "seed=3,garbage=0.1@2+3,dead=2@6+1,unplug@9+1.5"``. Each item draws
from its own random stream, keyed by the seed, its kind and its rank among that kind, so
that adding an item of another kind changes no other item's draws.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from daemon.config import ConfigError

__all__ = ["Fault", "FaultPlan"]

_KINDS = ("garbage", "checksum", "drop", "delay", "dead", "deaf", "unplug")


@dataclass
class Fault:
    """One fault item: its kind, arguments, window (board time) and its own random stream."""

    kind: str
    probability: float = 1.0
    delay_ms: float = 0.0
    channel: int = 0
    start: float = 0.0
    duration: float = math.inf
    rng: random.Random = field(default_factory=random.Random, repr=False)
    wall_start: float | None = None  # unplug / deaf: when the window opened on the wall clock

    def active(self, t: float, wall: float) -> bool:
        """Whether the window is open at board time ``t`` (a wall-clock length for unplug and
        deaf)."""
        if t + 1e-9 < self.start:
            return False
        if self.kind in ("unplug", "deaf"):
            if self.wall_start is None:
                self.wall_start = wall
            return wall - self.wall_start < self.duration
        return t + 1e-9 < self.start + self.duration

    def fires(self, t: float, wall: float) -> bool:
        """Active and the seeded coin says yes."""
        return self.active(t, wall) and (
            self.probability >= 1.0 or self.rng.random() < self.probability
        )


def _fault_item(item: str, name: str, arg: str, window: str) -> Fault:
    """One ``--faults`` item but ``seed``: its kind, argument and window checked."""

    def bad(why: str) -> ConfigError:
        return ConfigError(f"--faults item {item!r}: {why}")

    if name not in _KINDS:
        raise bad(f"unknown fault {name!r}; choose one of seed, {', '.join(_KINDS)}")
    f = Fault(name)
    try:
        if window:
            start, _, dur = window.partition("+")
            f.start = float(start)
            f.duration = float(dur) if dur else math.inf
            if f.start < 0 or f.duration <= 0:
                raise ValueError
        if name in ("garbage", "checksum", "drop"):
            f.probability = float(arg)
        elif name == "delay":
            p, _, ms = arg.partition(":")
            f.probability, f.delay_ms = float(p), float(ms)
            if not f.delay_ms > 0:
                raise ValueError
        elif name == "dead":
            f.channel = int(arg)
            if f.channel not in (1, 2, 3):
                raise ValueError
        elif arg:
            raise ValueError
    except ValueError:
        raise bad(
            "expected garbage=P, checksum=P, drop=P, delay=P:MS, dead=CH (1-3), deaf or unplug, "
            "each with an optional window @T+D (seconds)"
        ) from None
    if not 0.0 < f.probability <= 1.0:
        raise bad(f"probability {f.probability} is not in (0, 1]")
    return f


class FaultPlan:
    """The parsed ``--faults`` spec."""

    def __init__(self, faults: list[Fault]) -> None:
        self.faults = faults

    @classmethod
    def parse(cls, spec: str) -> FaultPlan:
        """Parse a spec (see the module docstring); raises :class:`ConfigError` naming the bad
        item."""
        seed = 0
        faults: list[Fault] = []
        for item in (s.strip() for s in spec.split(",") if s.strip()):
            body, _, window = item.partition("@")
            name, _, arg = body.partition("=")
            name = name.strip()
            if name != "seed":
                faults.append(_fault_item(item, name, arg, window))
                continue
            try:
                seed = int(arg)
            except ValueError:
                raise ConfigError(
                    f"--faults item {item!r}: seed needs a whole number, e.g. seed=3"
                ) from None
        # one stream per item, keyed by kind: adding another kind changes no stream
        for kind in _KINDS:
            for j, f in enumerate(x for x in faults if x.kind == kind):
                f.rng = random.Random(f"{seed}:{kind}:{j}")
        return cls(faults)

    def of(self, kind: str) -> list[Fault]:
        """The items of one kind."""
        return [f for f in self.faults if f.kind == kind]

    def any_fires(self, kind: str, t: float, wall: float) -> Fault | None:
        """The first item of ``kind`` that fires now (each item draws from its own stream)."""
        return next((f for f in self.faults if f.kind == kind and f.fires(t, wall)), None)
