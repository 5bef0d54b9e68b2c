"""``tankd identify`` on logs the daemon wrote on the FMU: the known answer is the FMU's own
plant.
"""

from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import tankd
from mcap.reader import make_reader

from daemon.cli import main as cli_main
from daemon.logs.read import read_log
from daemon.logs.recorder import Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.model import PlantParams, equilibrium
from daemon.tools.identify_segments import DEFAULT_FIT, MIN_SEGMENT_S, log_data

# every test here is slow; one worker runs this module: its fixtures
# (the runs of ``logs``)
# are made once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("identify")]

NOMINAL = PlantParams()
#: the FMU's plant in these tests: every fitted parameter away from the default start
TRUE = PlantParams(
    C=(NOMINAL.C[0] * 1.05, NOMINAL.C[1] * 0.96, NOMINAL.C[2] * 1.06),
    kq=NOMINAL.kq * 0.95,
    u0=NOMINAL.u0 + 0.02,
)


def _value(p: PlantParams, name: str) -> float:
    return p.C[int(name[1]) - 1] if name[0] == "C" else float(getattr(p, name))


def _plant_toml(p: PlantParams, table: str = "plant") -> str:
    return f"[{table}]\nC = [{', '.join(repr(c) for c in p.C)}]\nkq = {p.kq!r}\nu0 = {p.u0!r}\n"


def _run(folder: Path, *args: str, config: str = "", table: str = "driver.fmu.plant") -> Path:
    """A fast run of the daemon on the FMU whose plant is TRUE (a child process); returns its log.

    ``table``: where TRUE goes; ``[driver.fmu.plant]`` (the default) keeps the
    controller's ``[plant]`` at the default, ``[plant]`` makes it the controller's too.
    """
    folder.mkdir(parents=True)
    (folder / "run.toml").write_text(_plant_toml(TRUE, table) + config)
    proc = subprocess.run(
        tankd(
            "run",
            "--plant",
            "fmu",
            "--fast",
            "--log-dir",
            str(folder),
            "--socket",
            str(folder / "s.sock"),
            "--config",
            str(folder / "run.toml"),
            *args,
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    (log,) = folder.glob("*.mcap")
    return log


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("identify")
    (base / "default.toml").write_text("[plant]\n")
    (base / "start-u0.toml").write_text(f"[plant]\nu0 = {TRUE.u0!r}\n")
    u_steady = equilibrium(TRUE, 1, 0.10).u
    return {
        "default": base / "default.toml",
        "start-u0": base / "start-u0.toml",
        # S1's first 80 s under ADP-2 designed on the default [plant]: a transient, several input
        # values
        "s1": _run(base / "s1", *["--scenario", "S1", "--duration", "80"]),
        # a constant 0.7 V from S1's start levels
        "const": _run(
            base / "const",
            *["--scenario", "S1", "--duration", "30", "--controller", "fixed"],
            config="[controller.fixed]\nvolts = 0.7\n",
        ),
        # S3 (0.5 mm of noise) starting at the plant's equilibrium of H1 = 0.10, held by its
        # constant input
        "steady": _run(
            base / "steady",
            *["--scenario", "S3", "--duration", "20", "--controller", "fixed"],
            config=f"[controller.fixed]\nvolts = {u_steady!r}\n",
            table="plant",
        ),
        # full pump until the (lowered) high limit stops it, draining, refilling; a dead sensor in
        # between
        "gaps": _run(
            base / "gaps",
            *[
                "--scenario",
                "S1",
                "--duration",
                "90",
                "--controller",
                "fixed",
                "--setpoint",
                "H3=0.06",
            ],
            config="[controller.fixed]\nvolts = 1.0\n[loop]\nhigh_limit = 0.15\nhysteresis = 0.03\n"
            '[[driver.fmu.faults]]\nkind = "dead"\nchannel = 2\nstart_s = 12.0\n'
            "duration_s = 0.5\n",
        ),
        # S1's first 40 s with the pump's gain dropping by 10 % at 20 s
        "change": _run(
            base / "change",
            *["--scenario", "S1", "--duration", "40"],
            config=f"[[driver.fmu.changes]]\nat_s = 20.0\nkq = {TRUE.kq * 0.9!r}\n",
        ),
    }


def write_log(folder: Path, steps: list[dict[str, Any]]) -> Path:
    """A log of hand-made steps written by the real recorder."""
    rec = Recorder(
        RecorderSettings(dir=folder, when_full="wait"),
        {"config": {"plant": {}}, "design_hash": None},
    )
    rec.open()
    for s in steps:
        rec.step(s)
    return rec.close()


def identify(
    capsys: pytest.CaptureFixture[str], *args: str
) -> tuple[int, dict[str, Any] | str, str]:
    code = cli_main(["identify", *args])
    out = capsys.readouterr()
    doc = json.loads(out.out) if "--json" in args and out.out.strip() else out.out
    return code, doc, out.err


def _steps(path: Path) -> list[dict[str, Any]]:
    """The step records read with the mcap library itself."""
    with open(path, "rb") as fh:
        return [
            json.loads(m.data)
            for _, c, m in make_reader(fh).iter_messages()
            if c.topic == "/tank/step"
        ]


def test_recovers_the_fmus_plant_from_the_default_start(
    logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fitted.toml"
    # the start is the controller's [plant] in the log's metadata: the default
    code, doc, err = identify(capsys, str(logs["s1"]), "--json", "--toml", str(out))
    assert code == 0, err
    assert isinstance(doc, dict)
    assert set(doc["params"]) == set(DEFAULT_FIT) and "metadata" in doc["start_source"]
    simulated = PlantParams.from_mapping(doc["logs"][0]["simulated_plant"])  # what the FMU ran
    assert (simulated.C, simulated.kq, simulated.u0) == (TRUE.C, TRUE.kq, TRUE.u0)
    for name, entry in doc["params"].items():
        assert entry["start"] == pytest.approx(_value(NOMINAL, name), rel=1e-12)
        assert entry["value"] == pytest.approx(_value(TRUE, name), rel=1e-3), name
        assert entry["stderr"] >= 0 and np.isfinite(entry["stderr"])
    # the FMU integrates the same equations with the same RK4 steps: the fit is exact
    assert doc["residual_rms_m"] < 1e-6 < doc["residual_rms_start_m"]
    assert doc["n_samples"] == 8000 and doc["n_segments"] == 1 and doc["iterations"] >= 1
    assert doc["time_s"] > 0 and np.isfinite(doc["condition"]) and doc["condition"] >= 1
    corr = np.array([[doc["correlation"][a][b] for b in DEFAULT_FIT] for a in DEFAULT_FIT])
    assert (
        np.allclose(corr, corr.T)
        and np.allclose(np.diag(corr), 1.0)
        and np.all(np.abs(corr) <= 1 + 1e-9)
    )
    # the [plant] table loads back and, as a start, leaves nothing to fit
    with open(out, "rb") as fh:
        fitted = PlantParams.from_mapping(tomllib.load(fh)["plant"])
    for name in DEFAULT_FIT:
        assert _value(fitted, name) == doc["params"][name]["value"]
    assert (fitted.hmax, fitted.a, fitted.b, fitted.R, fitted.alpha) == (
        NOMINAL.hmax,
        NOMINAL.a,
        NOMINAL.b,
        NOMINAL.R,
        NOMINAL.alpha,
    )
    code, again, err = identify(capsys, str(logs["s1"]), "--config", str(out), "--json")
    assert code == 0, err
    assert again["residual_rms_start_m"] < 1e-6


def test_a_config_files_plant_is_the_start_and_the_table_reads_for_people(
    logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "true.toml").write_text(_plant_toml(TRUE))
    code, text, err = identify(
        capsys, str(logs["s1"]), "--fit", "C1,C3", "--config", str(tmp_path / "true.toml")
    )
    assert code == 0, err
    assert isinstance(text, str)
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["parameter", "start", "fitted"]
    assert [line.split()[0] for line in lines[2:4]] == ["C1", "C3"]
    # the file holds the FMU's plant: the start is the answer, no change
    assert all(line.split()[-2] in ("+0.000", "-0.000") for line in lines[2:4])
    assert f"start: [plant] of {tmp_path / 'true.toml'}" in text


def test_pump_stops_and_sensor_gaps_split_the_log_and_the_fit_still_recovers_the_plant(
    logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    steps = _steps(logs["gaps"])
    stopped_valid = [s for s in steps if s["u"] is None and s["interlock"] == "overflow"]
    bad = [s for s in steps if s["interlock"] in ("hold", "fault")]
    assert len(stopped_valid) > 500 and 10 <= len(bad) < 100  # the log has both kinds of gap
    data = log_data(read_log(logs["gaps"]))
    assert len(data.segments) == 2 and data.skipped_invalid == len(bad)
    assert sum(s.n for s in data.segments) + len(bad) == len(steps)
    # the pump's stops stay inside the segments as zero input
    assert sum(int(np.count_nonzero(s.u == 0.0)) for s in data.segments) == len(stopped_valid)
    # one running input value: kq and u0 are not told apart, so u0 is given (the start) and kq
    # fitted
    png = tmp_path / "fit.png"
    code, doc, err = identify(
        capsys,
        str(logs["gaps"]),
        "--config",
        str(logs["start-u0"]),
        "--fit",
        "C1,C2,C3,kq",
        "--json",
        "--plot",
        str(png),
    )
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"wrote the figure {png}" in err
    assert doc["n_segments"] == 2 and doc["logs"][0]["skipped_invalid"] == len(bad)
    for name in ("C1", "C2", "C3", "kq"):
        assert doc["params"][name]["value"] == pytest.approx(_value(TRUE, name), rel=1e-3), name
    assert doc["residual_rms_m"] < 1e-6


def test_several_logs_are_fitted_jointly(
    logs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, doc, err = identify(capsys, str(logs["s1"]), str(logs["gaps"]), "--json")
    assert code == 0, err
    assert doc["n_segments"] == 3 and [d["segments"] for d in doc["logs"]] == [1, 2]
    assert doc["n_samples"] == sum(d["samples"] for d in doc["logs"])
    for name in DEFAULT_FIT:
        assert doc["params"][name]["value"] == pytest.approx(_value(TRUE, name), rel=1e-3), name


def test_a_constant_input_is_refused_naming_kq_and_u0(
    logs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli_main(["identify", str(logs["const"]), "--config", str(logs["default"])])
    err = capsys.readouterr().err
    assert code == 2
    assert "do not excite kq, u0 enough" in err and "u = 0.7000 V" in err
    assert "--fit C1,C2,C3,kq" in err and "Traceback" not in err
    code, doc, _ = identify(capsys, str(logs["const"]), "--json")
    assert (
        code == 2
        and doc["unidentifiable"] == ["kq", "u0"]
        and doc["suggested_fit"] == ["C1", "C2", "C3", "kq"]
    )
    # what the message suggests is what the log determines: C1..C3 and kq with u0 given
    code, doc, err = identify(
        capsys,
        str(logs["const"]),
        "--config",
        str(logs["start-u0"]),
        "--fit",
        "C1,C2,C3,kq",
        "--json",
    )
    assert code == 0, err
    for name in ("C1", "C2", "C3", "kq"):
        assert doc["params"][name]["value"] == pytest.approx(_value(TRUE, name), rel=1e-3), name


def test_a_log_at_one_steady_state_is_refused_naming_every_parameter(
    logs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, doc, _err = identify(capsys, str(logs["steady"]), "--json")
    assert code == 2 and doc["unidentifiable"] == list(DEFAULT_FIT)
    assert (
        "of one steady state: record a transient" in doc["error"]
        and "input takes one value" in doc["error"]
    )
    # at one equilibrium with the pump's gain and dead zone given, the levels fix each C
    assert doc["suggested_fit"] == ["C1", "C2", "C3"]


def test_a_plant_change_during_the_log_is_warned_about(
    logs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, doc, err = identify(capsys, str(logs["change"]), "--fit", "C1,C2,C3,kq", "--json")
    assert code == 0, err
    assert "warning: the simulated plant's parameters change during this log (at t = 20 s)" in err
    assert doc["logs"][0]["plant_changes_t"] == [20.0]


def test_segmentation_rules_on_a_hand_written_log(tmp_path: Path) -> None:
    def rec(
        k: int, u: float | None, interlock: str = "ok", h: list[float | None] | None = None
    ) -> dict[str, Any]:
        return {
            "k": k,
            "t": round(k * 0.01, 9),
            "h": h or [0.1, 0.1, 0.1],
            "h_true": None,
            "h_ref": [0.1] * 3,
            "u": u,
            "u_cmd": u,
            "controller": "fixed",
            "compute_us": 1.0,
            "lateness_us": 0.0,
            "interlock": interlock,
            "status": 0,
            "diag": {},
        }

    n_short = int(MIN_SEGMENT_S / 0.01) - 10
    steps = [rec(k, 0.8) for k in range(300)]  # segment 1
    steps += [
        rec(k, 0.8, "hold", [0.1, None, 0.1]) for k in range(300, 305)
    ]  # a bad reading: a break
    steps += [
        rec(k, None, "overflow") if 400 <= k < 450 else rec(k, 0.9) for k in range(305, 555)
    ]  # segment 2
    steps += [rec(k, 0.9) for k in range(600, 600 + n_short)]  # after a gap in k; too short
    data = log_data(read_log(write_log(tmp_path, steps)))
    assert [(s.t[0], s.n) for s in data.segments] == [(0.0, 300), (3.05, 250)]
    second = data.segments[1].u
    assert np.count_nonzero(second == 0.0) == 50 and np.all(second[(second != 0.0)] == 0.9)
    assert (data.skipped_invalid, data.skipped_short, data.samples) == (5, n_short, 550)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--fit", "C1,bogus"],
            "unknown parameter(s) 'bogus'; choose from C1, C2, C3, kq, u0, alpha1",
        ),
        (["--fit", ","], "names no parameter"),
        (["--fit", "C1,C1"], "names C1 more than once"),
        (["--config", "{missing}"], "does not exist"),
        (["--config", "{badplant}"], "unknown plant parameter(s) ['Cx']"),
    ],
)
def test_bad_options_exit_2_with_a_clear_message(
    logs: dict[str, Path],
    tmp_path: Path,
    args: list[str],
    message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "bad.toml").write_text("[plant]\nCx = 1.0\n")
    args = [a.format(missing=tmp_path / "nope.toml", badplant=tmp_path / "bad.toml") for a in args]
    assert cli_main(["identify", str(logs["const"]), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tankd identify: error: ") and message in err


def test_not_a_log_and_bad_flags_exit_2_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("levels, not a log\n")
    proc = subprocess.run(tankd("identify", str(text)), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"tankd identify: error: {text} is not an MCAP file" in proc.stderr
    assert cli_main(["identify", str(tmp_path / "none.mcap")]) == 2
    assert "cannot read" in capsys.readouterr().err
    for args, message in (
        ([str(text), "--bogus"], "unrecognized arguments: --bogus"),
        ([], "the following arguments are required: LOG.mcap"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli_main(["identify", *args])
        assert exc.value.code == 2 and message in capsys.readouterr().err
