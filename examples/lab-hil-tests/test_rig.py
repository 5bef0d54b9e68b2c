"""A lab's hardware-in-the-loop tests of its three-tank rig, written against tankd's pytest
plugin (installed with tankd; no conftest.py needed).

In CI, on the simulated plant (the FMU, fast):

    python -m pytest test_rig.py

In the lab, the very same file on the rig's board, in real time:

    python -m pytest test_rig.py --tankd-plant serial --tankd-port /dev/ttyACM0 \
        --tankd-config /etc/tankd/tankd.toml

The test that sets the simulated plant's parameters is skipped on the rig.
"""

from __future__ import annotations

import numpy as np

#: the lab's acceptance bounds
HOLD_MM = 2.0
PUMP_V = (0.54, 1.0)


def test_s3_holds_the_named_level_within_2_mm(tankd_run):
    report = tankd_run(scenario="S3", duration=60)
    report.assert_within("named_offset_m", HOLD_MM / 1000)
    assert report.metrics["named_tank"] == 1
    assert not report.events_of("fault") and report.metrics["interlocks"] == {}


def test_the_pump_stays_in_its_clamp_through_the_s1_step(tankd_run):
    report = tankd_run(scenario="S1", duration=150)
    assert np.isfinite(report.u).all()  # the pump never stopped
    assert PUMP_V[0] <= report.u.min() and report.u.max() <= PUMP_V[1]
    # the step to H1 = 0.15 m at 125 s: H1 follows it, and no tank comes near the top
    before = np.searchsorted(report.t, 125.0) - 1
    assert report.levels[-1, 0] > report.levels[before, 0] + 0.03
    assert report.metrics["max_level_m"] < 0.30


def test_a_pump_weaker_than_the_model_is_still_held(tankd_run):
    """The offset-free estimator against a plant whose pump gives 8 % less than the
    controller's model assumes (the simulated plant's own parameter)."""
    report = tankd_run(scenario="S3", duration=120, plant={"kq": 9.0e-05})
    assert report.config["driver"]["fmu"]["plant"]["kq"] == 9.0e-05
    report.assert_within("named_offset_m", HOLD_MM / 1000)


def test_the_operator_swaps_the_controller_of_a_running_daemon(tankd_daemon):
    daemon = tankd_daemon(scenario="S3")
    assert daemon.status()["controller"] == "ADP-2"
    swap = daemon.controller("ADP-1")
    daemon.wait(daemon.status()["t"] + 1.0)
    report = daemon.stop()
    assert report.metrics["controllers"] == ["ADP-1", "ADP-2"]
    applied = [e for e in report.events_of("controller") if e.get("phase") == "applied"]
    assert [e["k"] for e in applied] == [swap["applied_k"]]
    assert report.events[-1]["kind"] == "stop"
