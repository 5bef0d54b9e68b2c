"""The loop's published snapshot and the control socket's rate limit: a real daemon, real
sockets, real logs."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hil import tankd
from test_loop import Sink, fmu_driver
from test_service import Daemon, read_log, the_log

from daemon.config import load_section
from daemon.control.fixed import FixedVoltage
from daemon.model import PlantParams, setpoint_from_spec
from daemon.rt.loop import ControlLoop
from daemon.rt.settings import LoopSettings
from daemon.rt.state import LoopSnapshot
from daemon.service.client import request
from daemon.service.control_socket import TokenBucket

P = PlantParams()
REF = setpoint_from_spec("H1=0.10", P)


def assert_matches_record(snap: LoopSnapshot, rec: dict[str, Any]) -> None:
    """Every field of a snapshot belongs to the one step it names (k - 1)."""
    assert rec["k"] == snap.k - 1
    assert (
        snap.t,
        snap.h,
        snap.h_true,
        snap.u,
        snap.interlock,
        snap.lateness_us,
        snap.compute_us,
        snap.read_us,
        snap.write_us,
    ) == (
        rec["t"],
        rec["h"],
        rec["h_true"],
        rec["u"],
        rec["interlock"],
        rec["lateness_us"],
        rec["compute_us"],
        rec["read_us"],
        rec["write_us"],
    )
    assert list(snap.ref.h) == rec["h_ref"] and snap.controller == rec["controller"]


@pytest.mark.slow
def test_snapshots_read_from_another_thread_are_whole_steps(fmu_path: Path) -> None:
    settings = load_section(LoopSettings, {"fast": True}, "loop")
    drv = fmu_driver(fmu_path, settings.period, noise_std=0.001)
    sink = Sink()
    # every 50 steps the loop waits until the reader has seen the snapshot published last: it
    # sees at least 20 of them however the host schedules the two threads
    target: list[LoopSnapshot | None] = [None]
    caught_up = threading.Event()

    def record(rec: dict[str, Any]) -> bool:
        time.sleep(0)  # and once a step at least, so that the reader runs whatever the host
        if rec["k"] % 50 == 0 and cl.snapshot is not None:
            caught_up.clear()
            target[0] = cl.snapshot
            assert caught_up.wait(60), "the reader did not see the last snapshot"
        return sink.record(rec)

    cl = ControlLoop(
        drv,
        FixedVoltage(0.7),
        P,
        settings,
        [(0.0, REF), (5.0, setpoint_from_spec("H1=0.12", P))],
        record,
        sink.event,
        duration=10.0,
    )
    seen: list[LoopSnapshot] = []
    th = threading.Thread(target=cl.run_fast)
    # the fast loop holds the interpreter lock through its FMU calls: hand it over often, so
    # that this reader sees many steps
    interval = sys.getswitchinterval()
    sys.setswitchinterval(2e-5)
    th.start()
    try:
        while th.is_alive():
            snap = cl.snapshot
            if snap is not None and (not seen or snap is not seen[-1]):
                seen.append(snap)
            if snap is not None and snap is target[0]:
                caught_up.set()
            time.sleep(0)
    finally:
        th.join()
        sys.setswitchinterval(interval)
        drv.close()
    seen.append(cl.snapshot)  # type: ignore[arg-type]  # set: the loop has run its 1000 cycles
    assert len(seen) > 10 and seen[-1].k == len(sink.steps) == 1000
    for snap in seen:
        assert_matches_record(snap, sink.steps[snap.k - 1])
        assert snap.stats is cl.stats  # the live histograms, not a copy
    with pytest.raises(AttributeError):
        seen[0].k = 5  # type: ignore[misc]  # the point: a snapshot is read-only
    assert cl.stats.lateness.count == cl.stats.io.count == 1000
    assert cl.stats.read.count == cl.stats.write.count == cl.stats.compute.count == 1000


@pytest.mark.slow
def test_status_replies_are_steps_of_the_log(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0", "--scenario", "S1") as d:
        replies = []
        for _ in range(15):
            replies.append(d.status())
            time.sleep(0.03)
        printed = subprocess.run(
            tankd("status", "--socket", str(d.sock)), capture_output=True, text=True, timeout=30
        ).stdout
        assert request(d.sock, {"cmd": "stop"})["ok"]
        code, _, err = d.finish()
    assert code == 0, err
    steps = read_log(the_log(tmp_path))["steps"]
    for r in replies:
        rec = steps[r["k"] - 1]
        assert (r["t"], r["h"], r["h_true"], r["u"], r["interlock"], r["h_ref"]) == (
            rec["t"],
            rec["h"],
            rec["h_true"],
            rec["u"],
            rec["interlock"],
            rec["h_ref"],
        )
        assert (
            r["recorder"]["state"] == "ok"
            and r["spin_us"] is not None
            and r["lateness_us_p99"] is not None
        )
        # the stages' times from the loop's histograms: within what the log's steps so far hold
        logged = steps[: r["k"] + 5]
        for stage in ("read", "compute", "write"):
            values = [s[f"{stage}_us"] for s in logged]
            assert (
                min(values) - 1
                <= r[f"{stage}_us_p50"]
                <= r[f"{stage}_us_p99"]
                <= max(values) + 0.01
            )
    assert len({r["k"] for r in replies}) > 5
    assert "read p50=" in printed and "compute p50=" in printed and "write p50=" in printed


def test_token_bucket_against_its_arithmetic() -> None:
    now = [100.0]
    bucket = TokenBucket(rate=4.0, burst=3, clock=lambda: now[0])
    assert [bucket.take() for _ in range(3)] == [0.0, 0.0, 0.0]  # the burst
    assert bucket.take() == pytest.approx(0.25)  # one token takes 1/rate
    now[0] += 0.1
    assert bucket.take() == pytest.approx(0.15)
    now[0] += 0.15
    assert bucket.take() == 0.0
    now[0] += 100.0  # a long pause saves up no more than the burst
    assert [bucket.take() == 0.0 for _ in range(4)] == [True, True, True, False]


def _burst(sock_path: Path, n: int) -> tuple[list[dict[str, Any]], float]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(str(sock_path))
        f = s.makefile("rwb")
        t0 = time.monotonic()
        out = []
        for _ in range(n):
            f.write(b'{"cmd": "status"}\n')
            f.flush()
            out.append(json.loads(f.readline()))
        return out, time.monotonic() - t0


@pytest.mark.slow
def test_the_socket_rate_limits_each_connection(tmp_path: Path) -> None:
    cfg = tmp_path / "rate.toml"
    cfg.write_text(
        "[service]\nrequest_rate_hz = 5.0\nrequest_burst = 3\ntotal_request_rate_hz = 100.0\n"
    )
    with Daemon(tmp_path, "--duration", "0", "--config", str(cfg)) as d:
        time.sleep(1.0)  # the start-up polls' bucket refills
        replies, elapsed = _burst(d.sock, 40)
        ok = sum(r["ok"] for r in replies)
        limited = [r for r in replies if not r["ok"]]
        assert 3 <= ok <= 3 + 5.0 * elapsed + 1, (ok, elapsed)
        assert limited and all(
            r["code"] == "rate_limited" and r["retry_after_s"] > 0 for r in limited
        )
        assert "service.request_rate_hz" in limited[0]["error"]
        other, _ = _burst(d.sock, 3)  # another connection has its own bucket
        assert all(r["ok"] for r in other)
        d.proc.terminate()
        code, _, err = d.finish()
    assert code == 0, err
