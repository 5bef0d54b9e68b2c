"""MCAP recorder: one record per control step, written on its own thread from a bounded queue.

The control loop hands over records with :meth:`Recorder.step` and :meth:`Recorder.event`,
which never wait for the disk: they append a reference to a bounded queue and return. A
writer thread encodes the records as JSON (:mod:`daemon.logschema`), writes them to an MCAP
file with zstd chunks, and closes a chunk at least every ``flush_interval_s`` seconds
(``mcap.Writer.flush``), so that a crash loses at most that much plus the writer's poll
period. When the queue is full a record is dropped and counted; once there is room again
the writer logs a ``dropped`` event saying how many. :meth:`Recorder.close` drains the
queue and ``finish()``\\ es the file, which gives it its summary and index.

A loop on virtual time (fast mode) opens the recorder ``inline``: it waits for the writer
anyway (nothing may be dropped), so a thread there only adds hand-overs of the interpreter
lock between the loop and the writer for every record. Inline, the same writer runs in the
calling thread, under a lock (events also come from the event loop's thread): a step is
queued, and every ``BATCH`` steps (fewer if the queue is shorter), and at each event,
rotation and close, the caller writes what is queued. Writing a batch at a time keeps the
writer's code and data warm in the processor's caches, where interleaved with the loop's
every cycle each record found them cold (a crash then also loses the steps of a batch not
yet full). Everything below holds for both.

A handed-over record belongs to the recorder: the caller must not mutate it afterwards.

Write errors (a full disk, ENOSPC; a failing one, EIO). The file is written through
:class:`_DiskStream`, which knows the offset of the last complete record on disk. When a
write fails the file is cut back to that offset (a valid MCAP prefix: ``tankd replay``
reads it, ``--recover`` makes a finished copy), the records of the chunk that did not
reach the disk and every record that arrives while the disk stays unusable are counted in
``lost`` (part of ``dropped``), the failure goes to the journal, and the writer retries
every ``retry_interval_s`` to open a new file. The first event of that file is a
``dropped`` event saying how many records were lost, between which plant times, and why.

Taps (:attr:`Recorder.taps`) see each message the writer thread has just written, as
``tap(topic, data, log_time_ns, record)`` with the very bytes of the file (the live view
sends them on; the metrics count events). A tap runs on the writer thread (inline: the
caller's): it must return at once and never raise.

The module is over 500 lines because the writer thread, the file layer under it and the
recovery from write errors share one state (the open file, its last complete offset, the
lost-record count); apart, that state would have to be passed around or exposed.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding

from daemon import __version__
from daemon.config import ConfigError, Section, setting
from daemon.logschema import (
    EVENT_KINDS,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    METADATA_NAME,
    STEP_SCHEMA,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    encode_json,
    encode_metadata,
)
from daemon.mcapwrite import McapWriter

__all__ = ["RecorderSettings", "Recorder", "RecorderState", "log_file_name", "BATCH"]

log = logging.getLogger(__name__)

#: chunk compressions, by this table's names, as MCAP names them
_COMPRESSION = {"zstd": "zstd", "lz4": "lz4", "none": ""}
#: the queue's length when the caller waits for room (``when_full = "wait"``, fast mode)
WAIT_QUEUE_SIZE = 512
#: longest sleep of the writer thread when the queue is empty (s)
_POLL_S = 0.02
#: records the writer takes at a time: the thread before it lets the loop have the
#: interpreter lock again; inline, the steps queued before the caller writes them
BATCH = 32

_STEP, _EVENT, _ROTATE = 0, 1, 2


@dataclass(frozen=True)
class RecorderSettings(Section):
    """The ``[recorder]`` table: where and how the MCAP logs are written (one declaration per
    key below).

    ``rotate_s`` bounds memory: the MCAP writer keeps one index entry per chunk until the file
    is finished, and a chunk is closed every ``flush_interval_s``, so a new file every ten
    minutes bounds that memory in a service that runs for months.
    """

    SECTION = "recorder"

    dir: Path = setting(
        Path("logs"), flag="--log-dir", doc="folder of the MCAP logs (created if missing)"
    )
    queue_size: int = setting(
        8192,
        lo=1,
        allowed="a whole number >= 1",
        doc="records queued before the recorder drops (and counts) them; with "
        'when_full = "wait" (fast mode) at most 512: the caller waits anyway',
    )
    flush_interval_s: float = setting(
        0.5,
        lo=0.0,
        lo_open=True,
        hi=1.0,
        unit="s",
        allowed="a number of seconds in (0, 1.0]: a crash must lose at most 1 s of records",
        doc="a chunk is written at least this often: what a crash can lose (<= 1 s)",
    )
    rotate_bytes: int = setting(
        0,
        lo=0,
        allowed="0 (off) or a size in bytes > 0",
        doc="start a new file at this size (0 = never); SIGHUP rotates too",
    )
    rotate_s: float = setting(
        600.0,
        lo=0.0,
        unit="s",
        allowed="0 (off) or an age in seconds > 0",
        doc="start a new file at this age in s (0 = never): bounds the MCAP index kept in memory",
    )
    compression: Literal["zstd", "lz4", "none"] = setting("zstd", doc='"zstd", "lz4" or "none"')
    chunk_size: int = setting(
        256 * 1024,
        lo=1024,
        allowed="a size in bytes >= 1024",
        doc="a chunk is also closed at this many bytes",
    )
    when_full: Literal["drop", "wait"] = setting(
        "drop", doc='"drop" (the loop never waits) or "wait"; fast mode waits unless set here'
    )
    fsync: bool = setting(
        False,
        doc="fsync at every flush so a power loss keeps what was flushed (a slow disk then "
        "delays the writer)",
    )
    retry_interval_s: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time in seconds > 0",
        doc="after a write error (disk full, EIO): lost records are counted, a new file tried "
        "this often (s)",
    )


def log_file_name(when: float, pid: int, n: int = 0) -> str:
    """``tankd-YYYYmmddTHHMMSS-<pid>[-N].mcap`` with the UTC time ``when`` (s since the epoch)."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(when))
    return f"tankd-{stamp}-{pid}{f'-{n}' if n else ''}.mcap"


class RecorderState(Enum):
    """Whether the recorder is writing."""

    OK = "ok"
    #: a write failed: records are being counted as lost until a new file opens
    FAILED = "failed"


class _DiskStream:
    """The file under the MCAP writer: unbuffered ``os.write`` calls, each ending on a record
    boundary.

    The MCAP writer hands over whole records (a header, a chunk, its message indexes) in
    each ``write``; ``good`` is the offset after the last one that reached the file
    entirely, and ``writes`` counts them, so that after an error the recorder knows what
    is on disk and can cut a partial record off.
    """

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.good = 0
        self.writes = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        if data:
            self.good += len(data)
            self.writes += 1
        return len(data)

    def tell(self) -> int:
        return self.good

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fileno(self) -> int:
        return self.fd

    def cut(self) -> None:
        """After a failed write: drop the partial record (best effort) and close."""
        with contextlib.suppress(OSError):  # best effort: the disk refused already
            os.ftruncate(self.fd, self.good)
        self.close()

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class _File:
    """One open MCAP file with its channels."""

    def __init__(self, path: Path, settings: RecorderSettings, metadata: dict[str, str]) -> None:
        self.path = path
        self.stream = _DiskStream(path)
        try:
            self._start(settings, metadata)
        except BaseException:
            self.stream.close()
            raise
        #: the file is rotated at this monotonic time or at this size (inf: never)
        self.rotate_at = time.monotonic() + settings.rotate_s if settings.rotate_s else math.inf
        self.rotate_bytes = settings.rotate_bytes or math.inf
        #: records handed to the writer that are not yet in a chunk on disk, the steps among
        #: them, and the plant time of the first of those steps
        self.pending = 0
        self.pending_steps = 0
        self.pending_t_first: Any = None
        self.flush(fsync=False)

    def _start(self, settings: RecorderSettings, metadata: dict[str, str]) -> None:
        self.writer = McapWriter(
            self.stream,
            chunk_size=settings.chunk_size,
            compression=_COMPRESSION[settings.compression],
        )
        self.writer.start(profile="", library=f"tankd {__version__}")
        self.writer.add_metadata(METADATA_NAME, metadata)
        step_schema = self.writer.register_schema(
            STEP_SCHEMA_NAME, SchemaEncoding.JSONSchema, encode_json(STEP_SCHEMA)
        )
        event_schema = self.writer.register_schema(
            EVENT_SCHEMA_NAME, SchemaEncoding.JSONSchema, encode_json(EVENT_SCHEMA)
        )
        self.step_channel = self.writer.register_channel(
            STEP_TOPIC, MessageEncoding.JSON, step_schema
        )
        self.event_channel = self.writer.register_channel(
            EVENT_TOPIC, MessageEncoding.JSON, event_schema
        )

    def add(
        self, channel: int, ns: int, data: bytes, sequence: int = 0, step: bool = False
    ) -> None:
        """Add one message; once a chunk containing it is on disk, nothing is pending."""
        self.pending += 1
        self.pending_steps += step
        w0 = self.stream.writes
        self.writer.add_message(channel, log_time=ns, data=data, publish_time=ns, sequence=sequence)
        if self.stream.writes != w0:
            self._committed()

    def _committed(self) -> None:
        self.pending = self.pending_steps = 0

    def written_after_error(self, writes_before: int) -> None:
        """A write failed: the chunk (the first write of a chunk's flush) may still have made it."""
        if self.stream.writes > writes_before:
            self._committed()

    @property
    def unflushed(self) -> bool:
        return self.pending > 0

    def flush(self, fsync: bool) -> None:
        self.writer.flush()
        self._committed()
        if fsync:
            os.fsync(self.stream.fileno())

    def finish(self, fsync: bool) -> None:
        self.writer.finish()
        self._committed()
        if fsync:
            os.fsync(self.stream.fileno())
        self.stream.close()


@dataclass
class _Outage:
    """A period in which the disk refused the log."""

    error: str
    since: float
    next_retry: float
    steps: int = 0
    events: int = 0
    t_first: Any = None
    t_last: Any = None

    @property
    def lost(self) -> int:
        return self.steps + self.events


class Recorder:
    """Writes step records and events to MCAP files on a thread of its own (or inline).

    ``metadata`` is what the ``tankd`` metadata record holds: ``config`` (the full
    configuration as a mapping), ``design_hash`` (str or None) and optionally ``versions``
    (filled in when missing); see :func:`daemon.logschema.encode_metadata`.

    Attributes:
        path: the file being written (the newest one after a rotation).
        files: every file this recorder has opened, oldest first.
        dropped: records (steps and events) not in the log: the queue was full, or a write
            error lost them (``lost``).
        steps_written, events_written: records the writer thread has handed to the file
            (those of a chunk that a write error then lost are taken back off).
        state: :class:`RecorderState`; ``last_error`` the latest write error's text.
        error: the exception that stopped the writer thread, if one did.
        taps: callables given each written message (see the module's docstring).
    """

    def __init__(self, settings: RecorderSettings, metadata: dict[str, Any]) -> None:
        self.settings = settings
        self._metadata = dict(metadata)
        self._queue: deque[tuple[int, Any, int]] = deque()
        self._wait = settings.when_full == "wait"
        # A caller that waits for room gains nothing from a long queue (it is held back to
        # the writer's pace either way), and each queued record holds memory: keep it short.
        self._size = (
            min(settings.queue_size, WAIT_QUEUE_SIZE) if self._wait else settings.queue_size
        )
        self._thread: threading.Thread | None = None
        #: inline: the caller writes the queue once it holds this many records
        self._batch = min(BATCH, self._size)
        self._inline: threading.Lock | None = None
        self._opened = False
        self._next_flush = 0.0
        self._closing = False
        self._running = False
        self._names_lock = threading.Lock()
        self._reserved: set[Path] = set()
        self._file: _File | None = None
        self._file_index = 0
        self._last_t: Any = None
        self._reported_drops = 0
        self.path: Path = Path()
        self.files: list[Path] = []
        self.dropped_steps = 0
        self.dropped_events = 0
        self.steps_written = 0
        self.events_written = 0
        self.lost_steps = 0
        self.lost_events = 0
        self.state = RecorderState.OK
        self.last_error: str | None = None
        self._outage: _Outage | None = None
        self.error: BaseException | None = None
        self.taps: list[Callable[[str, bytes, int, dict[str, Any]], None]] = []

    @property
    def dropped(self) -> int:
        """Records (steps and events) not in the log so far: queue full or lost to write errors."""
        return self.dropped_steps + self.dropped_events + self.lost_steps + self.lost_events

    @property
    def lost(self) -> int:
        """Records lost to write errors (disk full, I/O error) so far."""
        return self.lost_steps + self.lost_events

    def health(self) -> dict[str, Any]:
        """The recorder's state for the status reply (plain JSON types)."""
        out = self._outage
        return {
            "state": self.state.value,
            "lost": self.lost,
            "queue_full_drops": self.dropped_steps + self.dropped_events,
            "last_error": self.last_error,
            "failing_since_s": None if out is None else round(time.monotonic() - out.since, 3),
        }

    # -- the loop's side -------------------------------------------------------------

    def open(self, inline: bool = False) -> Path:
        """Create the first file (in the calling thread, so errors surface at start) and start
        the writer: a thread, or with ``inline`` none (the caller writes the records it hands
        over, a batch at a time; see the module's docstring).

        Raises :class:`ConfigError` when the log folder cannot be created or written.
        """
        if self._opened:
            raise RuntimeError("the recorder is already open")
        self._file = self._open_file(self._new_path())
        self._opened = self._running = True
        self._next_flush = time.monotonic() + self.settings.flush_interval_s
        if inline:
            self._inline = threading.Lock()
        else:
            self._thread = threading.Thread(target=self._run, name="tankd-recorder", daemon=True)
            self._thread.start()
        return self.path

    def step(self, record: dict[str, Any]) -> bool:
        """Queue one ``/tank/step`` record; False (counted in ``dropped``) if the queue is full."""
        if not self._room():
            self.dropped_steps += 1
            return False
        self._queue.append((_STEP, record, time.time_ns()))
        if self._inline is not None and len(self._queue) >= self._batch:
            self._drain()
        return True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        """Queue one ``/tank/event`` (``kind`` from :data:`~daemon.logschema.EVENT_KINDS`).

        ``t`` may be given among ``fields``; without it the event takes the ``t`` of the
        last step written. False (and counted) if the queue is full.
        """
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; choose one of {', '.join(EVENT_KINDS)}")
        if not self._room():
            self.dropped_events += 1
            return False
        payload = {"kind": kind, "message": message, "t": fields.pop("t", None), **fields}
        self._queue.append((_EVENT, payload, time.time_ns()))
        if self._inline is not None:
            self._drain()
        return True

    def rotate(self) -> Path:
        """Finish the current file and continue in a new one (SIGHUP); returns the new file's path.

        Does not wait: the writer thread switches files after the records queued so far,
        which stay in the old file (inline: at once).
        """
        if not self._running:
            raise RuntimeError("the recorder is not open")
        path = self._new_path()
        self._queue.append((_ROTATE, path, time.time_ns()))  # past the bound: never dropped
        if self._inline is not None:
            self._drain()
        return path

    def close(self) -> Path:
        """Drain the queue, ``finish()`` the file (summary and index) and join the writer thread.

        Returns the path of the last file. A writer failure is logged and kept in ``error``.
        """
        if not self._opened:
            raise RuntimeError("the recorder was never opened")
        if self._inline is not None:
            self._drain(finish=True)
        else:
            assert self._thread is not None
            self._closing = True
            self._thread.join()
        self._running = False
        if self.error is not None:
            log.error("the recorder failed; %s may be unfinished: %s", self.path, self.error)
        if self.lost:
            log.error(
                "the recorder lost %d record(s) to write errors (last: %s)",
                self.lost,
                self.last_error,
            )
        return self.path

    def _room(self) -> bool:
        """Whether the queue takes one more record now (after waiting for room, when the
        recorder is set to wait rather than drop)."""
        if len(self._queue) < self._size and self._running:
            return True
        return self._wait and self._wait_for_room()

    def _wait_for_room(self) -> bool:
        while self._running and len(self._queue) >= self._size:
            time.sleep(0.0005)
        return self._running

    def _new_path(self) -> Path:
        folder = self.settings.dir
        now, pid = time.time(), os.getpid()
        with self._names_lock:
            n = 0
            while (path := folder / log_file_name(now, pid, n)).exists() or path in self._reserved:
                n += 1
            self._reserved.add(path)
        return path

    # -- the writer thread -----------------------------------------------------------

    def _open_file(self, path: Path) -> _File:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return self._open_raw(path)
        except OSError as exc:
            raise ConfigError(
                f"recorder.dir = {str(self.settings.dir)!r} cannot hold the log {path.name}: "
                f"{exc.strerror or exc}; "
                f"choose a writable folder (--log-dir)"
            ) from None

    def _open_raw(self, path: Path) -> _File:
        """Create ``path`` with its header, metadata and channels (OSError: the disk refuses)."""
        md = dict(self._metadata)
        md["file_index"] = self._file_index
        md["started_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        f = _File(path, self.settings, encode_metadata(md))
        with self._names_lock:  # the file exists now, which reserves its name: a service
            self._reserved.discard(path)  # that rotates for months keeps no set of them
        self._file_index += 1
        self.files.append(path)
        self.path = path
        return f

    def _run(self) -> None:
        q = self._queue
        try:
            while True:
                if q:
                    for _ in range(min(len(q), BATCH)):
                        self._take(*q.popleft())
                    time.sleep(
                        0
                    )  # a point where the loop thread, if it waits, takes the interpreter lock
                elif self._closing:
                    break
                else:
                    time.sleep(max(0.0, min(_POLL_S, self._next_flush - time.monotonic())))
                self._tend(time.monotonic())
            self._finish()
        except BaseException as exc:  # keep the loop alive: it sees step() fail and can read .error
            self._stopped(exc)
        finally:
            self._running = False

    def _drain(self, finish: bool = False) -> None:
        """Inline: the housekeeping due (a retry of a failed disk resumes before the records),
        then the records queued so far written (``finish``: and the file finished), on the
        calling thread under the lock. A failure stops the writer as it stops the thread: the
        loop sees step() fail and can read ``error``."""
        assert self._inline is not None
        q = self._queue
        with self._inline:
            if not self._running:
                return
            try:
                self._tend(time.monotonic())
                while q:
                    self._take(*q.popleft())
                if finish:
                    self._finish()
            except Exception as exc:
                self._stopped(exc)

    def _stopped(self, exc: BaseException) -> None:
        self.error = exc
        self._running = False
        log.exception("the recorder's writer stopped")

    def _tend(self, now: float) -> None:
        """The writer's housekeeping between records: a failed disk retried when due, drops
        reported, a chunk closed every ``flush_interval_s``, the file rotated when due."""
        if self._outage is not None:
            if now >= self._outage.next_retry:
                self._resume(now)
            return
        if (
            self.dropped_steps + self.dropped_events > self._reported_drops
            and len(self._queue) <= self._size // 2
        ):
            self._guard(self._report_drops)
        f = self._file
        if now >= self._next_flush:
            if f is not None and f.unflushed:
                self._guard(f.flush, self.settings.fsync)
            self._next_flush = now + self.settings.flush_interval_s
        f = self._file
        if f is not None and (now >= f.rotate_at or f.stream.good >= f.rotate_bytes):
            self._guard(lambda: self._switch(self._new_path()))  # naming it may fail too

    def _finish(self) -> None:
        """After the last record: one last try of a failed disk (so that the log says what it
        lost), the drops reported, the file finished."""
        if self._outage is not None:
            self._resume(time.monotonic())
        if self._outage is None:
            if self.dropped_steps + self.dropped_events > self._reported_drops:
                self._guard(self._report_drops)
            f = self._file
            if f is not None and self._outage is None:
                self._guard(f.finish, self.settings.fsync)

    def _take(self, kind: int, payload: Any, ns: int) -> None:
        """One record off the queue: written, or counted as lost while the disk refuses it."""
        out = self._outage
        if out is not None:
            if kind == _STEP:
                out.steps += 1
                self.lost_steps += 1
                t = payload.get("t")
                out.t_first = t if out.t_first is None else out.t_first
                out.t_last = t
            elif kind == _EVENT:
                out.events += 1
                self.lost_events += 1
            return
        if kind == _STEP:
            self._guard(self._write_step, payload, ns)
        elif kind == _EVENT:
            self._guard(self._write_event, payload, ns)
        else:
            self._guard(self._switch, payload)

    def _guard(self, op: Callable[..., None], *args: Any) -> None:
        """Run a write, ``op(*args)``; an OSError starts an outage (the file cut back to its
        last complete record)."""
        f = self._file
        writes = f.stream.writes if f is not None else 0
        try:
            op(*args)
        except OSError as exc:
            if f is not None and f is self._file:
                f.written_after_error(writes)
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        f = self._file
        pending_steps = pending_events = 0
        if f is not None:
            pending_steps, pending_events = f.pending_steps, f.pending - f.pending_steps
            f.stream.cut()
            self._file = None
        self.steps_written -= pending_steps
        self.events_written -= pending_events
        self.lost_steps += pending_steps
        self.lost_events += pending_events
        name = errno.errorcode.get(exc.errno or 0, "OSError")
        self.last_error = f"{name}: {exc.strerror or exc}"
        now = time.monotonic()
        self._outage = _Outage(
            error=self.last_error,
            since=now,
            next_retry=now + self.settings.retry_interval_s,
            steps=pending_steps,
            events=pending_events,
            t_first=f.pending_t_first if f is not None and pending_steps else None,
            t_last=self._last_t if pending_steps else None,
        )
        self.state = RecorderState.FAILED
        log.error(
            "recorder: cannot write %s (%s): %d record(s) of its last chunk lost; "
            "the part written stays "
            "readable; counting lost records and retrying every %g s",
            self.path,
            self.last_error,
            pending_steps + pending_events,
            self.settings.retry_interval_s,
        )

    def _resume(self, now: float) -> None:
        """Try a new file; on success its first event says what the outage lost."""
        out = self._outage
        assert out is not None
        path = self._new_path()
        try:
            f = self._open_raw(path)
        except OSError as exc:
            path.unlink(missing_ok=True)
            self.last_error = (
                f"{errno.errorcode.get(exc.errno or 0, 'OSError')}: {exc.strerror or exc}"
            )
            out.next_retry = now + self.settings.retry_interval_s
            return
        self._file, self._outage = f, None
        self.state = RecorderState.OK
        lost = out.lost
        self._guard(
            self._write_event,
            {
                "kind": "dropped",
                "t": out.t_first,
                "message": f"{lost} record(s) lost to a write error ({out.error}) "
                f"between t={out.t_first} and "
                f"t={out.t_last} s; logging resumed in {path.name}",
                "count": lost,
                "total": self.dropped,
                "steps": out.steps,
                "events": out.events,
                "cause": out.error,
                "t_first": out.t_first,
                "t_last": out.t_last,
                "outage_s": round(now - out.since, 3),
            },
            time.time_ns(),
        )
        if self._outage is None:
            self._guard(f.flush, self.settings.fsync)
        if self._outage is None:
            log.warning(
                "recorder: logging resumed in %s after losing %d record(s) (%s)",
                path,
                lost,
                out.error,
            )

    def _write_step(self, record: dict[str, Any], ns: int) -> None:
        f = self._file
        assert f is not None
        k = record.get("k", 0)
        t = record.get("t")
        if f.pending_steps == 0:
            f.pending_t_first = t
        self.steps_written += 1
        self._last_t = t
        data = encode_json(record)
        f.add(f.step_channel, ns, data, k & 0xFFFFFFFF if isinstance(k, int) else 0, step=True)
        for tap in self.taps:
            tap(STEP_TOPIC, data, ns, record)

    def _write_event(self, payload: dict[str, Any], ns: int) -> None:
        f = self._file
        assert f is not None
        if payload.get("t") is None:
            payload["t"] = self._last_t
        self.events_written += 1
        data = encode_json(payload)
        f.add(f.event_channel, ns, data)
        for tap in self.taps:
            tap(EVENT_TOPIC, data, ns, payload)

    def _report_drops(self) -> None:
        total = self.dropped_steps + self.dropped_events
        count = total - self._reported_drops
        self._reported_drops = total
        self._write_event(
            {
                "kind": "dropped",
                "message": f"the recorder queue was full: {count} record(s) dropped "
                f"({total} in all)",
                "t": None,
                "count": count,
                "total": total,
                "steps": self.dropped_steps,
                "events": self.dropped_events,
            },
            time.time_ns(),
        )

    def _switch(self, path: Path) -> None:
        f = self._file
        assert f is not None
        self._write_event(
            {
                "kind": "rotate",
                "message": f"continued in {path.name}",
                "t": None,
                "next": path.name,
            },
            time.time_ns(),
        )
        f.finish(self.settings.fsync)
        self._file = None
        self._file = self._open_raw(path)
        self._write_event(
            {
                "kind": "rotate",
                "message": f"continues {f.path.name}",
                "t": None,
                "previous": f.path.name,
            },
            time.time_ns(),
        )
