"""The MCAP writer of tankd's logs: a message costs one ``struct.pack`` into the chunk.

``mcap.writer.Writer`` builds each message as a record object and writes it field by field
through a ``BytesIO``; at one message per control step that Python is most of what the log
costs a fast run. Here the message records of a chunk are packed straight into one
``bytearray`` and the message index is kept as flat lists; everything written once per chunk
or once per file (chunk index, statistics, schemas, channels, metadata, summary, footer) is
encoded by mcap's own record classes. The file is standard MCAP 0 with the same layout as
``mcap.writer.Writer`` makes (summary with schemas, channels, statistics, chunk and metadata
indexes, summary offsets and the footer's CRC; chunk CRCs), so every MCAP reader reads it.

The stream is written in whole record groups: each ``write`` ends on a record boundary (the
header, a metadata record, a schema or channel, a chunk with its message indexes, the
summary with the footer). A file cut after any complete ``write`` is a readable MCAP prefix,
which is what the recorder's recovery from a full disk relies on.
"""

from __future__ import annotations

import struct
import zlib
from array import array
from collections.abc import Callable, Iterable, Iterator
from typing import Protocol

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["MAGIC", "Stream", "McapWriter", "Compress", "compressor", "chunk_block"]

MAGIC = b"\x89MCAP0\r\n"

#: a Message record's opcode and length, then channel id, sequence, log and publish time
_MESSAGE = struct.Struct("<BQHIQQ")
#: what a Message record's length counts besides its data
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
_OP_MESSAGE = int(Opcode.MESSAGE)
#: a Chunk record up to its compression string: opcode, length, start, end, size, CRC
_CHUNK = struct.Struct("<BQQQQI")
#: a Message Index record up to its entries: opcode, length, channel id, entries' length
_MESSAGE_INDEX = struct.Struct("<BQHI")
#: room in the chunk's block past ``chunk_size`` for the record that ends a chunk
_SPARE = 4096
#: the fields of a chunk's row in the flat chunk index: start and end time, offset, length,
#: message indexes' length, compressed and uncompressed size, number of channels
_ROW = 8


def _encode(record: McapRecord) -> bytes:
    """One record's bytes, encoded by mcap's own record class."""
    b = RecordBuilder()
    record.write(b)
    return b.end()


#: a chunk compression: the chunk's records in, the compressed bytes out
Compress = Callable[[memoryview], bytes]


def compressor(name: str) -> Compress:
    """The chunk compression ``name`` (as MCAP names it: "zstd", "lz4" or "" for none).

    A zstd compressor holds one compression context (its work space, about a megabyte) for
    every chunk it compresses; a caller that writes file after file (the recorder) keeps one
    and hands it to each :class:`McapWriter`, so that the context is not freed and made
    again at every file.
    """
    if name == "zstd":
        return zstandard.ZstdCompressor(level=1).compress
    if name == "lz4":
        import lz4.frame  # imported only when chosen

        return lz4.frame.compress
    if name == "":
        return bytes
    raise ValueError(f"unknown MCAP chunk compression {name!r}; choose zstd, lz4 or ''")


def chunk_block(chunk_size: int) -> bytearray:
    """A block to build chunks of ``chunk_size`` in (:class:`McapWriter`'s ``block``).

    A caller that writes file after file (the recorder) keeps one, as it keeps its
    compressor: a block made per file is freed at each rotation while the next file's is
    made, which leaves the allocator a hole of a chunk's size in the writer thread's heap
    and grows it by as much at a rotation.
    """
    return bytearray(chunk_size + _SPARE)


class Stream(Protocol):
    """What the writer needs of a file: ``write`` of whole record groups and ``tell``."""

    def write(self, data: bytes, /) -> int: ...

    def tell(self) -> int: ...


class McapWriter:
    """Writes one chunked, indexed MCAP file to ``stream``.

    Use: :meth:`start`, then :meth:`add_metadata`, :meth:`register_schema` and
    :meth:`register_channel`, then :meth:`add_message` (a chunk is written once it holds more
    than ``chunk_size`` bytes, and at :meth:`flush`), and :meth:`finish` once. Schemas and
    channels are written at the top level of the data section, where a reader of a file cut
    short finds them before any chunk. ``compress``, if given, is the ``compression``'s
    compressor to use (:func:`compressor`), else the writer makes its own; ``block``, if
    given, the block to build chunks in (:func:`chunk_block` of ``chunk_size``, used by one
    writer at a time), else the writer makes its own.
    """

    def __init__(
        self,
        stream: Stream,
        chunk_size: int = 1024 * 1024,
        compression: str = "zstd",
        compress: Compress | None = None,
        block: bytearray | None = None,
    ):
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = compression
        self._compress = compress if compress is not None else compressor(compression)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata: list[MetadataIndex] = []
        #: the chunk index, kept flat until the summary makes its records: per chunk the
        #: :data:`_ROW` fields, and its channels' message index offsets as (channel id,
        #: offset) pairs in ``_chunk_offsets``; a file that runs for minutes holds two
        #: growing buffers, not a record object and a dict for each of its chunks
        self._chunk_rows = array("Q")
        self._chunk_offsets = array("Q")
        #: messages written per channel (in chunks on the stream)
        self._counts: dict[int, int] = {}
        #: the chunk's records, in one block made once and refilled for every chunk (a chunk
        #: ends at the first record past ``chunk_size``): not a buffer grown anew from empty
        #: at each chunk, which leaves a trail of freed blocks of every size in the heap
        if block is not None and len(block) < chunk_size + _SPARE:
            raise ValueError(
                f"a chunk block of {len(block)} bytes is too small for chunk_size {chunk_size}: "
                f"make it with chunk_block({chunk_size})"
            )
        self._buf = block if block is not None else chunk_block(chunk_size)
        self._new_chunk()

    def _new_chunk(self) -> None:
        #: the chunk's length in the buffer, and per channel its message index as
        #: (log time, offset) pairs
        self._n = 0
        self._index: dict[int, list[int]] = {}
        self._t0 = 1 << 64
        self._t1 = -1

    def start(self, profile: str = "", library: str = "") -> None:
        """The magic and the Header record."""
        self._stream.write(MAGIC + _encode(Header(profile, library)))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record (indexed in the summary)."""
        offset = self._stream.tell()
        record = _encode(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._metadata.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A Schema record; returns its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._stream.write(_encode(schema))
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """A Channel record; returns its id (1, 2, ...)."""
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._stream.write(_encode(channel))
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """One Message record into the chunk in progress (written once the chunk is full)."""
        buf, n = self._buf, self._n
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, n)
        start = n + _MESSAGE.size  # n <= chunk_size: the record's head fits in the block
        end = start + len(data)
        _MESSAGE.pack_into(
            buf,
            n,
            _OP_MESSAGE,
            _MESSAGE_FIELDS + len(data),
            channel_id,
            sequence,
            log_time,
            publish_time,
        )
        buf[start:end] = data  # past the block's end (a large message) the block grows
        self._n = end
        if log_time < self._t0:
            self._t0 = log_time
        if log_time > self._t1:
            self._t1 = log_time
        if end > self._chunk_size:
            self.flush()

    def flush(self) -> None:
        """Write the chunk in progress, if it holds a message: one write of the Chunk record
        and its Message Index records."""
        size = self._n
        if not size:
            return
        # the chunk's records are compressed and summed where they are, and the Chunk record
        # and its indexes joined once: the writer's thread allocates no copy of the chunk
        with memoryview(self._buf) as whole, whole[:size] as data:
            compressed = self._compress(data)
            crc = zlib.crc32(data)
        name = self._compression.encode()
        head = _CHUNK.pack(
            Opcode.CHUNK,
            8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(compressed),
            self._t0,
            self._t1,
            size,
            crc,
        )
        parts = (head, struct.pack("<I", len(name)), name, struct.pack("<Q", len(compressed)))
        chunk_length = sum(map(len, parts)) + len(compressed)
        offset = self._stream.tell()
        indexes, offsets = self._message_indexes(offset + chunk_length)
        self._stream.write(b"".join((*parts, compressed, indexes)))
        self._chunk_rows.extend(
            (
                self._t0,
                self._t1,
                offset,
                chunk_length,
                len(indexes),
                len(compressed),
                size,
                len(offsets),
            )
        )
        for channel_id, at in offsets.items():
            self._chunk_offsets.extend((channel_id, at))
        for channel_id, entries in self._index.items():
            self._counts[channel_id] += len(entries) // 2  # (log time, offset) pairs
        self._new_chunk()

    def _message_indexes(self, at: int) -> tuple[bytes, dict[int, int]]:
        """The chunk's Message Index records (one per channel, in channel order) written from
        offset ``at``, and each one's offset."""
        parts: list[bytes] = []
        offsets: dict[int, int] = {}
        pos = at
        for channel_id in sorted(self._index):
            entries = self._index[channel_id]
            body = struct.pack(f"<{len(entries)}Q", *entries)
            record = (
                _MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), channel_id, len(body))
                + body
            )
            offsets[channel_id] = pos
            parts.append(record)
            pos += len(record)
        return b"".join(parts), offsets

    def finish(self) -> None:
        """The last chunk, the Data End, the summary, the summary offsets, the Footer and the
        closing magic (one write after the chunk). The stream stays open."""
        self.flush()
        head = _encode(DataEnd(0))
        start = self._stream.tell() + len(head)
        groups: list[tuple[Opcode, Iterable[McapRecord]]] = [
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [self._statistics()]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes()),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata),
        ]
        b = RecordBuilder()
        offsets = []
        for opcode, records in groups:
            group_start = b.count
            for record in records:
                record.write(b)
            offsets.append(SummaryOffset(opcode, start + group_start, b.count - group_start))
        offsets_start = start + b.count
        for offset in offsets:
            offset.write(b)
        summary = b.end()
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, start, offsets_start),
            zlib.crc32(summary),
        )
        footer = Footer(summary_start=start, summary_offset_start=offsets_start, summary_crc=crc)
        self._stream.write(head + summary + _encode(footer) + MAGIC)

    def _chunk_indexes(self) -> Iterator[ChunkIndex]:
        """The Chunk Index records, one at a time from the flat rows."""
        rows, pairs, at = self._chunk_rows, self._chunk_offsets, 0
        for i in range(0, len(rows), _ROW):
            t0, t1, offset, length, index_length, compressed, size, n = rows[i : i + _ROW]
            yield ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=offset,
                chunk_length=length,
                message_index_offsets={pairs[j]: pairs[j + 1] for j in range(at, at + 2 * n, 2)},
                message_index_length=index_length,
                compression=self._compression,
                compressed_size=compressed,
                uncompressed_size=size,
            )
            at += 2 * n

    def _statistics(self) -> Statistics:
        """The file's Statistics record, from the channels' counts and the chunk indexes."""
        rows = self._chunk_rows
        return Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts={k: v for k, v in self._counts.items() if v},
            chunk_count=len(rows) // _ROW,
            message_count=sum(self._counts.values()),
            message_end_time=max(rows[1::_ROW], default=0),
            message_start_time=min(rows[0::_ROW], default=0),
            metadata_count=len(self._metadata),
            schema_count=len(self._schemas),
        )
