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
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import FOOTER_SIZE, make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from daemon.config import ConfigError
from daemon.logs.schema import EVENT_TOPIC, METADATA_NAME, SCHEMA_VERSION, STEP_TOPIC, decode_metadata

__all__ = ["LogError", "Log", "read_log"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
#: the Data End record's opcode; the Footer record: opcode, length, summary start, summary
#: offset start, summary CRC
_DATA_END = 0x0F
_FOOTER = struct.Struct("<BQQQI")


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
    #: the damaged parts of the file (a chunk that fails its CRC or does not decompress,
    #: messages the summary counts but no intact chunk holds), one line each; empty: intact
    damage: list[str] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        """Whether part of the file is damaged (its records there are lost, the rest read)."""
        return bool(self.damage)

    def describe_damage(self) -> str:
        """One paragraph on a damaged log: what is lost and where."""
        return (
            f"{self.path}: damaged log: {'; '.join(self.damage)}; read {self.records} records "
            f"({len(self.steps)} steps, {len(self.events)} events) from the intact parts"
        )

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


def _parse_record(data: bytes) -> list[Any]:
    """The records of one complete top-level record (a chunk's messages, its CRC checked);
    raises :class:`_Damaged` naming what is wrong with it."""
    try:
        record = next(StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True).records)
        return breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
    except (McapError, struct.error, ValueError, EOFError, StopIteration) as exc:
        raise _Damaged(str(exc) or type(exc).__name__) from None
    except Exception as exc:  # a chunk's decompressor names its own errors
        if type(exc).__module__.split(".")[0] not in ("zstandard", "lz4", "zstd"):
            raise
        raise _Damaged(f"it does not decompress ({exc})") from None


class _Damaged(Exception):
    """A record that is complete but cannot be read: its bytes were changed."""


def _stream_records(data: bytes, finished: bool) -> tuple[list[Any], int, list[str]]:
    """Every record of an unfinished file up to the cut, the cut's byte offset, and the
    damaged records before it (and the last one too in a ``finished`` file).

    Each top-level record is parsed on its own. A crash leaves its last record incomplete
    (or a complete one that does not read, the end of the file not written): the cut. A
    record that does not read with intact records after it was damaged after it was
    written: it is reported and skipped, and reading goes on after it.
    """
    out: list[Any] = []
    cut = MAGIC_SIZE
    bad: list[tuple[int, int, str]] = []
    for start, end in _scan_complete_records(data):
        if data[start] == _DATA_END:  # the summary follows: its records repeat the data's
            break
        try:
            records = _parse_record(data[start:end])
        except _Damaged as exc:
            bad.append((start, end, str(exc)))
            continue
        out.extend(records)
        cut = end
    if bad and bad[-1][0] >= cut and not finished:  # nothing intact after it: the cut
        bad.pop()
    return (
        out,
        cut,
        [f"the record at byte {a} ({b - a} bytes) does not read: {r}" for a, b, r in bad],
    )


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


def _has_footer(fh: Any) -> bool:
    """Whether the file ends with the MCAP magic: it was finished (a cut file does not)."""
    fh.seek(0, io.SEEK_END)
    if fh.tell() < 2 * MAGIC_SIZE + FOOTER_SIZE:
        return False
    fh.seek(-MAGIC_SIZE, io.SEEK_END)
    return bool(fh.read(MAGIC_SIZE) == _MAGIC)


def _read_finished(fh: Any, damage: list[str]) -> list[Any] | None:
    """Metadata, schemas, channels and messages of a finished file, chunk by chunk through
    its summary's chunk index; None when the summary does not read (``damage`` says why).

    Each chunk is read and checked (its CRC, its decompression) on its own: a damaged one is
    listed in ``damage`` and skipped, and the messages the summary counts that no intact
    chunk gave are counted there too.
    """
    crc_error = _summary_crc_error(fh)
    if crc_error:
        damage.append(crc_error)
        return None
    fh.seek(0)
    reader = make_reader(fh)
    try:
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
    except (McapError, struct.error, ValueError, EOFError, KeyError) as exc:
        damage.append(f"its summary or metadata index does not read ({exc or type(exc).__name__})")
        return None
    if summary is None:  # finished without a summary: the data section is all there is
        return None
    records: list[Any] = [*metadata, *summary.schemas.values(), *summary.channels.values()]
    messages = 0
    for index in summary.chunk_indexes:
        fh.seek(index.chunk_start_offset)
        data = fh.read(index.chunk_length)
        try:
            chunk = _parse_record(data) if len(data) == index.chunk_length else None
        except _Damaged as exc:
            chunk = None
            damage.append(
                f"the chunk at byte {index.chunk_start_offset} ({index.chunk_length} bytes) does "
                f"not read: {exc}"
            )
        if chunk is not None:
            found = [r for r in chunk if isinstance(r, Message)]
            records += found
            messages += len(found)
    expected = summary.statistics.message_count if summary.statistics is not None else messages
    if messages < expected:
        damage.append(f"{expected - messages} of the {expected} messages it holds are lost")
    elif messages > expected:
        damage.append(f"its chunks hold {messages} messages and its summary counts {expected}")
    return records


def _summary_crc_error(fh: Any) -> str | None:
    """What is wrong with a finished file's summary section by its footer's CRC (None: it
    matches, or the writer left the CRC out)."""
    fh.seek(-(MAGIC_SIZE + _FOOTER.size), io.SEEK_END)
    footer_at = fh.tell()
    opcode, _, start, _, crc = _FOOTER.unpack(fh.read(_FOOTER.size))
    if opcode != 0x02:
        return "its footer does not read"
    if crc == 0 or start == 0:  # no CRC, or no summary
        return None
    if not MAGIC_SIZE <= start <= footer_at:
        return f"its footer places the summary at byte {start}, outside the file"
    fh.seek(start)
    covered = fh.read(footer_at + _FOOTER.size - 4 - start)  # up to the CRC field itself
    if zlib.crc32(covered) != crc:
        return f"its summary (bytes {start} to {footer_at}) fails its CRC"
    return None


def read_log(path: str | Path) -> Log:
    """Read one tankd log, finished or unfinished.

    Raises :class:`LogError` for a missing, empty or non-MCAP file, a file without tankd
    metadata, or a log of another format version than
    :data:`~daemon.logs.schema.SCHEMA_VERSION`.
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
            damage: list[str] = []
            finished = _has_footer(fh)
            records = _read_finished(fh, damage) if finished else None
            log = Log(path=path, metadata={}, steps=[], events=[], complete=finished, size=size)
            if records is None:
                fh.seek(0)
                records, cut, more = _stream_records(fh.read(), finished)
                damage += more
                if not finished:
                    log.cut_offset = cut
            log.damage = damage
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
