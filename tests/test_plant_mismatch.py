"""A simulated plant that differs from the controller's model: ``[driver.fmu.plant]`` and
``[[driver.fmu.changes]]``.

The reference of every trajectory here is :func:`daemon.model.step` with the true plant's
parameters (in force at each cycle's start), an implementation of the physics independent
of the C FMU; the controller's side is checked against ``[plant]``.
"""

from __future__ import annotations

import dataclasses
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import Emulator, drive_board, tankd

from daemon.config import ConfigError
from daemon.logs.read import read_log
from daemon.logs.replay import step_arrays
from daemon.model import PlantParams, setpoint_from_spec, step
from drivers.fmu import FmuDriver, make
from drivers.mtboard_calibration import duty_to_volts

P = PlantParams()
START = (0.03, 0.05, 0.05)
#: a plant a few per cent off the model: pump gain, dead zone and the middle valve
TRUE = {"kq": 9.4e-5, "u0": 0.40, "C": [1.1081e-4, 7.6e-5, 8.2107e-5]}
SUBSTEPS = 2  # the FMU driver's default


def inputs(n: int) -> np.ndarray:
    """A varying input in the control range (no tank overflows in the runs below)."""
    return 0.72 + 0.15 * np.sin(2 * np.pi * np.arange(n) / 700.0)


def open_driver(
    fmu_path: Path, period: float, **table: Any
) -> tuple[FmuDriver, list[dict[str, Any]]]:
    drv = make({"fmu": str(fmu_path), "h0": list(START), **table}, P)
    events: list[dict[str, Any]] = []
    drv.event_sink = lambda kind, message, **f: events.append(
        {"kind": kind, "message": message, **f}
    )
    drv.period = period
    drv.open()
    return drv, events


def drive(drv: FmuDriver, u: np.ndarray) -> np.ndarray:
    """True levels at the start of each cycle and after the last (len(u) + 1 rows)."""
    rows = []
    for uk in u:
        rows.append(drv.read().h_true)
        drv.write(float(uk))
    rows.append(drv.levels)
    drv.close()
    return np.array(rows)


def reference(
    u: np.ndarray, period: float, params_at: Callable[[float], PlantParams]
) -> np.ndarray:
    """daemon.model.step with the parameters in force at each cycle's start (plant time k *
    period).
    """
    x = np.array(START)
    rows = [x]
    for k, uk in enumerate(u):
        x = step(x, float(uk), period, params_at(k * period), SUBSTEPS)
        rows.append(x)
    return np.array(rows)


# ---------------------------------------------------------------- the true plant


def test_the_fmu_runs_the_true_plant_not_the_model(fmu_path: Path) -> None:
    u = inputs(3000)
    drv, events = open_driver(fmu_path, 0.05, plant=TRUE)
    assert drv.model_params == P  # the controller's model is untouched
    true_p = PlantParams(kq=9.4e-5, u0=0.40, C=(1.1081e-4, 7.6e-5, 8.2107e-5))
    assert drv.params == true_p
    h = drive(drv, u)
    np.testing.assert_allclose(h, reference(u, 0.05, lambda t: true_p), rtol=1e-12, atol=0)
    # and the mismatch matters: the model's own trajectory is centimetres away
    assert np.max(np.abs(h - reference(u, 0.05, lambda t: P))) > 0.01
    assert events == []


def test_a_step_change_and_a_ramp_act_at_their_times(fmu_path: Path) -> None:
    ts = 0.05
    table = {
        "plant": {"kq": 9.4e-5},
        "changes": [
            {"at_s": 40.0, "C": [1.1081e-4, 7.0e-5, 8.2107e-5]},  # C2 -17 % at once
            {"at_s": 20.0, "ramp_s": 60.0, "kq": 6.58e-5},  # the pump gain -30 % over a minute
        ],
    }
    drv, events = open_driver(fmu_path, ts, **table)
    u = inputs(2400)  # 120 s

    def params_at(t: float) -> PlantParams:  # the schedule, written out independently
        f = min(max((t - 20.0) / 60.0, 0.0), 1.0)
        kq = 9.4e-5 + (6.58e-5 - 9.4e-5) * f if f < 1.0 else 6.58e-5
        c2 = 7.0e-5 if t >= 40.0 - 1e-9 else P.C[1]
        return PlantParams(kq=kq, C=(P.C[0], c2, P.C[2]))

    h = drive(drv, u)
    np.testing.assert_allclose(h, reference(u, ts, params_at), rtol=1e-11, atol=0)
    # the changes matter: without them the plant ends millimetres elsewhere
    assert np.max(np.abs(h[-1] - reference(u, ts, lambda t: params_at(0.0))[-1])) > 5e-3
    got = [(e["phase"], e["index"], e["t"], e["k"]) for e in events]
    assert got == [("ramp", 1, 20.0, 400), ("step", 0, 40.0, 800), ("ramp_end", 1, 80.0, 1600)]
    assert all(e["kind"] == "plant_change" for e in events)
    assert events[0]["values"] == {"kq": 6.58e-5} and events[0]["previous"] == {"kq": 9.4e-5}
    assert events[1]["previous"] == {"C": list(P.C)} and events[1]["ramp_s"] == 0.0


def test_a_change_between_two_cycles_acts_from_the_next_one(fmu_path: Path) -> None:
    drv, events = open_driver(fmu_path, 0.1, changes=[{"at_s": 1.05, "kq": 8e-5}])
    u = inputs(30)
    h = drive(drv, u)
    np.testing.assert_allclose(
        h,
        reference(u, 0.1, lambda t: P if t < 1.05 else dataclasses.replace(P, kq=8e-5)),
        rtol=1e-12,
        atol=0,
    )
    assert [(e["t"], e["k"]) for e in events] == [(1.1, 11)]


# ---------------------------------------------------------------- bad tables


@pytest.mark.parametrize(
    ("table", "names"),
    [
        ({"plant": {"kqq": 1e-4}}, ["driver.fmu.plant.kqq", "kq", "u0"]),
        ({"plant": {"kq": -1e-4}}, ["[driver.fmu.plant]", "'kq'", "positive"]),
        ({"plant": {"C": [1e-4, 1e-4]}}, ["[driver.fmu.plant]", "'C'", "3 values"]),
        ({"plant": {"u0": 1.2}}, ["[driver.fmu.plant]", "'u_max'", "dead zone"]),
        ({"plant": 3}, ["driver.fmu.plant", "table"]),
        ({"changes": [{"kq": 8e-5}]}, ["driver.fmu.changes[0]", "at_s"]),
        ({"changes": [{"at_s": 10.0}]}, ["driver.fmu.changes[0]", "changes nothing"]),
        (
            {"changes": [{"at_s": 10.0, "kq": 8e-5, "when": 3}]},
            ["driver.fmu.changes[0].when", "ramp_s"],
        ),
        (
            {"changes": [{"at_s": -1.0, "kq": 8e-5}]},
            ["driver.fmu.changes[0]", "at_s = -1.0", ">= 0"],
        ),
        (
            {"changes": [{"at_s": "soon", "kq": 8e-5}]},
            ["driver.fmu.changes[0].at_s", "'soon'", "number"],
        ),
        ({"changes": [{"at_s": 1.0, "ramp_s": -2.0, "kq": 8e-5}]}, ["ramp_s = -2.0", ">= 0"]),
        ({"changes": [{"at_s": 1.0, "kq": 0.0}]}, ["driver.fmu.changes[0]", "'kq'", "positive"]),
        (
            {"changes": [{"at_s": 10.0, "ramp_s": 20.0, "kq": 8e-5}, {"at_s": 20.0, "kq": 7e-5}]},
            ["driver.fmu.changes[1]", "kq", "driver.fmu.changes[0]", "30.0"],
        ),
        ({"changes": {"at_s": 1.0}}, ["driver.fmu.changes", "list"]),
    ],
)
def test_bad_plant_tables_are_refused_by_name(
    fmu_path: Path, table: dict[str, Any], names: list[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        make({"fmu": str(fmu_path), **table}, P)
    for name in names:
        assert name in str(info.value), str(info.value)


def test_changes_of_different_fields_may_overlap_and_a_field_may_change_again(
    fmu_path: Path,
) -> None:
    drv = make(
        {
            "fmu": str(fmu_path),
            "changes": [
                {"at_s": 10.0, "ramp_s": 20.0, "kq": 8e-5},
                {"at_s": 15.0, "u0": 0.39},
                {"at_s": 30.0, "kq": 9e-5},
            ],
        },
        P,
    )
    s = drv.schedule
    assert s.params_at(20.0) == dataclasses.replace(P, kq=9.78e-5 + (8e-5 - 9.78e-5) * 0.5, u0=0.39)
    assert s.params_at(30.0).kq == 9e-5 and s.previous[2] == {"kq": 8e-5}


def test_tankd_run_exits_2_naming_the_bad_key(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[driver.fmu.plant]\nkq = 9.4e-5\nCC = 1.0\n")
    proc = subprocess.run(
        tankd("run", "--config", str(cfg), "--fast", "--controller", "fixed"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        proc.returncode == 2
        and "driver.fmu.plant.CC" in proc.stderr
        and "Traceback" not in proc.stderr
    )


# ---------------------------------------------------------------- the daemon: log and controller


def _true_plant_at(t: float) -> PlantParams:
    """The plant of the run below at time ``t``, written out: kq ramps from 5 s to 15 s, C2
    steps at 12 s."""
    f = min(max((t - 5.0) / 10.0, 0.0), 1.0)
    kq = 9.4e-5 + (7.0e-5 - 9.4e-5) * f if f < 1.0 else 7.0e-5
    return PlantParams(kq=kq, u0=0.40, C=(P.C[0], 7.0e-5 if t >= 12.0 - 1e-9 else P.C[1], P.C[2]))


@pytest.mark.slow
def test_a_run_logs_both_plants_and_each_change_and_the_controller_keeps_its_model(
    tmp_path: Path,
) -> None:
    cfg = tmp_path / "mismatch.toml"
    cfg.write_text(
        "[controller.fixed]\nvolts = 0.8\n"
        "[driver.fmu.plant]\nkq = 9.4e-5\nu0 = 0.40\n"
        "[[driver.fmu.changes]]\nat_s = 12.0\nC = [1.1081e-4, 7.0e-5, 8.2107e-5]\n"
        "[[driver.fmu.changes]]\nat_s = 5.0\nramp_s = 10.0\nkq = 7.0e-5\n"
    )
    proc = subprocess.run(
        tankd(
            *["run", "--config", str(cfg), "--fast", "--controller", "fixed"],
            *["--setpoint", "H1=0.10", "--duration", "30", "--log-dir", str(tmp_path / "log")],
            *["--socket", str(tmp_path / "s.sock")],
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (path,) = sorted((tmp_path / "log").glob("*.mcap"))
    log = read_log(path)
    md = log.metadata
    assert md["config"]["plant"] == P.to_dict()  # the controller's model
    true0 = PlantParams(kq=9.4e-5, u0=0.40)
    assert md["driver"]["name"] == "fmu" and md["driver"]["plant"] == true0.to_dict()
    assert [c["at_s"] for c in md["driver"]["changes"]] == [12.0, 5.0]
    changes = [e for e in log.events if e["kind"] == "plant_change"]
    assert [(e["phase"], e["t"], e["k"]) for e in changes] == [
        ("ramp", 5.0, 500),
        ("step", 12.0, 1200),
        ("ramp_end", 15.0, 1500),
    ]
    # the set point is the model's equilibrium, not the true plant's
    ref = setpoint_from_spec("H1=0.10", P)
    a = step_arrays(log)
    np.testing.assert_array_equal(a["h_ref"][0], ref.h)
    assert setpoint_from_spec("H1=0.10", true0).u != pytest.approx(ref.u, abs=1e-3)
    # the plant the log saw is the true one, changes included, step for step
    scenario_start = a["h_true"][0]

    x = scenario_start
    for k in range(len(a["u"]) - 1):
        x = step(x, float(a["u"][k]), 0.01, _true_plant_at(k * 0.01), SUBSTEPS)
        np.testing.assert_allclose(a["h_true"][k + 1], x, rtol=1e-11, atol=0, err_msg=f"k={k + 1}")


# ---------------------------------------------------------------- the emulator's plant


@pytest.mark.slow
def test_the_emulator_serves_the_true_plant_with_its_changes(tmp_path: Path) -> None:
    config = (
        "[emulator]\nperiod = 0.05\n"
        "[driver.fmu.plant]\nkq = 9.4e-5\nC = [1.1081e-4, 7.6e-5, 8.2107e-5]\n"
        "[[driver.fmu.changes]]\nat_s = 2.0\nramp_s = 3.0\nkq = 7.0e-5\n"
        "[driver.fmu]\nnoise_std = 0.001\n"
    )  # the FMU driver's own keys are not the board's: not used
    n = 200
    u = inputs(n)
    with Emulator(tmp_path, "--lockstep", config=config) as emu:
        duties, samples = drive_board(emu, u, P)
        trace = emu.trace()
    assert len(duties) == n

    def params_at(t: float) -> PlantParams:
        f = min(max((t - 2.0) / 3.0, 0.0), 1.0)
        kq = 9.4e-5 + (7.0e-5 - 9.4e-5) * f if f < 1.0 else 7.0e-5
        return PlantParams(kq=kq, C=(1.1081e-4, 7.6e-5, 8.2107e-5))

    x = np.array(START)
    expected = [x]
    for k, duty in enumerate(duties):
        x = step(x, duty_to_volts(duty), 0.05, params_at(k * 0.05), SUBSTEPS)
        expected.append(x)
    np.testing.assert_allclose(samples[: n + 1], np.array(expected), rtol=1e-11, atol=0)
    changes = [e for e in trace if e["kind"] == "plant_change"]
    assert [(e["phase"], e["t"], e["k"]) for e in changes] == [
        ("ramp", 2.0, 40),
        ("ramp_end", 5.0, 100),
    ]


def test_the_emulator_refuses_a_bad_plant_table(tmp_path: Path) -> None:
    cfg = tmp_path / "emu.toml"
    cfg.write_text("[[driver.fmu.changes]]\nat_s = 1.0\nkq = -3.0\n")
    proc = subprocess.run(
        tankd("emulate", "--tcp", "0", "--config", str(cfg)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "driver.fmu.changes[0]" in proc.stderr and "'kq'" in proc.stderr
    assert "Traceback" not in proc.stderr
