"""The plant FMU (plant_fmu/): FMI validity, agreement with daemon.model, saturation,
parameters, build.

Over 500 lines as one module: the FMU's checks share its build and fixtures.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fmpy import calloc, extract, free, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.model_description import ModelDescription
from fmpy.validation import validate_fmu
from scipy.integrate import simpson

from daemon import model as m
from daemon.model import PlantParams
from plant_fmu import build

P = PlantParams()
S1_START = (0.03, 0.05, 0.05)
EXPECTED_VARIABLES = {
    # name: (value reference, type, causality, variability)
    "time": (0, "Real", "independent", "continuous"),
    "u": (1, "Real", "input", "continuous"),
    "H1": (2, "Real", "output", "continuous"),
    "H2": (3, "Real", "output", "continuous"),
    "H3": (4, "Real", "output", "continuous"),
    "q": (5, "Real", "output", "continuous"),
    "der(H1)": (6, "Real", "local", "continuous"),
    "der(H2)": (7, "Real", "local", "continuous"),
    "der(H3)": (8, "Real", "local", "continuous"),
    "overflow": (9, "Boolean", "output", "discrete"),
    "hmax": (10, "Real", "parameter", "tunable"),
    "a": (11, "Real", "parameter", "tunable"),
    "b": (12, "Real", "parameter", "tunable"),
    "c": (13, "Real", "parameter", "tunable"),
    "w": (14, "Real", "parameter", "tunable"),
    "R": (15, "Real", "parameter", "tunable"),
    "alpha1": (16, "Real", "parameter", "tunable"),
    "alpha2": (17, "Real", "parameter", "tunable"),
    "alpha3": (18, "Real", "parameter", "tunable"),
    "C1": (19, "Real", "parameter", "tunable"),
    "C2": (20, "Real", "parameter", "tunable"),
    "C3": (21, "Real", "parameter", "tunable"),
    "kq": (22, "Real", "parameter", "tunable"),
    "u0": (23, "Real", "parameter", "tunable"),
    "u_min": (24, "Real", "parameter", "tunable"),
    "u_max": (25, "Real", "parameter", "tunable"),
    "beta3_floor_level": (26, "Real", "parameter", "tunable"),
    "H1_start": (27, "Real", "parameter", "fixed"),
    "H2_start": (28, "Real", "parameter", "fixed"),
    "H3_start": (29, "Real", "parameter", "fixed"),
    "nSubsteps": (30, "Integer", "parameter", "tunable"),
}


def fmu_parameters(
    p: PlantParams, h0: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> dict[str, float]:
    """FMU parameter values for ``p``: a tuple field ``C`` becomes ``C1``, ``C2``, ``C3``."""
    out: dict[str, float] = {}
    for name, value in p.to_dict().items():
        if isinstance(value, list):
            out.update({f"{name}{i + 1}": float(v) for i, v in enumerate(value)})
        else:
            out[name] = float(value)
    out.update({f"H{i + 1}_start": float(h) for i, h in enumerate(h0)})
    return out


def python_run(
    h0: tuple[float, float, float], u: np.ndarray, dt: float, p: PlantParams = P, substeps: int = 10
) -> np.ndarray:
    out = [np.asarray(h0, dtype=float)]
    for uk in u:
        out.append(m.step(out[-1], float(uk), dt, p, substeps=substeps))
    return np.array(out)


def piecewise_input(duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Segment boundaries and values of a varying input in [0.54, 0.9] V that never overflows."""
    values = np.array([0.70, 0.85, 0.60, 0.90, 0.54, 0.80, 0.65, 0.88, 0.75, 0.58])
    edges = np.linspace(0.0, duration, 2 * len(values) + 1)
    return edges, np.tile(values, 2)


def zoh(edges: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    return values[np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(values) - 1)]


def me_input(edges: np.ndarray, values: np.ndarray) -> np.ndarray:
    """fmpy input signal with a step at each edge (a repeated time point is a discontinuity)."""
    rows = [(edges[0], values[0])]
    for k in range(1, len(values)):
        rows += [(edges[k], values[k - 1]), (edges[k], values[k])]
    rows.append((edges[-1], values[-1]))
    return np.array(rows, dtype=[("time", np.float64), ("u", np.float64)])


def simulate_me(
    fmu_path: Path,
    stop: float,
    interval: float,
    start: Mapping[str, float],
    signal: np.ndarray | None = None,
) -> np.ndarray:
    """Model Exchange through fmpy's CVode with tight tolerances, sampled on the regular grid
    only."""
    return simulate_fmu(
        str(fmu_path),
        fmi_type="ModelExchange",
        solver="CVode",
        relative_tolerance=1e-10,
        stop_time=stop,
        output_interval=interval,
        start_values=dict(start),
        input=signal,
        record_events=False,
    )


def levels_of(result: np.ndarray) -> np.ndarray:
    return np.column_stack([result["H1"], result["H2"], result["H3"]])


# ---------------------------------------------------------------- a Co-Simulation instance


class CoSim:
    """One Co-Simulation instance of the plant FMU, stepped through fmpy's FMU2Slave."""

    def __init__(self, unzipdir: str, md: ModelDescription) -> None:
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[str] = []
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=unzipdir,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="plant",
        )
        self.fmu.instantiate(callbacks=self._callbacks)
        self.fmu.setupExperiment(startTime=0.0)
        self.t = 0.0

    def _log(self, env: Any, name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.messages.append(message.decode())

    def set(self, values: Mapping[str, float]) -> None:
        for name, value in values.items():
            if name == "nSubsteps":
                self.fmu.setInteger([self.vr[name]], [int(value)])
            else:
                self.fmu.setReal([self.vr[name]], [float(value)])

    def initialize(self, values: Mapping[str, float] = {}) -> CoSim:
        self.set(values)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()
        return self

    def step(self, u: float, dt: float) -> np.ndarray:
        self.fmu.setReal([self.vr["u"]], [u])
        self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=dt)
        self.t += dt
        return self.levels()

    def run(self, u: np.ndarray, dt: float) -> np.ndarray:
        return np.array([self.levels()] + [self.step(float(uk), dt) for uk in u])

    def levels(self) -> np.ndarray:
        return np.array(self.fmu.getReal([self.vr["H1"], self.vr["H2"], self.vr["H3"]]))

    def real(self, name: str) -> float:
        return float(self.fmu.getReal([self.vr[name]])[0])

    def overflow(self) -> bool:
        return bool(self.fmu.getBoolean([self.vr["overflow"]])[0])


@pytest.fixture(scope="module")
def md(fmu_path: Path) -> ModelDescription:
    return read_model_description(str(fmu_path))


@pytest.fixture(scope="module")
def unzipdir(fmu_path: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    return extract(str(fmu_path), unzipdir=str(tmp_path_factory.mktemp("fmu")))


@pytest.fixture
def cosim(unzipdir: str, md: ModelDescription) -> Iterator[Callable[[], CoSim]]:
    """Factory of Co-Simulation instances, all freed at the end of the test."""
    made: list[CoSim] = []

    def make() -> CoSim:
        made.append(CoSim(unzipdir, md))
        return made[-1]

    yield make
    for sim in made:
        sim.fmu.freeInstance()


# ---------------------------------------------------------------- FMI validity and interface


def test_fmu_validates_without_problems(fmu_path: Path) -> None:
    assert validate_fmu(str(fmu_path)) == []


def test_fmu_archive_holds_binary_description_and_sources(
    fmu_path: Path, md: ModelDescription
) -> None:
    with zipfile.ZipFile(fmu_path) as zf:
        names = set(zf.namelist())
        assert zf.testzip() is None
    assert {"modelDescription.xml", "binaries/linux64/ThreeTank.so"} <= names
    for interface in (md.coSimulation, md.modelExchange):
        assert interface is not None and interface.modelIdentifier == "ThreeTank"
        assert interface.canGetAndSetFMUstate
    listed = {
        f
        for config in md.buildConfigurations
        for files in config.sourceFileSets
        for f in files.sourceFiles
    }
    assert listed == {"model.c", "fmi2Functions.c"}
    assert {f"sources/{f}" for f in (*listed, "config.h", "model.h")} <= names


def test_variables_have_the_documented_references_causality_and_variability(
    md: ModelDescription,
) -> None:
    actual = {
        v.name: (v.valueReference, v.type, v.causality, v.variability) for v in md.modelVariables
    }
    assert actual == EXPECTED_VARIABLES
    assert md.numberOfContinuousStates == 3 and md.numberOfEventIndicators == 0


def test_every_plant_parameter_is_an_fmu_parameter_with_the_same_default(
    md: ModelDescription, cosim: Callable[[], CoSim]
) -> None:
    """Names, start values in the XML, and the binary's own start values all equal PlantParams."""
    expected = fmu_parameters(P)
    variables = {v.name: v for v in md.modelVariables}
    sim = cosim()
    for name, default in expected.items():
        assert variables[name].causality == "parameter", name
        assert float(variables[name].start) == default, name
        assert sim.real(name) == default, name
    assert int(variables["nSubsteps"].start) == 10
    assert sim.fmu.getInteger([sim.vr["nSubsteps"]]) == [10]


def test_simulate_fmu_runs_as_co_simulation_and_model_exchange(fmu_path: Path) -> None:
    start = {"H1_start": S1_START[0], "H2_start": S1_START[1], "H3_start": S1_START[2], "u": 0.8}
    for fmi_type in ("CoSimulation", "ModelExchange"):
        result = simulate_fmu(
            str(fmu_path),
            fmi_type=fmi_type,
            stop_time=50.0,
            output_interval=1.0,
            start_values=start,
        )
        assert result["time"][-1] == pytest.approx(50.0)
        h = levels_of(result)
        assert np.all(np.isfinite(h)) and np.all(np.diff(h[:, 0]) > 0), (
            fmi_type
        )  # tank 1 fills at 0.8 V
        np.testing.assert_allclose(result["q"], float(m.inflow(0.8, P)), rtol=1e-12)


# ---------------------------------------------------------------- agreement with the Python model


def test_co_simulation_step_is_the_python_step(cosim: Callable[[], CoSim]) -> None:
    """Same RK4, same clipping, same order of operations: agreement to rounding, at the loop's
    Ts too."""
    edges, values = piecewise_input(500.0)
    dt = 0.5
    u = zoh(edges, values, np.arange(1000) * dt)
    fmu_h = cosim().initialize(fmu_parameters(P, S1_START)).run(u, dt)
    py_h = python_run(S1_START, u, dt)
    assert py_h.max() < P.hmax, "the input must not overflow a tank"
    np.testing.assert_allclose(fmu_h, py_h, rtol=1e-10, atol=0)
    assert np.ptp(py_h[:, 2]) > 0.1  # the input really moves the plant

    ts = 0.01
    u_fast = 0.72 + 0.15 * np.sin(2 * np.pi * np.arange(2000) * ts / 7.0)
    fmu_fast = cosim().initialize(fmu_parameters(P, S1_START)).run(u_fast, ts)
    np.testing.assert_allclose(fmu_fast, python_run(S1_START, u_fast, ts), rtol=1e-12, atol=0)


def test_model_exchange_agrees_with_the_python_model(fmu_path: Path) -> None:
    edges, values = piecewise_input(500.0)
    dt = 0.5
    result = simulate_me(fmu_path, 500.0, dt, fmu_parameters(P, S1_START), me_input(edges, values))
    py_h = python_run(S1_START, zoh(edges, values, np.arange(1000) * dt), dt)
    np.testing.assert_allclose(result["time"], np.arange(1001) * dt, atol=1e-9)
    np.testing.assert_allclose(levels_of(result), py_h, rtol=1e-6, atol=0)
    assert not result["overflow"].any()


def test_both_interfaces_settle_at_the_plant_md_steady_state_at_0_85_volt(
    fmu_path: Path, cosim: Callable[[], CoSim]
) -> None:
    plant_md = [0.167, 0.289, 0.305]
    exact = m.equilibrium(P, 1, (float(m.inflow(0.85, P)) / P.C[0]) ** 2).h
    u = np.full(300, 0.85)
    cs = cosim().initialize(fmu_parameters(P, S1_START)).run(u, 10.0)
    py = python_run(S1_START, u, 10.0)
    np.testing.assert_allclose(cs, py, rtol=1e-10)
    me = levels_of(simulate_me(fmu_path, 3000.0, 100.0, {**fmu_parameters(P, S1_START), "u": 0.85}))
    for final in (cs[-1], py[-1], me[-1]):
        np.testing.assert_allclose(final, plant_md, atol=1e-3)
        np.testing.assert_allclose(final, exact, atol=2e-5)


# ---------------------------------------------------------------- mass balance


def _assert_mass_balance(h: np.ndarray, q: np.ndarray, dt: float) -> None:
    """Stored volume change = integrated inflow - outflow of tank 3 (``q`` constant per step)."""
    assert np.all(h < P.hmax), "no overflow"
    v = m.volumes(h, P).sum(axis=1)
    outflow3 = simpson(m.outflows(h, P)[:, 2], dx=dt)
    inflow = float(np.sum(q * dt))
    assert v[-1] - v[0] == pytest.approx(inflow - outflow3, rel=1e-7)
    assert abs(v[-1] - v[0] - inflow) > 0.1 * abs(v[-1] - v[0])


def test_fmu_conserves_mass(fmu_path: Path, cosim: Callable[[], CoSim]) -> None:
    edges, values = piecewise_input(300.0)
    dt = 0.1
    u = zoh(edges, values, np.arange(3000) * dt)
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    h, q = [sim.levels()], []
    for uk in u:
        h.append(sim.step(float(uk), dt))
        q.append(sim.real("q"))  # the FMU's inflow output over the step just taken
    _assert_mass_balance(np.array(h), np.array(q), dt)

    result = simulate_me(fmu_path, 300.0, dt, fmu_parameters(P, S1_START), me_input(edges, values))
    _assert_mass_balance(levels_of(result), m.inflow(u, P), dt)


# ---------------------------------------------------------------- saturation and robustness


def test_empty_start_and_hours_at_the_lowest_input_stay_finite_and_non_negative(
    fmu_path: Path, cosim: Callable[[], CoSim]
) -> None:
    low = m.reachable_range(P)[0].h  # the equilibrium at u_min
    cs = (
        cosim().initialize(fmu_parameters(P)).run(np.full(1440, P.u_min), 10.0)
    )  # four hours from empty
    me = levels_of(simulate_me(fmu_path, 14400.0, 60.0, {**fmu_parameters(P), "u": P.u_min}))
    for h in (cs, me):
        assert np.all(np.isfinite(h)) and np.all(h >= 0)
        np.testing.assert_allclose(h[-1], low, rtol=1e-5)


def test_pump_off_drains_without_negative_levels(
    fmu_path: Path, cosim: Callable[[], CoSim]
) -> None:
    full = (0.2, 0.2, 0.2)
    cs = cosim().initialize(fmu_parameters(P, full)).run(np.full(600, 0.0), 10.0)
    me = levels_of(simulate_me(fmu_path, 6000.0, 10.0, {**fmu_parameters(P, full), "u": 0.0}))
    assert np.all(cs >= 0) and np.all(me >= 0)
    np.testing.assert_array_equal(cs[-1], 0.0)
    np.testing.assert_allclose(me[-1], 0.0, atol=1e-9)


def test_overflow_saturates_at_hmax_and_raises_the_flag_until_it_ends(
    fmu_path: Path, cosim: Callable[[], CoSim]
) -> None:
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    assert not sim.overflow()
    trajectory, flags = [], []
    for _ in range(200):
        trajectory.append(sim.step(P.u_max, 10.0))
        flags.append(sim.overflow())
    h = trajectory[-1]
    np.testing.assert_array_equal(h[1:], P.hmax)  # tanks 2 and 3 overflow at 1 V (docs/plant.md)
    assert h[0] < P.hmax and flags[-1] and not flags[0]
    # clipped inside the step as the model is: the spill of tank 2 must not reach tank 3
    py = python_run(S1_START, np.full(200, P.u_max), 10.0)[1:]
    np.testing.assert_allclose(trajectory, py, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(flags, np.any(py >= P.hmax, axis=1))
    for _ in range(200):
        sim.step(0.6, 10.0)
    assert not sim.overflow() and np.all(sim.levels() < P.hmax)

    signal = np.array(
        [(0.0, P.u_max), (2000.0, P.u_max), (2000.0, 0.6), (4000.0, 0.6)],
        dtype=[("time", float), ("u", float)],
    )
    me = simulate_me(fmu_path, 4000.0, 100.0, fmu_parameters(P, S1_START), signal)
    at_2000 = int(np.argmin(np.abs(me["time"] - 2000.0)))
    assert me["overflow"][at_2000] and not me["overflow"][0] and not me["overflow"][-1]
    np.testing.assert_allclose(levels_of(me)[at_2000][1:], P.hmax, rtol=0, atol=1e-12)
    assert np.all(levels_of(me) <= P.hmax)


# ---------------------------------------------------------------- parameters


def test_non_default_parameters_change_the_fmu_as_they_change_the_model(
    fmu_path: Path, cosim: Callable[[], CoSim]
) -> None:
    p = PlantParams(C=(1.5e-4, P.C[1], P.C[2]), alpha=(0.5, 0.6, 0.5), kq=9.0e-5)
    u = np.full(60, 0.8)
    cs = cosim().initialize(fmu_parameters(p, S1_START)).run(u, 5.0)
    py = python_run(S1_START, u, 5.0, p)
    np.testing.assert_allclose(cs, py, rtol=1e-10)
    assert np.max(np.abs(py[-1] - python_run(S1_START, u, 5.0)[-1])) > 5e-3  # the change matters
    me = levels_of(simulate_me(fmu_path, 300.0, 5.0, {**fmu_parameters(p, S1_START), "u": 0.8}))
    np.testing.assert_allclose(me, py, rtol=1e-6)


def test_a_tunable_parameter_changed_mid_run_acts_from_then_on(cosim: Callable[[], CoSim]) -> None:
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    u = np.full(20, 0.8)
    sim.run(u, 5.0)
    sim.set({"C3": 6e-5, "nSubsteps": 4})
    h = sim.run(u, 5.0)[-1]
    first = python_run(S1_START, u, 5.0)[-1]
    expected = python_run(tuple(first), u, 5.0, PlantParams(C=(P.C[0], P.C[1], 6e-5)), substeps=4)[
        -1
    ]
    np.testing.assert_allclose(h, expected, rtol=1e-10)


@pytest.mark.parametrize(
    ("values", "names"),
    [
        ({"a": -0.1}, ["'a'", "positive"]),
        ({"alpha2": 1.5}, ["'alpha2'", "(0, 1]"]),
        ({"alpha1": 0.0}, ["'alpha1'"]),
        ({"u_min": 1.0, "u_max": 0.54}, ["'u_min'", "'u_max'", "reversed"]),
        ({"C3": -1e-5}, ["'C3'", "positive"]),
        ({"H1_start": 0.5}, ["'H1_start'", "[0, hmax]"]),
        ({"nSubsteps": 0}, ["'nSubsteps'"]),
    ],
)
def test_bad_parameters_are_rejected_by_name(
    cosim: Callable[[], CoSim], values: dict[str, float], names: list[str]
) -> None:
    sim = cosim()
    with pytest.raises(FMICallException, match="fmi2ExitInitializationMode"):
        sim.initialize(values)
    text = " ".join(sim.messages)
    for name in names:
        assert name in text
    with pytest.raises(FMICallException):  # the instance is in the error state
        sim.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)


def test_a_bad_parameter_set_mid_run_stops_the_next_step(cosim: Callable[[], CoSim]) -> None:
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    sim.step(0.7, 1.0)
    sim.set({"C2": -1.0})
    with pytest.raises(FMICallException, match="fmi2DoStep"):
        sim.step(0.7, 1.0)
    assert any("'C2'" in msg for msg in sim.messages)


def test_fixed_start_levels_cannot_change_after_initialisation(cosim: Callable[[], CoSim]) -> None:
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    with pytest.raises(FMICallException, match="fmi2SetReal"):
        sim.set({"H1_start": 0.1})
    assert any("fixed" in msg for msg in sim.messages)
    with pytest.raises(FMICallException, match="fmi2SetReal"):
        sim.fmu.setReal([sim.vr["H1"]], [0.1])  # an output is computed, never set


def test_fmu_state_get_and_set_replays_exactly(cosim: Callable[[], CoSim]) -> None:
    sim = cosim().initialize(fmu_parameters(P, S1_START))
    sim.run(np.full(10, 0.9), 5.0)
    state = sim.fmu.getFMUstate()
    t_saved = sim.t
    first = sim.run(np.full(10, 0.6), 5.0)
    sim.fmu.setFMUstate(state)
    sim.t = t_saved
    again = sim.run(np.full(10, 0.6), 5.0)
    sim.fmu.freeFMUstate(state)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[-1])


# ---------------------------------------------------------------- the build


def test_an_up_to_date_fmu_is_not_rebuilt(fmu_path: Path) -> None:
    before = fmu_path.stat().st_mtime_ns
    assert build.ensure_built() == fmu_path
    assert fmu_path.stat().st_mtime_ns == before


def test_changed_flags_or_sources_rebuild(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TANKD_FMU_DIR", str(tmp_path / "out"))
    path = build.ensure_built()
    assert path == tmp_path / "out" / "ThreeTank.fmu" and validate_fmu(str(path)) == []
    key = path.with_name("ThreeTank.fmu.key").read_text()
    assert build.ensure_built() == path and path.with_name("ThreeTank.fmu.key").read_text() == key

    monkeypatch.setattr(build, "CFLAGS", (*build.CFLAGS, "-DTANKD_FLAG_CHANGED"))
    build.ensure_built()
    key_flags = path.with_name("ThreeTank.fmu.key").read_text()
    assert key_flags != key

    src = tmp_path / "src"
    shutil.copytree(build.SRC_DIR, src)
    with open(src / "model.c", "a") as fh:
        fh.write("/* edited */\n")
    monkeypatch.setattr(build, "SRC_DIR", src)
    build.ensure_built()
    assert path.with_name("ThreeTank.fmu.key").read_text() not in (key, key_flags)
    assert sorted(p.name for p in path.parent.iterdir()) == [
        ".ThreeTank.lock",
        "ThreeTank.fmu",
        "ThreeTank.fmu.key",
    ]


def test_a_read_only_package_builds_into_the_user_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("TANKD_FMU_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert build.fmu_output_dir() == build.PACKAGE_DIR / "out"
    monkeypatch.setattr(
        build.os, "access", lambda path, mode: False
    )  # an installed, read-only package
    assert build.fmu_output_dir() == tmp_path / "cache" / "tankd"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert build.fmu_output_dir() == Path.home() / ".cache" / "tankd"


def test_warnings_fail_the_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TANKD_FMU_DIR", str(tmp_path / "out"))
    src = tmp_path / "src"
    shutil.copytree(build.SRC_DIR, src)
    with open(src / "model.c", "a") as fh:
        fh.write("static int unused_helper(void) { return 0; }\n")
    monkeypatch.setattr(build, "SRC_DIR", src)
    with pytest.raises(build.BuildError, match="unused_helper"):
        build.ensure_built()
    assert not (tmp_path / "out" / "ThreeTank.fmu").exists()


def test_missing_compiler_says_how_to_get_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(build.BuildError) as info:
        build.ensure_built()
    assert (
        "no C compiler" in str(info.value)
        and "apt-get install gcc" in str(info.value)
        and "CC" in str(info.value)
    )
    monkeypatch.setenv("CC", "no-such-compiler")
    with pytest.raises(build.BuildError, match="CC='no-such-compiler'"):
        build.ensure_built()


@pytest.mark.slow
def test_concurrent_builds_from_the_command_line_are_safe(tmp_path: Path) -> None:
    env = {**os.environ, "TANKD_FMU_DIR": str(tmp_path)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "plant_fmu.build", *(["--force"] if i % 2 else [])],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(3)
    ]
    outputs = [proc.communicate(timeout=120) for proc in procs]
    assert [proc.returncode for proc in procs] == [0, 0, 0], [err for _, err in outputs]
    last_lines = {out.strip().splitlines()[-1] for out, _ in outputs}
    assert last_lines == {str(tmp_path / "ThreeTank.fmu")}
    assert validate_fmu(str(tmp_path / "ThreeTank.fmu")) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".ThreeTank.lock",
        "ThreeTank.fmu",
        "ThreeTank.fmu.key",
    ]


@pytest.mark.slow
def test_a_project_fmu_that_cannot_be_built_is_a_clear_error(tmp_path: Path) -> None:
    """No working C compiler and no FMU built yet: exit 2 naming driver.fmu.fmu and the fix,
    no traceback, and no log started."""
    env = {**os.environ, "CC": "false", "TANKD_FMU_DIR": str(tmp_path / "fmu")}
    proc = subprocess.run(
        [sys.executable, "-m", "daemon", "run", "--plant", "fmu", "--fast", "--duration", "1"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert "driver.fmu.fmu" in proc.stderr and "Install a C compiler" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "logs").exists()
