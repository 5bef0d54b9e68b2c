"""A stderr that nobody reads never holds the daemon: the log goes through a writer thread.

A real ``tankd run`` whose stderr is a pipe filled to the brim before it starts (one page,
``F_SETPIPE_SZ``, filled through a second open file description of it, so that the daemon's
own stays blocking): every request is still answered, and once the pipe is read the lines
queued meanwhile arrive. And :class:`~daemon.service.stderr_log.StderrWriter` on such a pipe
counts the lines a full queue drops and says so once it can write again.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest
from hil import START_TIMEOUT_S, tankd

from daemon.service.client import request
from daemon.service.stderr_log import StderrWriter

F_SETPIPE_SZ = 1031  # Linux's fcntl


def full_pipe() -> tuple[int, int]:
    """A pipe of one page whose buffer is full: a blocking write to it waits for a read."""
    r, w = os.pipe()
    fcntl.fcntl(w, F_SETPIPE_SZ, 4096)
    filler = os.open(f"/proc/self/fd/{w}", os.O_WRONLY | os.O_NONBLOCK)  # a description of its own
    try:
        while True:
            os.write(filler, b"#" * 512)
    except BlockingIOError:
        pass
    finally:
        os.close(filler)
    return r, w


def drain(fd: int) -> tuple[threading.Thread, list[bytes]]:
    """Read ``fd`` to its end in a thread; the thread and the chunks read so far."""
    chunks: list[bytes] = []

    def run() -> None:
        while data := os.read(fd, 65536):
            chunks.append(data)
        os.close(fd)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, chunks


def test_the_writer_counts_what_a_full_queue_drops_and_says_so_in_order() -> None:
    r, w = full_pipe()
    with os.fdopen(w, "w") as stream:
        writer = StderrWriter(stream, size=3)
        for i in range(10):  # the pipe is full: the thread holds one line at most, 3 queue
            writer.write(f"line {i}\n")
        dropped = writer.dropped
        reader, chunks = drain(r)
        deadline = time.monotonic() + 30
        while b"".join(chunks).count(b"line ") < 10 - dropped:  # the queue written out
            assert time.monotonic() < deadline, chunks
            time.sleep(0.01)
        writer.write("after\n")
        writer.close(timeout=30)
    reader.join(30)
    text = b"".join(chunks).decode()
    lines = text.lstrip("#").splitlines()
    kept = [x for x in lines if x.startswith("line ")]
    assert kept == [f"line {i}" for i in range(len(kept))] and len(kept) in (3, 4)
    assert dropped == 10 - len(kept)
    # the notice comes where the lines were lost: after those kept, before the next one
    assert lines[len(kept) :] == [
        f"tankd: {dropped} log line(s) dropped here: stderr was not read",
        "after",
    ]


@pytest.mark.slow
def test_a_daemon_whose_stderr_is_not_read_answers_every_request(tmp_path: Path) -> None:
    sock = tmp_path / "tankd.sock"
    r, w = full_pipe()
    cmd = tankd(
        "run",
        "--controller",
        "fixed",
        "--duration",
        "0",
        "--log-dir",
        str(tmp_path / "logs"),
        "--socket",
        str(sock),
    )
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=w, text=True)
    os.close(w)
    reader = None
    try:
        # the socket is there before the first log line: without the writer thread the service
        # blocks on that line and no request below gets a reply
        deadline = time.monotonic() + START_TIMEOUT_S
        while not sock.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "tankd did not start"
            time.sleep(0.05)
        assert request(sock, {"cmd": "status"}, timeout=START_TIMEOUT_S)["ok"]
        for spec in ("H3=0.20", "H3=0.18", "H3=0.19"):  # each logs two lines
            reply = request(sock, {"cmd": "setpoint", "spec": spec}, timeout=60)
            assert reply["ok"], reply
        assert request(sock, {"cmd": "stop"}, timeout=60)["ok"]
        reader, chunks = drain(r)  # read at last: the daemon writes what it queued, and ends
        out, _ = proc.communicate(timeout=120)
        reader.join(30)
    finally:
        if proc.poll() is None:  # failed: the pipe read, so that no process stays blocked on it
            if reader is None:
                reader, chunks = drain(r)
            proc.kill()
            proc.wait()
    err = b"".join(chunks).decode().lstrip("#")
    assert proc.returncode == 0, err
    assert "logging to" in err and "stop: loop stopped (stop request" in err, err
    assert [x for x in err.splitlines() if "set point" in x and "requested" in x] != []
    assert err.count("requested") == 3 and "dropped" not in err, err
    assert "steps" in out
