"""The board emulator: the FMU plant served as an MT-BOARD (``docs/protocol.md``) on a pty or TCP.

``tankd emulate [--link PATH | --tcp PORT] [--lockstep] [--faults SPEC] [--config FILE]``

The plant is an FMU behind :class:`drivers.fmu.FmuDriver` (the project's, or any FMI 2.0
FMU mapped as for ``tankd run``: ``[emulator] fmu`` and ``[driver.fmu.variables]``); the protocol is
:mod:`drivers.mtboard`, the same codec the serial driver uses. The emulator implements the
whole board: IDENT, SET, READ, SET_READ, STOP, WATCHDOG, INFO (protocol 1.1: lock-step
with its period under ``--lockstep``, else a plant on the wall clock; a board configured
as protocol 1.0 answers it with ERROR 2), ERROR replies (bad checksum,
unknown code), the DATA sequence counter, the status bits (pump enabled, watchdog
tripped, overflow switch at any level >= ``overflow_level``, sensor fault), the
calibration counts of the reference board, and the watchdog on the wall clock.

Time. By default the plant runs in real time: it advances by one period ``Ts`` at the
absolute times ``t0 + k*Ts`` with the pump as last set. With ``--lockstep`` it advances by
exactly one period per SET_READ (and not otherwise), so a daemon in fast mode runs a whole
scenario over a real pty in seconds and sees the same plant as over the FMU driver. The
*board time* (``t`` in fault windows) is the plant time.

One thread serves everything from a ``select`` loop (requests, plant steps, watchdog,
delayed replies, fault windows), so the board state needs no locks and every request is
answered as soon as it is read (well within the 2 ms of the spec).

Fault injection (``--faults``, comma-separated; each item switchable and seeded)::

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
Example: ``--faults "seed=3,garbage=0.1@2+3,dead=2@6+1,unplug@9+1.5"``.

``--trace FILE`` writes one JSON line per request, per sample (with the plant's true
levels) and per board event (for tests and debugging); ``--levels H1,H2,H3`` sets the
start levels. The ``[emulator]`` table of ``--config`` holds :class:`EmulatorSettings`
(``deploy/emulator.toml`` lists every key), and ``[plant]`` the plant parameters. As in
``tankd run``, ``[driver.fmu.plant]`` overrides ``[plant]`` for the emulated plant and
``[[driver.fmu.changes]]`` changes it during the run (board time), so that one file can
give the daemon its model and the emulator a plant that differs from it. The FMU's
mapping comes from the same tables as well (:data:`PLANT_KEYS`: ``variables``,
``parameters``, ``interface``, ``me_solver``, ``me_rtol``), and so do the rig's sensors and
pump drive (``[driver.fmu.sensor]``: the board converts the levels they show, offset,
quantised and delayed, into its counts; ``[driver.fmu.pump]``: the pump's lag behind the
duty set); the other keys of ``[driver.fmu]`` (measurement noise, sensor faults, start
levels, FMU file, sub-steps) are the FMU driver's own and not used here (``[emulator]``
and ``--faults`` have theirs). Each change is a ``plant_change`` line in the trace.

The module is over 500 lines because it is a whole board (its settings, faults, protocol
state machine, ports, serve loop and the child-process helper for tests); the fault plan and
the ports are the seams to split along.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import select
import signal
import socket
import sys
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from daemon.config import ConfigError, Section, load_section, read_toml, setting
from daemon.model import PlantParams
from drivers import mtboard as mb
from drivers.base import Status
from drivers.fmu_settings import FmuSettings

__all__ = [
    "EmulatorSettings",
    "Fault",
    "FaultPlan",
    "Board",
    "PtyPort",
    "TcpPort",
    "add_arguments",
    "main",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmulatorSettings(Section):
    """The ``[emulator]`` table (one declaration per key below)."""

    SECTION = "emulator"

    period: float = setting(
        0.01,
        lo=1e-4,
        hi=1.0,
        unit="s",
        allowed="a period in seconds in [0.0001, 1]",
        doc="plant step Ts (s): real time, or one step per SET_READ with --lockstep",
    )
    initial_levels: tuple[float, float, float] = setting(
        (0.03, 0.05, 0.05),
        lo=0.0,
        hi=1.0,
        unit="m",
        allowed="three levels in metres, 0..1",
        doc="start levels (m), scenario S1's; --levels H1,H2,H3 replaces them",
    )
    gains: tuple[float, float, float] = setting(
        mb.Calibration.gains,
        unit="m",
        doc="level calibration of the reference board: H = gain * (count - bias)",
    )
    biases: tuple[float, float, float] = setting(
        mb.Calibration.biases, doc="the calibration's bias of each channel (counts)"
    )
    overflow_level: float = setting(
        0.345,
        lo=0,
        lo_open=True,
        unit="m",
        allowed="a level in metres > 0",
        doc="the overflow switch (status bit 2) closes at any level at or above this (m)",
    )
    protocol_major: int = setting(
        mb.PROTOCOL_MAJOR,
        lo=0,
        hi=0x7F,
        allowed="0..127",
        doc="the protocol version the board announces in IDENT",
    )
    protocol_minor: int = setting(
        mb.PROTOCOL_MINOR,
        lo=0,
        hi=0x7F,
        allowed="0..127",
        doc="1 answers INFO (lock-step and period); 0 makes a 1.0 board (ERROR 2 to INFO)",
    )
    substeps: int = setting(
        FmuSettings.substeps,
        lo=1,
        hi=10000,
        allowed="a whole number in 1..10000",
        doc="RK4 sub-steps per period inside the FMU; default that of [driver.fmu], so that "
        "the emulated plant is the FMU driver's plant step for step",
    )
    fmu: str = setting(
        "",
        doc='the FMU file; "" = the project\'s, built if needed; any FMI 2.0 FMU with its '
        "variables mapped in [driver.fmu.variables], as in tankd.toml",
    )
    faults: str = setting(
        "",
        doc='fault injection, e.g. "seed=3,garbage=0.1@5+2,unplug@20+1.5" (see tankd emulate '
        "--help); --faults replaces it",
    )

    def validate(self) -> None:
        """A calibration the codec accepts."""
        try:
            mb.Calibration(self.gains, self.biases)
        except ValueError as exc:
            raise ConfigError(f"emulator.gains/biases: {exc}") from None


# --------------------------------------------------------------------------------------
# Faults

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


# --------------------------------------------------------------------------------------
# The board


class Board:
    """The MT-BOARD's logic over a plant: requests in, replies out (no I/O of its own).

    ``plant`` is a :class:`drivers.fmu.FmuDriver` (opened); the board advances it with
    ``write(u)`` / ``stop()`` and samples its true levels.
    """

    def __init__(
        self,
        plant: Any,
        settings: EmulatorSettings,
        faults: FaultPlan,
        lockstep: bool,
        trace: IO[str] | None = None,
    ) -> None:
        self.plant = plant
        self.s = settings
        self.faults = faults
        self.lockstep = lockstep
        self.cal = mb.Calibration(settings.gains, settings.biases)
        self.decoder = mb.RequestDecoder()
        self.trace = trace
        self.duty = 0
        self.enable = False
        self.tripped = False
        self.watchdog_ms = 0
        self.seq = 0
        self.steps = 0
        self.wall0 = time.monotonic()
        self.last_set = self.wall0
        self.next_step = self.wall0 + settings.period
        self._dead_before: set[int] = set()
        plant.event_sink = self._event  # the plant's parameter changes, on the board's clock

    @property
    def t(self) -> float:
        """Board time: the plant time (s)."""
        return self.steps * self.s.period

    def _trace(self, kind: str, **fields: Any) -> None:
        if self.trace is not None:
            self.trace.write(
                json.dumps(
                    {
                        "wall": round(time.monotonic() - self.wall0, 6),
                        "t": round(self.t, 6),
                        "kind": kind,
                        **fields,
                    }
                )
                + "\n"
            )

    def flush_trace(self) -> None:
        """Write the buffered trace out (the serve loop does it before replying and before
        waiting)."""
        if self.trace is not None:
            self.trace.flush()

    def _event(self, kind: str, message: str, **fields: Any) -> None:
        log.info("%s", message)
        self._trace(kind, message=message, **fields)

    # ---------------------------------------------------------------- plant and watchdog

    def _step(self) -> None:
        if self.enable:
            self.plant.write(self.duty / mb.DUTY_MAX)
        else:
            self.plant.stop()
        self.steps += 1

    def tick(self, wall: float) -> None:
        """Advance a real-time plant to ``wall`` and run the watchdog."""
        if self.watchdog_ms and self.enable and (wall - self.last_set) * 1000.0 > self.watchdog_ms:
            late = (wall - self.last_set) * 1000.0
            self.enable, self.duty, self.tripped = False, 0, True
            self._event(
                "watchdog",
                f"watchdog tripped: {late:.0f} ms without SET or SET_READ "
                f"(timeout {self.watchdog_ms} ms): pump stopped",
                after_ms=round(late, 1),
                timeout_ms=self.watchdog_ms,
            )
        if not self.lockstep:
            while self.next_step <= wall:
                self._step()
                self.next_step += self.s.period

    def next_deadline(self) -> float:
        """The next time :meth:`tick` has work (a plant step or the watchdog)."""
        out = math.inf if self.lockstep else self.next_step
        if self.watchdog_ms and self.enable:
            out = min(out, self.last_set + self.watchdog_ms / 1000.0 + 1e-4)
        return out

    # ---------------------------------------------------------------- status and samples

    def _dead(self, wall: float) -> set[int]:
        dead = {f.channel for f in self.faults.of("dead") if f.active(self.t, wall)}
        if dead != self._dead_before:
            self._event(
                "sensor", f"dead level sensor(s): {sorted(dead) or 'none'}", dead=sorted(dead)
            )
            self._dead_before = dead
        return dead

    def status(self, wall: float, h: Any | None = None, dead: set[int] | None = None) -> int:
        """The status byte now (``h`` the true levels and ``dead`` the dead channels, if known)."""
        h = self.plant.levels if h is None else h
        dead = self._dead(wall) if dead is None else dead
        st = Status.NONE
        if self.enable:
            st |= Status.PUMP_ENABLED
        if self.tripped:
            st |= Status.WATCHDOG_TRIPPED
        if float(max(h)) >= self.s.overflow_level:
            st |= Status.OVERFLOW
        if dead:
            st |= Status.SENSOR_FAULT
        return int(st)

    def _data(self, wall: float) -> mb.DataReply:
        h = self.plant.levels
        dead = self._dead(wall)
        counts = list(self.cal.to_counts(self.plant.measured))
        for ch in dead:
            counts[ch - 1] = 0
        reply = mb.DataReply(
            self.seq, (counts[0], counts[1], counts[2]), self.duty, self.status(wall, h, dead)
        )
        self._trace("sample", seq=self.seq, h=[float(x) for x in h], counts=counts)
        self.seq = (self.seq + 1) % mb.SEQ_MODULO
        return reply

    # ---------------------------------------------------------------- requests

    def handle(self, data: bytes, wall: float) -> list[tuple[float, bytes]]:
        """Bytes from the host -> ``(due time, bytes)`` to send (after the reply faults)."""
        if self.faults.any_fires("deaf", self.t, wall):
            self._trace(
                "unheard", raw=data.hex()
            )  # recorded, so that a test can see what the board ignored
            return []
        out: list[tuple[float, bytes]] = []
        for item in self.decoder.feed(data):
            reply = self.reply_to(item, wall)
            out.extend(self._inject(reply.encode(), wall))
        return out

    def reply_to(self, item: mb.Request | mb.Rejected, wall: float) -> mb.Reply:
        """Carry out one request and return the reply (the protocol table, line by line)."""
        if isinstance(item, mb.Rejected):
            self._trace("rejected", reason=item.reason.name, raw=item.raw.hex())
            return mb.ErrorReply(item.reason)
        name = mb.RequestCode(item.code).name
        if isinstance(item, (mb.SetRequest, mb.SetReadRequest)):
            self._trace("request", name=name, duty=item.duty, enable=item.enable)
            self.duty, self.enable = item.duty, item.enable
            self.tripped = False
            self.last_set = wall
            if isinstance(item, mb.SetRequest):
                return mb.AckReply(self.status(wall))
            if self.lockstep:
                self._step()
            return self._data(wall)
        if isinstance(item, mb.WatchdogRequest):
            self._trace("request", name=name, timeout_ms=item.timeout_ms)
            self.watchdog_ms = item.timeout_ms
            self.last_set = wall
            return mb.AckReply(self.status(wall))
        self._trace("request", name=name)
        if isinstance(item, mb.IdentRequest):
            return mb.IdentReply(mb.MAGIC, self.s.protocol_major, self.s.protocol_minor)
        if isinstance(item, mb.InfoRequest):
            if (self.s.protocol_major, self.s.protocol_minor) < (1, 1):
                return mb.ErrorReply(mb.ErrorCode.UNKNOWN_CODE)  # a 1.0 board does not know INFO
            if self.lockstep:
                return mb.InfoReply(mb.INFO_LOCKSTEP, round(self.s.period * 1e6))
            return mb.InfoReply(0, 0)  # the plant runs on the wall clock
        if isinstance(item, mb.ReadRequest):
            return self._data(wall)
        self.duty, self.enable = 0, False  # STOP
        return mb.AckReply(self.status(wall))

    def _inject(self, raw: bytes, wall: float) -> list[tuple[float, bytes]]:
        t, f = self.t, self.faults
        if f.any_fires("drop", t, wall):
            self._trace("fault", fault="drop")
            return []
        if f.any_fires("checksum", t, wall):
            raw = raw[:-1] + bytes([(raw[-1] + 1) & 0x7F])
            self._trace("fault", fault="checksum")
        g = f.any_fires("garbage", t, wall)
        if g is not None:
            junk = bytes(g.rng.randrange(256) for _ in range(g.rng.randint(1, 8)))
            raw = junk + raw
            self._trace("fault", fault="garbage", bytes=junk.hex())
        d = f.any_fires("delay", t, wall)
        due = wall
        if d is not None:
            due = wall + d.delay_ms / 1000.0
            self._trace("fault", fault="delay", ms=d.delay_ms)
        return [(due, raw)]

    def unplugged(self, wall: float) -> bool:
        """Whether an ``unplug`` window is open."""
        return any(f.active(self.t, wall) for f in self.faults.of("unplug"))


# --------------------------------------------------------------------------------------
# Ports


class PtyPort:
    """A pseudo-terminal whose slave is reachable through a symlink at ``link``."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None
        self._slave: int | None = None
        self.device = ""

    def plug(self) -> None:
        """Create the pty (raw mode, so no byte is translated) and the symlink to its slave."""
        if not self.link.parent.is_dir():
            raise ConfigError(
                f"--link {str(self.link)!r}: the folder {str(self.link.parent)!r} does not exist"
            )
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        self.device = os.ttyname(slave)
        if self.link.is_symlink():
            self.link.unlink()
        elif self.link.exists():
            raise ConfigError(
                f"--link {str(self.link)!r} exists and is not a symlink: choose another path"
            )
        self.link.symlink_to(self.device)

    def unplug(self) -> None:
        """Close the pty (the host's reads and writes fail) and remove the link."""
        if self.link.is_symlink() and os.readlink(self.link) == self.device:
            self.link.unlink()
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def fds(self) -> list[int]:
        return [] if self.master is None else [self.master]

    def readable(self, fd: int) -> bytes:
        try:
            return os.read(fd, 4096)
        except BlockingIOError:
            return b""

    def send(self, data: bytes) -> None:
        if self.master is not None:
            os.write(self.master, data)

    def describe(self) -> str:
        return f"link={self.link} device={self.device}"


class TcpPort:
    """A TCP port on 127.0.0.1 that serves one host at a time (the newest connection wins)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None

    def plug(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(4)
        s.setblocking(False)
        self.port = s.getsockname()[1]
        self.listener = s

    def unplug(self) -> None:
        for s in (self.client, self.listener):
            if s is not None:
                s.close()
        self.client = self.listener = None

    def fds(self) -> list[int]:
        return [s.fileno() for s in (self.listener, self.client) if s is not None]

    def readable(self, fd: int) -> bytes:
        if self.listener is not None and fd == self.listener.fileno():
            conn, addr = self.listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setblocking(False)
            if self.client is not None:
                log.info("a new host connected from %s: the previous one is dropped", addr)
                self.client.close()
            self.client = conn
            return b""
        assert self.client is not None
        try:
            data = self.client.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self.client.close()
            self.client = None
        return data

    def send(self, data: bytes) -> None:
        if self.client is not None:
            try:
                self.client.sendall(data)
            except OSError:
                self.client.close()
                self.client = None

    def describe(self) -> str:
        return f"tcp=127.0.0.1:{self.port}"


class _Shutdown(Exception):
    pass


def serve(board: Board, port: PtyPort | TcpPort) -> None:
    """Run the board on ``port`` until SIGTERM/SIGINT."""
    pending: list[tuple[float, bytes]] = []
    plugged = True
    while True:
        wall = time.monotonic()
        board.tick(wall)
        if board.unplugged(wall) == plugged:
            plugged = not plugged
            if plugged:
                port.plug()
                board._event("plug", f"port back: {port.describe()}")
            else:
                port.unplug()
                pending.clear()
                board._event("unplug", "port unplugged")
        while pending and pending[0][0] <= wall:
            port.send(pending.pop(0)[1])
        deadline = min(board.next_deadline(), pending[0][0] if pending else math.inf, wall + 0.05)
        fds = port.fds() if plugged else []
        board.flush_trace()
        ready, _, _ = select.select(fds, [], [], max(0.0, deadline - time.monotonic()))
        for fd in ready:
            data = port.readable(fd)
            if data:
                now = time.monotonic()
                board.tick(now)
                replies = board.handle(data, now)
                board.flush_trace()  # a host that has its reply finds the request in the trace
                for due, raw in replies:
                    if due <= now and not pending:
                        port.send(raw)
                    else:
                        pending.append((due, raw))
                pending.sort(key=lambda x: x[0])


# --------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``tankd emulate``."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--link", type=Path, help="symlink to create to the pty's device (removed at exit)"
    )
    where.add_argument(
        "--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0: any free port)"
    )
    parser.add_argument(
        "--lockstep", action="store_true", help="advance the plant one period per SET_READ"
    )
    parser.add_argument(
        "--faults", help="fault injection spec, e.g. 'seed=1,garbage=0.05,unplug@5+1'"
    )
    parser.add_argument(
        "--levels", help="start levels H1,H2,H3 in m (default emulator.initial_levels)"
    )
    parser.add_argument("--config", type=Path, help="TOML file with [emulator] and [plant]")
    parser.add_argument(
        "--trace", type=Path, help="write every request and board event as JSON lines here"
    )


#: the keys of ``[driver.fmu]`` that describe the simulated plant, which the emulator takes too
PLANT_KEYS = (
    "plant",
    "changes",
    "variables",
    "parameters",
    "interface",
    "me_solver",
    "me_rtol",
    "sensor",
    "pump",
)


def _settings(args: argparse.Namespace) -> tuple[EmulatorSettings, PlantParams, dict[str, Any]]:
    data = read_toml(args.config) if args.config else {}
    table: dict[str, Any] = dict(data.get("emulator", {}))
    if args.levels:
        try:
            table["initial_levels"] = [float(x) for x in args.levels.split(",")]
        except ValueError:
            raise ConfigError(
                f"--levels {args.levels!r}: expected three levels in metres, e.g. 0.03,0.05,0.05"
            ) from None
    if args.faults is not None:
        table["faults"] = args.faults
    settings = load_section(EmulatorSettings, table, "emulator")
    try:
        params = PlantParams.from_mapping(data.get("plant", {}))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[plant] {exc}") from None
    driver_t = data.get("driver", {})
    fmu_t = driver_t.get("fmu", {}) if isinstance(driver_t, dict) else {}
    if not isinstance(fmu_t, dict):
        raise ConfigError(f"[driver.fmu] must be a table, got {fmu_t!r}")
    return settings, params, {k: fmu_t[k] for k in PLANT_KEYS if k in fmu_t}


def make_plant(
    settings: EmulatorSettings, params: PlantParams, plant_table: dict[str, Any] | None = None
) -> Any:
    """The FMU plant (through the FMU driver), opened at the start levels.

    ``plant_table`` holds the :data:`PLANT_KEYS` of ``[driver.fmu]`` (the plant's own parameters
    and changes).
    """
    from drivers.fmu import make as make_fmu

    table: dict[str, Any] = {
        **(plant_table or {}),
        "h0": list(settings.initial_levels),
        "substeps": settings.substeps,
    }
    if settings.fmu:
        table["fmu"] = settings.fmu
    plant = make_fmu(table, params)
    plant.period = settings.period
    plant.open()
    return plant


def main(args: argparse.Namespace) -> int:
    """``tankd emulate``: serve until SIGTERM or SIGINT."""
    logging.basicConfig(level=logging.INFO, format="tankd emulate: %(message)s", stream=sys.stderr)
    settings, params, plant_table = _settings(args)
    faults = FaultPlan.parse(settings.faults)
    plant = make_plant(settings, params, plant_table)
    trace = open(args.trace, "a", encoding="utf-8") if args.trace else None  # noqa: SIM115 - closed in the finally below, with the port and the plant
    port: PtyPort | TcpPort = PtyPort(args.link) if args.link is not None else TcpPort(args.tcp)

    def shutdown(signum: int, frame: Any) -> None:
        raise _Shutdown(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, shutdown)
    signal.signal(signal.SIGINT, shutdown)
    board = Board(plant, settings, faults, args.lockstep, trace)
    try:
        port.plug()
        mode = "lockstep" if args.lockstep else "real time"
        board._event(
            "ready",
            f"serving MT-BOARD {settings.protocol_major}.{settings.protocol_minor} ({mode}) on "
            f"{port.describe()}",
            port=port.describe(),
        )
        print(f"ready {port.describe()}", flush=True)
        serve(board, port)
    except _Shutdown as exc:
        log.info("stopping on %s after %d plant steps (t = %.2f s)", exc, board.steps, board.t)
    finally:
        port.unplug()
        plant.close()
        if trace is not None:
            trace.close()
    return 0
