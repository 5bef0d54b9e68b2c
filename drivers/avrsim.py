"""The MT-BOARD firmware on a simulated ATmega2560: ``tankd emulate --firmware ELF``.

The firmware in ``firmware/`` (``make -C firmware``) is the board a lab flashes; this module
builds it and runs the very ELF on simavr through the C harness ``firmware/sim/harness.c``
(``make -C firmware sim``): UART0 bridged to a pty whose slave is reachable through
``--link``, the three ADC inputs driven by the project's C plant model (``plant_fmu/src/model.c``)
through the sensors' transfer, the pump voltage read back from the PWM pin, the overflow
switch from the levels, in real time. The configuration is the Python emulator's
(:func:`drivers.emulator._settings`: ``[emulator]``, ``[plant]``, ``[driver.fmu.plant]`` and
``[[driver.fmu.changes]]``); changes are sent to the harness at their board time.
``--trace FILE`` gets the harness's JSON lines: ``ready``, ``request``, ``rejected``,
``sample``, ``watchdog`` (the board's watchdog lamp lit, with the pump's state),
``pump``, ``plant_change``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from daemon.config import ConfigError

__all__ = ["FIRMWARE_DIR", "FRONTEND", "MissingTool", "build"]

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
    proc = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE_DIR), target], capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise ConfigError(f"make -C {FIRMWARE_DIR} {target} failed:\n{proc.stdout}{proc.stderr}")
    return FIRMWARE_DIR / "build" / _ARTIFACT[target]
