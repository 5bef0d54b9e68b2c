"""The MT-BOARD firmware on a simulated ATmega2560: ``tankd emulate --firmware ELF``.

The firmware in ``firmware/`` (``make -C firmware``) is the board a lab flashes; this module
builds it and runs the very ELF on simavr through the C harness ``firmware/sim/harness.c``
(``make -C firmware sim``): UART0 bridged to a pty whose slave is reachable through
``--link``, the three ADC inputs driven by the project's C plant model (``plant_fmu/src/model.c``)
through the sensors' transfer, the pump voltage read back from the PWM pin, the overflow
switch from the levels, in real time. The configuration is the Python emulator's
(:func:`drivers.emulator_settings.load_settings`: ``[emulator]``, ``[plant]``,
``[driver.fmu.plant]`` and ``[[driver.fmu.changes]]``); changes are sent to the harness at
their board time.
``--trace FILE`` gets the harness's JSON lines: ``ready``, ``request``, ``rejected``,
``sample``, ``watchdog`` (the board's watchdog lamp lit, with the pump's state),
``pump``, ``plant_change``.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from daemon.config import ConfigError
from daemon.model import PlantParams
from drivers import emulator
from drivers.emulator_ports import PtyPort
from drivers.emulator_settings import EmulatorSettings, load_settings
from drivers.fmu import make as make_fmu
from drivers.plant_changes import PLANT_FIELDS, ChangeProgress, ChangeSchedule, fmu_values

__all__ = [
    "FIRMWARE_DIR",
    "FRONTEND",
    "MissingTool",
    "build",
    "add_arguments",
    "main",
    "plant_setup",
    "run_firmware",
]

log = logging.getLogger(__name__)

#: the firmware's source tree
FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "firmware"

#: what each build target needs: (a file or command, the Debian package that provides it)
_NEEDS: dict[str, list[tuple[str, str]]] = {
    "host": [("cc", "gcc"), ("make", "make")],
    "avr": [
        ("avr-gcc", "gcc-avr"),
        ("/usr/lib/avr/include/avr/io.h", "avr-libc"),
        ("make", "make"),
    ],
    "sim": [
        ("cc", "gcc"),
        ("pkg-config", "pkg-config"),
        ("/usr/include/simavr/sim_avr.h", "libsimavr-dev"),
        ("make", "make"),
    ],
}
_ARTIFACT = {
    "host": "libmtboard-host.so",
    "avr": "mtboard-atmega2560.elf",
    "sim": "mtboard-sim",
}


class MissingTool(ConfigError):
    """A tool or library the firmware's build needs is not installed (names the package)."""


def _read_frontend() -> dict[str, float]:
    """The sensors' analog front end as ``firmware/core/config.h`` declares it (one source)."""
    text = (FIRMWARE_DIR / "core" / "config.h").read_text()
    names = {
        "vref": "MTB_VREF",
        "v_zero": "MTB_SENSOR_V_ZERO",
        "v_per_m": "MTB_SENSOR_V_PER_M",
        "v_min": "MTB_SENSOR_V_MIN",
        "v_max": "MTB_SENSOR_V_MAX",
    }
    out = {}
    for key, macro in names.items():
        m = re.search(rf"#define {macro} ([0-9.eE+-]+)", text)
        assert m, f"{macro} is not defined in firmware/core/config.h"
        out[key] = float(m.group(1))
    return out


#: the level sensors' transfer V = v_zero + v_per_m * H, the ADC reference and the valid window
FRONTEND = _read_frontend()


def build(target: str) -> Path:
    """Build ``target`` (``host``, ``avr`` or ``sim``) with make; the artifact's path.

    The build folder is ``$TANKD_FIRMWARE_BUILD`` if set (the tests build there, not in the
    source tree), else ``firmware/build``.

    Raises :class:`MissingTool` naming the Debian package when a tool is absent, and
    :class:`ConfigError` with the compiler's output when the build fails.
    """
    for need, package in _NEEDS[target]:
        found = Path(need).exists() if need.startswith("/") else shutil.which(need)
        if not found:
            raise MissingTool(
                f"building the firmware's {target} target needs {need}: install the Debian "
                f"package {package} (apt-get install {package})"
            )
    build_dir = Path(os.environ.get("TANKD_FIRMWARE_BUILD", "").strip() or FIRMWARE_DIR / "build")
    build_dir.mkdir(parents=True, exist_ok=True)
    # one make at a time: two test workers or two emulators building at once would each relink
    # an artifact the other is about to run
    with open(build_dir / ".lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        proc = subprocess.run(
            ["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={build_dir}", target],
            capture_output=True,
            text=True,
        )
    if proc.returncode != 0:
        raise ConfigError(f"make -C {FIRMWARE_DIR} {target} failed:\n{proc.stdout}{proc.stderr}")
    return build_dir / _ARTIFACT[target]


# --------------------------------------------------------------------------------------
# tankd emulate --firmware ELF


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``tankd emulate``: the Python emulator's, and ``--firmware``."""
    emulator.add_arguments(parser)
    parser.add_argument(
        "--firmware",
        type=Path,
        metavar="ELF",
        help="run this MT-BOARD firmware ELF (make -C firmware) on a simulated ATmega2560 "
        "instead of the Python board; real time, over --link only",
    )
    parser.add_argument(
        "--priority",
        type=int,
        default=0,
        metavar="P",
        help="with --firmware: run the simulated chip at SCHED_FIFO priority P (1..99; default 0, "
        "the normal scheduler), above the daemon's loop.realtime_priority, so that the host's "
        "load cannot hold the board up as it cannot hold up a real one",
    )
    parser.add_argument(
        "--hold-levels",
        action="store_true",
        help="with --firmware: the plant keeps its start levels until the pump first runs, so "
        "that a run starts from them however long the daemon takes to start (comparisons)",
    )


def main(args: argparse.Namespace) -> int:
    """``tankd emulate``: the firmware on simavr with ``--firmware``, else the Python board."""
    if args.firmware is None:
        return emulator.main(args)
    return run_firmware(args)


def _check_args(args: argparse.Namespace) -> Path:
    if args.link is None:
        raise ConfigError("--firmware serves a pty: give --link PATH (not --tcp)")
    if args.lockstep:
        raise ConfigError(
            "--firmware runs a real-time board (INFO says so): --lockstep does not apply; "
            "drop it, and run the daemon without --fast"
        )
    if args.faults:
        raise ConfigError(
            "--faults is the Python board's fault injection; with --firmware, inject faults "
            "on the rig's side (drop --faults)"
        )
    if not 0 <= args.priority <= 99:
        raise ConfigError(f"--priority {args.priority}: allowed 0 (normal scheduler) or 1..99")
    elf = Path(args.firmware)
    if not elf.is_file():
        raise ConfigError(
            f"--firmware {str(elf)!r}: no such file; build it with make -C {FIRMWARE_DIR}"
        )
    return elf


def plant_setup(args: argparse.Namespace) -> tuple[EmulatorSettings, PlantParams, ChangeSchedule]:
    """The emulator's configuration (its own loader) and the plant over the run.

    The plant's parameters and changes are checked by the FMU driver's settings, exactly as
    for the Python emulator; the harness then simulates them with the same C model.
    """
    settings, params, plant_table = load_settings(args)
    if settings.fmu:
        raise ConfigError(
            f"emulator.fmu = {settings.fmu!r}: with --firmware the rig is the project's C plant "
            "model; remove emulator.fmu"
        )
    if settings.faults:
        raise ConfigError(
            f"emulator.faults = {settings.faults!r}: fault injection is the Python board's; "
            "with --firmware remove it"
        )
    ref = EmulatorSettings()
    for key in ("gains", "biases", "protocol_major", "protocol_minor"):
        if getattr(settings, key) != getattr(ref, key):
            log.warning(
                "emulator.%s is the Python board's: the firmware reports its own (%s); see "
                "docs/firmware.md, Calibration",
                key,
                "calibration" if key in ("gains", "biases") else "protocol 1.1",
            )
    table = {**plant_table, "h0": list(settings.initial_levels), "substeps": settings.substeps}
    drv = make_fmu(table, params)
    return settings, drv.params, drv.schedule


def _harness_command(
    harness: Path, elf: Path, fd: int, settings: EmulatorSettings, params: PlantParams
) -> list[str]:
    cmd = [str(harness), "--elf", str(elf), "--fd", str(fd)]
    cmd += ["--period", repr(settings.period), "--substeps", str(settings.substeps)]
    cmd += ["--overflow-level", repr(settings.overflow_level)]
    cmd += ["--levels", ",".join(repr(float(h)) for h in settings.initial_levels)]
    for name in PLANT_FIELDS:
        for key, value in fmu_values(name, getattr(params, name)).items():
            cmd += ["--param", f"{key}={value!r}"]
    return cmd


class _Shutdown(Exception):
    pass


def run_firmware(args: argparse.Namespace) -> int:
    """Serve the firmware on the simulated chip until SIGTERM or SIGINT (or the chip stops)."""
    logging.basicConfig(level=logging.INFO, format="tankd emulate: %(message)s", stream=sys.stderr)
    elf = _check_args(args)
    settings, params, schedule = plant_setup(args)
    harness = build("sim")
    port = PtyPort(args.link)
    port.plug()
    assert port.master is not None
    cmd = _harness_command(harness, elf, port.master, settings, params)
    cmd += ["--priority", str(args.priority), "--hold-levels", str(int(args.hold_levels))]
    if args.trace:
        cmd += ["--trace", str(args.trace)]

    def shutdown(signum: int, frame: Any) -> None:
        raise _Shutdown(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, shutdown)
    signal.signal(signal.SIGINT, shutdown)
    proc = subprocess.Popen(
        cmd, pass_fds=[port.master], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        return _serve(proc, port, schedule, args.trace)
    except _Shutdown as exc:
        log.info("stopping on %s", exc)
        return 0
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait()
        port.unplug()


def _serve(
    proc: subprocess.Popen[str], port: PtyPort, schedule: ChangeSchedule, trace: Path | None
) -> int:
    """Wait for the harness, then feed it the plant's changes at their board time."""
    assert proc.stdout is not None and proc.stdin is not None
    line = proc.stdout.readline()
    if not line.startswith("ready"):
        proc.kill()
        proc.wait()
        raise ConfigError(f"the simavr harness did not start: {line.strip()!r}")
    t0 = time.monotonic()
    log.info("serving MT-BOARD firmware on simavr (real time) on %s", port.describe())
    print(f"ready {port.describe()}", flush=True)
    progress = ChangeProgress(schedule)
    stdin = proc.stdin

    def send(values: dict[str, float]) -> None:
        stdin.write("".join(f"set {k} {v!r}\n" for k, v in values.items()))
        stdin.flush()

    while proc.poll() is None:
        t = time.monotonic() - t0
        if t + 1e-9 >= progress.due:
            for message, index, phase in progress.advance(t, send):
                log.info("%s", message)
                _trace_line(
                    trace, t, "plant_change", message=message, index=index, phase=phase.value
                )
        time.sleep(0.05)
    log.info("the simulated chip stopped (harness exit %s)", proc.returncode)
    return 0 if proc.returncode == 0 else 3


def _trace_line(trace: Path | None, t: float, kind: str, **fields: Any) -> None:
    if trace is None:
        return
    with open(trace, "a", encoding="utf-8") as f:  # one write of one line: the harness appends too
        f.write(json.dumps({"wall": round(t, 6), "t": round(t, 6), "kind": kind, **fields}) + "\n")
