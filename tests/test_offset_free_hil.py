"""Offset-free control of the daemon on an FMU plant that differs from the controller's model.

Real parts only: ``tankd run --fast`` in a subprocess on the project FMU, whose simulated
plant (``[driver.fmu.plant]``, ``[[driver.fmu.changes]]``) differs from ``[plant]``; the
MCAP log it writes is read back and verified by replay.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon.logs.read import read_log
from daemon.logs.verify import verify_log
from daemon.model import PlantParams

# every test here is slow; one worker runs this module: its fixtures
# (the three 400 s runs of ``runs``)
# are made once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("offset_free_hil")]

P = PlantParams()
HOLD_S = 400.0


def _run(folder: Path, toml: str, *extra: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    cfg = folder / "tankd.toml"
    cfg.write_text(toml)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "daemon",
            "run",
            "--fast",
            "--config",
            str(cfg),
            "--scenario",
            "S3",
            "--duration",
            str(HOLD_S),
            "--log-dir",
            str(folder),
            "--socket",
            str(folder / "tankd.sock"),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NOTIFY_SOCKET": ""},
    )
    assert proc.returncode == 0, proc.stderr
    (path,) = folder.glob("*.mcap")
    return path


WEAK_PUMP = f"[driver.fmu.plant]\nkq = {P.kq * 0.95!r}\n"
DRIFT = f"[[driver.fmu.changes]]\nat_s = 50.0\nramp_s = 60.0\nkq = {P.kq * 0.7!r}\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("offset_free")
    return {
        "ekf": _run(base / "ekf", WEAK_PUMP),
        "none": _run(base / "none", WEAK_PUMP, "--estimator", "none"),
        "drift": _run(base / "drift", DRIFT),
    }


def _last_100_s(path: Path) -> tuple[float, int, list[dict]]:
    log = read_log(path)
    steps = [r for r in log.steps if r["t"] >= HOLD_S - 100.0]
    offset = float(np.mean([r["h_true"][0] for r in steps])) - 0.10
    u = np.array([r["u"] for r in steps], dtype=float)
    return offset, int(np.count_nonzero(np.abs(np.diff(u)) > 1e-3)), log.events


def test_weaker_pump_is_held_without_offset_and_without_chatter(runs: dict[str, Path]) -> None:
    offset, changes, _events = _last_100_s(runs["ekf"])
    assert abs(offset) < 1e-4 and changes < 100  # < 0.1 mm of the true level, < 1 change per second
    plain, _, _ = _last_100_s(runs["none"])
    assert plain < -1e-3  # the same plant without the estimator: more than a millimetre low


def test_the_log_carries_the_estimate_and_the_target(runs: dict[str, Path]) -> None:
    log = read_log(runs["ekf"])
    last = log.steps[-1]
    assert last["d_est"][0] == pytest.approx(-0.05, abs=0.01)  # the pump gain's error, estimated
    assert last["u_target"] == pytest.approx(last["u"], abs=2e-3)
    assert last["h_target"][0] == pytest.approx(0.10, abs=1e-6)
    assert read_log(runs["none"]).steps[-1]["h_est"] is None
    config = log.metadata["config"]
    assert config["estimator"]["kind"] == "ekf"


def test_a_30_percent_pump_drift_is_absorbed_without_an_interlock(runs: dict[str, Path]) -> None:
    offset, changes, events = _last_100_s(runs["drift"])
    assert abs(offset) < 1e-4 and changes < 100
    kinds = {e["kind"] for e in events}
    assert "interlock" not in kinds and "plant_change" in kinds
    redesigns = [e for e in events if e["kind"] == "redesign" and e.get("phase") == "applied"]
    assert redesigns and redesigns[-1]["params"]["kq"] == pytest.approx(P.kq * 0.7, rel=0.02)


def test_replay_verifies_an_estimator_run_with_redesigns(runs: dict[str, Path]) -> None:
    log = read_log(runs["drift"])
    assert any(e["kind"] == "redesign" for e in log.events)
    v = verify_log(log)
    assert v["ok"] is True and v["max_abs_diff_v"] == 0.0 and v["steps_compared"] == len(log.steps)
    # a re-design left out of the log is missed: the commands after it differ
    log.events = [
        e for e in log.events if not (e["kind"] == "redesign" and e.get("phase") == "applied")
    ][:]
    assert verify_log(log)["ok"] is False


def test_replay_reports_the_named_tanks_offset(runs: dict[str, Path]) -> None:
    from daemon.logs.replay import log_metrics

    for name, bound in (("ekf", 1e-4), ("none", None)):
        log = read_log(runs[name])
        m = log_metrics(log)
        end = log.steps[-1]["t"]
        h1 = np.array([r["h_true"][0] for r in log.steps if r["t"] >= end - 100.0])
        assert m["named_tank"] == 1 and m["named_offset_m"] == pytest.approx(
            np.mean(h1) - 0.10, abs=1e-12
        )
        if bound is not None:
            assert abs(m["named_offset_m"]) < bound
