"""tankd's pytest plugin: through ``pytester`` (options, hooks, messages), its fixtures on real
daemons (their reports against an independent read of the logs with mcap's own reader),
and the example lab suite copied out of the repository and run with plain ``python -m
pytest``, the plugin found through its installed entry point."""

from __future__ import annotations

import importlib.metadata
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_service import read_log

from daemon.service.client import RequestRefused
from daemon.testing.hiltest import RunSpec, Target, compose_config, toml_text

pytest_plugins = ("pytester",)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "lab-hil-tests"

#: two bounds no run meets, for the messages of a failed bound
TIGHT = """
def test_ise_bound(tankd_run):
    report = tankd_run(scenario="S3", duration=10)
    assert report.ise < 1e-9


def test_offset_bound(tankd_run):
    report = tankd_run(scenario="S3", duration=10)
    report.assert_within("named_offset_m", 1e-9)
"""


def _independent(path: Path) -> dict[str, Any]:
    """The figures the report must have, from the file read by mcap's own reader."""
    log = read_log(path)
    steps = log["steps"]
    h_true = np.array([s["h_true"] for s in steps], dtype=float)
    h_ref = np.array([s["h_ref"] for s in steps], dtype=float)
    return {
        "steps": steps,
        "events": log["events"],
        "ise": float(np.sum((h_true - h_ref) ** 2)),
        "u": np.array([np.nan if s["u"] is None else s["u"] for s in steps]),
    }


# ------------------------------------------------------------------ no daemon: options, config


def test_the_entry_point_is_installed() -> None:
    (ep,) = [e for e in importlib.metadata.entry_points(group="pytest11") if e.name == "tankd"]
    assert ep.value == "daemon.testing.pytest_plugin"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--tankd-plant", "serial"], "--tankd-plant serial needs --tankd-port PORT"),
        (["--tankd-port", "/dev/ttyACM0"], "--tankd-port /dev/ttyACM0 is only for the board"),
        (["--tankd-config", "nope.toml"], "--tankd-config nope.toml: no such file"),
    ],
)
def test_bad_options_are_usage_errors(
    pytester: pytest.Pytester, args: list[str], message: str
) -> None:
    pytester.makepyfile("def test_x(): pass")
    result = pytester.runpytest_subprocess(*args)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert message in result.stderr.str()


def test_the_header_names_the_plant_and_a_setting_of_the_real_plant_is_skipped_on_it(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(
        """
        def test_mismatch(tankd_run):
            tankd_run(scenario="S3", plant={"kq": 9e-5})

        def test_typo(tankd_run):
            tankd_run(senario="S3")

        def test_forever(tankd_run):
            tankd_run(duration=0)
        """
    )
    result = pytester.runpytest("--tankd-plant", "serial", "--tankd-port", "/dev/null", "-rs")
    result.assert_outcomes(skipped=1, failed=2)
    result.stdout.fnmatch_lines(
        [
            "tankd: plant serial on /dev/null (real time); base configuration none",
            "*TypeError: unknown keyword(s) senario; allowed: scenario, duration*",
            "*ValueError: tankd_run runs to the end of the run: give duration > 0*",
            "*plant= sets the simulated plant's parameters; the serial plant is real*",
        ]
    )


def test_the_run_configuration_is_the_base_file_the_tests_config_and_its_plant(
    tmp_path: Path,
) -> None:
    base = tmp_path / "rig.toml"
    base.write_text('[loop]\nperiod = 0.02\n[controller]\nname = "ADP-1"\n')
    spec = RunSpec(
        config={
            "controller": {"name": "ADP-3"},
            "driver": {"fmu": {"faults": [{"kind": "dead", "channel": 2, "start_s": 2.0}]}},
        },
        plant={"kq": 9e-5, "C": [1.1e-4, 8.4e-5, 8.2e-5]},
    )
    data = tomllib.loads(toml_text(compose_config(Target(config=base), spec)))
    assert data == {
        "loop": {"period": 0.02},
        "controller": {"name": "ADP-3"},
        "driver": {
            "fmu": {
                "faults": [{"kind": "dead", "channel": 2, "start_s": 2.0}],
                "plant": {"kq": 9e-5, "C": [1.1e-4, 8.4e-5, 8.2e-5]},
            }
        },
    }


def test_a_failed_comparison_of_two_runs_figures_names_both_logs(
    pytester: pytest.Pytester,
) -> None:
    pytester.makepyfile(
        """
        from daemon.testing.hilreport import Count, Figure

        def test_compare():
            a = Figure(2.5e-4, "ise", "scenario S3, controller ADP-1; log a.mcap")
            b = Figure(1.0e-4, "ise", "scenario S3, controller ADP-2; log b.mcap")
            assert a < b

        def test_count():
            assert Count(3, "overruns", "scenario S1; log c.mcap") == 0
        """
    )
    result = pytester.runpytest()
    result.assert_outcomes(failed=2)
    result.stdout.fnmatch_lines(
        [
            "E       assert tankd: ise = 0.00025, not < ise = 0.0001",
            "E           run: scenario S3, controller ADP-1; log a.mcap",
            "E           run: scenario S3, controller ADP-2; log b.mcap",
            "E       assert tankd: overruns = 3, not == 0",
            "E           run: scenario S1; log c.mcap",
        ]
    )


# ------------------------------------------------------------------ the fixtures, real daemons


@pytest.mark.slow
def test_tankd_run_reports_the_log_it_wrote(tankd_run: Any) -> None:
    """A dead sensor for 0.5 s: the interlock stops the pump (u NaN), the fault is an event;
    every array against the log read by mcap's reader."""
    fault = {"kind": "dead", "channel": 2, "start_s": 2.0, "duration_s": 0.5}
    report = tankd_run(
        scenario="S3",
        duration=5,
        controller="fixed",
        config={"driver": {"fmu": {"faults": [fault]}}},
        plant={"kq": 9.5e-5},
    )
    ref = _independent(report.log)
    steps = ref["steps"]
    assert len(report.t) == len(steps) == 500 and report.logs == [report.log]
    assert report.t.tolist() == [s["t"] for s in steps]
    assert report.true_levels is not None
    assert report.true_levels.tolist() == [s["h_true"] for s in steps]
    assert report.ise == pytest.approx(ref["ise"], rel=1e-12)
    stopped = np.isnan(ref["u"])
    assert stopped.any() and np.array_equal(np.isnan(report.u), stopped)
    assert np.array_equal(report.u[~stopped], ref["u"][~stopped])
    assert [e["kind"] for e in report.events] == [e["kind"] for e in ref["events"]]
    assert report.events_of("fault") and report.events[-1]["kind"] == "stop"
    assert report.config["driver"]["fmu"]["plant"]["kq"] == 9.5e-5
    # the metrics are those of tankd replay --json, key for key
    replay = subprocess.run(
        [sys.executable, "-m", "daemon", "replay", str(report.log), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )

    expected = json.loads(replay.stdout)
    assert report.metrics.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float):
            assert report.metrics[key] == pytest.approx(value, rel=1e-12), key


@pytest.mark.slow
def test_tankd_daemon_is_driven_over_its_socket(tankd_daemon: Any) -> None:
    daemon = tankd_daemon(scenario="S3", controller="fixed")
    with pytest.raises(RequestRefused, match="not reachable"):
        daemon.setpoint("H3=0.9")
    applied = daemon.setpoint("H3=0.19")
    status = daemon.wait(daemon.status()["t"] + 0.5)
    assert status["setpoint"] == "H3=0.19" and status["controller"] == "fixed"
    report = daemon.stop()
    assert daemon.proc.returncode == 0 and report.exit_code == 0
    ref = _independent(report.log)
    assert len(report.t) == len(ref["steps"]) >= status["k"]
    assert report.h_ref[applied["applied_k"]].tolist() == applied["h_ref"]
    assert report.config["loop"]["fast"] is False  # real time
    assert [e["phase"] for e in report.events_of("setpoint")] == ["requested", "applied"]


@pytest.mark.slow
def test_the_example_lab_suite_runs_outside_the_repository(tmp_path: Path) -> None:
    """The example suite copied to a folder of its own, with two bounds too tight beside it,
    run with plain ``python -m pytest``: the suite passes; the tight bounds fail with the
    figure, the bound and the log, whose ISE is the one the message names."""
    lab = tmp_path / "lab"
    shutil.copytree(EXAMPLE, lab)
    assert not (lab / "conftest.py").exists()
    (lab / "test_tight.py").write_text(TIGHT)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider",
         "--basetemp", str(tmp_path / "basetemp")],
        cwd=lab, capture_output=True, text=True, timeout=3600,
    )  # fmt: skip
    out = proc.stdout
    assert proc.returncode == 1, out + proc.stderr
    assert "tankd: plant fmu (fast, virtual time)" in out  # the plugin, from its entry point
    assert re.findall(r"test_rig\.py::\w+ (\w+)", out) == ["PASSED"] * 4, out
    assert re.findall(r"test_tight\.py::\w+ (\w+)", out) == ["FAILED"] * 2, out
    ise = re.search(r"tankd: ise = (\S+), not < 1e-09\n.*\n?.*run: scenario S3, controller "
                    r"ADP-2, plant fmu \(fast\); log (\S+\.mcap)", out)  # fmt: skip
    assert ise, out
    assert float(ise[1]) == pytest.approx(_independent(Path(ise[2]))["ise"], rel=1e-5)
    offset = re.search(
        r"tankd: named_offset_m = (\S+), not within 1e-09 \(\|named_offset_m\| <= 1e-09\)\n"
        r".*run: scenario S3, controller ADP-2, plant fmu \(fast\); log (\S+\.mcap)",
        out,
    )
    assert offset and Path(offset[2]).is_file(), out
    assert "def assert_within" not in out  # the helper's own frame is hidden


@pytest.mark.slow
def test_the_same_tests_run_on_the_board_in_real_time(
    pytester: pytest.Pytester, tmp_path: Path
) -> None:
    """``--tankd-plant serial --tankd-port PORT``: the fixtures on the board (here its
    emulator, a real ``tankd emulate`` on a real pty), in real time, without true levels.

    The board loses half its replies (its seeded ``drop`` fault; a loaded host or a noisy
    line loses some): the report's levels are NaN exactly where a reading failed, each such
    step is one the interlocks booked, and the log says why."""
    from hil import Emulator

    pytester.makepyfile(
        """
        import numpy as np

        def test_run(tankd_run):
            report = tankd_run(scenario="S3", duration=2, controller="fixed")
            assert report.true_levels is None and report.config["loop"]["fast"] is False
            assert report.config["service"]["plant"] == "serial"
            read = np.isfinite(report.levels).all(axis=1)  # the steps whose reading came back
            assert read.sum() > len(read) // 2 and (~read).any() and report.events_of("fault")
            assert (report.interlock[~read] != "ok").all()  # each lost one booked as bad
            # each of the 2 s's 200 ticks is a step, or one an overrun skipped (a loaded host;
            # the last overrun may skip past the end)
            ticks = np.round(report.t / 0.01).astype(int)
            assert ticks[0] == 0 and np.all(np.diff(ticks) >= 1) and ticks[-1] < 200
            skipped = sum(e["skipped"] for e in report.events_of("overrun"))
            assert 200 - len(ticks) <= skipped

        def test_daemon(tankd_daemon):
            daemon = tankd_daemon(scenario="S3", controller="fixed")
            assert daemon.status()["h_true"] is None
            assert daemon.stop().true_levels is None
        """
    )
    with Emulator(tmp_path, "--faults", "seed=1,drop=0.5") as emu:
        result = pytester.runpytest_subprocess(
            "--tankd-plant", "serial", "--tankd-port", emu.port, "-v"
        )
    result.stdout.fnmatch_lines([f"tankd: plant serial on {emu.port} (real time)*"])
    result.assert_outcomes(passed=2)
