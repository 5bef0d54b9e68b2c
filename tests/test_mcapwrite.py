"""tankd's MCAP writer, checked by mcap's own reader and against mcap's own writer.

The reference is the ``mcap`` package: its seeking reader (summary, chunk and message
indexes, CRCs validated), its stream reader (record by record, as replay reads a file cut
short) and its ``Writer``, whose file of the same messages must read back the same.
"""

from __future__ import annotations

import io
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from daemon.logs.mcapwrite import MAGIC, McapWriter

_MCAP_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": None}

#: (channel index 0 or 1, log time, data, sequence)
_messages = st.lists(
    st.tuples(
        st.integers(0, 1),
        st.integers(0, 2**63),
        st.binary(max_size=300),
        st.integers(0, 2**32 - 1),
    ),
    max_size=120,
)


class _Stream:
    """A file in memory that remembers where each write ended."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ends: list[int] = []

    def write(self, data: bytes) -> int:
        n = self.buf.write(data)
        self.ends.append(self.buf.tell())
        return n

    def tell(self) -> int:
        return self.buf.tell()


def _write(writer: Any, messages: list[tuple[int, int, bytes, int]]) -> None:
    writer.start(profile="p", library="test")
    writer.add_metadata("tankd", {"config": "{}", "k": "v"})
    schema = writer.register_schema("S", "jsonschema", b'{"type": "object"}')
    channels = [
        writer.register_channel("/a", "json", schema),
        writer.register_channel("/b", "json", schema, {"m": "1"}),
    ]
    for i, (c, t, data, seq) in enumerate(messages):
        writer.add_message(channels[c], log_time=t, data=data, publish_time=t + i, sequence=seq)
    writer.finish()


def _ours(messages: list[tuple[int, int, bytes, int]], compression: str, chunk: int) -> _Stream:
    s = _Stream()
    _write(McapWriter(s, chunk_size=chunk, compression=compression), messages)
    return s


def _as_tuples(messages: Any) -> list[tuple[int, int, int, int, bytes]]:
    return [(m.channel_id, m.log_time, m.publish_time, m.sequence, m.data) for m in messages]


@settings(max_examples=60, deadline=None)
@given(
    messages=_messages,
    compression=st.sampled_from(["zstd", "lz4", ""]),
    chunk=st.integers(0, 2000),
)
def test_the_seeking_reader_reads_every_message_index_and_statistic(
    messages: list[tuple[int, int, bytes, int]], compression: str, chunk: int
) -> None:
    data = _ours(messages, compression, chunk).buf.getvalue()
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None
    stats = summary.statistics
    assert stats is not None
    expected = [(c + 1, t, t + i, seq, d) for i, (c, t, d, seq) in enumerate(messages)]
    in_file_order = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    assert _as_tuples(in_file_order) == expected
    # log-time order goes through the chunk index times and the message indexes
    by_time = [m for _, _, m in reader.iter_messages(log_time_order=True)]
    assert sorted(_as_tuples(by_time)) == sorted(expected)
    assert [m.log_time for m in by_time] == sorted(t for _, t, _, _ in messages)
    on_b = reader.iter_messages(topics=["/b"], log_time_order=False)
    assert _as_tuples(m for _, _, m in on_b) == [e for e in expected if e[0] == 2]
    counts = {c + 1: sum(1 for m in messages if m[0] == c) for c in (0, 1)}
    assert stats.message_count == len(messages)
    assert stats.channel_message_counts == {k: v for k, v in counts.items() if v}
    assert (stats.schema_count, stats.channel_count, stats.metadata_count) == (1, 2, 1)
    if messages:
        times = [t for _, t, _, _ in messages]
        assert (stats.message_start_time, stats.message_end_time) == (min(times), max(times))
    assert stats.chunk_count == len(summary.chunk_indexes)
    assert [m.metadata for m in reader.iter_metadata()] == [{"config": "{}", "k": "v"}]
    assert summary.channels[2].metadata == {"m": "1"}


@settings(max_examples=30, deadline=None)
@given(messages=_messages, compression=st.sampled_from(["zstd", "lz4", ""]))
def test_the_file_reads_back_as_mcaps_own_writer_file_of_the_same_messages(
    messages: list[tuple[int, int, bytes, int]], compression: str
) -> None:
    theirs = io.BytesIO()
    kind = _MCAP_COMPRESSION[compression]
    _write(Writer(theirs, chunk_size=700, compression=kind or CompressionType.NONE), messages)
    ours = _ours(messages, compression, 700).buf
    ra, rb = make_reader(io.BytesIO(ours.getvalue())), make_reader(io.BytesIO(theirs.getvalue()))
    sa, sb = ra.get_summary(), rb.get_summary()
    assert sa is not None and sb is not None and sa.statistics and sb.statistics
    assert sa.schemas == sb.schemas and sa.channels == sb.channels
    skip = {"chunk_count"}  # mcap's first chunk also holds the schema and channel records
    assert {k: v for k, v in vars(sa.statistics).items() if k not in skip} == {
        k: v for k, v in vars(sb.statistics).items() if k not in skip
    }
    for order in (False, True):
        got = [m for _, _, m in ra.iter_messages(log_time_order=order)]
        want = [m for _, _, m in rb.iter_messages(log_time_order=order)]
        assert _as_tuples(got) == _as_tuples(want)


@settings(max_examples=30, deadline=None)
@given(messages=_messages, compression=st.sampled_from(["zstd", ""]))
def test_a_file_cut_after_any_write_streams_as_a_prefix_of_the_messages(
    messages: list[tuple[int, int, bytes, int]], compression: str
) -> None:
    """What the recorder's recovery from a full disk relies on: each write a whole record
    group, so every cut at a write's end leaves records the stream reader reads entirely."""
    s = _ours(messages, compression, 400)
    data = s.buf.getvalue()
    expected = [(c + 1, t, t + i, seq, d) for i, (c, t, d, seq) in enumerate(messages)]
    for end in s.ends:
        last = end - len(MAGIC) if end == len(data) else end  # the file ends with the magic
        assert _record_ends(data, last)[-1] == last  # the write ended on a record boundary
        records = list(
            StreamReader(io.BytesIO(data[:end]), skip_magic=False, validate_crcs=True).records
            if end == len(data)
            else _prefix_records(data[:end])
        )
        got = _as_tuples(r for r in records if isinstance(r, Message))
        assert got == expected[: len(got)]
        if any(isinstance(r, Message) for r in records):
            kinds = {type(r) for r in records}
            assert {Schema, Channel, Metadata} <= kinds  # found before the first chunk
    assert data.endswith(MAGIC) and data.startswith(MAGIC)


def _record_ends(data: bytes, limit: int) -> list[int]:
    """Where each top-level record ends, by the opcode-and-length framing of MCAP, up to
    ``limit`` (the magic is the first "record")."""
    ends, pos = [len(MAGIC)], len(MAGIC)
    while pos + 9 <= limit:
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        pos += 9 + length
        ends.append(pos)
    return ends


def _prefix_records(data: bytes) -> list[Any]:
    """The records of an unfinished file: the stream reader until the data runs out."""
    out: list[Any] = []
    reader = StreamReader(io.BytesIO(data), skip_magic=False, validate_crcs=True).records
    try:
        for record in reader:
            out.append(record)
    except EndOfFile:  # the cut: after the last whole record, where the next one would start
        pass
    return out


def test_an_unknown_compression_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="'brotli'"):
        McapWriter(_Stream(), compression="brotli")


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_messages_larger_than_the_chunk_block_are_written_whole(compression: str) -> None:
    # the chunk's block holds chunk_size and 4 KiB more: these messages overflow it (the
    # block grows), land in it after a large one, and end chunks; mcap's reader, with the
    # CRCs checked, must read each back as it was given
    sizes = [10, 9000, 5, 30_000, 4100, 3, 4096, 100_000, 7]
    messages = [(i % 2, 1000 + i, bytes([i]) * n, i) for i, n in enumerate(sizes)]
    data = _ours(messages, compression, 1024).buf.getvalue()
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    got = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    assert _as_tuples(got) == [(c + 1, t, t + i, s, d) for i, (c, t, d, s) in enumerate(messages)]


def test_a_chunk_block_too_small_for_the_chunk_size_is_refused() -> None:
    with pytest.raises(ValueError, match=r"chunk_block\(4096\)"):
        McapWriter(_Stream(), chunk_size=4096, block=bytearray(4096))
