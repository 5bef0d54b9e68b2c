"""The loop in a process of its own, seen from outside: real child processes, real sockets,
the kernel's own tables (``/proc``) and the MCAP logs.

- the two paths (the loop in the service's process, and in the loop process driven in lock
  step through the ring and the command pipe) log the same steps, bit for bit;
- the loop process holds no listening socket (the service holds the control socket, the
  metrics endpoint, the live view's gate and the Foxglove server's loopback port behind it);
- SIGKILL of the loop process: the service finishes the log, says why and exits 3;
- SIGKILL of the service: the loop process stops the pump and ends, and the log is
  readable up to where it breaks off.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from hil import Daemon, tankd
from proc_tables import listening_inodes, loop_process, socket_inodes, thread_names
from test_service import read_log, read_truncated

#: the fields of a step that are measured on the wall clock, not computed
TIMING = ("compute_us", "read_us", "write_us", "lateness_us")


def _fast_run(tmp: Path, process: str) -> dict[str, Any]:
    tmp.mkdir()
    cfg = tmp / "run.toml"
    cfg.write_text(f'[loop]\nprocess = "{process}"\n')
    proc = subprocess.run(
        tankd(
            "run",
            "--fast",
            "--scenario",
            "S3",
            "--duration",
            "40",
            "--config",
            str(cfg),
            "--log-dir",
            str(tmp / "logs"),
            "--socket",
            str(tmp / "s.sock"),
        ),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    (path,) = sorted((tmp / "logs").glob("*.mcap"))
    return read_log(path)


@pytest.mark.slow
def test_the_loop_process_logs_the_same_steps_bit_for_bit(tmp_path: Path) -> None:
    inline = _fast_run(tmp_path / "inline", "inline")
    child = _fast_run(tmp_path / "child", "child")
    assert len(inline["steps"]) == len(child["steps"]) == 4000

    def computed(steps: list[dict[str, Any]]) -> list[str]:
        # each step as its JSON text without the wall-clock fields: floats compared as the
        # log's own digits, which round-trip the doubles exactly
        return [json.dumps({k: v for k, v in s.items() if k not in TIMING}) for s in steps]

    assert computed(inline["steps"]) == computed(child["steps"])
    # the re-designs (asked for and swapped in at the same cycles) and the stop
    assert inline["events"] == child["events"]
    assert any(e["kind"] == "redesign" for e in child["events"])


def test_the_loop_process_holds_no_listening_socket(tmp_path: Path) -> None:
    cfg = "[metrics]\nenabled = true\nport = 0\n[live]\nenabled = true\nport = 0\n"
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        assert d.proc is not None
        child = loop_process(d.proc.pid)
        listening = listening_inodes(d.proc.pid)
        service_listens = socket_inodes(d.proc.pid) & listening
        loop_listens = socket_inodes(child) & listening
        code, _, err = d.stop()
    assert code == 0, err
    # the control socket, the metrics endpoint, the live view's gate and the Foxglove
    # server's loopback port behind the gate: all the service's
    assert len(service_listens) >= 4
    assert not loop_listens


def test_the_daemons_threads_are_named_for_the_kernel(tmp_path: Path) -> None:
    """``top -H`` and ``ps -L`` tell the loop's thread from the recorder's: the kernel has
    each thread's name, as its own tables show."""
    with Daemon(tmp_path, "--duration", "0") as d:
        assert d.proc is not None
        d.status()  # the control socket answered: the work is under way on every thread
        service = thread_names(d.proc.pid)
        loop = thread_names(loop_process(d.proc.pid))
        code, _, err = d.stop()
    assert code == 0, err
    assert {"tankd-recorder", "tankd-stderr"} <= set(service) and "tankd-loop" not in service
    assert "tankd-loop" in loop and "tankd-recorder" not in loop


def test_sigkill_of_the_loop_process_finishes_the_log_and_exits_3(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        assert d.proc is not None
        d.wait_k(30)
        os.kill(loop_process(d.proc.pid), signal.SIGKILL)
        code, _, err = d.finish()
    assert code == 3, err
    assert "the loop process died (signal 9)" in err
    (path,) = d.logs()
    log = read_log(path)
    assert log["summary"] is not None  # finished
    fault = [e for e in log["events"] if e["kind"] == "fault"]
    assert fault and fault[-1]["problem"] == "loop_process"
    assert [s["k"] for s in log["steps"]] == list(range(len(log["steps"])))
    assert len(log["steps"]) >= 30


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state == "Z"


def test_sigkill_of_the_service_stops_the_loop_process(tmp_path: Path) -> None:
    with Daemon(tmp_path, "--duration", "0") as d:
        assert d.proc is not None
        d.wait_k(30)
        child = loop_process(d.proc.pid)
        d.proc.kill()
        d.proc.wait()
        deadline = time.monotonic() + 60
        while not _gone(child):  # it sees its parent gone at the next cycle boundary
            assert time.monotonic() < deadline, "the loop process outlived the service"
            time.sleep(0.05)
        (path,) = d.logs()
    steps = read_truncated(path)
    assert [s["k"] for _, s in steps] == list(range(len(steps)))
