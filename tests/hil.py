"""Helpers of the hardware-in-the-loop tests: a real ``tankd emulate`` process on a real pty or TCP port."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers import mtboard as mb
from drivers.base import Driver, Reading

__all__ = ["Emulator", "tankd", "QuantisedDriver", "CLAMP_DUTIES"]

#: the duties a running pump may receive: the 0.54-1 V clamp in board units
CLAMP_DUTIES = (mb.volts_to_duty(0.54), mb.DUTY_MAX)


def tankd(*args: str) -> list[str]:
    """The command line of ``tankd ARGS`` with this interpreter."""
    return [sys.executable, "-m", "daemon", *args]


class Emulator:
    """``tankd emulate`` in a child process; a context manager that waits for its ``ready`` line.

    ``where`` is ``"pty"`` (a symlink ``board`` in ``tmp``) or ``"tcp"`` (any free port).
    The trace (one JSON line per request and board event) and stderr land in ``tmp``.
    """

    def __init__(self, tmp: Path, *args: str, where: str = "pty", config: str | None = None, name: str = "board") -> None:
        self.tmp = tmp
        self.link = tmp / name
        self.trace_path = tmp / f"{name}.trace.jsonl"
        self.log_path = tmp / f"{name}.stderr"
        cmd = tankd("emulate", *(["--link", str(self.link)] if where == "pty" else ["--tcp", "0"]),
                    "--trace", str(self.trace_path), *args)
        if config is not None:
            cfg = tmp / f"{name}.toml"
            cfg.write_text(config)
            cmd += ["--config", str(cfg)]
        self.cmd = cmd
        self.proc: subprocess.Popen[str] | None = None
        self.port = ""

    def __enter__(self) -> Emulator:
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self._log, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready "):
            self.proc.kill()
            raise RuntimeError(f"emulator did not start: {line!r}; stderr: {self.log_path.read_text()}")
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
        self._log.close()

    def trace(self) -> list[dict[str, Any]]:
        """Everything the board saw and did so far."""
        if not self.trace_path.exists():
            return []
        return [json.loads(x) for x in self.trace_path.read_text().splitlines() if x.strip()]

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
        raise AssertionError(f"no {kind!r} event in the emulator's trace within {timeout} s")

    def stderr(self) -> str:
        return self.log_path.read_text()


def assert_duties_clamped(requests: list[dict[str, Any]]) -> int:
    """Every SET/SET_READ is within the clamp with the pump enabled, or 0 with it disabled; returns how many."""
    lo, hi = CLAMP_DUTIES
    n = 0
    for r in requests:
        if r["name"] in ("SET", "SET_READ"):
            n += 1
            assert (r["enable"] and lo <= r["duty"] <= hi) or (not r["enable"] and r["duty"] == 0), r
    return n


class QuantisedDriver(Driver):
    """An FMU driver whose signals pass through the board's quantisation: levels via counts, volts via duty.

    The reference of the serial HIL test: the same plant and the same rounding as the
    emulator applies, without the serial path in between.
    """

    name = "fmu"

    def __init__(self, inner: Driver, cal: mb.Calibration | None = None) -> None:
        self.inner = inner
        self.cal = cal or mb.Calibration()

    def open(self) -> None:
        self.inner.period = self.period
        self.inner.open()

    def read(self) -> Reading:
        r = self.inner.read()
        h: NDArray[np.float64] = self.cal.quantise(r.h)
        return Reading(t=r.t, h=h, status=r.status, seq=r.seq, h_true=r.h_true)

    def write(self, u: float) -> None:
        self.inner.write(mb.duty_to_volts(mb.volts_to_duty(u)))

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


def pids_alive(pid: int) -> bool:
    """Whether process ``pid`` still exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
