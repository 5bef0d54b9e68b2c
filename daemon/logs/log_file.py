"""One MCAP log file being written: its channels over a disk stream that knows what is on disk.

:class:`_DiskStream` writes each record the MCAP writer hands over with unbuffered
``os.write`` calls and keeps the offset of the last complete one, so that after a write
error the file can be cut back to a valid MCAP prefix. :class:`LogFile` is the open file
with its schemas and channels, counting the records not yet in a chunk on disk.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding

from daemon import __version__
from daemon.logs.mcapwrite import Compress, McapWriter
from daemon.logs.schema import (
    EVENT_SCHEMA_JSON,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    METADATA_NAME,
    STEP_SCHEMA_JSON,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    encode_json,
)

__all__ = ["LogFile", "COMPRESSION"]

#: chunk compressions, by ``recorder.compression``'s names, as MCAP names them
COMPRESSION = {"zstd": "zstd", "lz4": "lz4", "none": ""}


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


class LogFile:
    """One open MCAP file with its channels, rotated at ``rotate_s`` of age or ``rotate_bytes``
    (0: never); its chunks built in ``block`` and compressed by ``compress`` (the
    ``compression``'s), both kept by the recorder for all its files (made here when not
    given)."""

    def __init__(
        self,
        path: Path,
        metadata: dict[str, str],
        chunk_size: int,
        compression: str,
        rotate_s: float = 0.0,
        rotate_bytes: int = 0,
        compress: Compress | None = None,
        block: bytearray | None = None,
    ) -> None:
        self.path = path
        self.stream = _DiskStream(path)
        try:
            self._start(metadata, chunk_size, compression, compress, block)
        except BaseException:
            self.stream.close()
            raise
        #: the file is rotated at this monotonic time or at this size (inf: never)
        self.rotate_at = time.monotonic() + rotate_s if rotate_s else math.inf
        self.rotate_bytes = rotate_bytes or math.inf
        #: records handed to the writer that are not yet in a chunk on disk, the steps among
        #: them, and the plant time of the first of those steps
        self.pending = 0
        self.pending_steps = 0
        self.pending_t_first: Any = None
        self.flush(fsync=False)

    def _start(
        self,
        metadata: dict[str, str],
        chunk_size: int,
        compression: str,
        compress: Compress | None,
        block: bytearray | None,
    ) -> None:
        self.writer = McapWriter(
            self.stream,
            chunk_size=chunk_size,
            compression=COMPRESSION[compression],
            compress=compress,
            block=block,
        )
        self.writer.start(profile="", library=f"tankd {__version__}")
        self.writer.add_metadata(METADATA_NAME, metadata)
        step_schema = self.writer.register_schema(
            STEP_SCHEMA_NAME, SchemaEncoding.JSONSchema, STEP_SCHEMA_JSON
        )
        event_schema = self.writer.register_schema(
            EVENT_SCHEMA_NAME, SchemaEncoding.JSONSchema, EVENT_SCHEMA_JSON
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
