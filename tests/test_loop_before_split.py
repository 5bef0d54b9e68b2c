"""The loop split into stages behaves as the loop that was one method: a log of the old loop
is reproduced record for record.

``data/loop-before-split.mcap`` was written by the loop before its split (the cycle as one
method, commit 060f104) with::

    tankd run --plant fmu --scenario S3 --fast --duration 4 \\
        --config tests/data/loop-before-split.toml

ADP-2 with the EKF over a plant that drifts (two re-designs), measurement noise, a dead
sensor (a hold, then a stop, then recovery) and a bias that trips the overflow interlock.
The FMU on virtual time is deterministic, so the same run with today's loop must log the
same steps and events, but for the clocks (the stage times, lateness) and the design keys
(which, when the old log was written, hashed the design code rather than its inputs and
algorithm version).
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import pytest
from hil import tankd

from daemon.logs.read import read_log
from daemon.logs.verify import verify_log

pytestmark = pytest.mark.slow  # every test here is slow

DATA = Path(__file__).with_name("data")
OLD_LOG = DATA / "loop-before-split.mcap"
CONFIG = DATA / "loop-before-split.toml"
#: the fields that hold a clock's reading, not the loop's decisions
CLOCKS = {"compute_us", "read_us", "write_us", "lateness_us"}


def _decisions(record: dict[str, Any], leave_out: set[str]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in leave_out}


#: settings added or given a new default since the old log was written
SETTINGS_SINCE = (
    ("loop", "threads_priority"),
    ("loop", "warm"),
    ("loop", "process"),
    ("recorder", "rotate_s"),
    ("live", "max_clients"),
    ("live", "header_timeout_s"),
    ("metrics", "max_connections"),
    ("metrics", "header_timeout_s"),
    ("metrics", "idle_timeout_s"),
    ("service", "heap_reserve_kb"),
    ("service", "object_reserve_kb"),
)


def test_replay_verify_reproduces_the_log_of_the_loop_before_the_split() -> None:
    log = read_log(OLD_LOG)
    assert "read_us" not in log.steps[0]  # written before the stages were timed apart
    v = verify_log(log)
    assert v["ok"] and v["max_abs_diff_v"] == 0.0 and v["steps_compared"] == 320


def test_todays_loop_logs_what_the_loop_before_the_split_logged(
    fmu_path: Path, tmp_path: Path
) -> None:
    proc = subprocess.run(
        tankd(
            *("run", "--plant", "fmu", "--scenario", "S3", "--fast", "--duration", "4"),
            *("--config", str(CONFIG), "--log-dir", str(tmp_path / "logs")),
            *("--socket", str(tmp_path / "s.sock")),
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    (path,) = (tmp_path / "logs").glob("*.mcap")
    old, new = read_log(OLD_LOG), read_log(path)
    # the same run but for where its files go
    old_cfg, new_cfg = old.metadata["config"], new.metadata["config"]
    for cfg in (old_cfg, new_cfg):
        cfg["recorder"].pop("dir")
        cfg["service"].pop("socket")
        for table, key in SETTINGS_SINCE:  # none acts in a 4 s fast run
            cfg[table].pop(key, None)
    assert old_cfg == new_cfg
    states = {s["interlock"] for s in old.steps}
    kinds = {e["kind"] for e in old.events}
    assert states == {"ok", "hold", "fault", "overflow"}
    assert {"redesign", "plant_change", "fault", "recovered", "interlock"} <= kinds
    assert len(new.steps) == len(old.steps) == 400
    for was, now in zip(old.steps, new.steps):
        assert _decisions(now, CLOCKS) == _decisions(was, CLOCKS), was["k"]
        assert set(now) - set(was) == {"read_us", "write_us"}
        assert now["read_us"] >= 0 and now["write_us"] >= 0
    assert [_decisions(e, {"design_key"}) for e in new.events] == [
        _decisions(e, {"design_key"}) for e in old.events
    ]
