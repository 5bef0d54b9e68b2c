"""Helpers of the hardware-in-the-loop tests: a real ``tankd emulate`` process on a real pty
or TCP port, a real ``tankd run``.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.model import PlantParams
from daemon.service.client import request
from drivers import mtboard as mb
from drivers.base import Driver, Reading
from drivers.mtboard_calibration import Calibration, duty_to_volts, volts_to_duty
from drivers.registry import make_driver

__all__ = [
    "Daemon",
    "Emulator",
    "tankd",
    "QuantisedDriver",
    "CLAMP_DUTIES",
    "assert_duties_clamped",
    "drive_board",
]

#: how long a daemon or an emulator may take to start (a deadline for a failure only: the
#: harness waits on the socket or the ready line, and a loaded machine starts slowly)
START_TIMEOUT_S = 180.0

#: the duties a running pump may receive: the 0.54-1 V clamp in board units
CLAMP_DUTIES = (volts_to_duty(0.54), mb.DUTY_MAX)


def tankd(*args: str) -> list[str]:
    """The command line of ``tankd ARGS`` with this interpreter."""
    return [sys.executable, "-m", "daemon", *args]


def assert_duties_clamped(requests: list[dict[str, Any]]) -> int:
    """Every SET/SET_READ is within the clamp with the pump enabled, or 0 with it disabled.

    Returns how many.
    """
    lo, hi = CLAMP_DUTIES
    n = 0
    for r in requests:
        if r["name"] in ("SET", "SET_READ"):
            n += 1
            assert (r["enable"] and lo <= r["duty"] <= hi) or (
                not r["enable"] and r["duty"] == 0
            ), r
    return n


class QuantisedDriver(Driver):
    """An FMU driver whose signals pass through the board's quantisation: levels via counts,
    volts via duty.

    The reference of the serial HIL test: the same plant and the same rounding as the
    emulator applies, without the serial path in between.
    """

    name = "fmu"

    def __init__(self, inner: Driver, cal: Calibration | None = None) -> None:
        self.inner = inner
        self.cal = cal or Calibration()

    def open(self) -> None:
        self.inner.period = self.period
        self.inner.open()

    def read(self) -> Reading:
        r = self.inner.read()
        h: NDArray[np.float64] = self.cal.quantise(r.h)
        return Reading(t=r.t, h=h, status=r.status, seq=r.seq, h_true=r.h_true)

    def write(self, u: float) -> None:
        self.inner.write(duty_to_volts(volts_to_duty(u)))

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


class Daemon:
    """``tankd run`` (real time unless ``--fast``) in a child process; entered once its loop
    answers with k > 0.

    ``controller`` defaults to ``fixed``, which starts at once where the control law does not
    matter; ``config`` is TOML text written to a file and passed with ``--config``; ``env``
    is added to the environment.
    """

    def __init__(
        self,
        tmp: Path,
        *args: str,
        env: dict[str, str] | None = None,
        controller: str = "fixed",
        config: str = "",
    ) -> None:
        self.tmp = tmp
        self.sock = tmp / "tankd.sock"
        extra: list[str] = []
        if config:
            cfg = tmp / "daemon.toml"
            cfg.write_text(config)
            extra = ["--config", str(cfg)]
        self.cmd = tankd(
            "run",
            "--controller",
            controller,
            "--log-dir",
            str(tmp / "logs"),
            "--socket",
            str(self.sock),
            *extra,
            *args,
        )
        self.env = {**os.environ, **(env or {})}
        self.proc: subprocess.Popen[str] | None = None
        self._err: list[str] = []  # stderr's lines, once wait_stderr reads them
        self._err_reader: threading.Thread | None = None
        self._err_seen = threading.Condition()

    def __enter__(self) -> Daemon:
        self.proc = subprocess.Popen(
            self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=self.env
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"tankd exited early: {self.proc.communicate()}")
            if self.sock.exists():
                try:
                    if self.status()["k"] > 0:
                        return self
                except (OSError, KeyError, RuntimeError):
                    pass
            time.sleep(0.05)
        self.__exit__()  # no __exit__ follows a failed __enter__: do not leave the daemon running
        raise RuntimeError(f"tankd did not run a cycle within {START_TIMEOUT_S} s")

    def status(self) -> dict[str, Any]:
        return request(self.sock, {"cmd": "status"}, timeout=10)

    def wait_k(self, k: int, timeout: float = 60) -> int:
        """Wait until the loop has run ``k`` cycles; the cycle count then."""
        deadline = time.monotonic() + timeout
        while (now := self.status()["k"]) < k:
            assert time.monotonic() < deadline, f"the loop did not reach k = {k}"
            time.sleep(0.02)
        return int(now)

    def wait_stderr(self, text: str, timeout: float = 60) -> str:
        """Wait for a line of the daemon's stderr that contains ``text``; that line. From the
        first call on, a thread reads stderr; :meth:`finish` returns every line."""
        assert self.proc is not None and self.proc.stderr is not None
        if self._err_reader is None:
            stream = self.proc.stderr

            def read() -> None:
                for line in stream:
                    with self._err_seen:
                        self._err.append(line)
                        self._err_seen.notify_all()

            self._err_reader = threading.Thread(target=read, daemon=True)
            self._err_reader.start()
        with self._err_seen:
            found = self._err_seen.wait_for(
                lambda: next((x for x in self._err if text in x), None), timeout
            )
        assert found, f"no line with {text!r} on the daemon's stderr: {''.join(self._err)}"
        return found

    def finish(self, timeout: float = 60) -> tuple[int, str, str]:
        """Wait for the daemon to end by itself: exit code, stdout, stderr."""
        assert self.proc is not None
        if self._err_reader is None:
            out, err = self.proc.communicate(timeout=timeout)
            return self.proc.returncode, out, err
        assert self.proc.stdout is not None
        self.proc.wait(timeout)
        out = self.proc.stdout.read()
        self._err_reader.join(timeout)
        return self.proc.returncode, out, "".join(self._err)

    def stop(self, timeout: float = 60) -> tuple[int, str, str]:
        """Ask the daemon to stop over its socket, then :meth:`finish`."""
        assert self.proc is not None
        if self.proc.poll() is None:
            request(self.sock, {"cmd": "stop"}, timeout=10)
        return self.finish(timeout)

    def logs(self) -> list[Path]:
        """The run's MCAP files, oldest first."""
        return sorted((self.tmp / "logs").glob("*.mcap"), key=lambda p: p.stat().st_mtime_ns)

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


class Emulator:
    """A real ``tankd emulate`` in a child process (tests, benchmarks); a context manager.

    ``where`` is ``"pty"`` (a symlink ``NAME`` in ``folder``) or ``"tcp"`` (any free port);
    ``args`` are further flags (``--lockstep``, ``--faults ...``), ``config`` the text of a
    TOML file for ``--config``. On entry it waits for the ``ready`` line; :attr:`port` is
    then what the driver's ``port`` takes. With ``trace`` (default) every request and board
    event is written to ``NAME.trace.jsonl``, a named pipe that a thread here drains into
    memory, so that :meth:`trace` never reads a file the emulator is still writing.
    """

    def __init__(
        self,
        folder: Path,
        *args: str,
        where: str = "pty",
        config: str | None = None,
        name: str = "board",
        trace: bool = True,
    ) -> None:
        self.link = folder / name
        self.trace_path = folder / f"{name}.trace.jsonl"
        self.log_path = folder / f"{name}.stderr"
        cmd = [
            sys.executable,
            "-m",
            "daemon",
            "emulate",
            *(["--link", str(self.link)] if where == "pty" else ["--tcp", "0"]),
            *args,
        ]
        self._lines: list[str] = []
        self._lines_lock = threading.Lock()
        self._reader: threading.Thread | None = None
        if trace:
            cmd += ["--trace", str(self.trace_path)]
        if config is not None:
            cfg = folder / f"{name}.toml"
            cfg.write_text(config)
            cmd += ["--config", str(cfg)]
        self.cmd = cmd
        self.proc: subprocess.Popen[str] | None = None
        self.port = ""

    def _pump(self) -> bool:
        """Move what the trace pipe holds into memory; False when no writer has it open."""
        with self._lines_lock:
            while True:
                try:
                    chunk = os.read(self._fifo, 65536)
                except BlockingIOError:
                    return True
                if not chunk:
                    return False
                *complete, self._partial = (self._partial + chunk).split(b"\n")
                self._lines.extend(x.decode() for x in complete if x.strip())

    def _drain(self) -> None:
        """Keep the pipe from filling (a full pipe would stop the emulator) until the end;
        each writer (the emulator; with ``--firmware`` also the chip's harness) may open and
        close it many times."""
        while not self._closing:
            if self._pump():
                select.select([self._fifo], [], [], 0.05)
            else:
                time.sleep(0.01)

    def __enter__(self) -> Emulator:
        self._closing = False
        if "--trace" in self.cmd:
            os.mkfifo(self.trace_path)
            # held open by this process from the start: a writer's open never waits, and what
            # is written before a call of trace() is in the pipe or already read when it runs
            self._fifo = os.open(self.trace_path, os.O_RDONLY | os.O_NONBLOCK)
            self._partial = b""
            self._reader = threading.Thread(target=self._drain, daemon=True)
            self._reader.start()
        self._stderr = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            self.cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready "):
            self.proc.kill()
            self.proc.wait()
            self._stop_reader()
            raise RuntimeError(
                f"tankd emulate did not start: {line!r}; its stderr: {self.log_path.read_text()}"
            )
        fields = dict(kv.split("=", 1) for kv in line.split()[1:])
        self.port = str(self.link) if "link" in fields else f"socket://{fields['tcp']}"
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()
        self._stop_reader()

    def _stop_reader(self) -> None:
        if self._reader is not None and not self._closing:
            self._closing = True
            self._reader.join()
            self._pump()
            os.close(self._fifo)

    def trace(self) -> list[dict[str, Any]]:
        """Everything the board saw and did so far (one dict per complete trace line)."""
        if self._reader is not None and not self._closing:
            self._pump()
        with self._lines_lock:
            lines = list(self._lines)
        return [json.loads(x) for x in lines]

    def requests(self) -> list[dict[str, Any]]:
        """The requests the board received, in order."""
        return [e for e in self.trace() if e["kind"] == "request"]

    def wait_for(self, kind: str, timeout: float = 10.0) -> dict[str, Any]:
        """The first trace event of ``kind``, waiting for it up to ``timeout`` s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in self.trace():
                if e["kind"] == kind:
                    return e
            time.sleep(0.02)
        raise TimeoutError(f"no {kind!r} event in the emulator's trace within {timeout} s")


def drive_board(
    emu: Emulator, u: NDArray[np.float64], params: PlantParams
) -> tuple[list[int], NDArray[np.float64]]:
    """Run the serial driver on the emulated board ``emu`` for the inputs ``u`` (a read and a
    write each); the duties the board received (SET_READ) and the levels it sampled, from its
    trace.
    """
    d = make_driver(
        "serial", {"port": emu.port, "reply_timeout_ms": 250.0, "cycle_budget_ms": 1000.0}, params
    )
    d.open()
    try:
        for uk in u:
            d.read()
            d.write(float(uk))
    finally:
        d.close()
    trace = emu.trace()
    duties = [r["duty"] for r in trace if r["kind"] == "request" and r["name"] == "SET_READ"]
    return duties, np.array([e["h"] for e in trace if e["kind"] == "sample"])
