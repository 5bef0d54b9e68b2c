"""The whole serial path in the loop: ``tankd run --plant serial`` against ``tankd emulate``
over a real pty.

The comparison with the FMU driver. Over the board, the controller sees levels that went
through 21-bit counts (about 1 µm steps) and the plant gets the duty's voltage
``round(u*16383)/16383``, not ``u``. A plain FMU-driver run therefore differs by the
feedback of those roundings (micrometres), which says nothing about the serial path. The
reference is an FMU-driver run whose signals pass through the same two roundings
(:class:`hil.QuantisedDriver`, built from the codec's own calibration helpers): then any
difference at all comes from the serial path itself (framing, lock-step timing, the
cycle semantics, calibration), and the logged levels must agree within 1e-9 m (they agree
exactly). The emulator's trace also gives the true levels of its plant at every sample:
they must follow the reference's true trajectory within 1e-9 m (they do exactly), and
the measured levels must lie within half a count of them. Against a plain FMU-driver run
the levels differ by up to about 1e-5 m over S1 with ADP-2 (it chooses differently in
about a hundred steps, reacting to the roundings); that is the quantisation of the
board, not a defect of the serial path.

The comparison is of the logged measurements, which are exactly what the controller is
given: equal measurements make any deterministic controller give equal commands, and a
sample taken one period early or late, a wrong count or a wrong duty shows as a difference
far above 1e-9 m.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from hil import Emulator, QuantisedDriver, assert_duties_clamped, tankd

from daemon.logs.read import read_log
from daemon.logs.replay import step_arrays
from daemon.service.parts import build
from daemon.service.run import Service
from daemon.service.settings import load_settings
from drivers import mtboard as mb
from drivers.base import Status
from drivers.mtboard_calibration import Calibration
from drivers.mtboard_stream import ReplyDecoder

pytestmark = pytest.mark.slow  # every test here is slow

#: the controller of the S1 comparison: ADP-2, a feedback controller whose choices react to
#: every rounding of the levels (the strict case); TANKD_HIL_CONTROLLER=fixed runs it without
#: a design, which still catches any shift of a sample, a wrong count or duty
CONTROLLER = os.environ.get("TANKD_HIL_CONTROLLER", "ADP-2")
DURATION = "250"  # the whole of S1
#: the real-time tests are about the link, not the control law: the fixed voltage starts at once
RT = ["--controller", "fixed"]


#: virtual time has no deadline: a loaded machine must not turn a slow reply into a retry
_FAST_LINK = (
    "[driver.serial]\nreply_timeout_ms = 2000.0\ncycle_budget_ms = 4000.0\nwatchdog_ms = 5000\n"
)


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(tankd("run", *args), capture_output=True, text=True, timeout=timeout)


def _log(folder: Path) -> dict[str, np.ndarray]:
    files = sorted(folder.glob("*.mcap"))
    assert len(files) == 1, files
    return step_arrays(read_log(files[0]))


def _reference_run(tmp: Path) -> dict[str, np.ndarray]:
    """S1 through the daemon's own service on the FMU driver, its signals rounded as the board
    rounds them."""
    folder = tmp / "ref"
    args = argparse.Namespace(
        config=None,
        plant="fmu",
        port=None,
        controller=CONTROLLER,
        scenario="S1",
        setpoint=None,
        duration=float(DURATION),
        fast=True,
        log_dir=folder,
        socket=str(tmp / "ref.sock"),
    )
    settings = load_settings(args)
    controller, driver, recorder = build(settings)
    code, _ = asyncio.run(Service(settings, controller, QuantisedDriver(driver), recorder).run())
    assert code == 0
    return _log(folder)


def test_s1_over_a_pty_matches_the_fmu_driver(tmp_path: Path) -> None:
    cfg = tmp_path / "serial.toml"
    # virtual time has no deadline: a loaded machine must not turn a slow reply into a retry
    cfg.write_text(
        "[driver.serial]\nreply_timeout_ms = 2000.0\ncycle_budget_ms = 4000.0\nwatchdog_ms = 5000\n"
    )
    with Emulator(tmp_path, "--lockstep") as emu, open(tmp_path / "daemon.stderr", "w+") as errfile:
        daemon = subprocess.Popen(
            tankd(
                "run",
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--scenario",
                "S1",
                "--fast",
                "--controller",
                CONTROLLER,
                "--duration",
                DURATION,
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "serial"),
                "--socket",
                str(tmp_path / "serial.sock"),
            ),
            stdout=subprocess.DEVNULL,
            stderr=errfile,
        )
        ref_q = _reference_run(tmp_path)  # meanwhile, on the other core
        daemon.wait(timeout=150)
        err = (tmp_path / "daemon.stderr").read_text()
        assert daemon.returncode == 0, err[-3000:]
        reqs = emu.requests()
        samples = [e for e in emu.trace() if e["kind"] == "sample"]
    names = [r["name"] for r in reqs]
    assert (
        names[:4] == ["IDENT", "INFO", "WATCHDOG", "STOP"]
        and reqs[2]["timeout_ms"] == 5000
        and names[-1] == "STOP"
    )
    steps = int(round(float(DURATION) / 0.01))
    assert assert_duties_clamped(reqs) == steps
    assert names.count("SET_READ") == steps and "timeout" not in err
    ser = _log(tmp_path / "serial")
    assert len(ser["h"]) == len(ref_q["h"]) == steps
    assert np.max(np.abs(ser["h"] - ref_q["h"])) <= 1e-9
    # the estimator's command is continuous in the levels: their last-digit rounding moves it by
    # far less than the board's duty step of 0.061 mV
    np.testing.assert_allclose(ser["u"], ref_q["u"], rtol=0, atol=1e-6)
    # the plant behind the board ran the reference's true trajectory: the sample of cycle k
    # (the first READ, then the SET_READ of cycle k-1) against the reference's true levels
    h_board = np.array([e["h"] for e in samples[:steps]])
    assert len(samples) == steps + 1 and [e["seq"] for e in samples[:3]] == [0, 1, 2]
    assert np.max(np.abs(h_board - ref_q["h_true"])) <= 1e-9
    # and the measured levels are the true ones to within half a count
    half_count = 0.5 * np.asarray(Calibration().gains) + 1e-12
    assert np.all(np.abs(ser["h"] - h_board) <= half_count)


# fault -> (spec, start, length) in board seconds: a lock-step board counts them from the first
# SET_READ
_WINDOWS = {
    "garbage": ("garbage=0.5", 2.5, 0.8),
    "checksum": ("checksum=0.3", 3.8, 0.8),
    "drop": ("drop=0.3", 5.1, 0.8),
    "delay": ("delay=0.3:15", 6.4, 0.8),
    "dead": ("dead=3", 7.7, 0.5),
    "unplug": ("unplug", 8.7, 0.8),
}
_RUN_S = 10.5
#: what the daemon prints of each fault (the driver's events are printed by the service, once)
_LOG_LINES = {
    "garbage": "of garbage",
    "checksum": "with a bad checksum",
    "drop": "no reply to",
    "delay": "before a request",
    "dead": "sensor_fault",
    "unplug": "is back after",
}


def test_every_injected_fault_is_survived_logged_and_recovered(tmp_path: Path) -> None:
    spec = ",".join(["seed=5"] + [f"{s}@{t}+{d}" for s, t, d in _WINDOWS.values()])
    cfg = tmp_path / "faults.toml"
    cfg.write_text(
        "[driver.serial]\nreconnect_min_ms = 50.0\nreconnect_max_ms = 200.0\n"
        "[loop]\nfault_timeout_s = 4.0\n"
    )
    # a real-time daemon over a lock-step board: the plant advances one period per cycle, so the
    # fault windows open at the same cycles however long the daemon took to start
    with Emulator(tmp_path, "--lockstep", "--faults", spec) as emu:
        res = _run(
            [
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--scenario",
                "S1",
                "--duration",
                str(_RUN_S),
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ],
            timeout=60,
        )
        reqs = emu.requests()
        trace = emu.trace()
    assert res.returncode == 0, res.stderr[-3000:]  # kept running to the end
    first_set = next(r["t"] for r in reqs if r["name"] == "SET_READ")
    log = read_log(next((tmp_path / "log").glob("*.mcap")))
    # most cycles wrote a duty, each within the clamp (how many cycles ran in the 10.5 s is the
    # host's: a loaded one skips ticks)
    assert assert_duties_clamped(reqs) > len(log.steps) / 2
    assert any(e["kind"] == "unplug" for e in trace) and any(e["kind"] == "plug" for e in trace)
    # an unplug window lasts wall-clock time, during which a lock-step board's clock stands still
    plugged = next(e["t"] for e in trace if e["kind"] == "plug")
    ends = sorted(
        (plugged if name == "unplug" else t + d, name) for name, (_, t, d) in _WINDOWS.items()
    )
    starts = [*sorted(t for _, t, _ in _WINDOWS.values()), _RUN_S + first_set]
    for name, line in _LOG_LINES.items():
        assert line in res.stderr, f"{name}: no {line!r} in the daemon's log"
    for (end, name), nxt in zip(ends, starts[1:]):
        # control resumed after the window: the board got enabled SET_READs before the next fault
        resumed = [
            r for r in reqs if r["name"] == "SET_READ" and r["enable"] and end <= r["t"] < nxt
        ]
        assert resumed, f"no control after the {name} fault window ended at board time {end}"
    names = [r["name"] for r in reqs]
    assert names.count("IDENT") == 2  # the replug reopened the board
    assert {"fault", "recovered"} <= {e["kind"] for e in log.events}
    # each of the driver's events printed once: a line per logged event, no second copy
    printed = [line for line in res.stderr.splitlines() if ": serial driver: " in line]
    logged = [e for e in log.events if e.get("source") == "driver"]
    assert len(printed) == len(logged) > 0
    assert not re.search(r"^tankd: serial \w+: ", res.stderr, re.MULTILINE)  # the driver's own


def test_a_board_that_stops_answering_stops_the_pump_and_ends_the_run(tmp_path: Path) -> None:
    cfg = tmp_path / "deaf.toml"
    cfg.write_text("[driver.serial]\nwatchdog_ms = 300\n[loop]\nfault_timeout_s = 1.0\n")
    with Emulator(
        tmp_path, "--lockstep", "--faults", "deaf@2"
    ) as emu:  # hears nothing from board time 2 s on
        res = _run(
            [
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--scenario",
                "S1",
                "--duration",
                "0",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ],
            timeout=60,
        )
        reqs = emu.requests()
        # the board's watchdog trips if the last request it heard left the pump running (on a loaded
        # host the loop may have stopped it before, after timeouts of its own)
        running = reqs[-1]["name"] in ("SET", "SET_READ") and reqs[-1]["enable"]
        trip = emu.wait_for("watchdog", timeout=10) if running else None
        unheard = [e for e in emu.trace() if e["kind"] == "unheard"]
    assert res.returncode == 3, res.stderr[-2000:]  # the loop's fault timeout ended the run
    assert (
        "fault persisted" in res.stdout + res.stderr and "no valid reply" in res.stdout + res.stderr
    )
    if trip is not None:
        assert trip["timeout_ms"] == 300 and trip["after_ms"] >= 300 and trip["t"] >= 2.0
    else:
        assert not any(e["kind"] == "watchdog" for e in emu.trace())
    # the daemon kept sending (the board recorded what it ignored), and nothing it sent was
    # carried out
    assert unheard and max(r["wall"] for r in reqs) < min(u["wall"] for u in unheard)
    assert max(r["t"] for r in reqs) < 2.0 <= min(u["t"] for u in unheard)
    assert assert_duties_clamped(reqs) > 10


def _read_status(port: str) -> mb.DataReply:
    with serial.serial_for_url(port, timeout=1.0) as p:
        p.reset_input_buffer()
        p.write(mb.ReadRequest().encode())
        dec = ReplyDecoder()
        end = time.monotonic() + 2
        while time.monotonic() < end:
            for item in dec.feed(p.read(16)):
                if isinstance(item, mb.DataReply):
                    return item
    raise AssertionError("no DATA reply to READ")


def test_sigkill_of_the_service_has_the_loop_process_stop_the_pump(tmp_path: Path) -> None:
    cfg = tmp_path / "kill.toml"
    cfg.write_text("[driver.serial]\nwatchdog_ms = 400\n")
    with Emulator(tmp_path) as emu:
        proc = subprocess.Popen(
            tankd(
                "run",
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--scenario",
                "S1",
                "--duration",
                "0",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        stops = 0
        try:
            end = time.monotonic() + 30
            while sum(1 for r in emu.requests() if r["name"] == "SET_READ" and r["enable"]) < 50:
                assert time.monotonic() < end and proc.poll() is None, (
                    "the daemon never ran the pump"
                )
                time.sleep(0.05)
            stops = sum(1 for r in emu.requests() if r["name"] == "STOP")
        finally:
            os.kill(proc.pid, signal.SIGKILL)  # the service; the loop process is its child
            proc.wait()
        end = time.monotonic() + 30
        # the loop process sees its parent gone at its next cycle boundary and stops the pump
        while sum(1 for r in emu.requests() if r["name"] == "STOP") <= stops:
            assert time.monotonic() < end, "nobody stopped the pump after the service was killed"
            time.sleep(0.05)
        status = _read_status(emu.port)
    assert not status.status & Status.PUMP_ENABLED and status.duty == 0


# ------------------------------------------------------------- virtual time needs a lock-step board


@pytest.mark.parametrize(
    "flags, config, why",
    [
        ((), None, "runs on the wall clock"),
        (("--lockstep",), "[emulator]\nperiod = 0.005\n", "lock-step period is 5000 µs"),
    ],
)
def test_fast_over_a_board_that_cannot_follow_is_refused_before_the_pump_is_enabled(
    tmp_path: Path, flags: tuple[str, ...], config: str | None, why: str
) -> None:
    with Emulator(tmp_path, *flags, config=config) as emu:
        res = _run(
            [
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--fast",
                "--duration",
                "20",
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ],
            timeout=60,
        )
        names = [r["name"] for r in emu.requests()]
    assert res.returncode == 2, res.stderr[-2000:]
    assert why in res.stderr and "--fast" in res.stderr and "Traceback" not in res.stderr
    assert names == ["IDENT", "INFO"]  # refused right after INFO: no WATCHDOG, STOP or SET_READ
    assert not list((tmp_path / "log").glob("*.mcap")) and "plant time" not in res.stdout


# ------------------------------------------------------------- interlocks and events over the board


def test_the_boards_overflow_switch_stops_the_pump_with_levels_below_the_high_limit(
    tmp_path: Path,
) -> None:
    # the switch closes at 0.06 m here; H3 starts at 0.065 m, far below loop.high_limit = 0.34 m
    cfg = tmp_path / "fast.toml"
    cfg.write_text(_FAST_LINK)
    with Emulator(
        tmp_path,
        "--lockstep",
        "--levels",
        "0.03,0.05,0.065",
        config="[emulator]\noverflow_level = 0.06\n",
    ) as emu:
        res = _run(
            [
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--fast",
                "--duration",
                "40",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ],
            timeout=120,
        )
        reqs = emu.requests()
    assert res.returncode == 0, res.stderr[-2000:]
    log = read_log(next((tmp_path / "log").glob("*.mcap")))
    steps = log.steps
    tripped = [s for s in steps if s["interlock"] == "overflow"]
    assert steps[0]["interlock"] == "overflow" and tripped
    assert all(s["u"] is None and s["status"] & Status.OVERFLOW for s in tripped)
    assert (
        max(max(s["h"]) for s in tripped) < 0.34 - 0.01
    )  # the levels alone would not have stopped it
    first = next(e for e in log.events if e["kind"] == "interlock")
    assert (
        first["state"] == "overflow" and "overflow switch" in first["message"] and first["k"] == 0
    )
    # once the switch opened (H3 drained below 0.06 m) control resumed
    resumed = next(i for i, s in enumerate(steps) if s["interlock"] == "ok")
    assert not steps[resumed]["status"] & Status.OVERFLOW and steps[resumed]["u"] == 0.75
    assert not any(
        r["name"] == "SET_READ" and r["enable"] for r in reqs[:resumed]
    )  # the pump stayed off


def test_while_the_link_is_down_every_cycle_logs_u_null_and_driver_events_carry_their_cycle(
    tmp_path: Path,
) -> None:
    cfg = tmp_path / "unplug.toml"
    cfg.write_text("[driver.serial]\nreconnect_min_ms = 50.0\nreconnect_max_ms = 100.0\n")
    # lock-step board, real-time daemon: the port vanishes after 150 cycles, for 0.6 s
    with Emulator(tmp_path, "--lockstep", "--faults", "unplug@1.5+0.6") as emu:
        res = _run(
            [
                *RT,
                "--plant",
                "serial",
                "--port",
                emu.port,
                "--duration",
                "4",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "log"),
                "--socket",
                str(tmp_path / "s.sock"),
            ],
            timeout=60,
        )
    assert res.returncode == 0, res.stderr[-2000:]
    log = read_log(next((tmp_path / "log").glob("*.mcap")))
    steps, events = log.steps, log.events
    # the driver's own events, logged at the cycle in which they happened (the loop drains them
    # each cycle)
    lost = next(
        e for e in events if e.get("problem") == "link_lost" and e.get("source") == "driver"
    )
    back = next(e for e in events if e.get("problem") == "reconnected")
    assert back["kind"] == "recovered" and lost["kind"] == "fault"
    k0, k1 = lost["k"], back["k"]
    assert lost["t"] == steps[k0]["t"] and back["t"] == steps[k1]["t"]
    # the cycle that lost the port is the first without a command; up to it the pump was controlled
    assert steps[k0 - 1]["u"] is not None and steps[k0]["u"] is None
    # every cycle while the port was gone read nothing and logged u = null
    down = steps[k0 + 1 : k1]
    assert len(down) > 10 and all(s["h"] == [None, None, None] for s in down)
    assert all(s["u"] is None and s["interlock"] == "fault" for s in steps[k0:k1])
    assert all(s["u_cmd"] is None for s in down)  # nothing to control with: no command was computed
    # the cycle after the reconnect reads the board again
    assert any(x is not None for x in steps[k1 + 1]["h"])
    # what the interlock event says is what the log shows: no hold is announced for a lost link.
    # The episode ends at the interlocks' own "recovered" (the first valid reading, in cycle k1
    # or k1 + 1); what comes after it (a write that times out on the new port, say) is another
    # episode's
    first = next(i for i, e in enumerate(events) if e["k"] >= k0)
    end = next(
        i
        for i, e in enumerate(events)
        if i > first and e["kind"] == "recovered" and e.get("source") != "driver"
    )
    assert k1 <= events[end]["k"] <= k1 + 1
    said = [e for e in events[first:end] if e["kind"] == "interlock"]
    assert (
        [e["state"] for e in said] == ["fault"]
        and "u null" in said[0]["message"]
        and said[0]["k"] == k0
    )
