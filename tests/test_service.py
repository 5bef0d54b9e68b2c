"""``tankd run`` end to end in child processes: FMU plant, real MCAP logs, signals, control
socket, systemd.

Over 500 lines as one module: the end-to-end checks share the daemon helpers and their logs.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time
import zipfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import Daemon, tankd
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from proc_tables import loop_process

from daemon.model import PlantParams, setpoint_from_spec
from daemon.service.client import request

P = PlantParams()


def read_log(path: Path) -> dict[str, Any]:
    """A finished log read with the mcap reader: steps, events, metadata, summary."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        steps, events = [], []
        for _, channel, message in reader.iter_messages(log_time_order=False):
            (steps if channel.topic == "/tank/step" else events).append(json.loads(message.data))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return {"summary": summary, "steps": steps, "events": events, "metadata": metadata}


def read_truncated(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """The (log_time, step) pairs of a possibly unfinished log, up to where it breaks off."""
    topics: dict[int, str] = {}
    out: list[tuple[int, dict[str, Any]]] = []
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and topics.get(rec.channel_id) == "/tank/step":
                    out.append((rec.log_time, json.loads(rec.data)))
        except (McapError, EOFError, ValueError):
            pass
    return out


def the_log(tmp: Path) -> Path:
    files = sorted((tmp / "logs").glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


# ------------------------------------------------------------------------ fast mode


@pytest.mark.slow
def test_s1_fast_end_to_end(tmp_path: Path) -> None:
    proc = subprocess.run(
        tankd(
            "run",
            "--plant",
            "fmu",
            "--scenario",
            "S1",
            "--fast",
            "--log-dir",
            str(tmp_path / "logs"),
            "--socket",
            str(tmp_path / "s.sock"),
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    path = the_log(tmp_path)
    assert str(path) in proc.stdout and "25000 steps" in proc.stdout and "ISE" in proc.stdout
    assert "controller ADP-2" in proc.stdout  # the default controller
    log = read_log(path)
    assert log["summary"] is not None, "the file was not finished"
    steps = log["steps"]
    assert len(steps) == 25000
    assert [s["k"] for s in steps] == list(range(25000))
    assert all(0.54 <= s["u"] <= 1.0 for s in steps)
    assert max(max(s["h_true"]) for s in steps) < 0.35
    assert all(s["interlock"] == "ok" for s in steps)
    refs = {tuple(s["h_ref"]) for s in steps}
    assert refs == {setpoint_from_spec("H1=0.10", P).h, setpoint_from_spec("H1=0.15", P).h}
    kinds = [e["kind"] for e in log["events"]]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    config = json.loads(log["metadata"]["tankd"]["config"])
    assert config["service"]["scenario"] == "S1" and config["loop"]["fast"] is True
    assert not (tmp_path / "s.sock").exists()
    # tracking, against an independent reference: the same controller closed around the Python
    # model by daemon.tools.simulate (no driver, loop, FMU or recorder), and Table 1
    # (docs/benchmarks/controllers.md). A controller stuck at u_min, or a loop that applied the
    # commands a cycle late, fails both
    from daemon.control.registry import make_controller
    from daemon.model.scenarios import SCENARIOS
    from daemon.tools.simulate import run_closed_loop

    h_true = np.array([s["h_true"] for s in steps])
    h_ref = np.array([s["h_ref"] for s in steps])
    ise = float(np.sum((h_true - h_ref) ** 2))
    model = run_closed_loop(make_controller("ADP-2", {}, P), SCENARIOS["S1"], P, substeps=2)
    assert ise == pytest.approx(float(np.sum((model.h - model.h_ref) ** 2)), rel=1e-3)
    assert ise == pytest.approx(348.6, rel=0.01)  # docs/benchmarks/controllers.md: S1, ADP-2
    assert np.max(np.abs(h_true - model.h)) < 1e-3  # the same trajectory, step for step
    assert (
        abs(h_true[12499, 0] - 0.10) < 0.02
    )  # H1 reached its first set point before the step at 125 s


def _s3_run(
    tmp: Path, capsys: pytest.CaptureFixture[str], controller: str, *extra: str
) -> list[dict[str, Any]]:
    # in this process (the same command line path as the child processes): the ADP's compiled
    # code is then built once per test session, not once per run
    from daemon.cli import main

    code = main(
        [
            "run",
            "--scenario",
            "S3",
            "--fast",
            "--controller",
            controller,
            "--log-dir",
            str(tmp / "logs"),
            "--socket",
            str(tmp / "s.sock"),
            *extra,
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert f"controller {controller}" in capsys.readouterr().out
    steps = read_log(the_log(tmp))["steps"]
    assert len(steps) == 25000
    return steps


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ADP-2", "ADP-3"])
def test_s3_holds_its_setpoint_within_1_mm(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], controller: str
) -> None:
    steps = _s3_run(tmp_path, capsys, controller)
    ref = setpoint_from_spec("H1=0.10", P)
    worst = max(abs(h - r) for s in steps for h, r in zip(s["h_true"], ref.h))
    assert worst < 1e-3
    noisy = max(abs(h - t) for s in steps for h, t in zip(s["h"], s["h_true"]))
    assert noisy > 1e-3  # S3 measures with 0.5 mm noise: the hold is not trivially noise-free


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["ADP-2", "ADP-3"])
def test_s3_from_a_disturbed_start_beats_the_constant_equilibrium_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], controller: str
) -> None:
    # S3 starts at its equilibrium, where the constant u_eq holds it as well as any controller;
    # from levels away from it, u_eq (the open loop) drifts back slowly and a controller must do
    # better
    from dataclasses import replace

    from daemon.control.fixed import FixedVoltage
    from daemon.model.scenarios import SCENARIOS
    from daemon.tools.simulate import run_closed_loop

    start = (0.13, 0.20, 0.16)
    cfg = tmp_path / "start.toml"
    cfg.write_text(f"[driver.fmu]\nh0 = {list(start)}\n")
    steps = _s3_run(tmp_path, capsys, controller, "--config", str(cfg))
    ref = setpoint_from_spec("H1=0.10", P)
    assert steps[0]["h_true"] == pytest.approx(list(start))
    e = np.array([s["h_true"] for s in steps]) - np.array(ref.h)
    # the reference: the constant equilibrium input from the same start on the model, with the
    # same noise
    open_loop = run_closed_loop(
        FixedVoltage(ref.u), replace(SCENARIOS["S3"], start=start), P, substeps=2
    )
    e_open = open_loop.h - open_loop.h_ref
    assert float(np.sum(e**2)) < 0.5 * float(np.sum(e_open**2))
    assert np.max(np.abs(e[-1])) < 0.5 * np.max(np.abs(e_open[-1]))
    assert np.max(np.abs(e[-1])) < 3e-3  # and it ends near the set point


@pytest.mark.slow
def test_a_persisting_fault_exits_3_with_the_pump_stopped_and_the_log_finished(
    tmp_path: Path,
) -> None:
    cfg = tmp_path / "fault.toml"
    cfg.write_text(
        "[loop]\nfault_timeout_s = 1.0\n"
        '[[driver.fmu.faults]]\nkind = "dead"\nchannel = 2\nstart_s = 2.0\n'
    )
    proc = subprocess.run(
        tankd(
            "run",
            "--config",
            str(cfg),
            "--fast",
            "--controller",
            "fixed",
            "--log-dir",
            str(tmp_path / "logs"),
            "--socket",
            str(tmp_path / "s.sock"),
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 3, proc.stderr
    log = read_log(the_log(tmp_path))
    assert log["summary"] is not None
    assert len(log["steps"]) == 301 and log["steps"][-1]["u"] is None
    stop = log["events"][-1]
    assert stop["kind"] == "stop" and stop["pump"] == "stopped" and stop["exit_code"] == 3
    assert "H2" in next(e for e in log["events"] if e["kind"] == "fault")["message"]


@pytest.mark.slow
def test_systemd_notifications_reach_a_real_datagram_socket(tmp_path: Path) -> None:
    addr = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sd:
        sd.bind(addr)
        sd.settimeout(60)
        proc = subprocess.Popen(
            tankd(
                "run",
                "--duration",
                "1",
                "--controller",
                "fixed",
                "--log-dir",
                str(tmp_path / "logs"),
                "--socket",
                str(tmp_path / "s.sock"),
            ),
            env={**os.environ, "NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "150000"},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        messages = []
        while not any("STOPPING=1" in m for m in messages):
            messages.append(sd.recv(4096).decode())
        assert proc.wait(60) == 0
    assert messages[0].splitlines()[0] == "READY=1" and "STATUS=" in messages[0]
    assert "STOPPING=1" in messages[-1]
    assert all("READY=1" not in m for m in messages[1:])
    pings = [m for m in messages if m.startswith("WATCHDOG=1")]
    assert len(pings) >= 3 and all(
        "STATUS=t=" in m for m in pings
    )  # pinged while the loop advanced


# ------------------------------------------------------------------------ real time


@pytest.mark.slow
def test_sigterm_stops_the_pump_and_finishes_the_log(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        d.wait_k(50)
        assert stat.S_IMODE(os.stat(d.sock).st_mode) == 0o600
        d.proc.send_signal(signal.SIGTERM)
        code, out, err = d.finish()
    assert code == 0, err
    log = read_log(the_log(tmp_path))
    assert log["summary"] is not None
    stop = log["events"][-1]
    assert stop["kind"] == "stop" and stop["pump"] == "stopped" and "SIGTERM" in stop["reason"]
    assert stop["steps"] == len(log["steps"]) >= 50
    assert "lateness p50" in out


@pytest.mark.slow
def test_sigkill_loses_nothing_the_log_had_flushed(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        deadline = time.monotonic() + 60
        flushed: list[tuple[int, dict[str, Any]]] = []
        while len(flushed) < 250:  # the recorder flushes while the daemon runs
            assert time.monotonic() < deadline
            time.sleep(0.1)
            flushed = read_truncated(the_log(tmp_path))
        d.proc.kill()
        d.proc.wait()
    steps = read_truncated(the_log(tmp_path))
    assert [s["k"] for _, s in steps] == list(range(len(steps)))
    assert steps[: len(flushed)] == flushed  # a kill takes at most what was not yet written


@pytest.mark.slow
def test_socket_setpoint_applies_at_a_cycle_boundary_and_garbage_gets_errors(
    tmp_path: Path,
) -> None:
    with Daemon(tmp_path, "--duration", "0", "--scenario", "S3") as d:
        before = d.status()
        reply = request(d.sock, {"cmd": "setpoint", "spec": "H3=0.20"})
        assert reply["ok"], reply
        # how many cycles the hand-over to the loop process takes is the host's load; the log
        # below shows that it was applied at the cycle the reply names, not before
        assert reply["applied_k"] >= reply["requested_k"]
        new = setpoint_from_spec("H3=0.20", P)
        assert d.status()["h_ref"] == list(new.h)

        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(30)  # a request that gets no answer fails the test instead of hanging it
            s.connect(str(d.sock))
            f = s.makefile("rwb")
            answers = {}
            for garbage in (
                b"garbage\n",
                b"[1, 2]\n",
                b'{"cmd": 5}\n',
                b'{"cmd": "launch"}\n',
                b'{"cmd": "setpoint", "spec": "H3=0.9"}\n',
                b"\xff\xfe\n",
            ):
                f.write(garbage)
                f.flush()
                answers[garbage] = answer = json.loads(f.readline())
                assert answer["ok"] is False and answer["error"], garbage
            assert (
                "Nearest reachable set point"
                in answers[b'{"cmd": "setpoint", "spec": "H3=0.9"}\n']["error"]
            )
            f.write(b"[" * 4000 + b"\n")  # nests deeper than the JSON parser's recursion
            f.flush()
            deep = json.loads(f.readline())
            assert deep["ok"] is False and "nests too deeply" in deep["error"]
            f.write(b'{"cmd": "status"}\n')
            f.flush()
            assert json.loads(f.readline())["ok"] is True  # the connection survives bad requests
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(d.sock))
            s.sendall(b"x" * 10000 + b"\n")
            answer = json.loads(s.makefile("rb").readline())
            assert answer["ok"] is False and "longer than" in answer["error"]

        cli = subprocess.run(
            tankd("status", "--socket", str(d.sock)), capture_output=True, text=True, timeout=30
        )
        assert cli.returncode == 0 and "H3=0.20" in cli.stdout
        cli = subprocess.run(
            tankd("setpoint", "H3=0.9", "--socket", str(d.sock)),
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert cli.returncode == 2 and "not reachable" in cli.stderr
        swap = request(d.sock, {"cmd": "controller", "name": "ADP-1"})
        assert swap["ok"] and swap["applied_k"] >= reply["applied_k"]
        assert d.status()["controller"] == "ADP-1"
        assert request(d.sock, {"cmd": "controller", "name": "PID"})["ok"] is False
        after = d.status()
        assert after["k"] > before["k"] and after["interlock"] == "ok"
        assert request(d.sock, {"cmd": "stop"})["ok"]
        code, _, err = d.finish()
    assert code == 0, err
    assert (
        "Traceback" not in err and "Unhandled exception" not in err and "RecursionError" not in err
    ), err
    log = read_log(the_log(tmp_path))
    steps = log["steps"]
    s = swap["applied_k"]  # the swap changed the controller at that cycle boundary
    assert {x["controller"] for x in steps[:s]} == {"fixed"} and {
        x["controller"] for x in steps[s:]
    } == {"ADP-1"}
    assert all(x["u"] == 0.75 for x in steps[:s]) and len({x["u"] for x in steps[s:]}) >= 1
    k, asked = reply["applied_k"], reply["requested_k"]
    assert steps[k]["h_ref"] == list(new.h) and steps[k - 1]["h_ref"] != list(new.h)
    assert all(x["h_ref"] != list(new.h) for x in steps[asked:k])
    events = [e for e in log["events"] if e["kind"] == "setpoint"]
    assert [e["phase"] for e in events] == ["requested", "applied"]
    assert asked <= events[0]["k"] <= events[1]["k"] == k
    assert [e["phase"] for e in log["events"] if e["kind"] == "controller"] == [
        "requested",
        "applied",
    ]
    assert not [e for e in log["events"] if e["kind"] in ("fault", "interlock")]


@pytest.mark.slow
def test_sighup_rotates_the_log(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        d.wait_k(20)
        d.proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 20
        while len(list((tmp_path / "logs").glob("*.mcap"))) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        k = d.status()["k"]
        d.wait_k(k + 20)
        d.proc.send_signal(signal.SIGINT)
        code, _, err = d.finish()
    assert code == 0, err
    logs = sorted(
        (read_log(p) for p in (tmp_path / "logs").glob("*.mcap")),
        key=lambda log: int(log["metadata"]["tankd"]["file_index"]),
    )
    first, second = logs
    assert first["summary"] is not None and second["summary"] is not None
    ks = [s["k"] for s in first["steps"] + second["steps"]]
    assert ks == list(range(len(ks))) and first["steps"] and second["steps"]


@pytest.mark.slow
def test_the_summary_of_a_run_of_many_files_names_the_first_and_the_last(tmp_path: Path) -> None:
    """A service rotating for months makes thousands of files: the summary names the first,
    the last and their number (here 60 s of S1 in files of 20 kB), not every one."""
    cfg = tmp_path / "rotate.toml"
    cfg.write_text("[recorder]\nrotate_bytes = 20000\n")
    logs = tmp_path / "logs"
    cmd = tankd("run", "--plant", "fmu", "--scenario", "S1", "--fast", "--duration", "60")
    cmd += ["--config", str(cfg), "--log-dir", str(logs), "--socket", str(tmp_path / "s.sock")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True).stdout
    files = sorted(
        logs.glob("*.mcap"), key=lambda p: int(read_log(p)["metadata"]["tankd"]["file_index"])
    )
    assert len(files) > 4
    (line,) = [x for x in out.splitlines() if x.startswith("  log: ")]
    assert line == f"  log: {files[0]} ... {files[-1]} ({len(files)} files)"


# ------------------------------------------------------------------------ configuration


BAD_CONFIGS = [
    ('[loop]\nperiod = "fast"\n', "loop.period"),
    ("[loop]\nperiod = -0.01\n", "loop.period"),
    ("[loop]\nhigh_limit = 0.5\nlevel_max = 0.4\n", "loop.level_max"),
    ("[loop]\nhold_cycles = 1.5\n", "loop.hold_cycles"),
    ("[loop]\nspeed = 3\n", "loop.speed"),
    ('[plant]\nhmax = "tall"\n', "hmax"),
    ("[plant]\nC = [1e-4, 1e-4]\n", "'C'"),
    ("[plant]\nheight = 1\n", "height"),
    ('[controller]\nname = "PID"\n', "controller.name"),
    (
        '[controller]\nname = "fixed"\n[controller.fixed]\nvolts = "high"\n',
        "controller.fixed.volts",
    ),
    ("[controller.fixd]\nvolts = 0.7\n", "controller.fixd"),
    ("[driver.fmu]\nsubsteps = 0\n", "driver.fmu.substeps"),
    ("[driver.fmu]\nnoise_std = true\n", "driver.fmu.noise_std"),
    ("[driver.usb]\nport = 1\n", "driver.usb"),
    ("[recorder]\nqueue_size = 0\n", "recorder.queue_size"),
    ('[recorder]\ncompression = "rar"\n', "recorder.compression"),
    ('[service]\nscenario = "S9"\n', "service.scenario"),
    ('[service]\nsetpoint = "H3=0.9"\n', "service.setpoint"),
    ('[service]\nsocket_mode = "rw"\n', "service.socket_mode"),
    ("[service]\nduration = -5.0\n", "service.duration"),
    ('[service]\nplant = "pneumatic"\n', "service.plant"),
    ('[servce]\nplant = "fmu"\n', "[servce]"),
    ("loop = 3\n", "[loop]"),
    ("[loop\n", "not valid TOML"),
]


def run_with_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str
) -> tuple[int, str]:
    """``tankd run`` in this process with the configuration file ``text`` (logs and socket in
    ``tmp_path``): its exit code and what it wrote to stderr."""
    from daemon.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code = main(
        [
            "run",
            "--config",
            str(cfg),
            "--log-dir",
            str(tmp_path / "logs"),
            "--socket",
            str(tmp_path / "s"),
        ]
    )
    return code, capsys.readouterr().err


@pytest.mark.parametrize("text, key", BAD_CONFIGS)
def test_bad_configuration_exits_2_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    code, err = run_with_config(tmp_path, capsys, text)
    assert code == 2
    assert key in err, err
    assert not (tmp_path / "logs").exists()


def test_bad_configuration_exit_code_from_the_command_line(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[loop]\nhysteresis = 1.0\n")
    proc = subprocess.run(
        tankd("run", "--config", str(cfg), "--controller", "fixed"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "loop.hysteresis = 1.0" in proc.stderr


def test_the_example_configuration_is_valid_and_documents_every_key() -> None:
    import argparse
    import dataclasses
    import tomllib

    from daemon.estimation.estimator import EstimatorSettings
    from daemon.logs.recorder_settings import RecorderSettings
    from daemon.rt.settings import LoopSettings
    from daemon.service.settings import ServiceSettings, load_settings
    from drivers.fmu_settings import FmuSettings

    path = Path(__file__).resolve().parents[1] / "deploy" / "tankd.toml"
    data = tomllib.loads(path.read_text())
    settings = load_settings(argparse.Namespace(config=path, fast=False))
    assert settings.service.plant == "fmu"
    from daemon.cluster import ClusterSettings

    for table, cls in (
        ("loop", LoopSettings),
        ("recorder", RecorderSettings),
        ("service", ServiceSettings),
        ("estimator", EstimatorSettings),
        ("cluster", ClusterSettings),
    ):
        assert set(data[table]) == {f.name for f in dataclasses.fields(cls)}, table
    assert set(data["driver"]["fmu"]) >= {f.name for f in dataclasses.fields(FmuSettings)} - {
        "faults",
        "changes",
        "fmu",
        "h0",
    }
    assert set(data["plant"]) == {f.name for f in dataclasses.fields(PlantParams)}
    from daemon.control.adp_settings import AdpSettings
    from daemon.control.fixed import FixedSettings
    from daemon.control.nmpc import NmpcSettings

    assert set(data["controller"]["fixed"]) == {f.name for f in dataclasses.fields(FixedSettings)}
    # the ADP and NMPC tables are listed commented out (their defaults are the controllers' own)
    text = path.read_text()
    for table, cls in (("adp", AdpSettings), ("nmpc", NmpcSettings)):
        block = text.split(f"# [controller.{table}]", 1)[1].split("\n\n", 1)[0]
        keys = set(re.findall(r"^# (\w+) = ", block, flags=re.M))
        assert keys == {f.name for f in dataclasses.fields(cls)}, table


BAD_CONFIGS_2 = [
    ('[plant]\nalpha = "half"\n', "'alpha'"),
    ("[plant]\nC = [1e-4, true, 1e-4]\n", "'C'"),
    ("[loop]\nhigh_limit = 0.36\n", "loop.high_limit = 0.36"),
    ("[loop]\nhigh_limit = 0.35\n", "plant.hmax"),
    (
        "[driver.serial]\nbogus = 1\n",
        "driver.serial.bogus",
    ),  # the FMU plant is in use, not this table
    ('[driver.serial]\nwatchdog_ms = "long"\n', "driver.serial.watchdog_ms"),
    (
        '[service]\nplant = "serial"\n[driver.serial]\nport = "/dev/null"\n'
        "[driver.fmu]\nsubsteps = 0\n",
        "driver.fmu.substeps",
    ),
]


@pytest.mark.parametrize("text, key", BAD_CONFIGS_2)
def test_bad_values_everywhere_in_the_file_exit_2_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    code, err = run_with_config(tmp_path, capsys, text)
    assert code == 2 and key in err, err
    assert not (tmp_path / "logs").exists()


def test_a_config_that_is_not_a_text_file_exits_2(tmp_path: Path) -> None:
    binary = tmp_path / "binary.toml"
    binary.write_bytes(Path(sys.executable).read_bytes()[:4096])
    for path, why in ((binary, "is not a text file"), (tmp_path, "is a directory")):
        proc = subprocess.run(
            tankd("run", "--config", str(path), "--controller", "fixed"),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 2 and why in proc.stderr and "--config" in proc.stderr, (
            proc.stderr
        )
        assert "Traceback" not in proc.stderr


def test_a_socket_in_a_folder_that_does_not_exist_is_refused(tmp_path: Path) -> None:
    # the socket's folder is not created: a mistyped path must not silently grow a tree of folders
    sock = tmp_path / "no" / "such" / "dir" / "x.sock"
    proc = subprocess.run(
        tankd(
            "run",
            "--controller",
            "fixed",
            "--fast",
            "--duration",
            "1",
            "--socket",
            str(sock),
            "--log-dir",
            str(tmp_path / "logs"),
        ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (
        proc.returncode == 2
        and "service.socket" in proc.stderr
        and "does not exist" not in proc.stdout
    )
    assert str(sock.parent) in proc.stderr and "--socket" in proc.stderr
    assert not (tmp_path / "no").exists() and not (tmp_path / "logs").exists()


@pytest.mark.slow
def test_two_hundred_clients_at_once_are_all_answered(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        assert d.proc is not None
        # stopped, the daemon accepts nothing: every connection waits in the listen backlog
        os.kill(d.proc.pid, signal.SIGSTOP)
        clients = []
        try:
            for _ in range(200):
                c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                c.setblocking(False)
                c.connect(str(d.sock))  # BlockingIOError (EAGAIN) once the backlog is full
                clients.append(c)
        finally:
            os.kill(d.proc.pid, signal.SIGCONT)
        answers, limited = [], 0
        for c in clients:
            c.setblocking(True)
            c.settimeout(30)
            c.sendall(b'{"cmd": "status"}\n')
        for c in clients:
            f = c.makefile("rb")
            a = json.loads(f.readline())
            for _ in range(50):  # over the socket's rate limit: answered, told when to ask again
                if a["ok"]:
                    break
                assert a["code"] == "rate_limited" and a["retry_after_s"] > 0, a
                limited += 1
                time.sleep(a["retry_after_s"])
                c.sendall(b'{"cmd": "status"}\n')
                a = json.loads(f.readline())
            answers.append(a)
            c.close()
        assert len(answers) == 200 and all(a["ok"] for a in answers)
        assert limited > 0  # 200 at once is more than the limit's burst: the limit answered too
        cli = subprocess.run(
            tankd("status", "--socket", str(d.sock)), capture_output=True, text=True, timeout=30
        )
        assert cli.returncode == 0
        d.proc.send_signal(signal.SIGTERM)
        code, _, err = d.finish()
    assert code == 0, err


@pytest.mark.slow
def test_real_time_adp2_designs_a_new_setpoint_off_the_loop_and_replay_verifies_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the default controller in real time, with measurement noise (S3), a dead sensor (a hold, then
    # a stop), a bias pushing H1's reading above high_limit (the overflow interlock), a set point
    # over the socket whose design nobody has computed yet, and a controller swap
    from daemon.cli import main as cli_main
    from daemon.control.adp_settings import AdpSettings
    from daemon.control.design import design_key

    cfg = tmp_path / "faults.toml"
    cfg.write_text(
        '[[driver.fmu.faults]]\nkind = "dead"\nchannel = 2\nstart_s = 1.0\nduration_s = 0.3\n'
        '[[driver.fmu.faults]]\nkind = "bias"\nchannel = 1\nvalue = 0.25\n'
        "start_s = 2.0\nduration_s = 0.5\n"
    )
    env = {"TANKD_DESIGN_CACHE": str(tmp_path / "designs")}
    with Daemon(
        tmp_path,
        "--duration",
        "0",
        "--scenario",
        "S3",
        "--config",
        str(cfg),
        controller="ADP-2",
        env=env,
    ) as d:
        d.wait_k(300)
        assert d.status()["controller"] == "ADP-2"
        reply = request(d.sock, {"cmd": "setpoint", "spec": "H3=0.20"})
        assert reply["ok"], reply
        d.wait_k(reply["applied_k"] + 50)
        swap = request(d.sock, {"cmd": "controller", "name": "ADP-1"})
        assert swap["ok"], swap
        d.wait_k(swap["applied_k"] + 50)
        assert request(d.sock, {"cmd": "stop"})["ok"]
        code, _, err = d.finish()
    assert code == 0, err
    path = the_log(tmp_path)
    log = read_log(path)
    steps, events = log["steps"], log["events"]
    new = setpoint_from_spec("H3=0.20", P)
    # the set point was designed off the loop and swapped in at a cycle boundary
    asked = [e for e in events if e["kind"] == "setpoint" and e.get("spec") == "H3=0.20"]
    assert [e["phase"] for e in asked] == ["requested", "applied"]
    requested, applied = asked
    assert (
        requested["k"] == reply["requested_k"]
        and applied["k"] == reply["applied_k"] > reply["requested_k"]
    )
    assert applied["design_key"] == design_key(
        P, new, AdpSettings()
    )  # the design of this set point
    k = reply["applied_k"]
    assert steps[k - 1]["h_ref"] != list(new.h) and all(
        s["h_ref"] == list(new.h) for s in steps[k:]
    )
    # while the design was computed the loop went on cycling under the old set point: the design
    # ran beside the loop, not in one of its cycles. Its own time, recorded in the cache file the
    # daemon wrote, says how many cycles that must span; half of them allows for a loaded host
    # overrunning cycles on its own. (A host fast enough to design within a cycle or two makes
    # the count check empty; the set point is still applied only at a later cycle, above.)
    with zipfile.ZipFile(tmp_path / "designs" / f"{applied['design_key']}.npz") as zf:
        design_s = json.loads(zf.read("meta.json"))["design_time_s"]
    between = steps[requested["k"] : k]
    assert len(between) >= max(1, int(design_s / 0.01) // 2), (len(between), design_s)
    assert all(s["h_ref"] != list(new.h) and s["controller"] == "ADP-2" for s in between)
    # the swap changed the controller at its cycle
    s = swap["applied_k"]
    assert {x["controller"] for x in steps[:s]} == {"ADP-2"} and {
        x["controller"] for x in steps[s:]
    } == {"ADP-1"}
    # the faults happened as planned
    states = {x["interlock"] for x in steps}
    assert {"hold", "fault", "overflow", "ok"} <= states
    assert any(
        abs(a - b) > 1e-3
        for x in steps
        for a, b in zip(x["h"][::2], x["h_true"][::2])
        if a is not None
    )
    # and replay re-runs both controllers on the logged measurements to the same commands
    assert cli_main(["replay", str(path), "--verify", "--json"]) == 0
    v = json.loads(capsys.readouterr().out)["verify"]
    assert v["ok"] is True and v["max_abs_diff_v"] == 0.0
    assert v["steps_compared"] == sum(1 for x in steps if x["u_cmd"] is not None) > 200


@pytest.mark.slow
def test_a_request_the_run_ends_before_applying_is_answered_not_left_waiting(
    tmp_path: Path,
) -> None:
    # a swap to ADP-1 whose design (an unpruned tree: about 10^4 input sequences, seconds of
    # computing, and no cache to load it from) is still being computed when a stop ends the
    # run: the loop will never apply it, and the reply says so instead of leaving the client
    # to its timeout
    slow = "[controller.adp]\nprune = false\nhorizon = 5\nlevels = 8\n"
    env = {"TANKD_DESIGN_CACHE": str(tmp_path / "designs")}
    with Daemon(tmp_path, "--duration", "0", config=slow, env=env) as d:
        d.wait_k(20)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as swap:
            swap.settimeout(60)
            swap.connect(str(d.sock))
            swap.sendall(json.dumps({"cmd": "controller", "name": "ADP-1"}).encode() + b"\n")
            d.wait_stderr("ADP-1 designing")  # logged as the design goes to a worker
            assert request(d.sock, {"cmd": "stop"})["ok"]
            reply = json.loads(swap.makefile("rb").readline())
            # answered at the end of the run, not after the design: it is not in the cache yet
            designed_before_reply = list((tmp_path / "designs").glob("*.npz"))
        code, _, err = d.finish()
    assert code == 0, err
    assert reply["ok"] is False and reply["code"] == "not_applied", reply
    assert designed_before_reply == [] and list((tmp_path / "designs").glob("*.npz"))
    assert "run ended" in reply["error"]
    log = read_log(the_log(tmp_path))
    asked = [e for e in log["events"] if e["kind"] == "controller"]
    assert [e["phase"] for e in asked] == ["requested"]  # requested, never applied
    assert {x["controller"] for x in log["steps"]} == {"fixed"}


@pytest.mark.slow
def test_the_systemd_watchdog_stops_when_the_loop_stalls(tmp_path: Path) -> None:
    # a board that goes deaf with a reply timeout of seconds: the loop thread blocks in the driver
    # while the event loop (socket, watchdog task) runs on
    from hil import Emulator

    cfg = tmp_path / "stall.toml"
    cfg.write_text(
        "[driver.serial]\nreply_timeout_ms = 3000.0\nretries = 0\ncycle_budget_ms = 6000.0\n"
        "watchdog_ms = 8000\n"
    )
    addr = str(tmp_path / "notify.sock")
    with (
        Emulator(tmp_path, "--lockstep", "--faults", "deaf@1") as emu,
        socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sd,
    ):
        sd.bind(addr)
        d = Daemon(
            tmp_path,
            "--plant",
            "serial",
            "--port",
            emu.port,
            "--duration",
            "0",
            "--config",
            str(cfg),
            env={"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "150000"},
        )
        sd.setblocking(False)
        messages: list[str] = []

        def receive() -> None:  # keep the datagram queue empty, so that no ping is lost
            while True:
                try:
                    messages.append(sd.recv(4096).decode())
                except BlockingIOError:
                    return

        with d:
            # stalled: the socket answers, k stands still over many watchdog intervals (50 ms here)
            seen: list[int] = []
            deadline = time.monotonic() + 60
            while len(seen) < 20 or len(set(seen[-20:])) != 1:
                assert time.monotonic() < deadline and d.proc.poll() is None
                receive()
                seen.append(d.status()["k"])
                time.sleep(0.05)
            stalled_at = seen[-1]
            receive()
            # the loop process outlives a killed service until its blocked read times out: it
            # has nothing more to show here, so it goes first
            os.kill(loop_process(d.proc.pid), signal.SIGKILL)
    pings = [m for m in messages if m.startswith("WATCHDOG=1")]
    times = [float(m.split("STATUS=t=", 1)[1].split("s", 1)[0]) for m in pings]
    assert len(pings) >= 3  # pinged while the loop ran ...
    # ... and only when it had advanced: over the stall (20 and more intervals with k at stalled_at)
    # a watchdog that pinged regardless would repeat the last cycle's time at every interval. The
    # status text is the last snapshot the service has read from the loop's ring, which on a
    # loaded host can lag the loop's cycle count by a ping or two: a time may repeat that often.
    assert times == sorted(times) and stalled_at > 0
    assert max(Counter(times).values()) <= 3, Counter(times).most_common(3)
