"""The recorder's writer: the records off the queue into the open log file, the file rotated,
and a write error's outage counted and recovered from.

One thread at a time calls it: the recorder's writer thread, or inline the caller under the
recorder's lock (:mod:`daemon.logs.recorder`). It owns the open :class:`LogFile`, what has
been written, dropped and lost, and the :class:`~daemon.logs.recorder_outage.Outage` while
the disk refuses the log.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from collections.abc import Callable
from enum import Enum
from pathlib import Path
from typing import Any

from daemon.config import ConfigError
from daemon.logs.log_file import COMPRESSION, LogFile
from daemon.logs.mcapwrite import chunk_block, compressor
from daemon.logs.recorder_outage import Outage
from daemon.logs.recorder_settings import RecorderSettings, log_file_name
from daemon.logs.schema import EVENT_TOPIC, STEP_TOPIC, encode_json, encode_metadata

__all__ = ["Writer", "RecorderState", "STEP", "EVENT", "ROTATE", "KEPT_FILES"]

log = logging.getLogger(__name__)

#: the kinds of the queue's entries: a step record, an event, a rotation to a new file
STEP, EVENT, ROTATE = 0, 1, 2

#: the files a writer names in ``files``: the first and the newest (a service that rotates
#: every minute for a year opens half a million; each file's ``rotate`` events name its
#: neighbours, so the chain is in the files themselves)
KEPT_FILES = 1000

#: what a tap is given: topic, the message's bytes, its log time (ns) and the record
Tap = Callable[[str, bytes, int, dict[str, Any]], None]


class RecorderState(Enum):
    """Whether the recorder is writing."""

    OK = "ok"
    #: a write failed: records are being counted as lost until a new file opens
    FAILED = "failed"


class Writer:
    """Writes the queue's records to MCAP files (see the module's docstring).

    Attributes are those the :class:`~daemon.logs.recorder.Recorder` reports: ``path``,
    ``files`` (the first and the newest, :data:`KEPT_FILES` at most), ``files_opened``, the
    counts of records written, dropped (queue full) and lost (write errors), ``state``,
    ``last_error`` and ``taps``.
    """

    def __init__(self, settings: RecorderSettings, metadata: dict[str, Any]) -> None:
        self.settings = settings
        self._metadata = dict(metadata)
        #: one chunk compressor and one chunk block for every file (one file is written at a
        #: time): neither is made again per file
        self._compress = compressor(COMPRESSION[settings.compression])
        self._block = chunk_block(settings.chunk_size)
        self._names_lock = threading.Lock()
        self._reserved: set[Path] = set()
        self._file: LogFile | None = None
        self._last_t: Any = None
        self._reported_drops = 0
        #: the monotonic time by which the chunk in progress is written
        self.next_flush = 0.0
        self.path: Path = Path()
        self.files: list[Path] = []
        self.files_opened = 0
        self.dropped_steps = 0
        self.dropped_events = 0
        self.steps_written = 0
        self.events_written = 0
        self.lost_steps = 0
        self.lost_events = 0
        self.state = RecorderState.OK
        self.last_error: str | None = None
        self.outage: Outage | None = None
        self.taps: list[Tap] = []

    @property
    def dropped(self) -> int:
        """Records (steps and events) not in the log so far: queue full or lost to write errors."""
        return self.dropped_steps + self.dropped_events + self.lost_steps + self.lost_events

    @property
    def lost(self) -> int:
        """Records lost to write errors (disk full, I/O error) so far."""
        return self.lost_steps + self.lost_events

    def drops_unreported(self) -> bool:
        """Whether records were dropped (queue full) since the last ``dropped`` event."""
        return self.dropped_steps + self.dropped_events > self._reported_drops

    def new_path(self) -> Path:
        """A file name in ``recorder.dir`` that no file and no earlier call has taken."""
        folder = self.settings.dir
        now, pid = time.time(), os.getpid()
        with self._names_lock:
            n = 0
            while (path := folder / log_file_name(now, pid, n)).exists() or path in self._reserved:
                n += 1
            self._reserved.add(path)
        return path

    def open_first(self) -> None:
        """Create the first file (:class:`ConfigError` when the folder cannot hold it)."""
        path = self.new_path()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self._open_raw(path)
        except OSError as exc:
            raise ConfigError(
                f"recorder.dir = {str(self.settings.dir)!r} cannot hold the log {path.name}: "
                f"{exc.strerror or exc}; "
                f"choose a writable folder (--log-dir)"
            ) from None
        self.next_flush = time.monotonic() + self.settings.flush_interval_s

    def _open_raw(self, path: Path) -> LogFile:
        """Create ``path`` with its header, metadata and channels (OSError: the disk refuses)."""
        md = dict(self._metadata)
        md["file_index"] = self.files_opened
        md["started_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        s = self.settings
        f = LogFile(
            path,
            encode_metadata(md),
            s.chunk_size,
            s.compression,
            s.rotate_s,
            s.rotate_bytes,
            self._compress,
            self._block,
        )
        with self._names_lock:  # the file exists now, which reserves its name: a service
            self._reserved.discard(path)  # that rotates for months keeps no set of them
        self.files_opened += 1
        self.files.append(path)
        if len(self.files) > KEPT_FILES:
            del self.files[1]
        self.path = path
        return f

    def tend(self, now: float, may_report: bool) -> None:
        """The housekeeping between records: a failed disk retried when due, drops reported
        (when ``may_report``: the queue has room again), a chunk closed every
        ``flush_interval_s``, the file rotated when due."""
        if self.outage is not None:
            if now >= self.outage.next_retry:
                self._resume(now)
            return
        if may_report and self.drops_unreported():
            self._guard(self._report_drops)
        f = self._file
        if now >= self.next_flush:
            if f is not None and f.unflushed:
                self._guard(f.flush, self.settings.fsync)
            self.next_flush = now + self.settings.flush_interval_s
        f = self._file
        if f is not None and (now >= f.rotate_at or f.stream.good >= f.rotate_bytes):
            del f  # no reference here keeps the old file alive while the new one is made
            self._guard(lambda: self.switch(self.new_path()))  # naming it may fail too

    def finish(self) -> None:
        """After the last record: one last try of a failed disk (so that the log says what it
        lost), the drops reported, the file finished."""
        if self.outage is not None:
            self._resume(time.monotonic())
        if self.outage is None:
            if self.drops_unreported():
                self._guard(self._report_drops)
            f = self._file
            if f is not None and self.outage is None:
                self._guard(f.finish, self.settings.fsync)

    def take(self, kind: int, payload: Any, ns: int) -> None:
        """One record off the queue: written, or counted as lost while the disk refuses it."""
        out = self.outage
        if out is not None:
            if kind == STEP:
                out.lose_step(payload.get("t"))
                self.lost_steps += 1
            elif kind == EVENT:
                out.lose_event()
                self.lost_events += 1
            return
        if kind == STEP:
            self._guard(self._write_step, payload, ns)
        elif kind == EVENT:
            self._guard(self._write_event, payload, ns)
        else:
            self._guard(self.switch, payload)

    def _guard(self, op: Callable[..., None], *args: Any) -> None:
        """Run a write, ``op(*args)``; an OSError starts an outage (the file cut back to its
        last complete record). The file is known by its path, not held: a rotation under the
        guard frees the old file before it makes the new one."""
        f = self._file
        if f is None:
            current, writes = None, 0
        else:
            current, writes = f.path, f.stream.writes
            del f
        try:
            op(*args)
        except OSError as exc:
            f = self._file  # still the file the write began in (a rotation's old one)?
            if f is not None and f.path == current:
                f.written_after_error(writes)
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        """The disk refused a write: the file cut and closed, its unwritten chunk counted as
        lost, an outage begun."""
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
        self.last_error = f"{errno.errorcode.get(exc.errno or 0, 'OSError')}: {exc.strerror or exc}"
        now = time.monotonic()
        self.outage = Outage(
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
        out = self.outage
        assert out is not None
        path = self.new_path()
        try:
            f = self._open_raw(path)
        except OSError as exc:
            path.unlink(missing_ok=True)
            self.last_error = (
                f"{errno.errorcode.get(exc.errno or 0, 'OSError')}: {exc.strerror or exc}"
            )
            out.next_retry = now + self.settings.retry_interval_s
            return
        self._file, self.outage = f, None
        self.state = RecorderState.OK
        event = out.resumed_event(path.name, self.dropped, now)
        self._guard(self._write_event, event, time.time_ns())
        if self.outage is None:
            self._guard(f.flush, self.settings.fsync)
        if self.outage is None:
            log.warning(
                "recorder: logging resumed in %s after losing %d record(s) (%s)",
                path,
                out.lost,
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

    def switch(self, path: Path) -> None:
        """Finish the current file and continue in ``path``, each file naming the other.

        The old file is freed before the new one is made, so that the new file's index and
        records take the old one's memory again instead of more of the writer's heap."""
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
        previous = f.path.name
        self._file = f = None
        self._file = self._open_raw(path)
        self._write_event(
            {
                "kind": "rotate",
                "message": f"continues {previous}",
                "t": None,
                "previous": previous,
            },
            time.time_ns(),
        )
