"""The daemon's stderr, written by a thread of its own.

A daemon's stderr is a pipe to whoever reads it: the journal, a terminal, the script that
started it. A reader that stops reading (a script that reads only at the end, a paused
terminal, a stuck journal) leaves the pipe full after 64 KiB, and a write to it then blocks
until it reads again. Written from the service's event loop, one log line then held the
control socket, the live view and the metrics: no request was answered, not even ``stop``.

So the log lines (and the status line) go to a bounded queue that a writer thread empties
onto stderr: a reader that stops reading stops only that thread. When the queue is full a
line is dropped and counted, and the next line written is preceded by one saying how many
were lost. At the end the writer gets :data:`FLUSH_S` to write what is queued.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterator
from typing import TextIO

from daemon import sched

__all__ = ["StderrWriter", "QueuedHandler", "queued_logging", "QUEUE_LINES", "FLUSH_S"]

#: lines the queue holds while stderr is not read (more are dropped and counted)
QUEUE_LINES = 1000
#: at the end, how long the writer gets to write the lines still queued (s)
FLUSH_S = 5.0


class StderrWriter:
    """Writes text to ``stream`` (default: ``sys.stderr`` at the time of each write) from a
    thread of its own; :meth:`write` never waits. ``dropped`` counts the lines lost to a
    full queue."""

    def __init__(self, stream: TextIO | None = None, size: int = QUEUE_LINES) -> None:
        self._stream = stream
        self._queue: queue.Queue[tuple[int, str | None]] = queue.Queue(size)
        self._lock = threading.Lock()
        self._unreported = 0  # dropped since the last line queued
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="tankd-stderr", daemon=True)
        self._thread.start()

    def write(self, text: str) -> None:
        """Queue ``text``; dropped (and counted) if the queue is full."""
        with self._lock:
            try:
                self._queue.put_nowait((self._unreported, text))
            except queue.Full:
                self._unreported += 1
                self.dropped += 1
            else:
                self._unreported = 0

    def close(self, timeout: float = FLUSH_S) -> None:
        """Let the writer write what is queued, for up to ``timeout`` s, and end it."""
        deadline = time.monotonic() + timeout
        with self._lock:
            lost, self._unreported = self._unreported, 0
        with contextlib.suppress(queue.Full):
            self._queue.put((lost, None), timeout=timeout)
        self._thread.join(max(0.0, deadline - time.monotonic()))

    def _run(self) -> None:
        sched.name_thread()
        while True:
            lost, text = self._queue.get()
            out = self._stream or sys.stderr
            with contextlib.suppress(OSError, ValueError):  # stderr closed: nothing to tell
                if lost:
                    out.write(f"tankd: {lost} log line(s) dropped here: stderr was not read\n")
                if text is not None:
                    out.write(text)
                out.flush()
            if text is None:
                return


class QueuedHandler(logging.Handler):
    """A logging handler that formats a record on the caller's thread and hands the line to a
    :class:`StderrWriter`."""

    def __init__(self, writer: StderrWriter) -> None:
        super().__init__()
        self.writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.writer.write(self.format(record) + "\n")
        except Exception:
            self.handleError(record)


@contextlib.contextmanager
def queued_logging(fmt: str) -> Iterator[StderrWriter]:
    """The process's log at INFO through a :class:`StderrWriter` (as ``logging.basicConfig``
    does for stderr: nothing is added if the root logger has handlers already); the writer
    is closed, after what is queued, on leaving."""
    writer = StderrWriter()
    root = logging.getLogger()
    handler: QueuedHandler | None = None
    if not root.handlers:
        handler = QueuedHandler(writer)
        handler.setFormatter(logging.Formatter(fmt))
        root.addHandler(handler)
        root.setLevel(logging.INFO)
    try:
        yield writer
    finally:
        if handler is not None:
            root.removeHandler(handler)
        writer.close()
