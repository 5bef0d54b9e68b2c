"""MCAP recorder: one record per control step, written on its own thread from a bounded queue.

The control loop hands over records with :meth:`Recorder.step` and :meth:`Recorder.event`,
which never wait for the disk: they append a reference to a bounded queue and return. A
writer thread encodes the records as JSON (:mod:`daemon.logschema`), writes them to an MCAP
file with zstd chunks, and closes a chunk at least every ``flush_interval_s`` seconds
(``mcap.Writer.flush``), so that a crash loses at most that much plus the writer's poll
period. When the queue is full a record is dropped and counted; once there is room again
the writer logs a ``dropped`` event saying how many. :meth:`Recorder.close` drains the
queue and ``finish()``\\ es the file, which gives it its summary and index.

A handed-over record belongs to the recorder: the caller must not mutate it afterwards.

Taps (:attr:`Recorder.taps`) see each message the writer thread has just written, as
``tap(topic, data, log_time_ns, record)`` with the very bytes of the file (the live view
sends them on; the metrics count events). A tap runs on the writer thread: it must return
at once and never raise.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from daemon import __version__
from daemon.config import ConfigError, check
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

__all__ = ["RecorderSettings", "Recorder", "log_file_name"]

log = logging.getLogger(__name__)

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
#: longest sleep of the writer thread when the queue is empty (s)
_POLL_S = 0.02
#: records written before the writer lets the loop thread have the interpreter lock again
_BATCH = 32

_STEP, _EVENT, _ROTATE = 0, 1, 2


@dataclass(frozen=True)
class RecorderSettings:
    """The ``[recorder]`` table.

    Attributes:
        dir: folder of the log files (created if missing), default ``logs``.
        queue_size: records the queue holds before it drops (default 8192: 80 s at 100 Hz).
        flush_interval_s: a chunk is closed and written at least this often (s), at most 1.0,
            default 0.5: the bound on what a crash loses.
        rotate_bytes: start a new file once the current one reaches this size (0: never).
        rotate_s: start a new file once the current one is this old (s, 0: never).
        compression: chunk compression, ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
        chunk_size: a chunk is also closed when it reaches this many bytes (default 256 KiB).
        when_full: ``"drop"`` (default: the loop never waits) or ``"wait"`` (the caller
            waits for room: for fast mode on virtual time, where nothing is late).
        fsync: also ``fsync`` the file at every flush, so that a power loss (not only a
            crashed or killed process, which the flush alone covers) keeps what was flushed;
            default false, since a slow disk then delays the writer.
    """

    dir: Path = Path("logs")
    queue_size: int = 8192
    flush_interval_s: float = 0.5
    rotate_bytes: int = 0
    rotate_s: float = 0.0
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = 256 * 1024
    when_full: Literal["drop", "wait"] = "drop"
    fsync: bool = False

    def __post_init__(self) -> None:
        check(self.queue_size >= 1, "recorder.queue_size", self.queue_size, "a whole number >= 1")
        check(
            0.0 < self.flush_interval_s <= 1.0,
            "recorder.flush_interval_s",
            self.flush_interval_s,
            "a number of seconds in (0, 1.0]: a crash must lose at most 1 s of records",
        )
        check(self.rotate_bytes >= 0, "recorder.rotate_bytes", self.rotate_bytes, "0 (off) or a size in bytes > 0")
        check(self.rotate_s >= 0.0, "recorder.rotate_s", self.rotate_s, "0 (off) or an age in seconds > 0")
        check(self.compression in _COMPRESSION, "recorder.compression", self.compression, "'zstd', 'lz4' or 'none'")
        check(self.chunk_size >= 1024, "recorder.chunk_size", self.chunk_size, "a size in bytes >= 1024")
        check(self.when_full in ("drop", "wait"), "recorder.when_full", self.when_full, "'drop' or 'wait'")


def log_file_name(when: float, pid: int, n: int = 0) -> str:
    """``tankd-YYYYmmddTHHMMSS-<pid>[-N].mcap`` with the UTC time ``when`` (s since the epoch)."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(when))
    return f"tankd-{stamp}-{pid}{f'-{n}' if n else ''}.mcap"


class _File:
    """One open MCAP file with its channels."""

    def __init__(self, path: Path, settings: RecorderSettings, metadata: dict[str, str]) -> None:
        self.path = path
        self.stream: IO[bytes] = open(path, "xb")
        self.writer = Writer(
            self.stream, chunk_size=settings.chunk_size, compression=_COMPRESSION[settings.compression]
        )
        self.writer.start(profile="", library=f"tankd {__version__}; {LIBRARY_IDENTIFIER}")
        self.writer.add_metadata(METADATA_NAME, metadata)
        step_schema = self.writer.register_schema(STEP_SCHEMA_NAME, SchemaEncoding.JSONSchema, encode_json(STEP_SCHEMA))
        event_schema = self.writer.register_schema(
            EVENT_SCHEMA_NAME, SchemaEncoding.JSONSchema, encode_json(EVENT_SCHEMA)
        )
        self.step_channel = self.writer.register_channel(STEP_TOPIC, MessageEncoding.JSON, step_schema)
        self.event_channel = self.writer.register_channel(EVENT_TOPIC, MessageEncoding.JSON, event_schema)
        self.opened = time.monotonic()
        self.unflushed = False
        self.flush(fsync=False)

    def flush(self, fsync: bool) -> None:
        self.writer.flush()
        if fsync:
            os.fsync(self.stream.fileno())
        self.unflushed = False

    def finish(self, fsync: bool) -> None:
        self.writer.finish()
        self.stream.flush()
        if fsync:
            os.fsync(self.stream.fileno())
        self.stream.close()


class Recorder:
    """Writes step records and events to MCAP files on a thread of its own.

    ``metadata`` is what the ``tankd`` metadata record holds: ``config`` (the full
    configuration as a mapping), ``design_hash`` (str or None) and optionally ``versions``
    (filled in when missing); see :func:`daemon.logschema.encode_metadata`.

    Attributes:
        path: the file being written (the newest one after a rotation).
        files: every file this recorder has opened, oldest first.
        dropped: records (steps and events) dropped because the queue was full.
        steps_written, events_written: records the writer thread has written.
        error: the exception that stopped the writer thread, if one did.
        taps: callables given each written message (see the module's docstring).
    """

    def __init__(self, settings: RecorderSettings, metadata: dict[str, Any]) -> None:
        self.settings = settings
        self._metadata = dict(metadata)
        self._queue: deque[tuple[int, Any, int]] = deque()
        self._size = settings.queue_size
        self._wait = settings.when_full == "wait"
        self._thread: threading.Thread | None = None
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
        self.error: BaseException | None = None
        self.taps: list[Callable[[str, bytes, int, dict[str, Any]], None]] = []

    @property
    def dropped(self) -> int:
        """Records (steps and events) dropped so far because the queue was full."""
        return self.dropped_steps + self.dropped_events

    # -- the loop's side -------------------------------------------------------------

    def open(self) -> Path:
        """Create the first file (in the calling thread, so errors surface at start) and start the writer.

        Raises :class:`ConfigError` when the log folder cannot be created or written.
        """
        if self._thread is not None:
            raise RuntimeError("the recorder is already open")
        self._file = self._open_file(self._new_path())
        self._running = True
        self._thread = threading.Thread(target=self._run, name="tankd-recorder", daemon=True)
        self._thread.start()
        return self.path

    def step(self, record: dict[str, Any]) -> bool:
        """Queue one ``/tank/step`` record; False (and counted in ``dropped``) if the queue is full."""
        if len(self._queue) >= self._size or not self._running:
            if not (self._wait and self._wait_for_room()):
                self.dropped_steps += 1
                return False
        self._queue.append((_STEP, record, time.time_ns()))
        return True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        """Queue one ``/tank/event`` (``kind`` from :data:`~daemon.logschema.EVENT_KINDS`).

        ``t`` may be given among ``fields``; without it the event takes the ``t`` of the
        last step written. False (and counted) if the queue is full.
        """
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; choose one of {', '.join(EVENT_KINDS)}")
        if len(self._queue) >= self._size or not self._running:
            if not (self._wait and self._wait_for_room()):
                self.dropped_events += 1
                return False
        payload = {"kind": kind, "message": message, "t": fields.pop("t", None), **fields}
        self._queue.append((_EVENT, payload, time.time_ns()))
        return True

    def rotate(self) -> Path:
        """Finish the current file and continue in a new one (SIGHUP); returns the new file's path.

        Does not wait: the writer thread switches files after the records queued so far,
        which stay in the old file.
        """
        if not self._running:
            raise RuntimeError("the recorder is not open")
        path = self._new_path()
        self._queue.append((_ROTATE, path, time.time_ns()))  # past the bound: a rotation is never dropped
        return path

    def close(self) -> Path:
        """Drain the queue, ``finish()`` the file (summary and index) and join the writer thread.

        Returns the path of the last file. A writer failure is logged and kept in ``error``.
        """
        if self._thread is None:
            raise RuntimeError("the recorder was never opened")
        self._closing = True
        self._thread.join()
        self._running = False
        if self.error is not None:
            log.error("the recorder failed; %s may be unfinished: %s", self.path, self.error)
        return self.path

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
        md = dict(self._metadata)
        md["file_index"] = self._file_index
        md["started_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            f = _File(path, self.settings, encode_metadata(md))
        except OSError as exc:
            raise ConfigError(
                f"recorder.dir = {str(self.settings.dir)!r} cannot hold the log {path.name}: {exc.strerror or exc}; "
                f"choose a writable folder (--log-dir)"
            ) from None
        self._file_index += 1
        self.files.append(path)
        self.path = path
        return f

    def _run(self) -> None:
        f = self._file
        assert f is not None
        q = self._queue
        interval = self.settings.flush_interval_s
        next_flush = time.monotonic() + interval
        try:
            while True:
                if q:
                    for _ in range(min(len(q), _BATCH)):
                        kind, payload, ns = q.popleft()
                        if kind == _STEP:
                            self._write_step(f, payload, ns)
                        elif kind == _EVENT:
                            self._write_event(f, payload, ns)
                        else:
                            f = self._switch(f, payload)
                    time.sleep(0)  # a point where the loop thread, if it waits, takes the interpreter lock
                elif self._closing:
                    break
                else:
                    time.sleep(max(0.0, min(_POLL_S, next_flush - time.monotonic())))
                if self.dropped > self._reported_drops and len(q) <= self._size // 2:
                    self._report_drops(f)
                now = time.monotonic()
                if now >= next_flush:
                    if f.unflushed:
                        f.flush(self.settings.fsync)
                    next_flush = now + interval
                if self._rotation_due(f, now):
                    f = self._switch(f, self._new_path())
            if self.dropped > self._reported_drops:
                self._report_drops(f)
            f.finish(self.settings.fsync)
        except BaseException as exc:  # keep the loop alive: it sees step() fail and can read .error
            self.error = exc
            log.exception("the recorder's writer thread stopped")
        finally:
            self._running = False
            self._file = f

    def _write_step(self, f: _File, record: dict[str, Any], ns: int) -> None:
        k = record.get("k", 0)
        data = encode_json(record)
        f.writer.add_message(f.step_channel, log_time=ns, data=data, publish_time=ns,
                             sequence=k & 0xFFFFFFFF if isinstance(k, int) else 0)
        for tap in self.taps:
            tap(STEP_TOPIC, data, ns, record)
        self._last_t = record.get("t")
        self.steps_written += 1
        f.unflushed = True

    def _write_event(self, f: _File, payload: dict[str, Any], ns: int) -> None:
        if payload.get("t") is None:
            payload["t"] = self._last_t
        data = encode_json(payload)
        f.writer.add_message(f.event_channel, log_time=ns, data=data, publish_time=ns)
        for tap in self.taps:
            tap(EVENT_TOPIC, data, ns, payload)
        self.events_written += 1
        f.unflushed = True

    def _report_drops(self, f: _File) -> None:
        total = self.dropped
        count = total - self._reported_drops
        self._reported_drops = total
        self._write_event(
            f,
            {
                "kind": "dropped",
                "message": f"the recorder queue was full: {count} record(s) dropped ({total} in all)",
                "t": None,
                "count": count,
                "total": total,
                "steps": self.dropped_steps,
                "events": self.dropped_events,
            },
            time.time_ns(),
        )

    def _rotation_due(self, f: _File, now: float) -> bool:
        s = self.settings
        if s.rotate_s and now - f.opened >= s.rotate_s:
            return True
        return bool(s.rotate_bytes) and f.stream.tell() >= s.rotate_bytes

    def _switch(self, f: _File, path: Path) -> _File:
        self._write_event(f, {"kind": "rotate", "message": f"continued in {path.name}", "t": None, "next": path.name},
                          time.time_ns())
        f.finish(self.settings.fsync)
        new = self._open_file(path)
        self._file = new
        self._write_event(new, {"kind": "rotate", "message": f"continues {f.path.name}", "t": None,
                                "previous": f.path.name}, time.time_ns())
        return new
