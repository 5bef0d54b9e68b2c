"""The firmware's protocol core (firmware/core, host build) against the Python codec.

The firmware and :mod:`drivers.mtboard` are two implementations of one protocol page. The
streams below (whole requests, garbage, corrupted checksums, frames cut by a code byte, in
arbitrary chunks) go to the firmware's core; what it answers must be, byte for byte, what
:class:`mtboard.RequestDecoder` says the stream holds, answered by a board written here
from the protocol page (:class:`PageBoard`). The counts are checked against the sensor
formula in floating point, the watchdog and the overflow switch against the page's rules.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import mtboard as mb
from drivers.avrsim import FRONTEND, build
from drivers.mtboard_calibration import Calibration
from drivers.mtboard_stream import Rejected, RequestDecoder

requests = st.one_of(
    st.just(mb.IdentRequest()),
    st.builds(mb.SetRequest, st.integers(0, mb.DUTY_MAX), st.integers(0, 0x7F)),
    st.just(mb.ReadRequest()),
    st.builds(mb.SetReadRequest, st.integers(0, mb.DUTY_MAX), st.integers(0, 0x7F)),
    st.just(mb.StopRequest()),
    st.builds(mb.WatchdogRequest, st.integers(0, mb.WATCHDOG_MAX_MS)),
    st.just(mb.InfoRequest()),
)
SUM_FULL = 16 * 1024


class Firmware:
    """The host build of the firmware core (libmtboard-host.so) through ctypes."""

    def __init__(self) -> None:
        lib = ctypes.CDLL(str(build("host")))
        lib.fw_feed.argtypes = [
            ctypes.c_char_p,
            ctypes.c_int,
            ctypes.c_uint32,
            ctypes.c_char_p,
            ctypes.c_int,
        ]
        lib.fw_poll.argtypes = [ctypes.c_uint32]
        lib.fw_set_inputs.argtypes = [ctypes.c_uint16] * 3 + [ctypes.c_int]
        lib.fw_pump.argtypes = [ctypes.POINTER(ctypes.c_int)]
        lib.fw_count.argtypes = [ctypes.c_int, ctypes.c_uint16]
        lib.fw_count.restype = ctypes.c_uint32
        self.lib = lib

    def reset(
        self, sums: tuple[int, int, int] = (4000, 5000, 6000), overflow: bool = False
    ) -> None:
        self.inputs(sums, overflow)
        self.lib.fw_reset()

    def inputs(self, sums: tuple[int, int, int], overflow: bool = False) -> None:
        self.lib.fw_set_inputs(*sums, int(overflow))

    def feed(self, data: bytes, now_ms: int = 0) -> bytes:
        out = ctypes.create_string_buffer(4096)
        n = self.lib.fw_feed(data, len(data), now_ms, out, len(out))
        assert n <= len(out)
        return out.raw[:n]

    def poll(self, now_ms: int) -> None:
        self.lib.fw_poll(now_ms)

    def pump(self) -> tuple[int, bool]:
        on = ctypes.c_int()
        duty = self.lib.fw_pump(ctypes.byref(on))
        return int(duty), bool(on.value)

    def lamp(self) -> bool:
        return bool(self.lib.fw_lamp())

    def count(self, channel: int, s: int) -> int:
        return int(self.lib.fw_count(channel, s))


@pytest.fixture(scope="module")
def fw() -> Firmware:
    return Firmware()


def expected_count(channel: int, s: int) -> int:
    """The count of an oversampled sum, from the sensor's transfer in floating point."""
    f = FRONTEND
    v = s * f["vref"] / SUM_FULL
    if not f["v_min"] <= v <= f["v_max"]:
        return 0
    h = (v - f["v_zero"]) / f["v_per_m"]
    cal = Calibration()
    return max(1, round(h / cal.gains[channel] + cal.biases[channel]))


@dataclass
class PageBoard:
    """A board written from the protocol page, over frames the Python codec found."""

    counts: tuple[int, int, int]
    overflow: bool = False
    duty: int = 0
    enable: bool = False
    seq: int = 0

    def status(self) -> int:
        st = 1 if self.enable else 0
        st |= 4 if self.overflow else 0
        st |= 8 if 0 in self.counts else 0
        return st

    def answer(self, item: mb.Request | Rejected) -> mb.Reply:
        if isinstance(item, Rejected):
            return mb.ErrorReply(item.reason)
        if isinstance(item, (mb.SetRequest, mb.SetReadRequest)):
            self.duty, self.enable = item.duty, item.enable
        if isinstance(item, mb.StopRequest):
            self.duty, self.enable = 0, False
        if isinstance(item, mb.IdentRequest):
            return mb.IdentReply(mb.MAGIC, 1, 1)
        if isinstance(item, mb.InfoRequest):
            return mb.InfoReply(0, 0)  # a real-time board
        if isinstance(item, (mb.ReadRequest, mb.SetReadRequest)):
            reply = mb.DataReply(self.seq, self.counts, self.duty, self.status())
            self.seq = (self.seq + 1) % mb.SEQ_MODULO
            return reply
        return mb.AckReply(self.status())


def corrupt(frame: bytes, delta: int) -> bytes:
    """The frame with a wrong checksum."""
    return frame[:-1] + bytes([(frame[-1] + delta) & 0x7F])


pieces = st.one_of(
    requests.map(lambda r: r.encode()),
    st.binary(max_size=12),  # garbage: data bytes, codes, unknown codes
    st.tuples(requests, st.integers(1, 0x7F)).map(lambda x: corrupt(x[0].encode(), x[1])),
    st.tuples(requests, st.integers(0, 4)).map(lambda x: x[0].encode()[: x[1]]),  # cut short
)
sums = st.integers(0, SUM_FULL - 16)


@settings(max_examples=300, deadline=None)
@given(st.lists(pieces, max_size=25), st.tuples(sums, sums, sums), st.booleans(), st.data())
def test_any_stream_is_answered_as_the_page_and_the_python_codec_say(
    fw: Firmware, chunks: list[bytes], s: tuple[int, int, int], overflow: bool, data: st.DataObject
) -> None:
    stream = b"".join(chunks)
    fw.reset(s, overflow)
    got = b""
    i = 0
    while i < len(stream):  # the stream in arbitrary chunks, as a UART delivers it
        n = data.draw(st.integers(1, 16))
        got += fw.feed(stream[i : i + n])
        i += n
    counts = (fw.count(0, s[0]), fw.count(1, s[1]), fw.count(2, s[2]))
    ref = PageBoard(counts, overflow)
    want = b"".join(ref.answer(x).encode() for x in RequestDecoder().feed(stream))
    assert got == want
    duty, on = fw.pump()
    assert on == (ref.enable and not overflow)
    assert duty == (ref.duty if on else 0)


@given(st.integers(0, 2), sums)
def test_counts_follow_the_sensor_and_the_reference_calibration(
    fw: Firmware, channel: int, s: int
) -> None:
    want = expected_count(channel, s)
    got = fw.count(channel, s)
    if want == 0:
        assert got == 0
    else:
        assert abs(got - want) <= 2, (got, want)


def test_every_sum_at_the_sensor_range_edges_is_live_or_dead_as_its_voltage_says(
    fw: Firmware,
) -> None:
    """The dead-sensor verdict (count 0) of every sum of every channel, against the formula:
    a sum just outside the voltage range is dead, one just inside is live (the edges fall
    between two sums, 819.2 and 15564.8)."""
    wrong = [
        (channel, s)
        for channel in range(3)
        for s in range(SUM_FULL - 15)
        if (fw.count(channel, s) == 0) != (expected_count(channel, s) == 0)
    ]
    assert wrong == []


EVERY_REQUEST = [
    (mb.IdentRequest(), mb.IdentReply(mb.MAGIC, 1, 1)),
    (mb.InfoRequest(), mb.InfoReply(0, 0)),
    (mb.WatchdogRequest(500), mb.AckReply(0)),
    (mb.SetRequest(9000, 1), mb.AckReply(1)),
    (mb.SetReadRequest(12000, 1), None),
    (mb.ReadRequest(), None),
    (mb.StopRequest(), mb.AckReply(0)),
]


@pytest.mark.parametrize("req, want", EVERY_REQUEST, ids=lambda x: type(x).__name__)
def test_every_request_alone(fw: Firmware, req: mb.Request, want: mb.Reply | None) -> None:
    fw.reset((8000, 8000, 8000))
    reply = mb.parse_reply(fw.feed(req.encode()))
    if want is not None:
        assert reply == want
        return
    assert isinstance(reply, mb.DataReply)
    assert reply.seq == 0 and reply.counts == tuple(expected_count(i, 8000) for i in range(3))
    enabled = isinstance(req, mb.SetReadRequest)
    assert reply.duty == (12000 if enabled else 0) and reply.status == int(enabled)


def test_pump_off_at_reset_until_the_first_enabling_set(fw: Firmware) -> None:
    fw.reset()
    assert fw.pump() == (0, False)
    fw.feed(mb.SetRequest(9000, 0).encode())  # a duty without the enable flag
    assert fw.pump() == (0, False)
    fw.feed(mb.SetRequest(9000, 1).encode())
    assert fw.pump() == (9000, True)
    assert mb.parse_reply(fw.feed(mb.StopRequest().encode())) == mb.AckReply(0)
    assert fw.pump() == (0, False)


def test_watchdog_stops_the_pump_after_its_timeout_and_the_next_set_clears_it(
    fw: Firmware,
) -> None:
    fw.reset()
    fw.feed(mb.WatchdogRequest(100).encode(), now_ms=0)
    fw.feed(mb.SetRequest(9000, 1).encode(), now_ms=50)
    fw.poll(150)  # exactly the timeout: not yet
    assert fw.pump() == (9000, True) and not fw.lamp()
    fw.poll(151)
    assert fw.pump() == (0, False) and fw.lamp()
    ack = mb.parse_reply(fw.feed(mb.ReadRequest().encode(), now_ms=160))
    assert isinstance(ack, mb.DataReply) and ack.status == 0b10 and ack.duty == 0
    ack = mb.parse_reply(fw.feed(mb.SetRequest(9000, 1).encode(), now_ms=170))
    assert ack == mb.AckReply(0b01) and not fw.lamp() and fw.pump() == (9000, True)
    fw.feed(mb.WatchdogRequest(0).encode(), now_ms=170)  # 0 = off
    fw.poll(100_000)
    assert fw.pump() == (9000, True)


def test_overflow_switch_holds_the_pump_off_and_sets_bit_2(fw: Firmware) -> None:
    fw.reset()
    fw.feed(mb.SetRequest(9000, 1).encode())
    fw.inputs((4000, 5000, 6000), overflow=True)
    fw.poll(1)
    assert fw.pump() == (0, False)
    assert mb.parse_reply(fw.feed(mb.SetRequest(9000, 1).encode())) == mb.AckReply(0b101)
    assert fw.pump() == (0, False)
    fw.inputs((4000, 5000, 6000), overflow=False)
    fw.poll(2)
    assert fw.pump() == (9000, True)


@pytest.mark.parametrize("volts", [0.0, 0.2, 4.9, 5.0])
def test_a_sensor_outside_its_window_reads_0_with_bit_3(fw: Firmware, volts: float) -> None:
    s = min(round(volts / FRONTEND["vref"] * SUM_FULL), SUM_FULL - 16)
    fw.reset((8000, s, 8000))
    reply = mb.parse_reply(fw.feed(mb.ReadRequest().encode()))
    assert isinstance(reply, mb.DataReply)
    assert reply.counts[1] == 0 and reply.counts[0] > 0 and reply.status & 0b1000
