"""``tankd identify`` and the log's clock: skipped ticks counted, a plant off the clock cut at
every skip (and refused when nothing is left), on hand-made logs written by the real recorder.

The known answer: levels made with :func:`daemon.model.step` as an FMU that advanced one
period per cycle would have made them, overruns logged as the loop logs them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon import model
from daemon.cli import main as cli_main
from daemon.logs.recorder import Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.model import PlantParams

P = PlantParams()
TS = 0.01
#: the staircase of the hand-made logs (V), 5 s per step
STEPS_V = (0.95, 0.62, 0.86, 0.70)


def _write(
    folder: Path, driver: dict[str, Any], skips: dict[int, int], seconds: float
) -> tuple[Path, int]:
    """A real-time log whose plant advanced one period per record; ``skips`` maps a record to
    the ticks skipped after it (an ``overrun`` event, the next record's ``t`` that much later).
    Returns the path and the ticks skipped in all."""
    rec = Recorder(
        RecorderSettings(dir=folder, when_full="wait"),
        {"config": {"plant": {}, "loop": {"period": TS, "fast": False}}, "driver": driver},
    )
    rec.open()
    h = np.array([0.03, 0.05, 0.05])
    tick = 0
    for k in range(round(seconds / TS)):
        u = STEPS_V[int(k * TS // 5.0) % len(STEPS_V)]
        t = round(tick * TS, 9)
        rec.step(
            {
                **{"k": k, "t": t, "h": h.tolist(), "h_true": h.tolist(), "h_ref": [0.1] * 3},
                **{"u": u, "u_cmd": u, "controller": "stall", "interlock": "ok", "status": 1},
                **{"compute_us": 1.0, "lateness_us": 0.0, "diag": {}},
            }
        )
        h = model.step(h, u, TS, P, substeps=2)
        tick += 1
        if k in skips:
            rec.event("overrun", "overrun", t=t, k=k + 1, skipped=skips[k])
            tick += skips[k]
    return rec.close(), sum(skips.values())


def _identify(capsys: pytest.CaptureFixture[str], path: Path) -> tuple[int, Any, str]:
    code = cli_main(["identify", str(path), "--json"])
    out = capsys.readouterr()
    return code, json.loads(out.out) if out.out.strip() else None, out.err


def test_a_plant_off_the_logs_clock_is_cut_at_every_skip_and_warned_about(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    skips = {k: 4 for k in range(499, 2000, 500)}  # an overrun every 5 s, 4 ticks each
    path, skipped = _write(tmp_path, {"name": "fmu"}, skips, 20.0)
    code, doc, err = _identify(capsys, path)
    assert code == 0, err
    assert "16 tick(s) skipped in 4 overrun(s)" in err and "one period per cycle" in err
    assert "cut at every skip" in err
    log = doc["logs"][0]
    assert log["skipped_ticks"] == skipped == 16 and not log["plant_on_ticks"]
    assert doc["n_segments"] == 4 and log["timing_warnings"]
    # each piece is on its own clock: the fit is exact
    assert doc["residual_rms_m"] < 1e-6
    for name, entry in doc["params"].items():
        assert entry["value"] == pytest.approx(entry["start"], rel=1e-4), name


def test_the_same_log_fitted_over_the_skips_would_be_off_by_more_than_the_noise(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the reference of the test above: a plant that claims to pass skipped ticks, but did not,
    # fitted as one segment over the log's times, is off (what the cut avoids)
    skips = {k: 4 for k in range(499, 2000, 500)}
    path, _ = _write(tmp_path, {"name": "fmu", "plant_clock": "ticks"}, skips, 20.0)
    code, doc, err = _identify(capsys, path)
    assert code == 0, err
    assert "warning" not in err and doc["n_segments"] == 1
    assert doc["logs"][0]["timing_notes"] == [
        "16 tick(s) skipped in 4 overrun(s); the plant passed them with the last command held, "
        "and the fit uses the log's times"
    ]
    assert doc["residual_rms_start_m"] > 1e-5


def test_a_log_whose_clock_leaves_nothing_to_fit_is_refused_naming_the_cause(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    skips = {k: 3 for k in range(99, 1000, 100)}  # an overrun every second: pieces of 1 s
    path, _ = _write(tmp_path, {"name": "fmu"}, skips, 10.0)
    code, doc, err = _identify(capsys, path)
    assert code == 2 and doc is None
    assert "the log's timing cannot support a fit" in err and "30 tick(s) skipped" in err
    assert "one period per cycle" in err and "--fast" in err and "Traceback" not in err


def test_a_rig_log_warns_of_commands_that_reached_the_pump_late(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a rig on the wall clock: a record whose cycle woke 30 ms late applied its command late
    rec = Recorder(
        RecorderSettings(dir=tmp_path, when_full="wait"),
        {"config": {"plant": {}, "loop": {"period": TS, "fast": False}}, "driver": {"name": "x"}},
    )
    rec.open()
    h = np.array([0.03, 0.05, 0.05])
    for k in range(600):
        u = STEPS_V[k // 150 % len(STEPS_V)]
        late = 30_000.0 if k % 100 == 50 else 50.0
        rec.step(
            {
                **{"k": k, "t": round(k * TS, 9), "h": h.tolist(), "h_true": None},
                **{"h_ref": [0.1] * 3, "u": u, "u_cmd": u, "controller": "c"},
                **{"interlock": "ok", "status": 1, "compute_us": 10.0, "read_us": 5.0},
                **{"lateness_us": late, "diag": {}},
            }
        )
        h = model.step(h, u, TS, P, substeps=2)
    code, doc, err = _identify(capsys, rec.close())
    assert code == 0, err
    assert doc["logs"][0]["timing_warnings"]
    assert "6 command(s) reached the plant more than half a period after" in err
    assert "30.0 ms" in err
