"""``[driver.fmu]``: the FMU driver's settings, each key declared once with ``setting()``.

The declarations feed the loader, ``tankd config`` (``deploy/tankd.toml``), the docs'
configuration reference, the check of a driver table not in use, the campaign's model runs
and the board emulator's defaults: all of them read the table without building a driver, so
it lives apart from the driver's cycle (:mod:`drivers.fmu`). The sub-tables are declared
beside what uses them: ``[[driver.fmu.faults]]`` in :mod:`drivers.fmu_faults`,
``[driver.fmu.variables]`` in :mod:`drivers.fmu_mapping`, ``[[driver.fmu.changes]]`` in
:mod:`drivers.plant_changes`, ``[driver.fmu.sensor]`` and ``[driver.fmu.pump]`` in
:mod:`drivers.rig_io`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon.config import ConfigError, Section, setting
from drivers.fmi import Interface, MeSolver
from drivers.fmu_faults import FaultSpec
from drivers.fmu_mapping import VariableSettings
from drivers.plant_changes import PlantChange
from drivers.rig_io import PumpSettings, SensorSettings

__all__ = ["FmuSettings"]


@dataclass(frozen=True)
class FmuSettings(Section):
    """``[driver.fmu]``: one declaration per key below (``deploy/tankd.toml`` lists them).

    ``substeps`` defaults to 2 RK4 steps of 5 ms: the plant's time constants are 40-150 s,
    so finer steps change the levels by less than the printed digits.
    """

    SECTION = "driver.fmu"

    fmu: Path | None = setting(
        None,
        doc="any FMI 2.0 FMU (map its variables below); default: the project's, built from "
        "plant_fmu/ when missing or stale",
        example='fmu = "plant_fmu/out/ThreeTank.fmu"',
    )
    substeps: int = setting(
        2,
        lo=1,
        hi=10000,
        allowed="a whole number in 1..10000",
        doc="RK4 sub-steps per period inside the project FMU (its nSubsteps; 5 ms steps: the "
        "plant is slow); the Euler steps per period of a Model Exchange run with "
        'me_solver = "euler"',
    )
    h0: tuple[float, float, float] | None = setting(
        None,
        lo=0.0,
        unit="m",
        allowed="levels must be >= 0 m",
        doc="start levels (m); default: the scenario's. An FMU without mapped start_levels "
        "must start there by itself, else: an error",
        example="h0 = [0.03, 0.05, 0.05]",
    )
    noise_std: float = setting(
        0.0,
        lo=0.0,
        unit="m",
        allowed="must be >= 0 (metres)",
        doc="measurement noise (m); default: the scenario's (0.5 mm for S2 and S3)",
    )
    noise_seed: int = setting(0, doc="noise seed; default: the scenario's")
    fault_seed: int = setting(0, doc="seed of random fault draws (faults with probability < 1)")
    faults: tuple[FaultSpec, ...] = setting(
        factory=tuple, doc="fault injection (tests): any number of these"
    )
    plant: Mapping[str, Any] = setting(factory=dict, doc="the simulated plant's own parameters")
    changes: tuple[PlantChange, ...] = setting(
        factory=tuple,
        doc="changes of the simulated plant during the run",
    )
    interface: Interface = setting(
        Interface.AUTO,
        doc='"auto" (Co-Simulation if the FMU has it), "co-simulation" or "model-exchange"',
    )
    me_solver: MeSolver = setting(
        MeSolver.CVODE,
        doc='Model Exchange through fmpy\'s solvers: "cvode" (SUNDIALS BDF) or "euler"',
    )
    me_rtol: float = setting(
        1e-8,
        lo=1e-12,
        hi=0.1,
        allowed="a relative tolerance in [1e-12, 0.1]",
        doc="CVode's relative tolerance (absolute: me_rtol times each state's nominal)",
    )
    variables: VariableSettings = setting(
        factory=VariableSettings,
        doc="which FMU variables are the plant's signals",
    )
    parameters: Mapping[str, Any] = setting(factory=dict, doc="the FMU's own parameters")
    c_cycle: bool = setting(
        True,
        doc="a Co-Simulation cycle's FMI calls (input, step, levels, flag) in one C call "
        "(drivers/fmi_cycle.c, compiled at the first open; without a C compiler: a warning and "
        "the separate calls); false: the separate calls through ctypes",
    )
    sensor: SensorSettings = setting(
        factory=SensorSettings,
        doc="the level sensors of the rig: ADC resolution, measurement delay and offsets "
        "(the noise above goes before the ADC); all off by default",
    )
    pump: PumpSettings = setting(
        factory=PumpSettings, doc="the pump drive of the rig: its lag behind the command"
    )

    def validate(self) -> None:
        """A given FMU file must exist."""
        if self.fmu is not None and not self.fmu.is_file():
            raise ConfigError(
                f"driver.fmu.fmu = {str(self.fmu)!r} is not allowed: no such file; omit it to "
                "build the project's FMU"
            )
