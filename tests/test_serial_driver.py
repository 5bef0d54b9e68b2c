"""The serial driver against the board emulator, both real: a ``tankd emulate`` process on a
pty or TCP.

Over 500 lines as one module: the driver's checks share one emulator process per test.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hil import CLAMP_DUTIES, Emulator, assert_duties_clamped

from daemon.config import ConfigError
from daemon.model import PlantParams
from drivers import mtboard as mb
from drivers.base import LinkLost, PlantTimeout, ProtocolError, SensorFault, Status
from drivers.mtboard_calibration import volts_to_duty
from drivers.mtboard_stream import Rejected, ReplyDecoder, RequestDecoder
from drivers.registry import make_driver
from drivers.serial_board import SerialBoardDriver
from drivers.serial_link import BoardRefused
from drivers.serial_open import IncompatibleBoard

P = PlantParams()


def driver(port: str, **table: object) -> SerialBoardDriver:
    """The driver on ``port``; generous timeouts unless a test sets its own (the machine may be
    loaded, and in lock-step a retry would advance the plant one extra period)."""
    table = {"reply_timeout_ms": 250.0, "cycle_budget_ms": 1000.0, **table}
    d = make_driver("serial", {"port": port, **table}, P)
    assert isinstance(d, SerialBoardDriver)
    return d


@pytest.mark.slow
def test_lifecycle_on_a_pty(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--lockstep") as emu:
        d = driver(emu.port, watchdog_ms=700)
        d.open()
        first = d.read()
        np.testing.assert_allclose(
            first.h, [0.03, 0.05, 0.05], atol=1e-6
        )  # the emulator's start levels, via counts
        us = np.linspace(0.54, 1.0, 40)
        seqs = [first.seq]
        for u in us:
            d.write(float(u))
            r = d.read()
            assert r.status & Status.PUMP_ENABLED
            seqs.append(r.seq)
        d.stop()  # STOP
        assert not d.read().status & Status.PUMP_ENABLED  # a READ after the STOP
        d.stop()  # keep-alive SET_READ(0, off)
        d.read()
        d.close()
        d.close()  # twice is safe
        reqs = emu.requests()
    assert not emu.link.is_symlink()  # the emulator removes its link when it stops
    names = [r["name"] for r in reqs]
    assert names[:4] == ["IDENT", "INFO", "WATCHDOG", "STOP"] and reqs[2]["timeout_ms"] == 700
    assert names[-1] == "STOP"
    assert d.info == mb.InfoReply(
        mb.INFO_LOCKSTEP, 10000
    )  # --lockstep at the emulator's period of 10 ms
    duties = [r["duty"] for r in reqs if r["name"] == "SET_READ" and r["enable"]]
    assert (
        duties == [volts_to_duty(float(u)) for u in us]
        and duties[0] == CLAMP_DUTIES[0]
        and duties[-1] == CLAMP_DUTIES[1]
    )
    assert assert_duties_clamped(reqs) == 41
    assert np.all(np.diff(seqs) == 1)
    assert d.counters().get("timeout", 0) == 0


def test_out_of_range_command_is_refused_before_the_wire(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--lockstep") as emu:
        d = driver(emu.port)
        d.open()
        with pytest.raises(mb.ValueRangeError, match="control range"):
            d.write(0.3)
        d.close()
        assert assert_duties_clamped(emu.requests()) == 0


def test_a_board_of_another_protocol_major_is_refused(tmp_path: Path) -> None:
    with Emulator(tmp_path, config="[emulator]\nprotocol_major = 2\nprotocol_minor = 3\n") as emu:
        d = driver(emu.port)
        with pytest.raises(IncompatibleBoard, match=r"protocol 2\.3.*speaks 1\.x"):
            d.open()
        assert [r["name"] for r in emu.requests()] == ["IDENT"]  # nothing else was sent to it


@pytest.mark.slow
def test_a_board_that_hears_nothing_times_out_on_open(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--faults", "deaf") as emu:
        d = driver(emu.port, open_timeout_ms=50, open_retries=1)
        with pytest.raises(PlantTimeout, match="no valid reply to IDENT after 2 attempt"):
            d.open()


def test_bad_configuration_names_the_key() -> None:
    with pytest.raises(ConfigError, match="driver.serial.port is not set"):
        make_driver("serial", {}, P)
    with pytest.raises(ConfigError, match="driver.serial.watchdog_ms"):
        make_driver("serial", {"port": "x", "watchdog_ms": 20000}, P)
    with pytest.raises(ConfigError, match="unknown key"):
        make_driver("serial", {"port": "x", "baudrate": 9600}, P)
    d = make_driver("serial", {"port": "x", "watchdog_ms": 15}, P)
    with pytest.raises(ConfigError, match="two loop periods"):
        d.open()


@pytest.mark.slow
def test_dead_sensor_is_a_fault_never_a_level(tmp_path: Path) -> None:
    # board time advances 10 ms per SET_READ: channel 2 is dead from cycle 20 for 10 cycles
    with Emulator(tmp_path, "--lockstep", "--faults", "dead=2@0.2+0.1") as emu:
        d = driver(emu.port)
        d.open()
        d.read()
        faults = []
        for k in range(40):
            d.write(0.7)
            try:
                r = d.read()
                assert np.all(np.isfinite(r.h)) and not r.status & Status.SENSOR_FAULT
            except SensorFault as exc:
                assert exc.channels == (2,) and "H2" in str(exc)
                assert (
                    exc.reading is not None
                    and np.isnan(exc.reading.h[1])
                    and np.isfinite(exc.reading.h[0])
                )
                faults.append(k)
        d.close()
    assert faults == list(range(19, 29))
    assert d.counters()["sensor_fault"] == 1  # one rising edge, logged once


@pytest.mark.slow
@pytest.mark.parametrize(
    "spec, kinds",
    [
        ("garbage=0.3", {"garbage"}),
        ("checksum=0.2", {"bad_checksum"}),
        ("drop=0.1", {"timeout"}),
        ("delay=0.1:60", {"timeout"}),
    ],
)
def test_link_faults_are_survived_and_counted(tmp_path: Path, spec: str, kinds: set[str]) -> None:
    with Emulator(tmp_path, "--lockstep", "--faults", f"seed=4,{spec}") as emu:
        d = driver(emu.port, reply_timeout_ms=20, retries=2, cycle_budget_ms=100)
        d.open()
        d.read()
        ok = failed = 0
        for _ in range(150):
            try:
                d.write(0.8)
                d.read()
                ok += 1
            except PlantTimeout:
                failed += 1
        d.close()
        reqs = emu.requests()
    c = d.counters()
    assert kinds <= set(c), c
    assert ok >= 140, (ok, failed, c)
    assert assert_duties_clamped(reqs) >= 150
    if spec.startswith(("drop", "delay")):
        assert (
            c["seq_jump"] >= 1 or c.get("stale_bytes", 0) >= 1
        )  # the missed or late replies were noticed


@pytest.mark.slow
@pytest.mark.parametrize("where", ["pty", "tcp"])
def test_unplug_raises_link_lost_then_reconnects_in_the_background(
    tmp_path: Path, where: str
) -> None:
    with Emulator(tmp_path, "--lockstep", "--faults", "unplug@0.5+0.6", where=where) as emu:
        d = driver(emu.port, reconnect_min_ms=50, reconnect_max_ms=200)
        d.open()
        d.read()
        lost_at = None
        for _ in range(200):
            try:
                d.write(0.75)
                d.read()
            except LinkLost:
                lost_at = time.monotonic()
                break
        assert lost_at is not None
        while_lost = []
        # the loop's safe state: stop() each cycle, which raises at once without touching the port
        while True:
            try:
                d.stop()
                d.read()
                break
            except LinkLost as exc:
                while_lost.append(str(exc))
                assert time.monotonic() - lost_at < 60, (
                    "no reconnect"
                )  # a hang guard, not a timing claim
                time.sleep(0.01)
        d.write(0.75)
        d.read()
        d.close()
        reqs = emu.requests()
    c = d.counters()
    assert c["link_lost"] == 1 and c["reconnected"] == 1
    # while the link was down, stop() raised before any I/O (no port to wait on), not after a
    # failed write
    assert while_lost and all("reconnecting in the background" in m for m in while_lost), while_lost
    names = [r["name"] for r in reqs]
    assert names.count("IDENT") == 2 and names.count("WATCHDOG") == 2  # reopened from scratch
    assert assert_duties_clamped(reqs) > 50


@pytest.mark.slow
def test_tcp_with_nodelay(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--lockstep", where="tcp") as emu:
        assert emu.port.startswith("socket://127.0.0.1:")
        d = driver(emu.port)
        d.open()
        link = d._link
        assert link is not None
        sock = link.port._socket  # type: ignore[attr-defined]  # only socket:// ports have one
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        d.read()
        for _ in range(20):
            d.write(0.6)
            d.read()
        d.close()
        names = [r["name"] for r in emu.requests()]
    assert names[0] == "IDENT" and names[-1] == "STOP" and names.count("SET_READ") == 20


@pytest.mark.slow
def test_board_watchdog_stops_the_pump_when_the_host_goes_quiet(tmp_path: Path) -> None:
    with Emulator(tmp_path) as emu:  # real time
        d = driver(emu.port, watchdog_ms=200)
        d.open()
        d.read()
        d.write(0.9)
        d.read()
        trip = emu.wait_for("watchdog", timeout=5)
        assert trip["timeout_ms"] == 200 and trip["after_ms"] >= 200
        # the next host sees the trip and the pump off
        d.stop()
        r = d.read()
        assert not r.status & Status.PUMP_ENABLED
        d.close()
    assert d.counters()["watchdog_tripped"] == 1


class ScriptedBoard:
    """A minimal board of someone else's making on a real pty: ``answer(request)`` gives the
    bytes to send."""

    def __init__(self, tmp: Path, answer) -> None:  # type: ignore[no-untyped-def]  # any callable
        import os
        import threading
        import tty

        self.master, slave = os.openpty()
        tty.setraw(slave)
        self._slave = slave
        self.port = str(tmp / "scripted")
        os.symlink(os.ttyname(slave), self.port)
        self.answer = answer
        self.seen: list[mb.Request] = []
        self._stop = False
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        import os
        import select

        dec = RequestDecoder()
        while not self._stop:
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if ready:
                for req in dec.feed(os.read(self.master, 4096)):
                    assert not isinstance(req, Rejected)
                    self.seen.append(req)
                    os.write(self.master, self.answer(req))

    def close(self) -> None:
        import os

        self._stop = True
        self._thread.join()
        os.close(self.master)
        os.close(self._slave)


def test_a_board_written_from_the_spec_by_someone_else(tmp_path: Path) -> None:
    # its sequence starts anywhere and wraps, it precedes replies with noise, answers
    # one SET_READ with ERROR 1 (as if the request had been corrupted) and reports protocol 1.7
    state = {"seq": mb.SEQ_MODULO - 2, "errors": 0}

    def answer(req: mb.Request) -> bytes:
        if isinstance(req, mb.IdentRequest):
            return b"\x00\x13" + mb.IdentReply(b"MTANK", 1, 7).encode()
        if isinstance(req, mb.InfoRequest):
            return mb.InfoReply(0, 0).encode()  # a real board: its plant runs on the wall clock
        if isinstance(req, (mb.WatchdogRequest, mb.StopRequest, mb.SetRequest)):
            return mb.AckReply(0).encode()
        if isinstance(req, mb.SetReadRequest) and state["errors"] == 0:
            state["errors"] += 1
            return mb.ErrorReply(mb.ErrorCode.BAD_CHECKSUM).encode()
        duty = req.duty if isinstance(req, mb.SetReadRequest) else 0
        seq = state["seq"]
        state["seq"] = (seq + 1) % mb.SEQ_MODULO
        return b"\x7f" + mb.DataReply(seq, (200000, 230000, 190000), duty, 1).encode()

    board = ScriptedBoard(tmp_path, answer)
    try:
        d = driver(board.port, reply_timeout_ms=50, cycle_budget_ms=200)
        d.open()
        assert d.ident == mb.IdentReply(b"MTANK", 1, 7)
        r = d.read()
        np.testing.assert_allclose(r.h, [0.1, 0.121, 0.095], rtol=1e-9)
        for _ in range(4):
            d.write(0.6)
            r = d.read()
        assert r.seq == 2  # wrapped: 16382, 16383, 0, 1, 2
        d.close()
    finally:
        board.close()
    c = d.counters()
    assert c["error_reply"] == 1 and c["retries"] == 1 and "seq_jump" not in c and c["garbage"] >= 1
    sent = [type(x).__name__ for x in board.seen]
    assert (
        sent[:4] == ["IdentRequest", "InfoRequest", "WatchdogRequest", "StopRequest"]
        and sent[-1] == "StopRequest"
    )
    assert d.info == mb.InfoReply(0, 0)


def test_a_board_that_refuses_a_value_is_a_clear_error(tmp_path: Path) -> None:
    def answer(req: mb.Request) -> bytes:
        if isinstance(req, mb.IdentRequest):
            return mb.IdentReply().encode()
        if isinstance(req, mb.InfoRequest):
            return mb.InfoReply(0, 0).encode()
        if isinstance(req, mb.WatchdogRequest):
            return mb.ErrorReply(mb.ErrorCode.OUT_OF_RANGE).encode()
        return mb.AckReply(0).encode()

    board = ScriptedBoard(tmp_path, answer)
    try:
        with pytest.raises(BoardRefused, match=r"WATCHDOG.*out of range \(ERROR 3\)"):
            driver(board.port, watchdog_ms=9000).open()
    finally:
        board.close()


@pytest.mark.slow
def test_emulator_answers_errors_as_the_spec_says(tmp_path: Path) -> None:
    import serial

    with Emulator(tmp_path, "--lockstep") as emu, serial.serial_for_url(emu.port, timeout=1.0) as p:
        dec = ReplyDecoder()

        def ask(raw: bytes) -> mb.Reply:
            p.write(raw)
            while True:
                items = [x for x in dec.feed(p.read(1)) if not isinstance(x, Rejected)]
                if items:
                    return items[0]  # type: ignore[return-value]  # the Rejected are filtered out

        bad = bytearray(mb.SetReadRequest(9000, 1).encode())
        bad[-1] ^= 0x01
        assert ask(bytes(bad)) == mb.ErrorReply(mb.ErrorCode.BAD_CHECKSUM)
        assert ask(bytes([0x87])) == mb.ErrorReply(mb.ErrorCode.UNKNOWN_CODE)
        assert ask(mb.InfoRequest().encode()) == mb.InfoReply(mb.INFO_LOCKSTEP, 10000)
        # a partial frame cut by a new code is dropped; the new frame is answered
        assert isinstance(
            ask(mb.SetReadRequest(9000, 1).encode()[:3] + mb.IdentRequest().encode()), mb.IdentReply
        )
        d1 = ask(mb.ReadRequest().encode())
        d2 = ask(mb.SetReadRequest(9000, 1).encode())
        assert isinstance(d1, mb.DataReply) and isinstance(d2, mb.DataReply)
        assert d2.seq == d1.seq + 1 and d2.duty == 9000 and d2.status & Status.PUMP_ENABLED
        assert ask(mb.StopRequest().encode()) == mb.AckReply(0)
    names = [r["name"] for r in emu.requests()]
    assert names == [
        "INFO",
        "IDENT",
        "READ",
        "SET_READ",
        "STOP",
    ]  # the corrupt and unknown frames did nothing


def test_fault_spec_errors_name_the_item() -> None:
    from drivers.emulator_faults import FaultPlan

    for spec, why in [
        ("garbag=0.1", "unknown fault 'garbag'"),
        ("drop=2", "not in"),
        ("dead=4", "dead=CH"),
        ("unplug@-1", "window"),
        ("seed=x", "seed needs"),
    ]:
        with pytest.raises(ConfigError, match=why):
            FaultPlan.parse(spec)
    plan = FaultPlan.parse("seed=2, garbage=0.5@1+2, dead=3@4")
    g, dead = plan.faults
    assert (g.probability, g.start, g.duration) == (0.5, 1.0, 2.0) and (
        dead.channel,
        dead.start,
    ) == (3, 4.0)
    draws = [g.fires(1.5, 0) for _ in range(50)]
    assert 10 < sum(draws) < 40 and not g.fires(3.0, 0) and not g.fires(0.5, 0)
    # seeded: the same spec draws the same; another fault kind beside it does not change the stream
    again = FaultPlan.parse("seed=2,drop=0.1,garbage=0.5@1+2").of("garbage")[0]
    assert [again.fires(1.5, 0) for _ in range(50)] == draws
    other = FaultPlan.parse("seed=3,garbage=0.5@1+2").of("garbage")[0]
    assert [other.fires(1.5, 0) for _ in range(50)] != draws


@pytest.mark.slow
def test_overflow_switch_is_reported(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--lockstep", "--levels", "0.1,0.346,0.2") as emu:
        d = driver(emu.port)
        d.open()
        r = d.read()
        assert r.status & Status.OVERFLOW and r.h[1] == pytest.approx(0.346, abs=1e-6)
        d.close()
    assert d.counters()["overflow"] == 1


def test_a_board_that_ignores_stop_is_an_error(tmp_path: Path) -> None:
    stops = []

    def answer(req: mb.Request) -> bytes:
        if isinstance(req, mb.IdentRequest):
            return mb.IdentReply().encode()
        if isinstance(req, mb.InfoRequest):
            return mb.InfoReply(0, 0).encode()
        if isinstance(req, mb.StopRequest):
            stops.append(req)  # the first STOP (while opening) works, later ones leave the pump on
            return mb.AckReply(int(Status.PUMP_ENABLED) if len(stops) > 1 else 0).encode()
        if isinstance(req, mb.SetReadRequest):
            return mb.DataReply(0, (1, 1, 1), req.duty, 1).encode()
        return mb.AckReply(0).encode()

    board = ScriptedBoard(tmp_path, answer)
    try:
        d = driver(board.port)
        d.open()
        d.write(0.7)
        with pytest.raises(ProtocolError, match="still reports the pump enabled"):
            d.stop()
        d.close()
    finally:
        board.close()
    assert d.counters()["stop_ignored"] == 1
    stops[:] = [
        mb.StopRequest()
    ]  # from now on every STOP leaves the pump on, the one of open() too
    (tmp_path / "again").mkdir()
    board = ScriptedBoard(tmp_path / "again", answer)
    try:
        with pytest.raises(ProtocolError, match="refusing to run it"):
            driver(board.port).open()
    finally:
        board.close()


def set_read_board(
    folder: Path, on_set_read: Callable[[mb.SetReadRequest, int], bytes]
) -> ScriptedBoard:
    """A scripted board that opens like a 1.1 board and answers the ``n``-th SET_READ (from 1)
    with ``on_set_read(req, n)``."""
    n = 0

    def answer(req: mb.Request) -> bytes:
        nonlocal n
        if isinstance(req, mb.IdentRequest):
            return mb.IdentReply().encode()
        if isinstance(req, mb.InfoRequest):
            return mb.InfoReply(0, 0).encode()
        if not isinstance(req, mb.SetReadRequest):
            return mb.AckReply(0).encode()
        n += 1
        return on_set_read(req, n)

    return ScriptedBoard(folder, answer)


def test_stale_and_repeated_replies_are_discarded(tmp_path: Path) -> None:
    def on_set_read(req: mb.SetReadRequest, n: int) -> bytes:
        def data(seq: int, duty: int) -> bytes:
            return mb.DataReply(seq, (200000, 230000, 190000), duty, 1).encode()

        if n == 1:
            return data(10, req.duty)
        # a repeat of the last reply, a reply to some other request, then the real one
        return data(10, req.duty) + data(11, 1234) + data(11, req.duty)

    board = set_read_board(tmp_path, on_set_read)
    try:
        d = driver(board.port)
        d.open()
        d.write(0.6)
        assert d.read().seq == 10
        d.write(0.6)
        assert d.read().seq == 11
        d.close()
    finally:
        board.close()
    c = d.counters()
    assert c["duplicate_reply"] == 1 and c["stale_reply"] == 1 and "seq_jump" not in c


def test_a_late_reply_behind_the_last_sequence_is_discarded(tmp_path: Path) -> None:
    """A reply to an earlier request that arrives after a newer one (its sequence a few steps
    behind) carries older levels: discarded, not taken as 16380 missed replies; a count far
    behind (a board that restarted it) is taken, as a jump."""

    def on_set_read(req: mb.SetReadRequest, n: int) -> bytes:
        def data(seq: int, level: int) -> bytes:
            return mb.DataReply(seq, (level, 230000, 190000), req.duty, 1).encode()

        if n == 1:
            return data(3000, 200000)
        if n == 2:  # a late reply (2997) before the one to this request
            return data(2997, 100000) + data(3001, 200100)
        return data(0, 200200)  # the board restarted its count

    board = set_read_board(tmp_path, on_set_read)
    try:
        d = driver(board.port)
        d.open()
        seen = []
        for _ in range(3):
            d.write(0.6)
            seen.append(d.read().seq)
        d.close()
    finally:
        board.close()
    assert seen == [3000, 3001, 0]
    c = d.counters()
    assert c["stale_reply"] == 1 and c["seq_jump"] == 1


def test_example_configurations_document_every_key() -> None:
    import dataclasses
    import tomllib

    from daemon.config import load_section
    from drivers.emulator_settings import EmulatorSettings
    from drivers.serial_settings import SerialSettings

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    serial_table = tomllib.loads((deploy / "tankd.toml").read_text())["driver"]["serial"]
    assert set(serial_table) == {f.name for f in dataclasses.fields(SerialSettings)}
    assert load_section(SerialSettings, serial_table, "driver.serial") == SerialSettings()
    emu_table = tomllib.loads((deploy / "emulator.toml").read_text())["emulator"]
    assert set(emu_table) == {f.name for f in dataclasses.fields(EmulatorSettings)}
    assert load_section(EmulatorSettings, emu_table, "emulator") == EmulatorSettings()


# ------------------------------------------------------------- protocol 1.1: INFO and virtual time


@pytest.mark.slow
def test_info_tells_a_lock_step_board_from_a_real_time_one_and_a_1_0_board(tmp_path: Path) -> None:
    boards = [
        (("--lockstep",), None, mb.InfoReply(mb.INFO_LOCKSTEP, 10000)),
        ((), None, mb.InfoReply(0, 0)),
        (("--lockstep",), "[emulator]\nperiod = 0.02\n", mb.InfoReply(mb.INFO_LOCKSTEP, 20000)),
        (("--lockstep",), "[emulator]\nprotocol_minor = 0\n", None),  # 1.0: ERROR 2 to INFO
    ]
    for i, (flags, config, info) in enumerate(boards):
        with Emulator(tmp_path, *flags, config=config, name=f"board{i}") as emu:
            d = driver(emu.port)
            d.open()
            d.close()
            names = [r["name"] for r in emu.requests()]
        assert d.info == info, (flags, config)
        assert names[:4] == ["IDENT", "INFO", "WATCHDOG", "STOP"]
        assert (
            "error_reply" not in d.counters() and "retries" not in d.counters()
        )  # ERROR 2 is an answer


@pytest.mark.parametrize(
    "flags, config, why",
    [
        ((), None, "runs on the wall clock"),
        (
            ("--lockstep",),
            "[emulator]\nperiod = 0.02\n",
            r"lock-step period is 20000 µs, the loop's \(loop.period\) 10000",
        ),
        (("--lockstep",), "[emulator]\nprotocol_minor = 0\n", "protocol 1.0"),
    ],
)
def test_virtual_time_is_refused_before_the_pump_can_be_enabled(
    tmp_path: Path, flags: tuple[str, ...], config: str | None, why: str
) -> None:
    from drivers.serial_open import VirtualTimeRefused

    with Emulator(tmp_path, *flags, config=config) as emu:
        d = driver(emu.port)
        d.virtual_time = True
        with pytest.raises(VirtualTimeRefused, match=why) as info:
            d.open()
        assert isinstance(info.value, ConfigError) and "--fast" in str(info.value)
        names = [r["name"] for r in emu.requests()]
        d.close()  # nothing open: a no-op
    assert names == [
        "IDENT",
        "INFO",
    ]  # no WATCHDOG, STOP or SET: nothing that could enable the pump


@pytest.mark.slow
def test_virtual_time_over_a_lock_step_board_at_the_loop_period(tmp_path: Path) -> None:
    with Emulator(tmp_path, "--lockstep", config="[emulator]\nperiod = 0.02\n") as emu:
        d = driver(emu.port)
        d.virtual_time, d.period = True, 0.02
        d.open()
        d.read()
        d.write(0.7)
        d.close()
    assert d.info == mb.InfoReply(mb.INFO_LOCKSTEP, 20000)


def test_a_1_0_board_written_from_the_spec_by_someone_else(tmp_path: Path) -> None:
    # it knows only the 1.0 page: INFO is an unknown code to it, which it answers with ERROR 2
    def answer(req: mb.Request) -> bytes:
        if isinstance(req, mb.IdentRequest):
            return mb.IdentReply(b"MTANK", 1, 0).encode()
        if isinstance(req, mb.InfoRequest):
            return mb.ErrorReply(mb.ErrorCode.UNKNOWN_CODE).encode()
        if isinstance(req, mb.SetReadRequest):
            return mb.DataReply(0, (200000, 230000, 190000), req.duty, 1).encode()
        return mb.AckReply(0).encode()

    from drivers.serial_open import VirtualTimeRefused

    board = ScriptedBoard(tmp_path, answer)
    try:
        d = driver(board.port)
        d.open()
        assert d.info is None and d.ident == mb.IdentReply(b"MTANK", 1, 0)
        d.write(0.6)
        d.close()
        fast = driver(board.port)
        fast.virtual_time = True
        with pytest.raises(VirtualTimeRefused, match="protocol 1.0"):
            fast.open()
    finally:
        board.close()
    assert "error_reply" not in d.counters()


@pytest.mark.slow
def test_all_requests_of_a_cycle_share_one_budget(tmp_path: Path) -> None:
    # lock-step: board time advances 10 ms per SET_READ, so the board goes deaf after 5 cycles
    with Emulator(tmp_path, "--lockstep", "--faults", "deaf@0.05") as emu:
        # times far above a loaded machine's scheduling delays: the budget runs out by the rules
        # alone
        d = driver(emu.port, reply_timeout_ms=50.0, retries=1, cycle_budget_ms=80.0)
        d.open()
        d.read()
        for _ in range(5):
            d.write(0.7)
            d.read()
        failures = []
        for _ in range(10):  # the loop's cycle against a deaf board: a READ, then a stop
            for call in (d.read, d.stop):
                try:
                    call()
                except PlantTimeout as exc:
                    failures.append((call.__name__, str(exc)))
        d.close()
        unheard = [e for e in emu.trace() if e["kind"] == "unheard"]
    c = d.counters()
    reads = [m for name, m in failures if name == "read"]
    stops = [m for name, m in failures if name == "stop"]
    assert len(reads) == len(stops) == 10
    assert all(
        "gave no valid reply to READ after 2 attempt(s)" in m for m in reads
    )  # the READ used the budget
    # so no stop got a second budget: each STOP went out without waiting for a reply
    assert all(
        "budget of 80.0 ms was spent before STOP: sent without waiting" in m for m in stops
    ), stops
    assert c["budget_spent"] == 10
    assert unheard  # the board got those requests and ignored them
