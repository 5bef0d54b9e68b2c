"""The operator's commands against a real daemon: ``tankd controller``, ``tankd stop``,
``tankd run --metrics`` and the summary's set point line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hil import Daemon, tankd
from test_live import free_port, scrape
from test_service import read_log, the_log


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(tankd(*args), capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_controller_and_stop_commands_drive_a_real_daemon(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0", "--scenario", "S3") as d:
        swap = _cli("controller", "ADP-1", "--socket", str(d.sock))
        assert swap.returncode == 0, swap.stderr
        assert swap.stdout.startswith("controller ADP-1 applied at cycle ")
        applied = int(swap.stdout.split("cycle ")[1].split()[0])
        assert d.status()["controller"] == "ADP-1"
        bad = _cli("controller", "PID", "--socket", str(d.sock))
        assert bad.returncode == 2 and "'PID'" in bad.stderr and "ADP-1" in bad.stderr
        assert "Traceback" not in bad.stderr
        stop = _cli("stop", "--json", "--socket", str(d.sock))
        assert stop.returncode == 0, stop.stderr
        reply = json.loads(stop.stdout)
        assert reply["ok"] is True and reply["k"] >= applied
        code, _, err = d.finish()
    assert code == 0, err
    log = read_log(the_log(tmp_path))
    assert log["summary"] is not None  # finished
    steps = log["steps"]
    assert {s["controller"] for s in steps[applied:]} == {"ADP-1"}
    assert {s["controller"] for s in steps[:applied]} == {"fixed"}
    stop_events = [e for e in log["events"] if e["kind"] == "stop"]
    assert stop_events and "stop request" in stop_events[-1]["message"]
    assert steps[-1]["k"] >= reply["k"]


def test_the_commands_without_a_daemon_say_so(tmp_path: Path) -> None:
    for cmd in (("stop",), ("controller", "ADP-1")):
        proc = _cli(*cmd, "--socket", str(tmp_path / "none.sock"))
        assert proc.returncode == 1
        assert f"tankd {cmd[0]}: error: no tankd is running at" in proc.stderr, proc.stderr


@pytest.mark.parametrize("cmd", [("stop",), ("controller", "ADP-1"), ("status",)])
def test_the_light_commands_import_neither_numba_scipy_nor_mcap(
    tmp_path: Path, cmd: tuple[str, ...]
) -> None:
    """Python's own import trace of the whole command, in a child process."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "daemon", *cmd, "--socket", str(tmp_path / "s")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1 and "no tankd is running" in proc.stderr
    imported = {
        line.split("|")[-1].strip().split(".")[0]
        for line in proc.stderr.splitlines()
        if line.startswith("import time:")
    }
    assert "daemon" in imported  # the trace is there
    assert not imported & {"numba", "scipy", "mcap", "casadi", "fmpy", "dask"}, imported


@pytest.mark.slow
def test_run_metrics_flag_serves_prometheus_at_that_port(tmp_path: Path) -> None:
    port = free_port()
    with Daemon(tmp_path, "--duration", "0", "--metrics", f"127.0.0.1:{port}") as d:
        k = d.status()["k"]
        first = scrape(port)
        d.wait_k(k + 20)
        second = scrape(port)
        code, _, err = d.stop()
    assert code == 0, err
    assert f"metrics on http://127.0.0.1:{port}/metrics" in err
    assert 0 < first["tankd_steps_total", ()] < second["tankd_steps_total", ()]


@pytest.mark.parametrize("value", ["host", ":9108", "a:b"])
def test_a_bad_metrics_flag_exits_2(tmp_path: Path, value: str) -> None:
    proc = _cli("run", "--metrics", value, "--fast", "--log-dir", str(tmp_path / "logs"))
    assert proc.returncode == 2
    assert f"--metrics {value!r} is not allowed: give PORT or HOST:PORT" in proc.stderr
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").glob("*.mcap"))


@pytest.mark.slow
def test_the_summary_names_the_setpoints_tank_and_its_offset(tmp_path: Path) -> None:
    """S1 (H1=0.10, then 0.15) for 150 s: H3 is still far from its level at the end (the
    largest error), H1, the tank the set point names, is held; the line's figure is the
    last logged step's true H1 minus its set point."""
    proc = _cli(
        "run", "--fast", "--duration", "150", "--log-dir", str(tmp_path / "logs"),
        "--socket", str(tmp_path / "s.sock"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    last = read_log(the_log(tmp_path))["steps"][-1]
    offset = last["h_true"][0] - last["h_ref"][0]
    line = next(x for x in proc.stdout.splitlines() if x.strip().startswith("set point"))
    assert line.strip() == (
        f"set point H1=0.1500 m: offset of H1 at the end {offset:+.5f} m "
        "(the other tanks follow the plant)"
    )
    largest = max(abs(h - r) for h, r in zip(last["h_true"], last["h_ref"]))
    assert f"largest final error of the three tanks {largest:.5f} m" in proc.stdout
    assert abs(offset) < largest  # the named tank is not the one still settling
