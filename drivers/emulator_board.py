"""The emulated MT-BOARD's logic over a plant: requests in, replies out, no I/O of its own.

:class:`Board` implements the whole board of ``docs/protocol.md``: IDENT, SET, READ,
SET_READ, STOP, WATCHDOG, INFO (protocol 1.1: lock-step with its period when the board
runs lock-step, else a plant on the wall clock; a board configured as protocol 1.0
answers it with ERROR 2), ERROR replies (bad checksum, unknown code), the DATA sequence
counter, the status bits (pump enabled, watchdog tripped, overflow switch at any level >=
``overflow_level``, sensor fault), the calibration counts of the reference board, and the
watchdog on the wall clock. The faults of the plan (:mod:`drivers.emulator_faults`) are
applied here, to the replies and the samples.

The plant is an opened :class:`drivers.fmu.FmuDriver`; the board advances it by one period
``Ts`` with the pump as last set: in real time at ``t0 + k*Ts`` (:meth:`Board.tick`), or
lock-step, once per SET_READ and not otherwise. The *board time* (``t`` in fault windows
and the trace) is the plant time. The port and the loop that feeds the board live in
:mod:`drivers.emulator`, so that a test can drive the board without a port.
"""

from __future__ import annotations

import json
import logging
import math
import time
from typing import IO, Any

from drivers import mtboard as mb
from drivers.base import Status
from drivers.emulator_faults import FaultPlan
from drivers.emulator_settings import EmulatorSettings
from drivers.mtboard_calibration import Calibration
from drivers.mtboard_stream import Rejected, RequestDecoder

__all__ = ["Board"]

log = logging.getLogger(__name__)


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
        self.cal = Calibration(settings.gains, settings.biases)
        self.decoder = RequestDecoder()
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
        plant.event_sink = self.event  # the plant's parameter changes, on the board's clock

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

    def event(self, kind: str, message: str, **fields: Any) -> None:
        """A board event: logged, and a ``kind`` line of the trace on the board's clock."""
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
            self.event(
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
            self.event(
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

    def reply_to(self, item: mb.Request | Rejected, wall: float) -> mb.Reply:
        """Carry out one request and return the reply (the protocol table, line by line)."""
        if isinstance(item, Rejected):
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
