"""The MT-BOARD codec: round trips, the spec's byte layout, and garbage that must never crash a
decoder.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import mtboard as mb
from drivers.base import ProtocolError
from drivers.mtboard_calibration import Calibration, duty_to_volts, volts_to_duty
from drivers.mtboard_stream import Rejected, ReplyDecoder, RequestDecoder

duty = st.integers(0, mb.DUTY_MAX)
flags = st.integers(0, 0x7F)
count = st.integers(0, mb.COUNT_MAX)
byte7 = st.integers(0, 0x7F)

requests = st.one_of(
    st.just(mb.IdentRequest()),
    st.builds(mb.SetRequest, duty, flags),
    st.just(mb.ReadRequest()),
    st.builds(mb.SetReadRequest, duty, flags),
    st.just(mb.StopRequest()),
    st.builds(mb.WatchdogRequest, st.integers(0, mb.WATCHDOG_MAX_MS)),
    st.just(mb.InfoRequest()),
)
replies = st.one_of(
    st.builds(
        mb.IdentReply,
        st.binary(min_size=5, max_size=5).map(lambda b: bytes(x & 0x7F for x in b)),
        byte7,
        byte7,
    ),
    st.builds(mb.AckReply, byte7),
    st.builds(
        mb.DataReply, st.integers(0, mb.SEQ_MODULO - 1), st.tuples(count, count, count), duty, byte7
    ),
    st.builds(mb.ErrorReply, byte7),
    st.builds(mb.InfoReply, byte7, st.integers(0, mb.PERIOD_MAX_US)),
)


def test_spec_layout_of_a_data_reply() -> None:
    # sequence 300 = 0b10_0101100 -> 0x02 0x2C; count 100000 = 0x06 0x0D 0x20; duty 8847 -> 0x45
    # 0x0F
    frame = mb.DataReply(300, (100000, 120000, 1), 8847, 0b0101).encode()
    assert len(frame) == 16 and frame[0] == 0x82
    assert frame[1:3] == bytes([0x02, 0x2C])
    assert frame[3:6] == bytes([0x06, 0x0D, 0x20])
    assert frame[12:14] == bytes([0x45, 0x0F])
    assert frame[14] == 0b0101
    assert frame[15] == sum(frame[:15]) & 0x7F
    assert all(b < 0x80 for b in frame[1:])


def test_spec_layout_of_info() -> None:
    # docs/protocol.md 1.1: INFO request 0x86 alone; reply 0x86, flags, period 21-bit (µs),
    # checksum: 6 bytes.
    # 10000 µs = 0 * 2^14 + 78 * 2^7 + 16
    assert mb.InfoRequest().encode() == bytes([0x86, 0x86 & 0x7F])
    frame = mb.InfoReply(0x01, 10000).encode()
    assert frame == bytes([0x86, 0x01, 0x00, 0x4E, 0x10, (0x86 + 0x01 + 0x4E + 0x10) & 0x7F])
    info = mb.parse_reply(frame)
    assert isinstance(info, mb.InfoReply) and info.lockstep and info.period_us == 10000
    real = mb.parse_reply(bytes([0x86, 0x00, 0x00, 0x00, 0x00, 0x06]))
    assert isinstance(real, mb.InfoReply) and not real.lockstep and real.period_us == 0
    # reserved flag bits are carried but do not make a board lock-step
    assert not mb.InfoReply(0x7E, 10000).lockstep
    assert mb.parse_request(bytes([0x86, 0x06])) == mb.InfoRequest()
    assert mb.RequestCode.INFO == 0x86 and (mb.PROTOCOL_MAJOR, mb.PROTOCOL_MINOR) == (1, 1)


@pytest.mark.parametrize(
    "frame, length",
    [
        (mb.IdentReply(), 9),
        (mb.InfoReply(1, 10000), 6),
        (mb.AckReply(0), 3),
        (mb.DataReply(0, (1, 2, 3), 0, 0), 16),
        (mb.ErrorReply(1), 3),
    ],
)
def test_reply_lengths_follow_the_spec(frame: mb.Reply, length: int) -> None:
    assert len(frame.encode()) == length


@pytest.mark.parametrize(
    "frame, length",
    [
        (mb.IdentRequest(), 2),
        (mb.SetRequest(1, 1), 5),
        (mb.ReadRequest(), 2),
        (mb.SetReadRequest(1, 1), 5),
        (mb.StopRequest(), 2),
        (mb.WatchdogRequest(500), 4),
        (mb.InfoRequest(), 2),
    ],
)
def test_request_lengths_follow_the_spec(frame: mb.Request, length: int) -> None:
    assert len(frame.encode()) == length


@given(requests)
def test_request_round_trip(req: mb.Request) -> None:
    raw = req.encode()
    assert mb.parse_request(raw) == req
    assert RequestDecoder().feed(raw) == [req]


@given(replies)
def test_reply_round_trip(rep: mb.Reply) -> None:
    raw = rep.encode()
    assert mb.parse_reply(raw) == rep
    assert ReplyDecoder().feed(raw) == [rep]


@given(st.lists(replies, min_size=1, max_size=8), st.data())
def test_reply_stream_in_arbitrary_chunks(reps: list[mb.Reply], data: st.DataObject) -> None:
    raw = b"".join(r.encode() for r in reps)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(raw)), max_size=10)))
    dec = ReplyDecoder()
    out: list[object] = []
    prev = 0
    for c in [*cuts, len(raw)]:
        out += dec.feed(raw[prev:c])
        prev = c
    assert out == reps
    assert dec.stats.dropped() == 0 and dec.stats.garbage_bytes == 0


@settings(max_examples=300)
@given(st.binary(max_size=400))
def test_garbage_never_raises(garbage: bytes) -> None:
    for dec in (ReplyDecoder(), RequestDecoder()):
        items = dec.feed(garbage)
        for it in items:
            # anything that comes out is either a rejection or a frame that re-encodes to its bytes
            assert isinstance(it, Rejected) or it.encode() in garbage


@settings(max_examples=300)
@given(st.lists(st.tuples(st.binary(max_size=30), replies), min_size=1, max_size=6))
def test_valid_frames_after_garbage_are_found(chunks: list[tuple[bytes, mb.Reply]]) -> None:
    # garbage followed by a code byte interrupting it: every valid frame must still come out, in
    # order
    dec = ReplyDecoder()
    found: list[object] = []
    for garbage, rep in chunks:
        found += [x for x in dec.feed(garbage) if not isinstance(x, Rejected)]
        found += [x for x in dec.feed(rep.encode()) if not isinstance(x, Rejected)]
    it = iter(found)
    assert all(any(x == rep for x in it) for _, rep in chunks)  # a subsequence, in order


@given(replies, st.integers(0, 15), st.integers(1, 0x7F))
def test_a_corrupted_checksum_drops_the_frame_and_is_counted(
    rep: mb.Reply, pos: int, delta: int
) -> None:
    raw = bytearray(rep.encode())
    raw[-1] = (raw[-1] + delta) & 0x7F
    dec = ReplyDecoder()
    out = dec.feed(bytes(raw) + rep.encode())
    assert out == [Rejected(mb.ErrorCode.BAD_CHECKSUM, bytes(raw)), rep]
    assert dec.stats.bad_checksum == 1
    assert dec.feed(bytes(raw)) == [Rejected(mb.ErrorCode.BAD_CHECKSUM, bytes(raw))]  # alone, too


def test_truncated_frame_is_dropped_and_the_next_code_starts_a_frame() -> None:
    good = mb.DataReply(5, (1, 2, 3), 4, 1).encode()
    dec = ReplyDecoder()
    assert dec.feed(good[:7] + good) == [mb.DataReply(5, (1, 2, 3), 4, 1)]
    assert dec.stats.truncated == 1


def test_direction_matters() -> None:
    # 0x81 is SET to a board (5 bytes) and ACK to a host (3 bytes)
    ack = mb.AckReply(1).encode()
    assert ReplyDecoder().feed(ack) == [mb.AckReply(1)]
    dec = RequestDecoder()
    assert dec.feed(ack) == [] and dec.pending == 3
    assert RequestDecoder().feed(bytes([0xFF])) == [Rejected(mb.ErrorCode.UNKNOWN_CODE, b"\xff")]


def test_typed_errors_for_whole_frames() -> None:
    with pytest.raises(mb.FrameLengthError):
        mb.parse_reply(mb.AckReply(0).encode() + b"\x00")
    with pytest.raises(mb.ChecksumError):
        mb.parse_reply(bytes([0x81, 0x01, 0x00]))
    with pytest.raises(mb.UnknownCodeError):
        mb.parse_reply(bytes([0x90, 0x10]))
    with pytest.raises(mb.UnknownCodeError):
        mb.parse_request(bytes([0xFF, 0x01, 0x00]))
    for exc in (mb.FrameLengthError, mb.ChecksumError, mb.UnknownCodeError, mb.ValueRangeError):
        assert issubclass(exc, ProtocolError)


@pytest.mark.parametrize(
    "build",
    [
        lambda: mb.SetReadRequest(mb.DUTY_MAX + 1, 1),
        lambda: mb.SetRequest(-1, 1),
        lambda: mb.SetRequest(0, 0x80),
        lambda: mb.WatchdogRequest(16384),
        lambda: mb.DataReply(0, (mb.COUNT_MAX + 1, 0, 0), 0, 0),
        lambda: mb.DataReply(mb.SEQ_MODULO, (0, 0, 0), 0, 0),
        lambda: mb.IdentReply(b"MTAN"),
        lambda: mb.InfoReply(0x80, 0),
        lambda: mb.InfoReply(1, mb.PERIOD_MAX_US + 1),
        lambda: volts_to_duty(1.01),
        lambda: volts_to_duty(-0.1),
        lambda: volts_to_duty(math.nan),
    ],
)
def test_out_of_range_values_are_rejected(build) -> None:  # type: ignore[no-untyped-def]  # build is a pytest fixture
    with pytest.raises(mb.ValueRangeError):
        build()


@given(st.floats(0.0, 1.0))
def test_duty_round_trip(u: float) -> None:
    d = volts_to_duty(u)
    assert 0 <= d <= mb.DUTY_MAX
    assert abs(duty_to_volts(d) - u) <= 0.5 / mb.DUTY_MAX + 1e-15
    assert volts_to_duty(duty_to_volts(d)) == d


def test_clamp_limits_in_duty() -> None:
    assert volts_to_duty(0.54) == round(0.54 * 16383) == 8847
    assert volts_to_duty(1.0) == 16383


@given(st.tuples(*[st.floats(0.0, 0.35)] * 3))
def test_counts_round_trip(h: tuple[float, float, float]) -> None:
    cal = Calibration()
    c = cal.to_counts(h)
    assert all(1 <= x <= mb.COUNT_MAX for x in c)
    back = cal.to_metres(c)
    assert np.all(np.abs(back - np.asarray(h)) <= 0.5 * np.asarray(cal.gains) + 1e-12)
    assert cal.to_counts(back) == c


def test_reference_calibration_and_dead_sensor() -> None:
    cal = Calibration()
    assert cal.to_counts((0.0, 0.0, 0.0)) == (100000, 120000, 90000)
    assert cal.to_metres((200000, 120000, 90000))[0] == pytest.approx(0.1)
    h = cal.to_metres((0, 130000, 90000))
    assert math.isnan(h[0]) and h[1] == pytest.approx(0.011)
    with pytest.raises(ValueError, match="gain of channel 2"):
        Calibration(gains=(1e-6, 0.0, 1e-6))


def test_sequence_distance_wraps() -> None:
    assert mb.seq_distance(16383, 0) == 1
    assert mb.seq_distance(5, 5) == 0
    assert mb.seq_distance(5, 4) == 16383
