"""MCAP recorder: one record per control step, written on its own thread from a bounded queue.

The control loop hands over records with :meth:`Recorder.step` and :meth:`Recorder.event`,
which never wait for the disk: they append a reference to a bounded queue and return. A
writer thread encodes the records as JSON (:mod:`daemon.logs.schema`), writes them to an MCAP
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
:class:`~daemon.logs.log_file._DiskStream`, which knows the offset of the last complete record on disk. When a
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

The parts: the settings (:mod:`daemon.logs.recorder_settings`), the queue and the thread
(here), the writer that takes the records off the queue (:mod:`daemon.logs.recorder_writer`),
the file it writes (:mod:`daemon.logs.log_file`) and a write error's outage
(:mod:`daemon.logs.recorder_outage`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from daemon import sched
from daemon.logs.recorder_settings import WAIT_QUEUE_SIZE, RecorderSettings
from daemon.logs.recorder_writer import EVENT, ROTATE, STEP, RecorderState, Tap, Writer
from daemon.logs.schema import EVENT_KINDS

__all__ = ["Recorder", "BATCH"]

log = logging.getLogger(__name__)

#: longest sleep of the writer thread when the queue is empty (s)
_POLL_S = 0.02
#: records the writer takes at a time: the thread before it lets the loop have the
#: interpreter lock again; inline, the steps queued before the caller writes them
BATCH = 32


class Recorder:
    """Writes step records and events to MCAP files on a thread of its own (or inline).

    ``metadata`` is what the ``tankd`` metadata record holds: ``config`` (the full
    configuration as a mapping), ``design_hash`` (str or None) and optionally ``versions``
    (filled in when missing); see :func:`daemon.logs.schema.encode_metadata`.
    ``heap_reserve``: bytes of C heap the writer thread faults in when it starts
    (:func:`daemon.sched.reserve_heap`; the service's ``service.heap_reserve_kb``).

    Attributes:
        path: the file being written (the newest one after a rotation).
        files: the files this recorder has opened, oldest first: all of them, or past
            :data:`~daemon.logs.recorder_writer.KEPT_FILES` the first and the newest.
        files_opened: how many files it has opened.
        dropped: records (steps and events) not in the log: the queue was full, or a write
            error lost them (``lost``).
        steps_written, events_written: records the writer thread has handed to the file
            (those of a chunk that a write error then lost are taken back off).
        state: :class:`RecorderState`; ``last_error`` the latest write error's text.
        error: the exception that stopped the writer thread, if one did.
        taps: callables given each written message (see the module's docstring).
    """

    def __init__(
        self, settings: RecorderSettings, metadata: dict[str, Any], heap_reserve: int = 0
    ) -> None:
        self.settings = settings
        self.heap_reserve = heap_reserve
        self._queue: deque[tuple[int, Any, int]] = deque()
        self._wait = settings.when_full == "wait"
        # A caller that waits for room gains nothing from a long queue (it is held back to
        # the writer's pace either way), and each queued record holds memory: keep it short.
        self._size = (
            min(settings.queue_size, WAIT_QUEUE_SIZE) if self._wait else settings.queue_size
        )
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        #: inline: the caller writes the queue once it holds this many records
        self._batch = min(BATCH, self._size)
        self._inline: threading.Lock | None = None
        self._opened = False
        self._closing = False
        self._running = False
        self._writer = Writer(settings, metadata)
        self.error: BaseException | None = None

    @property
    def path(self) -> Path:
        return self._writer.path

    @property
    def files(self) -> list[Path]:
        return self._writer.files

    @property
    def files_opened(self) -> int:
        return self._writer.files_opened

    @property
    def taps(self) -> list[Tap]:
        return self._writer.taps

    @property
    def state(self) -> RecorderState:
        return self._writer.state

    @property
    def last_error(self) -> str | None:
        return self._writer.last_error

    @property
    def dropped_steps(self) -> int:
        """Steps dropped because the queue was full (the service adds the ring's to them)."""
        return self._writer.dropped_steps

    @dropped_steps.setter
    def dropped_steps(self, n: int) -> None:
        self._writer.dropped_steps = n

    @property
    def dropped_events(self) -> int:
        """Events dropped because the queue was full (the service adds the ring's to them)."""
        return self._writer.dropped_events

    @dropped_events.setter
    def dropped_events(self, n: int) -> None:
        self._writer.dropped_events = n

    @property
    def steps_written(self) -> int:
        return self._writer.steps_written

    @property
    def events_written(self) -> int:
        return self._writer.events_written

    @property
    def lost_steps(self) -> int:
        return self._writer.lost_steps

    @property
    def lost_events(self) -> int:
        return self._writer.lost_events

    @property
    def dropped(self) -> int:
        """Records (steps and events) not in the log so far: queue full or lost to write errors."""
        return self._writer.dropped

    @property
    def lost(self) -> int:
        """Records lost to write errors (disk full, I/O error) so far."""
        return self._writer.lost

    def health(self) -> dict[str, Any]:
        """The recorder's state for the status reply (plain JSON types)."""
        w = self._writer
        out = w.outage
        return {
            "state": w.state.value,
            "lost": w.lost,
            "queue_full_drops": w.dropped_steps + w.dropped_events,
            "last_error": w.last_error,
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
        self._writer.open_first()
        self._opened = self._running = True
        if inline:
            self._inline = threading.Lock()
        else:
            self._thread = threading.Thread(target=self._run, name="tankd-recorder", daemon=True)
            self._thread.start()
            self._started.wait()  # its heap reserved before the loop hands it a record
        return self.path

    def step(self, record: dict[str, Any]) -> bool:
        """Queue one ``/tank/step`` record; False (counted in ``dropped``) if the queue is full."""
        if not self._room():
            self._writer.dropped_steps += 1
            return False
        self._queue.append((STEP, record, time.time_ns()))
        if self._inline is not None and len(self._queue) >= self._batch:
            self._drain()
        return True

    def event(self, kind: str, message: str, **fields: Any) -> bool:
        """Queue one ``/tank/event`` (``kind`` from :data:`~daemon.logs.schema.EVENT_KINDS`).

        ``t`` may be given among ``fields``; without it the event takes the ``t`` of the
        last step written. False (and counted) if the queue is full.
        """
        if kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {kind!r}; choose one of {', '.join(EVENT_KINDS)}")
        if not self._room():
            self._writer.dropped_events += 1
            return False
        payload = {"kind": kind, "message": message, "t": fields.pop("t", None), **fields}
        self._queue.append((EVENT, payload, time.time_ns()))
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
        path = self._writer.new_path()
        self._queue.append((ROTATE, path, time.time_ns()))  # past the bound: never dropped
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

    # -- the writer thread -----------------------------------------------------------

    def _run(self) -> None:
        q, w = self._queue, self._writer
        try:
            sched.name_thread()
            sched.reserve_heap(self.heap_reserve)
            self._started.set()
            while True:
                if q:
                    for _ in range(min(len(q), BATCH)):
                        w.take(*q.popleft())
                    time.sleep(
                        0
                    )  # a point where the loop thread, if it waits, takes the interpreter lock
                elif self._closing:
                    break
                else:
                    time.sleep(max(0.0, min(_POLL_S, w.next_flush - time.monotonic())))
                self._tend()
            w.finish()
        except BaseException as exc:  # keep the loop alive: it sees step() fail and can read .error
            self._stopped(exc)
        finally:
            self._running = False
            self._started.set()  # open() never waits on a writer that failed to start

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
                self._tend()
                while q:
                    self._writer.take(*q.popleft())
                if finish:
                    self._writer.finish()
            except Exception as exc:
                self._stopped(exc)

    def _stopped(self, exc: BaseException) -> None:
        self.error = exc
        self._running = False
        log.exception("the recorder's writer stopped")

    def _tend(self) -> None:
        """The writer's housekeeping; drops are reported once the queue is at most half full."""
        self._writer.tend(time.monotonic(), len(self._queue) <= self._size // 2)
