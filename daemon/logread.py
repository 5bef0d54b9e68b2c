"""Reading tankd logs: MCAP files finished or cut by a crash (the first part of ``tankd replay``).

A finished log is read with mcap's seeking reader (summary and index). An unfinished one
(the process was killed, the disk filled up) has no summary: it is streamed record by
record up to the cut, the end of the last complete record, and :class:`Log` says how many
records were recovered and at which byte offset the cut is.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import FOOTER_SIZE, make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from daemon.config import ConfigError
from daemon.logschema import EVENT_TOPIC, METADATA_NAME, SCHEMA_VERSION, STEP_TOPIC, decode_metadata

__all__ = ["LogError", "Log", "read_log"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")


class LogError(ConfigError):
    """A file that replay cannot read as a tankd log (exit code 2); the message says why."""


@dataclass
class Log:
    """One log read back.

    Attributes:
        path: the file.
        metadata: the decoded ``tankd`` metadata (``config``, ``design_hash``, ``versions``, ...).
        steps: the ``/tank/step`` records in file order.
        events: the ``/tank/event`` records in file order.
        complete: whether the file was finished (has its summary).
        size: file size in bytes.
        cut_offset: for an unfinished file, the byte offset where the readable part ends.
        schemas, channels: the MCAP schema and channel records (for ``--recover``).
        messages: the raw messages (channel id, log time, publish time, sequence, data).
    """

    path: Path
    metadata: dict[str, Any]
    steps: list[dict[str, Any]]
    events: list[dict[str, Any]]
    complete: bool
    size: int
    cut_offset: int | None = None
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    messages: list[Message] = field(default_factory=list)
    raw_metadata: dict[str, str] = field(default_factory=dict)

    @property
    def records(self) -> int:
        """Messages read (steps and events)."""
        return len(self.steps) + len(self.events)

    def describe_cut(self) -> str:
        """One line on an unfinished log: what was recovered and where the cut is."""
        return (
            f"{self.path}: unfinished log (no summary): recovered {self.records} records "
            f"({len(self.steps)} steps, {len(self.events)} events) up to byte offset "
            f"{self.cut_offset} of {self.size} (the cut; "
            f"{self.size - (self.cut_offset or 0)} bytes after it unreadable)"
        )


def _scan_complete_records(data: bytes) -> Iterator[tuple[int, int]]:
    """``(offset, end)`` of each complete top-level record after the magic, in order."""
    pos = MAGIC_SIZE
    while pos + _RECORD_HEADER.size <= len(data):
        _, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > len(data):
            return
        yield pos, end
        pos = end


def _stream_records(data: bytes) -> tuple[list[Any], int]:
    """Every record of an unfinished file up to the cut, and the cut's byte offset.

    Each top-level record is parsed on its own, so a record that was only partly written
    (or whose chunk does not decompress) ends the readable part at its own offset.
    """
    out: list[Any] = []
    cut = MAGIC_SIZE
    for start, end in _scan_complete_records(data):
        try:
            record = next(
                StreamReader(io.BytesIO(data[start:end]), skip_magic=True, emit_chunks=True).records
            )
            records = breakup_chunk(record) if isinstance(record, Chunk) else [record]
        except (McapError, struct.error, ValueError, EOFError):
            break
        except Exception as exc:  # a chunk's decompressor names its own errors
            if type(exc).__module__.split(".")[0] not in ("zstandard", "lz4", "zstd"):
                raise
            break
        out.extend(records)
        cut = end
    return out, cut


def _check_header(path: Path, data_head: bytes, size: int) -> None:
    if size == 0:
        raise LogError(
            f"{path} is empty (0 bytes): not a tankd log; give an MCAP file written by tankd run"
        )
    if not data_head.startswith(_MAGIC):
        raise LogError(
            f"{path} is not an MCAP file (it does not start with the MCAP magic); "
            "give a tankd .mcap log"
        )


def _read_finished(fh: Any) -> list[Any] | None:
    """Metadata, schemas, channels and messages through the seeking reader; None without a
    footer."""
    fh.seek(0, io.SEEK_END)
    if fh.tell() < 2 * MAGIC_SIZE + FOOTER_SIZE:
        return None
    fh.seek(-MAGIC_SIZE, io.SEEK_END)
    if fh.read(MAGIC_SIZE) != _MAGIC:
        return None
    fh.seek(0)
    reader = make_reader(fh)
    try:
        summary = reader.get_summary()
    except (McapError, struct.error, ValueError, EOFError):
        return None
    records: list[Any] = list(reader.iter_metadata())
    if summary is not None:
        records += [*summary.schemas.values(), *summary.channels.values()]
        records += [m for _, _, m in reader.iter_messages(log_time_order=False)]
    else:  # finished without a summary: the reader scans the data section
        fh.seek(0)
        records += [
            r for r in StreamReader(fh).records if isinstance(r, (Schema, Channel, Message))
        ]
    return records


def read_log(path: str | Path) -> Log:
    """Read one tankd log, finished or unfinished.

    Raises :class:`LogError` for a missing, empty or non-MCAP file, a file without tankd
    metadata, or a log of another format version than
    :data:`~daemon.logschema.SCHEMA_VERSION`.
    """
    path = Path(path)
    log, records = _read_records(path)
    for rec in records:
        if isinstance(rec, Metadata):
            if rec.name == METADATA_NAME:
                log.raw_metadata = dict(rec.metadata)
        elif isinstance(rec, Schema):
            log.schemas.append(rec)
        elif isinstance(rec, Channel):
            log.channels.append(rec)
        elif isinstance(rec, Message):
            log.messages.append(rec)
    log.metadata = _metadata(log)
    _decode_messages(log)
    return log


def _read_records(path: Path) -> tuple[Log, list[Any]]:
    """The file's records (through the seeking reader, else streamed up to the cut) and an
    empty :class:`Log` saying which."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            _check_header(path, fh.read(len(_MAGIC)), size)
            fh.seek(0)
            records = _read_finished(fh)
            log = Log(
                path=path, metadata={}, steps=[], events=[], complete=records is not None, size=size
            )
            if records is None:
                fh.seek(0)
                records, log.cut_offset = _stream_records(fh.read())
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror or exc}") from None
    return log, records


def _metadata(log: Log) -> dict[str, Any]:
    """The decoded ``tankd`` metadata; :class:`LogError` when it is missing, damaged or of
    another format version."""
    path, raw = log.path, log.raw_metadata
    if not raw and not log.complete:
        raise LogError(
            f"{path} is cut before its '{METADATA_NAME}' metadata record ({log.size} bytes "
            f"readable up to offset {log.cut_offset}): nothing to recover"
        )
    if not raw:
        raise LogError(
            f"{path} has no '{METADATA_NAME}' metadata record: it is an MCAP file but not a "
            "tankd log"
        )
    try:
        metadata = decode_metadata(raw)
    except ValueError as exc:
        raise LogError(f"{path}: {exc}") from None
    version = metadata.get("schema_version")
    if version != SCHEMA_VERSION:
        tankd = metadata.get("versions", {}).get("tankd", "?")
        raise LogError(
            f"{path} is a log of format version {version!r}; this tankd reads version "
            f"{SCHEMA_VERSION}. Analyse it with the tankd version that wrote it ({tankd})"
        )
    return metadata


def _decode_messages(log: Log) -> None:
    """The step and event messages as records, in file order."""
    topics = {c.id: c.topic for c in log.channels}
    sinks = {STEP_TOPIC: log.steps, EVENT_TOPIC: log.events}
    for i, m in enumerate(log.messages):
        sink = sinks.get(topics.get(m.channel_id, ""))
        if sink is not None:
            try:
                sink.append(json.loads(m.data))
            except ValueError as exc:
                raise LogError(
                    f"{log.path}: message {i} on {topics[m.channel_id]} is not valid JSON "
                    f"({exc}): the file is damaged"
                ) from None
