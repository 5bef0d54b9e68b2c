"""TV(u) and the input changes count the commands the pump was given, nothing else: a real
fast run in which a biased sensor trips the high-level interlock (the pump stops, then
control resumes), its summary and ``tankd replay`` against a plain sum over the log's
applied commands (read with the mcap library, not tankd's reader).
"""

from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from daemon.metrics import INPUT_CHANGE_V


@pytest.mark.slow
def test_tv_u_sums_the_applied_commands_only(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    # sensor 3 reads 0.34 m high from 20 s to 25 s (no estimator learns the bias): the
    # high-level interlock stops the pump, and control resumes once it reads true again
    cfg.write_text(
        '[[driver.fmu.faults]]\nkind = "bias"\nchannel = 3\nvalue = 0.34\n'
        "start_s = 20.0\nduration_s = 5.0\n"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "daemon",
            "run",
            "--fast",
            "--duration",
            "60",
            "--estimator",
            "none",
            "--config",
            str(cfg),
            "--log-dir",
            str(tmp_path / "logs"),
            "--socket",
            str(tmp_path / "s.sock"),
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "NOTIFY_SOCKET": ""},
    )
    assert proc.returncode == 0, proc.stderr
    (log,) = (tmp_path / "logs").glob("*.mcap")
    with open(log, "rb") as fh:
        u = [
            json.loads(m.data)["u"]
            for _, ch, m in make_reader(fh).iter_messages(topics=["/tank/step"])
            if ch.topic == "/tank/step"
        ]
    applied = [v for v in u if v is not None]
    stopped_between = [i for i in range(1, len(u) - 1) if u[i] is None and u[i - 1] is not None]
    assert stopped_between, "the pump was never stopped after running"
    diffs = [abs(b - a) for a, b in itertools.pairwise(applied)]
    tv, changes = sum(diffs), sum(d > INPUT_CHANGE_V for d in diffs)
    summary = re.search(r"TV\(u\) (\S+) V  input changes (\d+)", proc.stdout)
    assert summary is not None, proc.stdout
    assert float(summary[1]) == pytest.approx(tv, abs=5e-5) and int(summary[2]) == changes
    replay = subprocess.run(
        [sys.executable, "-m", "daemon", "replay", str(log), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    doc = json.loads(replay.stdout)
    assert doc["tv_u"] == pytest.approx(tv, rel=1e-9) and doc["input_changes"] == changes
