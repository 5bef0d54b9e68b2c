"""The FMU plant on the log's clock: in real time the ticks an overrun skipped pass too.

The reference is an independent integration of the plant's equations of docs/plant.md
(written out here, solved by scipy's DOP853 at tight tolerances) over the log's own times,
holding each record's applied input until the next record: what a rig does, whose board
holds the last command while the loop skips ticks. Real-time runs assert physics, never
timing: the stalls make overruns whatever the machine's load, and the checks hold for any
number of them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from stall_plugin import StallingSteps
from test_loop import Sink

from daemon.cli import main as cli_main
from daemon.config import load_section
from daemon.logs.read import read_log
from daemon.model import PlantParams, setpoint_from_spec
from daemon.rt.loop import ControlLoop
from daemon.rt.result import RunResult
from daemon.rt.settings import LoopSettings
from drivers.fmu import FmuDriver, make

P = PlantParams()
#: the plant of the identification run: every fitted parameter away from the default start
TRUE = PlantParams(C=(P.C[0] * 1.05, P.C[1] * 0.96, P.C[2] * 1.06), kq=P.kq * 0.95, u0=P.u0 + 0.02)
S1_START = [0.03, 0.05, 0.05]
TS = 0.01


def plant_md_rates(h: np.ndarray, u: float, p: PlantParams) -> np.ndarray:
    """The three balances of docs/plant.md (levels above the bottom tank's section floor)."""
    q = p.kq * max(u - p.u0, 0.0)
    out = [p.C[i] * max(h[i], 0.0) ** p.alpha[i] for i in range(3)]
    beta1 = p.a * p.w
    beta2 = p.c * p.w + h[1] / p.hmax * p.b * p.w
    h3 = max(h[2], p.beta3_floor_level)
    beta3 = p.w * np.sqrt(p.R**2 - (p.R - h3) ** 2)
    return np.array([(q - out[0]) / beta1, (out[0] - out[1]) / beta2, (out[1] - out[2]) / beta3])


def integrate_over_log(
    t: np.ndarray, u: Sequence[float | None], h0: np.ndarray, p: PlantParams
) -> np.ndarray:
    """The levels at every logged time, from ``h0`` at the first, each record's ``u`` (None:
    the pump stopped, no inflow) held until the next record."""
    out = np.empty((len(t), 3))
    out[0] = h = np.asarray(h0, dtype=float)
    for i in range(len(t) - 1):
        ui = float(u[i] or 0.0)
        sol = solve_ivp(
            lambda _t, x, ui=ui: plant_md_rates(x, ui, p),
            (t[i], t[i + 1]),
            h,
            method="DOP853",
            rtol=1e-12,
            atol=1e-14,
        )
        out[i + 1] = h = sol.y[:, -1]
    return out


def open_driver(fmu_path: Path, **table: Any) -> FmuDriver:
    drv = make({"fmu": str(fmu_path), "h0": S1_START, **table}, P)
    drv.period = TS
    drv.open()
    return drv


# ------------------------------------------------------------------------ the driver


@pytest.mark.parametrize("last", ["write", "stop"])
def test_skipped_ticks_pass_with_the_last_command_held(fmu_path: Path, last: str) -> None:
    skipping, cycling = open_driver(fmu_path), open_driver(fmu_path)
    try:
        for drv in (skipping, cycling):
            for _ in range(20):
                drv.read()
                drv.write(0.9)
        end = (lambda d: d.write(0.8)) if last == "write" else (lambda d: d.stop())
        skipping.read()
        end(skipping)
        skipping.skip_ticks(7)
        after_skip = skipping.read()
        # the second implementation: the same ticks as cycles that repeat the last command
        for _ in range(8):
            cycling.read()
            end(cycling)
        after_cycles = cycling.read()
    finally:
        skipping.close()
        cycling.close()
    assert after_skip.t == pytest.approx(28 * TS) and after_skip.t == after_cycles.t
    assert np.array_equal(after_skip.h, after_cycles.h)
    assert after_skip.status == after_cycles.status
    assert after_skip.seq == 28  # the sample sequence counts the periods the plant passed


# ------------------------------------------------------------------------ a real-time run


def test_a_stalling_controller_in_real_time_leaves_the_plant_on_the_logs_clock(
    fmu_path: Path,
) -> None:
    settings = load_section(LoopSettings, {"period": TS}, "loop")
    drv = open_driver(fmu_path)
    sink = Sink()
    ref = setpoint_from_spec("H1=0.10", P)
    controller = StallingSteps(every=40, stall_s=0.045, hold=60)
    loop = ControlLoop(
        drv, controller, P, settings, [(0.0, ref)], sink.record, sink.event, duration=2.5
    )
    out: list[RunResult] = []
    th = threading.Thread(target=lambda: out.append(loop.run_thread()))
    th.start()
    th.join(120)
    drv.close()
    assert out and out[0].exit_code == 0
    # every 45 ms stall outlasts four periods: ticks were skipped, however many
    assert out[0].skipped_ticks >= 4 * (controller.updates // 40)
    t = np.array([r["t"] for r in sink.steps])
    h_true = np.array([r["h_true"] for r in sink.steps])
    assert np.any(np.diff(t) > 1.5 * TS)
    ref_levels = integrate_over_log(t, [r["u"] for r in sink.steps], h_true[0], P)
    assert np.max(np.abs(ref_levels - h_true)) < 1e-6


# ------------------------------------------------------------------------ the daemon and identify


def _stall_run(folder: Path, duration: float, hold: int) -> Path:
    """The real daemon in real time on the FMU plant TRUE, driven by the stalling plug-in (a
    step of its staircase every ``hold`` updates)."""
    folder.mkdir(parents=True)
    cfg = folder / "run.toml"
    cfg.write_text(
        f'[controller."stall_plugin:make"]\nhold = {hold}\n'
        f"[driver.fmu]\nh0 = {S1_START}\n[driver.fmu.plant]\n"
        f"C = [{', '.join(repr(c) for c in TRUE.C)}]\nkq = {TRUE.kq!r}\nu0 = {TRUE.u0!r}\n"
    )
    # the plug-in by its module:attr, importable in the daemon and its loop process
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "daemon",
            "run",
            *("--plant", "fmu", "--controller", "stall_plugin:make", "--estimator", "none"),
            *("--scenario", "S1", "--duration", str(duration), "--config", str(cfg)),
            *("--log-dir", str(folder), "--socket", str(folder / "s.sock")),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=duration * 4 + 300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (log,) = folder.glob("*.mcap")
    return log


@pytest.mark.slow
def test_identify_recovers_the_plant_from_a_real_time_log_with_stalls(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _stall_run(tmp_path / "run", 15.0, 400)
    log = read_log(path)
    steps = log.steps
    skipped = sum(int(e.get("skipped", 0)) for e in log.events if e["kind"] == "overrun")
    # the staircase's table reached the plug-in: a step every 400 updates, three in the run
    assert len({r["u"] for r in steps}) >= 3
    assert skipped >= 4 * (len(steps) // 150)  # a stall every 150 updates, each >= 4 ticks
    t = np.array([r["t"] for r in steps])
    h_true = np.array([r["h_true"] for r in steps])
    ref_levels = integrate_over_log(t, [r["u"] for r in steps], h_true[0], TRUE)
    assert np.max(np.abs(ref_levels - h_true)) < 1e-6
    code = cli_main(["identify", str(path), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    doc = json.loads(out.out)
    assert doc["logs"][0]["skipped_ticks"] == skipped and doc["logs"][0]["plant_on_ticks"]
    assert not doc["logs"][0]["timing_warnings"]
    fitted = {n: e["value"] for n, e in doc["params"].items()}
    for i in range(3):
        assert fitted[f"C{i + 1}"] == pytest.approx(TRUE.C[i], rel=0.01)
    assert fitted["kq"] == pytest.approx(TRUE.kq, rel=0.01)
    assert abs(fitted["u0"] - TRUE.u0) < 4e-3
