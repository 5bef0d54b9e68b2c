"""The firmware's own ELF: built for the ATmega2560, and run on simavr with the daemon in the loop.

Needs Debian's gcc-avr and avr-libc (the build) and simavr with libsimavr-dev (the
simulated chip); each test is skipped, naming the package, where they are missing.

The simulated-chip tests run the daemon in real time over a real pty against
``tankd emulate --firmware``. What they check does not depend on the machine's speed: the
board's trace is in simulated time (the chip's own clock), and the references are
independent of the harness: the sensor chain against the protocol's calibration (the
codec's), the simulated plant against the Python model (daemon.model, the C model's other
implementation), the watchdog's trip against the page's rule.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial
from hil import Emulator

from daemon.logs.read import read_log
from daemon.logs.replay import step_arrays
from daemon.model import PlantParams, step
from drivers import mtboard as mb
from drivers.avrsim import FIRMWARE_DIR, MissingTool, build
from drivers.base import Status
from drivers.mtboard_calibration import Calibration
from drivers.mtboard_stream import ReplyDecoder


def _build(target: str) -> Path:
    try:
        return build(target)
    except MissingTool as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def elf() -> Path:
    _build("sim")
    return _build("avr")


def wait_trace(
    emu: Emulator,
    pred: Any,
    what: str,
    proc: subprocess.Popen[Any] | None = None,
    timeout: float = 60.0,
) -> list[dict[str, Any]]:
    """Wait until some complete line satisfies ``pred``; all lines then."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        lines = emu.trace()
        if any(pred(e) for e in lines):
            return lines
        assert proc is None or proc.poll() is None, f"the daemon exited before {what}"
        time.sleep(0.05)
    raise AssertionError(f"no {what} in the board's trace within {timeout} s")


@pytest.mark.slow
def test_make_builds_the_elf_and_hex_within_the_chips_memory(tmp_path: Path) -> None:
    _build("avr")  # skips, naming the package, where avr-gcc is missing
    # a build folder of its own: the shared one holds the ELF other tests are running
    out = tmp_path / "build"
    proc = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), f"BUILD={out}", "avr"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    m = re.search(
        r"flash (\d+) bytes of 262144, RAM \(data\+bss\) (\d+) bytes of 8192", proc.stdout
    )
    assert m, proc.stdout
    flash, ram = int(m.group(1)), int(m.group(2))
    assert 0 < flash <= 256 * 1024 and 0 < ram <= 8 * 1024
    elf_file = out / "mtboard-atmega2560.elf"
    head = elf_file.read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and int.from_bytes(head[18:20], "little") == 83  # EM_AVR
    hexfile = (out / "mtboard-atmega2560.hex").read_text().splitlines()
    assert hexfile[-1] == ":00000001FF" and all(line.startswith(":") for line in hexfile)
    assert "-Werror" in proc.stdout


def _daemon(tmp: Path, port: str, duration: str, config: str) -> subprocess.Popen[str]:
    cfg = tmp / "daemon.toml"
    cfg.write_text(config)
    cmd = [
        sys.executable,
        "-m",
        "daemon",
        "run",
        "--controller",
        "fixed",
        "--plant",
        "serial",
        "--port",
        port,
        "--scenario",
        "S1",
        "--duration",
        duration,
        "--config",
        str(cfg),
        "--log-dir",
        str(tmp / "logs"),
        "--socket",
        str(tmp / "s.sock"),
    ]
    # a session of its own, so that a test can kill the service and its loop process together
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


#: a loaded machine must not turn a slow reply into a fault: the link is what is tested here
_LINK = "[driver.serial]\nreply_timeout_ms = 20.0\ncycle_budget_ms = 9.0\n"
#: ... and a stall of the daemon must not trip the watchdog where the plant is checked
_PATIENT = _LINK + "watchdog_ms = 3000\n"


@pytest.mark.slow
def test_the_daemon_drives_the_firmware_on_the_simulated_chip(tmp_path: Path, elf: Path) -> None:
    with Emulator(tmp_path, "--firmware", str(elf)) as emu:
        proc = _daemon(tmp_path, emu.port, "12", _PATIENT)
        _, err = proc.communicate(timeout=120)
        lines = emu.trace()
    assert proc.returncode == 0, err
    reqs = [e for e in lines if e["kind"] == "request"]
    assert [r["name"] for r in reqs[:4]] == ["IDENT", "INFO", "WATCHDOG", "STOP"]
    runs = [r for r in reqs if r["name"] == "SET_READ" and r["enable"]]
    assert len(runs) > 300, f"only {len(runs)} SET_READ with the pump on: {err[-2000:]}"
    samples = [e for e in lines if e["kind"] == "sample"]
    # the sensor chain: voltages -> ADC -> 16x oversampling -> counts, read back through the
    # protocol's calibration, within a millimetre of the plant's true levels
    h_true = np.array([s["h"] for s in samples])
    h_meas = np.array([Calibration().to_metres(s["counts"]) for s in samples])
    assert np.max(np.abs(h_meas - h_true)) < 1e-3
    assert all(s["status"] & 0b1110 == 0 for s in samples)  # no trip, overflow or sensor fault
    _check_plant_against_the_python_model(samples, runs)
    _check_the_link(tmp_path, lines, samples)


def _check_the_link(tmp: Path, lines: list[dict[str, Any]], samples: list[dict[str, Any]]) -> None:
    """What does not depend on the machine's load: the chip answered every request it heard,
    its DATA sequence never skipped, and every level the daemon logged is one the chip sent.

    How many replies came too late for the daemon's timeout is the load's (the loop recovered
    from each: exit 0); bench/firmware_rtt.py and the benchmarks page measure that.
    """
    asked = [e for e in lines if e["kind"] == "request" and e["name"] in ("READ", "SET_READ")]
    assert len(samples) == len(asked)
    assert all(b["seq"] - a["seq"] == 1 for a, b in itertools.pairwise(samples))
    sent = {tuple(np.round(Calibration().to_metres(s["counts"]), 12)) for s in samples}
    logs = sorted((tmp / "logs").glob("*.mcap"))
    h = step_arrays(read_log(logs[0]))["h"]
    valid = h[np.all(np.isfinite(h), axis=1)]
    assert len(valid) > 300
    assert all(tuple(np.round(row, 12)) in sent for row in valid)


def _check_plant_against_the_python_model(
    samples: list[dict[str, Any]], runs: list[dict[str, Any]]
) -> None:
    """From the first sample with the pump at its fixed duty, the Python model under that
    voltage must reach the simulated plant's last sampled levels."""
    duty = runs[-1]["duty"]
    start = next(r["t"] for r in runs if r["duty"] == duty)
    seg = [s for s in samples if s["t"] > start + 0.02 and s["pump_v"] > 0]
    a, b = seg[0], seg[-1]
    n = round((b["t"] - a["t"]) / 0.01)
    assert n > 500
    h = np.array(a["h"])
    p = PlantParams()
    for _ in range(n):
        h = step(h, duty / mb.DUTY_MAX, 0.01, p, substeps=2)
    np.testing.assert_allclose(h, b["h"], atol=5e-4)
    assert abs(h[0] - a["h"][0]) > 5e-3  # the plant did move: the check has teeth


def _read_status(port: str) -> mb.DataReply:
    with serial.serial_for_url(port, timeout=1.0) as p:
        p.reset_input_buffer()
        p.write(mb.ReadRequest().encode())
        dec = ReplyDecoder()
        end = time.monotonic() + 5
        while time.monotonic() < end:
            for item in dec.feed(p.read(16)):
                if isinstance(item, mb.DataReply):
                    return item
    raise AssertionError("no DATA reply to READ")


@pytest.mark.slow
def test_sigkill_of_the_whole_daemon_leaves_the_pump_to_the_chips_watchdog(
    tmp_path: Path, elf: Path
) -> None:
    with Emulator(tmp_path, "--firmware", str(elf)) as emu:
        proc = _daemon(tmp_path, emu.port, "0", _LINK + "watchdog_ms = 400\n")
        try:
            wait_trace(
                emu,
                lambda e: e["kind"] == "sample" and e["seq"] >= 60 and e["pump_v"] > 0,
                "the pump running",
                proc,
            )
        finally:
            # the whole daemon at once, the loop process included (which would otherwise stop
            # the pump itself): nothing on the host is left to stop it but the chip's watchdog
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        lines = wait_trace(emu, lambda e: e["kind"] == "watchdog", "watchdog trip")
        status = _read_status(emu.port)
    trip = next(e for e in lines if e["kind"] == "watchdog")
    before = [e for e in lines if e["kind"] == "request" and e["t"] < trip["t"]]
    sets = [e for e in before if e["name"] in ("SET", "SET_READ")]
    assert sets[-1]["enable"] and "STOP" not in [e["name"] for e in before[-5:]]  # it died
    # in the chip's own time: not before the timeout, and within the 2 kHz tick after it
    late_ms = (trip["t"] - sets[-1]["t"]) * 1000.0
    assert trip["timeout_ms"] == 400 and 400.0 < late_ms <= 402.0 and not trip["pump_on"]
    pump_off = [e for e in lines if e["kind"] == "pump" and not e["on"]]
    assert pump_off and abs(pump_off[-1]["t"] - trip["t"]) < 1e-3
    assert status.status & Status.WATCHDOG_TRIPPED and not status.status & Status.PUMP_ENABLED
    assert status.duty == 0


def _pump_until_after_the_change(
    emu: Emulator,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Pump at 1 V and sample until 1.5 s of board time after the plant change."""
    with serial.serial_for_url(emu.port, timeout=0.05) as p:
        p.write(mb.SetRequest(mb.DUTY_MAX, 1).encode())
        end = time.monotonic() + 60
        while time.monotonic() < end:
            p.write(mb.ReadRequest().encode())
            p.read(64)
            lines = emu.trace()
            change = [e for e in lines if e["kind"] == "plant_change"]
            if change and lines[-1]["t"] > change[0]["t"] + 1.5:
                return lines, change
    raise AssertionError("no plant change in the board's trace")


@pytest.mark.slow
def test_a_plant_change_from_the_config_reaches_the_simulated_plant(
    tmp_path: Path, elf: Path
) -> None:
    # the pump at 1 V fills the top tank; from board time 1.5 s the pump moves no water
    # ([[driver.fmu.changes]] kq = 1e-9, as for the FMU plant): the top tank must then fall
    config = "[emulator]\ninitial_levels = [0.05, 0.05, 0.05]\n"
    config += "[[driver.fmu.changes]]\nat_s = 1.5\nkq = 1e-9\n"
    with Emulator(tmp_path, "--firmware", str(elf), config=config) as emu:
        lines, change = _pump_until_after_the_change(emu)
    assert change and change[0]["index"] == 0
    samples = [e for e in lines if e["kind"] == "sample" and e["pump_v"] > 0.99]
    t_c = change[0]["t"]
    before = [s["h"][0] for s in samples if t_c - 1.0 < s["t"] < t_c]
    after = [s["h"][0] for s in samples if s["t"] > t_c + 0.2]
    assert before[-1] > before[0] + 1e-3  # filling
    assert after[-1] < after[0] - 1e-3  # draining with the pump still at 1 V
