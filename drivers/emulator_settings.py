"""The board emulator's configuration: ``[emulator]``, and the plant tables it shares with the FMU.

``tankd emulate --config FILE`` reads the ``[emulator]`` table (:class:`EmulatorSettings`,
each key declared once; ``deploy/emulator.toml`` lists every key) and ``[plant]``, the plant
parameters. As in ``tankd run``, ``[driver.fmu.plant]`` overrides ``[plant]`` for the
emulated plant and ``[[driver.fmu.changes]]`` changes it during the run (board time), so
that one file can give the daemon its model and the emulator a plant that differs from it.
The FMU's mapping comes from the same tables as well (:data:`PLANT_KEYS`: ``variables``,
``parameters``, ``interface``, ``me_solver``, ``me_rtol``), and so do the rig's sensors and
pump drive (``[driver.fmu.sensor]``: the board converts the levels they show, offset,
quantised and delayed, into its counts; ``[driver.fmu.pump]``: the pump's lag behind the
duty set); the other keys of ``[driver.fmu]`` (measurement noise, sensor faults, start
levels, FMU file, sub-steps) are the FMU driver's own and not used here (``[emulator]``
and ``--faults`` have theirs). ``--levels`` and ``--faults`` replace their keys.

Both boards read it: the Python board (:mod:`drivers.emulator`) and the firmware on a
simulated chip (:mod:`drivers.avrsim`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from daemon.config import ConfigError, Section, load_section, read_toml, setting
from daemon.model import PlantParams
from drivers import mtboard as mb
from drivers.fmu_settings import FmuSettings
from drivers.mtboard_calibration import Calibration

__all__ = ["EmulatorSettings", "PLANT_KEYS", "load_settings"]


@dataclass(frozen=True)
class EmulatorSettings(Section):
    """The ``[emulator]`` table (one declaration per key below)."""

    SECTION = "emulator"

    period: float = setting(
        0.01,
        lo=1e-4,
        hi=1.0,
        unit="s",
        allowed="a period in seconds in [0.0001, 1]",
        doc="plant step Ts (s): real time, or one step per SET_READ with --lockstep",
    )
    initial_levels: tuple[float, float, float] = setting(
        (0.03, 0.05, 0.05),
        lo=0.0,
        hi=1.0,
        unit="m",
        allowed="three levels in metres, 0..1",
        doc="start levels (m), scenario S1's; --levels H1,H2,H3 replaces them",
    )
    gains: tuple[float, float, float] = setting(
        Calibration.gains,
        unit="m",
        doc="level calibration of the reference board: H = gain * (count - bias)",
    )
    biases: tuple[float, float, float] = setting(
        Calibration.biases, doc="the calibration's bias of each channel (counts)"
    )
    overflow_level: float = setting(
        0.345,
        lo=0,
        lo_open=True,
        unit="m",
        allowed="a level in metres > 0",
        doc="the overflow switch (status bit 2) closes at any level at or above this (m)",
    )
    protocol_major: int = setting(
        mb.PROTOCOL_MAJOR,
        lo=0,
        hi=0x7F,
        allowed="0..127",
        doc="the protocol version the board announces in IDENT",
    )
    protocol_minor: int = setting(
        mb.PROTOCOL_MINOR,
        lo=0,
        hi=0x7F,
        allowed="0..127",
        doc="1 answers INFO (lock-step and period); 0 makes a 1.0 board (ERROR 2 to INFO)",
    )
    substeps: int = setting(
        FmuSettings.substeps,
        lo=1,
        hi=10000,
        allowed="a whole number in 1..10000",
        doc="RK4 sub-steps per period inside the FMU; default that of [driver.fmu], so that "
        "the emulated plant is the FMU driver's plant step for step",
    )
    fmu: str = setting(
        "",
        doc='the FMU file; "" = the project\'s, built if needed; any FMI 2.0 FMU with its '
        "variables mapped in [driver.fmu.variables], as in tankd.toml",
    )
    faults: str = setting(
        "",
        doc='fault injection, e.g. "seed=3,garbage=0.1@5+2,unplug@20+1.5" (see tankd emulate '
        "--help); --faults replaces it",
    )

    def validate(self) -> None:
        """A calibration the codec accepts."""
        try:
            Calibration(self.gains, self.biases)
        except ValueError as exc:
            raise ConfigError(f"emulator.gains/biases: {exc}") from None


#: the keys of ``[driver.fmu]`` that describe the simulated plant, which the emulator takes too
PLANT_KEYS = (
    "plant",
    "changes",
    "variables",
    "parameters",
    "interface",
    "me_solver",
    "me_rtol",
    "sensor",
    "pump",
)


def load_settings(
    args: argparse.Namespace,
) -> tuple[EmulatorSettings, PlantParams, dict[str, Any]]:
    """The ``[emulator]`` settings (with ``--levels`` and ``--faults`` over them), ``[plant]``,
    and the :data:`PLANT_KEYS` of ``[driver.fmu]``: the configuration of ``tankd emulate``."""
    data = read_toml(args.config) if args.config else {}
    table: dict[str, Any] = dict(data.get("emulator", {}))
    if args.levels:
        try:
            table["initial_levels"] = [float(x) for x in args.levels.split(",")]
        except ValueError:
            raise ConfigError(
                f"--levels {args.levels!r}: expected three levels in metres, e.g. 0.03,0.05,0.05"
            ) from None
    if args.faults is not None:
        table["faults"] = args.faults
    settings = load_section(EmulatorSettings, table, "emulator")
    try:
        params = PlantParams.from_mapping(data.get("plant", {}))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"[plant] {exc}") from None
    driver_t = data.get("driver", {})
    fmu_t = driver_t.get("fmu", {}) if isinstance(driver_t, dict) else {}
    if not isinstance(fmu_t, dict):
        raise ConfigError(f"[driver.fmu] must be a table, got {fmu_t!r}")
    return settings, params, {k: fmu_t[k] for k in PLANT_KEYS if k in fmu_t}
