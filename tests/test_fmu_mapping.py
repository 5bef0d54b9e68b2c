"""Any FMI 2.0 plant: an FMU tankd did not build, mapped by ``[driver.fmu.variables]`` and
``[driver.fmu.parameters]``.

The foreign FMU is ``plant_fmu/foreign`` (TankRig), a second C implementation of the three
tanks with its own names and units (levels in cm, the input as a 0-100 % duty, a tunable
``gain``), compiled here by the project's build machinery, in a Co-Simulation and an
ME-only variant. The reference of its trajectories is :func:`daemon.model.step`.

Over 500 lines as one module: the mapping's checks share the foreign FMU's two builds.
"""

from __future__ import annotations

import dataclasses
import subprocess
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import Emulator, drive_board, tankd

from daemon.config import ConfigError
from daemon.logs.read import read_log
from daemon.logs.replay import log_metrics
from daemon.model import PlantParams, step
from drivers.base import LinkLost, SensorFault
from drivers.fmi import FmiError
from drivers.fmu import FmuDriver, make
from drivers.mtboard_calibration import duty_to_volts
from plant_fmu.build import build_fmu, foreign_source

# one worker runs this module: its fixtures (the foreign FMUs, compiled)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("fmu_mapping")

P = PlantParams()
START = (0.03, 0.05, 0.05)


def cm(name: str) -> dict[str, Any]:
    return {"name": name, "scale": 0.01}


#: TankRig's mapping: levels in cm, the input as a duty in %, its start-level parameters
RIG = {
    "levels": [cm("level_top"), cm("level_mid"), cm("level_bottom")],
    "input": {"name": "duty", "scale": 0.01},
    "overflow": "spilling",
    "start_levels": [cm("level_top_start"), cm("level_mid_start"), cm("level_bottom_start")],
}
RIG_TOML = """
[driver.fmu.variables]
levels = [{name = "level_top", scale = 0.01}, {name = "level_mid", scale = 0.01},
          {name = "level_bottom", scale = 0.01}]
input = {name = "duty", scale = 0.01}
overflow = "spilling"
start_levels = [{name = "level_top_start", scale = 0.01}, {name = "level_mid_start", scale = 0.01},
                {name = "level_bottom_start", scale = 0.01}]
"""


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """TankRig.fmu (Co-Simulation and Model Exchange)."""
    return build_fmu(foreign_source(), tmp_path_factory.mktemp("rig"))


@pytest.fixture(scope="module")
def rig_me(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """TankRigME.fmu: the same binary, Model Exchange only."""
    return build_fmu(foreign_source(me_only=True), tmp_path_factory.mktemp("rig_me"))


def driver(path: Path, period: float = 0.01, **table: Any) -> FmuDriver:
    d = make({"fmu": str(path), "h0": list(START), "variables": RIG, **table}, P)
    d.period = period
    d.open()
    return d


def inputs(n: int) -> np.ndarray:
    return 0.72 + 0.15 * np.sin(2 * np.pi * np.arange(n) / 900.0)


def drive(d: FmuDriver, u: np.ndarray) -> np.ndarray:
    rows = []
    try:
        for uk in u:
            rows.append(d.read().h_true)
            d.write(float(uk))
        rows.append(d.levels)
    finally:
        d.close()
    return np.array(rows)


def reference(
    u: np.ndarray, period: float, p: PlantParams = P, substeps: int = 4, change: Any = None
) -> np.ndarray:
    x = np.array(START)
    rows = [x]
    for k, uk in enumerate(u):
        x = step(x, float(uk), period, change(k * period) if change else p, substeps)
        rows.append(x)
    return np.array(rows)


def edited(
    src: Path, dst: Path, replace: tuple[str, str] | None = None, drop_binaries: bool = False
) -> Path:
    """A copy of an FMU with its model description edited or its binaries left out."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if drop_binaries and item.filename.startswith("binaries/"):
                continue
            if replace and item.filename == "modelDescription.xml":
                text = data.decode()
                assert replace[0] in text
                data = text.replace(*replace).encode()
            zout.writestr(item, data)
    return dst


# ---------------------------------------------------------------- mapping, scaling, parameters


@pytest.mark.slow
def test_a_foreign_co_simulation_fmu_runs_the_plant_through_the_mapping(rig: Path) -> None:
    """TankRig's RK4 in cm with 2.5 ms steps is daemon.model.step's with 4 sub-steps of a 10 ms
    period."""
    u = inputs(4000)
    d = driver(rig)
    assert d.describe()["fmu"]["interface"] == "co-simulation" and d.describe()["plant"] == {}
    first = d.read()
    np.testing.assert_allclose(
        first.h, START, rtol=1e-12
    )  # cm -> m, through the start-level parameters
    h = drive(d, u)
    np.testing.assert_allclose(h, reference(u, 0.01), rtol=1e-9, atol=1e-12)
    assert np.ptp(h[:, 0]) > 0.02  # the input moves the plant


def test_fmu_parameters_are_set_before_initialisation_and_recorded(rig: Path) -> None:
    u = inputs(2000)
    d = driver(
        rig, parameters={"gain": 9.0e-5, "max_step": 0.005}
    )  # max_step: 2 RK4 steps per 10 ms
    md = d.describe()["fmu"]
    assert md["guid"] == "{2b8f5d1c-7e3a-4f60-a9d2-6c1b0e4f8a37}" and md[
        "generation_tool"
    ].startswith("TankRig")
    assert md["values_set"] == {
        "gain": 9.0e-5,
        "max_step": 0.005,
        "level_top_start": pytest.approx(3.0),
        "level_mid_start": pytest.approx(5.0),
        "level_bottom_start": pytest.approx(5.0),
    }
    h = drive(d, u)
    np.testing.assert_allclose(
        h, reference(u, 0.01, dataclasses.replace(P, kq=9.0e-5), substeps=2), rtol=1e-9, atol=1e-12
    )
    assert np.max(np.abs(h - reference(u, 0.01, substeps=2))) > 1e-3  # the gain mattered


def test_the_overflow_flag_is_mapped(rig: Path) -> None:
    d = driver(rig, period=1.0)
    try:
        flags = []
        for _ in range(400):
            flags.append(bool(d.read().status & d.read().status.OVERFLOW))
            d.write(1.0)  # 1 V overflows tanks 2 and 3 (docs/plant.md)
    finally:
        d.close()
    assert not flags[0] and flags[-1]


def test_a_change_of_the_fmus_own_tunable_parameter_acts_at_its_time(rig: Path) -> None:
    u = inputs(3000)
    events: list[dict[str, Any]] = []
    d = make(
        {
            "fmu": str(rig),
            "h0": list(START),
            "variables": RIG,
            "changes": [{"at_s": 10.0, "ramp_s": 10.0, "gain": 7.0e-5}],
        },
        P,
    )
    d.event_sink = lambda kind, message, **f: events.append(f)
    d.period = 0.01
    d.open()
    h = drive(d, u)

    def at(t: float) -> PlantParams:
        f = min(max((t - 10.0) / 10.0, 0.0), 1.0)
        return dataclasses.replace(P, kq=9.78e-5 + (7.0e-5 - 9.78e-5) * f if f < 1.0 else 7.0e-5)

    np.testing.assert_allclose(h, reference(u, 0.01, change=at), rtol=1e-9, atol=1e-12)
    assert [(e["phase"], e["t"], e["k"], e["previous"]) for e in events] == [
        ("ramp", 10.0, 1000, {"gain": 9.78e-5}),
        ("ramp_end", 20.0, 2000, {"gain": 9.78e-5}),
    ]


def test_sensor_faults_act_on_the_mapped_levels(rig: Path) -> None:
    d = driver(
        rig,
        faults=[
            {"kind": "bias", "channel": 2, "value": 0.01},
            {"kind": "dead", "channel": 3, "start_cycle": 5},
        ],
    )
    try:
        r = d.read()
        assert r.h[1] == pytest.approx(r.h_true[1] + 0.01) and r.h[0] == r.h_true[0]
        for _ in range(5):
            d.write(0.8)
        with pytest.raises(SensorFault) as info:
            d.read()
        assert info.value.channels == (3,)
    finally:
        d.close()


# ---------------------------------------------------------------- Model Exchange


def held(n: int) -> np.ndarray:
    """An input held for seconds at a time, as the controllers' is."""
    return np.repeat([0.7, 0.85, 0.6, 0.9, 0.54, 0.8], n // 6)


@pytest.mark.parametrize(("solver", "tol"), [("cvode", 5e-8), ("euler", 2e-6)])
def test_an_me_only_fmu_runs_through_fmpys_solver(rig_me: Path, solver: str, tol: float) -> None:
    u = held(3000)
    d = driver(rig_me, me_solver=solver, substeps=4)
    assert d.describe()["fmu"]["interface"] == "model-exchange"
    h = drive(d, u)
    ref = reference(u, 0.01, substeps=10)
    err = np.max(np.abs(h - ref))
    assert err < tol, err  # levels in metres; the plant moves by centimetres
    assert np.ptp(ref[:, 0]) > 0.02


def test_the_project_fmu_runs_as_model_exchange_too(fmu_path: Path) -> None:
    u = held(2400)
    d = make(
        {
            "fmu": str(fmu_path),
            "h0": list(START),
            "interface": "model-exchange",
            "changes": [{"at_s": 5.0, "kq": 8e-5}],
        },
        P,
    )
    d.period = 0.01
    d.open()
    h = drive(d, u)
    ref = reference(
        u,
        0.01,
        substeps=10,
        change=lambda t: dataclasses.replace(P, kq=8e-5) if t >= 5.0 - 1e-9 else P,
    )
    assert np.max(np.abs(h - ref)) < 5e-8


# ---------------------------------------------------------------- refused, by name


@pytest.mark.parametrize(
    ("table", "names"),
    [
        (
            {
                "variables": {
                    **RIG,
                    "levels": [cm("level_top"), cm("level_midd"), cm("level_bottom")],
                }
            },
            ["driver.fmu.variables.levels[1]", "'level_midd'", "level_mid"],
        ),
        (
            {"variables": {**RIG, "levels": [cm("level_top"), cm("gain"), cm("level_bottom")]}},
            ["driver.fmu.variables.levels[1]", "causality 'parameter'", "not 'output'"],
        ),
        (
            {"variables": {**RIG, "input": "level_top"}},
            ["driver.fmu.variables.input", "'output'", "duty"],
        ),
        ({"variables": {**RIG, "overflow": "spill"}}, ["driver.fmu.variables.overflow", "'spill'"]),
        (
            {"variables": {**RIG, "levels": [cm("level_top"), cm("level_mid"), cm("spilling")]}},
            ["driver.fmu.variables.levels[2]", "Boolean"],
        ),
        (
            {"variables": {**RIG, "start_levels": ["level_top", "level_mid", "level_bottom"]}},
            ["driver.fmu.variables.start_levels[0]", "no settable start"],
        ),
        (
            {"variables": {**RIG, "input": {"name": "duty", "scale": 0.0}}},
            ["driver.fmu.variables.input", "scale"],
        ),
        (
            {"variables": {**RIG, "input": {"nam": "duty"}}},
            ["driver.fmu.variables.input.nam", "name"],
        ),
        ({"variables": {**RIG, "levels": ["a", "b"]}}, ["driver.fmu.variables.levels", "3 values"]),
        ({"variables": {**RIG, "speed": 1}}, ["driver.fmu.variables.speed"]),
        ({"variables": {}}, ["driver.fmu.variables.levels[0]", "'H1'", "the default", "level_top"]),
        ({"parameters": {"gian": 1e-4}}, ["driver.fmu.parameters.gian", "gain"]),
        ({"parameters": {"gain": "high"}}, ["driver.fmu.parameters.gain", "'high'", "Real"]),
        (
            {"parameters": {"level_top": 3.0}},
            ["driver.fmu.parameters.level_top", "causality 'output'"],
        ),
        ({"parameters": {"level_top_start": 3.0}}, ["driver.fmu.parameters.level_top_start", "h0"]),
        ({"plant": {"kq": 9e-5}}, ["driver.fmu.plant.kq", "no parameter", "gain"]),
        ({"changes": [{"at_s": 1.0, "kq": 9e-5}]}, ["driver.fmu.changes[0].kq", "gain"]),
        (
            {"changes": [{"at_s": 1.0, "level_top_start": 9.0}]},
            ["driver.fmu.changes[0].level_top_start", "gain"],
        ),
        ({"changes": [{"at_s": 1.0, "gain": "x"}]}, ["driver.fmu.changes[0].gain", "'x'"]),
        ({"interface": "model-exchange-ish"}, ["driver.fmu.interface", "'model-exchange'"]),
        ({"me_rtol": 0.5}, ["driver.fmu.me_rtol", "0.1"]),
    ],
)
def test_a_bad_mapping_is_refused_by_name(
    rig: Path, table: dict[str, Any], names: list[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        make({"fmu": str(rig), "variables": RIG, **table}, P)
    for name in names:
        assert name in str(info.value), str(info.value)


def test_the_project_fmu_refuses_parameters_that_the_plant_tables_set(fmu_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"driver.fmu.parameters.kq: .*\[driver.fmu.plant\]"):
        make({"fmu": str(fmu_path), "parameters": {"kq": 9e-5}}, P)
    with pytest.raises(
        ConfigError, match=r"driver.fmu.parameters.nSubsteps: .*driver.fmu.substeps"
    ):
        make({"fmu": str(fmu_path), "parameters": {"nSubsteps": 3}}, P)
    with pytest.raises(ConfigError, match=r"driver.fmu.changes\[0\].C2: .*C = \[...\]"):
        make({"fmu": str(fmu_path), "changes": [{"at_s": 1.0, "C2": 7e-5}]}, P)


def test_checks_at_open_fmi_version_interface_binary_and_step_size(
    rig: Path, rig_me: Path, tmp_path: Path
) -> None:
    with pytest.raises(
        ConfigError, match="interface = 'co-simulation': TankRigME.fmu offers model-exchange"
    ):
        make({"fmu": str(rig_me), "variables": RIG, "interface": "co-simulation"}, P)
    fmi1 = edited(rig, tmp_path / "v1.fmu", ('fmiVersion="2.0"', 'fmiVersion="1.0"'))
    with pytest.raises(ConfigError, match="FMI 1.0 FMU; tankd runs FMI 2.0"):
        make({"fmu": str(fmi1), "variables": RIG}, P)
    bare = edited(rig, tmp_path / "bare.fmu", drop_binaries=True)
    with pytest.raises(
        ConfigError, match=r"no binary for this platform \(binaries/linux64/TankRig.so\)"
    ):
        make({"fmu": str(bare), "variables": RIG}, P)
    not_fmu = tmp_path / "plain.fmu"
    not_fmu.write_text("not a zip")
    with pytest.raises(ConfigError, match="is not an FMU one can read"):
        make({"fmu": str(not_fmu)}, P)
    fixed = edited(
        rig,
        tmp_path / "fixed.fmu",
        (
            'canHandleVariableCommunicationStepSize="true"',
            'canHandleVariableCommunicationStepSize="false"',
        ),
    )
    fixed = edited(fixed, tmp_path / "fixed2.fmu", ('stepSize="0.01"', 'stepSize="0.02"'))
    d = make({"fmu": str(fixed), "h0": list(START), "variables": RIG}, P)
    d.period = 0.01
    with pytest.raises(ConfigError, match=r"loop.period = 0.01 s .* step size is 0.02 s"):
        d.open()
    d.period = 0.04
    d.open()  # a whole multiple is a constant step the FMU can take
    d.write(0.8)
    d.close()


def test_start_levels_the_fmu_cannot_take_are_an_error_unless_it_starts_there(rig: Path) -> None:
    no_start = {k: v for k, v in RIG.items() if k != "start_levels"}
    d = make({"fmu": str(rig), "h0": list(START), "variables": no_start}, P)
    d.period = 0.01
    with pytest.raises(
        ConfigError, match=r"no start-level variables mapped and starts at \[0.0, 0.0, 0.0\] m"
    ):
        d.open()
    d = make(
        {"fmu": str(rig), "h0": [0.0, 0.0, 0.0], "variables": no_start}, P
    )  # where it starts by itself
    d.period = 0.01
    d.open()
    np.testing.assert_array_equal(d.read().h, 0.0)
    d.close()


def test_fmu_failures_are_typed_exceptions_with_the_fmus_message(rig: Path) -> None:
    d = make(
        {"fmu": str(rig), "h0": list(START), "variables": RIG, "parameters": {"gain": -1.0}}, P
    )
    d.period = 0.01
    with pytest.raises(LinkLost) as info:
        d.open()
    cause = info.value.__cause__
    assert (
        isinstance(cause, FmiError)
        and cause.function == "fmi2ExitInitializationMode"
        and cause.status == 3
    )
    assert "gain must be > 0" in str(info.value)
    d = make(
        {
            "fmu": str(rig),
            "h0": list(START),
            "variables": RIG,
            "changes": [{"at_s": 0.05, "gain": -1.0}],
        },
        P,
    )
    d.period = 0.01
    d.open()
    try:
        for _ in range(5):
            d.read()
            d.write(0.8)
        with pytest.raises(LinkLost, match="fmi2SetReal returned error: gain must be > 0"):
            d.write(0.8)
    finally:
        d.close()


# ---------------------------------------------------------------- the daemon and the emulator


@pytest.mark.slow
def test_s1_on_the_foreign_fmu_is_within_1_percent_of_the_project_fmus_ise(
    rig: Path, tmp_path: Path
) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[driver.fmu]\nfmu = "{rig}"\n' + RIG_TOML)
    procs = {}
    for name, extra in (("rig", ["--config", str(cfg)]), ("project", [])):
        procs[name] = subprocess.Popen(
            tankd(
                "run",
                "--scenario",
                "S1",
                "--fast",
                "--duration",
                "150",  # the first set point and 25 s past the step: both FMUs' transients
                *extra,
                "--log-dir",
                str(tmp_path / name),
                "--socket",
                str(tmp_path / f"{name}.sock"),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    ise = {}
    for name, proc in procs.items():
        _out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        (path,) = sorted((tmp_path / name).glob("*.mcap"))
        log = read_log(path)
        ise[name] = log_metrics(log)["ise"]
        if name == "rig":
            fmu = log.metadata["driver"]["fmu"]
            assert (
                fmu["guid"] == "{2b8f5d1c-7e3a-4f60-a9d2-6c1b0e4f8a37}"
                and fmu["model_name"] == "TankRig"
            )
            assert fmu["values_set"]["level_top_start"] == pytest.approx(3.0)
    assert ise["rig"] == pytest.approx(ise["project"], rel=0.01), ise


@pytest.mark.slow
def test_the_emulator_serves_a_foreign_fmu_as_a_board(rig: Path, tmp_path: Path) -> None:
    config = (
        f'[emulator]\nfmu = "{rig}"\nperiod = 0.05\n'
        + RIG_TOML
        + "[driver.fmu.parameters]\ngain = 9.0e-5\n"
    )
    n = 150
    u = inputs(n)
    with Emulator(tmp_path, "--lockstep", config=config) as emu:
        duties, samples = drive_board(emu, u, P)
    x = np.array(START)
    expected = [x]
    for duty in duties:  # TankRig: 20 RK4 steps of 2.5 ms per 50 ms period
        x = step(x, duty_to_volts(duty), 0.05, dataclasses.replace(P, kq=9.0e-5), 20)
        expected.append(x)
    assert len(duties) == n
    np.testing.assert_allclose(samples[: n + 1], np.array(expected), rtol=1e-9, atol=1e-12)


def test_the_emulator_refuses_a_bad_mapping_by_name(rig: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "emu.toml"
    cfg.write_text(f'[emulator]\nfmu = "{rig}"\n[driver.fmu.variables]\nlevels = ["a", "b", "c"]\n')
    proc = subprocess.run(
        tankd("emulate", "--tcp", "0", "--config", str(cfg)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "driver.fmu.variables.levels[0] = 'a'" in proc.stderr
    assert "Traceback" not in proc.stderr
