"""``tankd replay``: metrics against hand-computed values, truncated logs, verification, errors.

Over 500 lines as one module: replay's checks share the logs they write.
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from daemon.cli import main as cli_main
from daemon.logs.read import LogError, read_log
from daemon.logs.recorder import Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.logs.replay import format_table, log_metrics, recover_log
from daemon.logs.schema import STEP_TOPIC
from daemon.logs.verify import verify_log

FIXED_CONFIG = {
    "plant": {},
    "loop": {"period": 1.0},
    "controller": {"name": "fixed", "fixed": {"volts": 0.7}},
    "service": {"scenario": "S1", "setpoint": ""},
}


def write_log(
    folder: Path,
    steps: list[dict[str, Any]],
    events: list[tuple[str, str, dict[str, Any]]] = (),
    config: dict[str, Any] | None = None,
    **settings: Any,
) -> Path:
    """A log written by the real recorder."""
    rec = Recorder(
        RecorderSettings(dir=folder, when_full="wait", **settings),
        {"config": FIXED_CONFIG if config is None else config, "design_hash": None},
    )
    rec.open()
    for kind, message, fields in events:
        rec.event(kind, message, **fields)
    for s in steps:
        rec.step(s)
    return rec.close()


def step(
    k: int,
    h_true: list[float] | None,
    h_ref: list[float],
    u: float | None,
    u_cmd: float | None,
    compute: float = 1.0,
    lateness: float = 0.0,
    h: list[float] | None = None,
    read: float | None = None,
    write: float | None = None,
) -> dict[str, Any]:
    """One step record; without ``read`` and ``write`` as the loop wrote it before it timed
    the driver's read and write apart."""
    measured = h if h is not None else [x + 0.1 for x in (h_true or [0.0, 0.0, 0.0])]
    times = {} if read is None else {"read_us": read, "write_us": write}
    return {
        **times,
        "k": k,
        "t": float(k),
        "h": measured,
        "h_true": h_true,
        "h_ref": h_ref,
        "u": u,
        "u_cmd": u_cmd,
        "controller": "fixed",
        "compute_us": compute,
        "lateness_us": lateness,
        "interlock": "ok" if u is not None else "overflow",
        "status": 0,
        "diag": {"cost": float(k)},
    }


def hand_log(folder: Path) -> Path:
    """Six steps with unit period whose metrics are worked out by hand in the test below."""
    one, two = [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]
    steps = [
        step(0, [0.0, 0.0, 0.0], one, 0.6, 0.6, compute=1, lateness=0, read=10, write=1),
        step(1, [0.5, 0.5, 0.5], one, 1.0, 1.2, compute=2, lateness=0, read=20, write=1),
        step(2, [1.0, 1.0, 1.0], one, 1.0, 1.0, compute=3, lateness=0, read=30, write=1),
        step(3, [1.0, 1.0, 1.0], two, None, None, compute=4, lateness=0, read=40, write=1),
        step(4, [2.5, 2.0, 2.0], two, 0.8, 0.8, compute=5, lateness=0, read=50, write=1),
        step(5, [2.0, 2.0, 2.0], two, 0.8, 0.8, compute=6, lateness=100, read=60, write=9),
    ]
    events = [
        ("overrun", "late", {"skipped": 1}),
        ("overrun", "late", {"skipped": 3}),
        ("interlock", "high", {"state": "overflow"}),
        ("interlock", "low again", {"state": "ok"}),
        ("fault", "nan", {"problem": "nan"}),
        ("fault", "nan", {"problem": "nan"}),
        ("fault", "gone", {"problem": "timeout"}),
        ("dropped", "queue full", {"count": 4}),
    ]
    return write_log(folder, steps, events)


def test_metrics_of_a_small_log_match_the_hand_computation(tmp_path: Path) -> None:
    m = log_metrics(read_log(hand_log(tmp_path)))
    # true-level errors: k0 (-1,-1,-1), k1 (-.5,-.5,-.5), k2 0, k3 (-1,-1,-1) after the change,
    # k4 (.5,0,0), k5 0
    assert m["levels"] == "true"
    assert m["steps"] == 6 and m["duration_s"] == pytest.approx(6.0)
    assert m["ise"] == pytest.approx(3 + 0.75 + 3 + 0.25)
    assert m["iae"] == pytest.approx(3 + 1.5 + 3 + 0.5)
    assert m["itae"] == pytest.approx(1 * 1.5 + 1 * 0.5)  # time since the latest set point change
    # over the applied commands only: k3 (pump stopped) applies none
    assert m["tv_u"] == pytest.approx(0.4 + 0 + 0.2 + 0)
    assert m["input_changes"] == 2
    assert m["clamped_steps"] == 1
    assert m["final_offset_m"] == 0.0 and m["max_level_m"] == 2.5
    assert (m["compute_us_p50"], m["compute_us_p99"], m["compute_us_max"]) == pytest.approx(
        (3.5, 5.95, 6)
    )
    assert (m["lateness_us_p50"], m["lateness_us_p99"], m["lateness_us_max"]) == pytest.approx(
        (0, 95, 100)
    )
    # the driver's read and write times: linear interpolation between the order statistics
    assert (m["read_us_p50"], m["read_us_p99"], m["read_us_max"]) == pytest.approx((35, 59.5, 60))
    assert (m["write_us_p50"], m["write_us_p99"], m["write_us_max"]) == pytest.approx((1, 8.6, 9))
    first, second = m["responses"]
    assert first["from"] == [0.0, 0.0, 0.0] and first["to"] == [1.0, 1.0, 1.0]
    assert first["settling_time_s"] == 2.0 and first["overshoot_pct"] == 0.0
    assert second["t"] == 3.0 and second["settling_time_s"] == 2.0
    assert second["overshoot_m"] == pytest.approx(0.5) and second["overshoot_pct"] == pytest.approx(
        50.0
    )
    assert (m["overruns"], m["skipped_ticks"], m["dropped_records"]) == (2, 4, 4)
    assert m["interlocks"] == {"overflow": 1}
    assert m["faults"] == {"nan": 2, "timeout": 1}
    assert m["complete"] is True and m["k_gaps"] == 0


def test_measured_levels_when_the_log_has_no_true_levels(tmp_path: Path) -> None:
    one = [1.0, 1.0, 1.0]
    path = write_log(
        tmp_path,
        [
            step(0, None, one, 0.7, 0.7, h=[0.5, 1.0, 1.0]),
            step(1, None, one, 0.7, 0.7, h=[1.0, 1.0, 1.0]),
        ],
    )
    m = log_metrics(read_log(path))
    assert m["levels"] == "measured"
    assert m["ise"] == pytest.approx(0.25) and m["iae"] == pytest.approx(0.5)


def test_json_and_table_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = hand_log(tmp_path / "a")
    b = hand_log(tmp_path / "b")
    assert cli_main(["replay", str(a), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in (
        "steps",
        "ise",
        "iae",
        "tv_u",
        "final_offset_m",
        "overruns",
        "lateness_us_p99",
        "compute_us_p50",
        "complete",
    ):
        assert key in doc
    assert doc["complete"] is True and doc["steps"] == 6
    assert cli_main(["replay", str(a), str(b), "--json"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert isinstance(both, list) and len(both) == 2 and both[0]["ise"] == both[1]["ise"]
    assert cli_main(["replay", str(a), str(b)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert a.name in table[0] and b.name in table[0]
    ise_row = next(line for line in table if line.startswith("ISE"))
    assert ise_row.split()[-2:] == ["7", "7"]


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level record of an MCAP file."""
    out = []
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
    return out


def _record_ends(data: bytes) -> list[int]:
    return [end for _, _, end in _records(data)]


def _chunks_with_steps(path: Path) -> list[tuple[int, list[int]]]:
    """(end offset, step k's) of every chunk of a finished file, in file order."""
    data = path.read_bytes()
    out = []
    for opcode, pos, end in _records(data):
        if opcode == 0x06:  # chunk
            chunk = next(
                StreamReader(io.BytesIO(data[pos:end]), skip_magic=True, emit_chunks=True).records
            )
            assert isinstance(chunk, Chunk)
            ks = [
                json.loads(r.data)["k"]
                for r in breakup_chunk(chunk)
                if isinstance(r, Message) and r.channel_id == 1
            ]
            out.append((end, ks))
    return out


def test_truncated_log_reads_every_record_before_the_cut_and_none_after(tmp_path: Path) -> None:
    steps = [step(k, [0.1, 0.2, 0.3], [0.1, 0.2, 0.3], 0.7, 0.7) for k in range(240)]
    full = write_log(tmp_path / "full", steps, chunk_size=1024)
    data = full.read_bytes()
    chunks = _chunks_with_steps(full)
    assert len(chunks) > 15
    meta_end = _record_ends(data)[1]  # the header, then the tankd metadata record
    for cut in (0, 5, 20, meta_end - 1):
        cut_file = tmp_path / f"early-{cut}.mcap"
        cut_file.write_bytes(data[:cut])
        with pytest.raises(
            LogError, match="empty|not an MCAP file|cut before its 'tankd' metadata"
        ):
            read_log(cut_file)
    cuts = sorted(
        {
            *range(meta_end, len(data), max(1, len(data) // 41)),
            *(end + d for end, _ in chunks for d in (-1, 0, 1)),
            len(data) - 1,
        }
    )
    cut_file = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        log = read_log(cut_file)
        expected = [k for end, ks in chunks if end <= cut for k in ks]
        assert [s["k"] for s in log.steps] == expected, f"cut at {cut}"
        assert log.complete is False and log.cut_offset is not None and log.cut_offset <= cut
    assert read_log(full).complete is True


def test_unfinished_log_is_reported_and_recovered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    steps = [step(k, [0.1, 0.2, 0.3], [0.1, 0.2, 0.3], 0.7, 0.7) for k in range(300)]
    full = write_log(tmp_path / "full", steps, chunk_size=2048)
    data = full.read_bytes()
    cut_at = len(data) * 2 // 3
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:cut_at])
    out = tmp_path / "recovered.mcap"
    assert cli_main(["replay", str(cut), "--json", "--recover", str(out)]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["complete"] is False and 0 < doc["steps"] < 300
    assert doc["cut_offset"] <= cut_at and doc["recovered_records"] == doc["steps"]
    assert (
        f"recovered {doc['steps']} records" in captured.err
        and f"byte offset {doc['cut_offset']}" in captured.err
    )
    again = read_log(out)
    assert again.complete is True
    assert again.steps == steps[: doc["steps"]]
    assert again.metadata["config"] == FIXED_CONFIG
    with pytest.raises(LogError, match="exists"):
        recover_log(read_log(cut), out)


def test_csv_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = hand_log(tmp_path)
    csv_file, png = tmp_path / "steps.csv", tmp_path / "run.png"
    assert cli_main(["replay", str(path), "--csv", str(csv_file), "--plot", str(png)]) == 0
    lines = csv_file.read_text().splitlines()
    assert lines[0].split(",")[:8] == ["k", "t", "h1", "h2", "h3", "h_true1", "h_true2", "h_true3"]
    assert "diag.cost" in lines[0].split(",")
    assert len(lines) == 7 and lines[2].startswith("1,1.0,0.6,0.6,0.6,0.5,0.5,0.5")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = hand_log(tmp_path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert cli_main(["replay", str(path), "--plot", str(tmp_path / "x.png")]) == 2
    assert "tankd[plot]" in capsys.readouterr().err


def _run_fast(folder: Path, *extra: str) -> Path:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "daemon",
            "run",
            "--fast",
            "--log-dir",
            str(folder),
            "--socket",
            str(folder / "tankd.sock"),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NOTIFY_SOCKET": ""},
    )
    assert proc.returncode == 0, proc.stderr
    (path,) = folder.glob("*.mcap")
    return path


@pytest.fixture(scope="module")
def s1_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real S1 run of the daemon with its default controller, ADP-2 (fast mode, shortened past
    the set point change)."""
    folder = tmp_path_factory.mktemp("s1")
    return _run_fast(folder, "--scenario", "S1", "--duration", "130")


@pytest.mark.slow
@pytest.mark.xdist_group("replay_s1")  # the two tests of s1_log: one run, not one per worker
def test_verify_passes_on_a_real_run(s1_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["replay", str(s1_log), "--verify", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["steps"] == 13000 and doc["complete"] is True
    v = doc["verify"]
    assert v["ok"] is True and v["max_abs_diff_v"] == 0.0 and v["steps_compared"] == 13000
    assert (
        doc["controllers"] == ["ADP-2"] and doc["input_changes"] > 1
    )  # a feedback law whose commands vary
    assert v["setpoints_exact"] is True
    assert len(doc["responses"]) == 2 and doc["responses"][1]["t"] == pytest.approx(125.0)


@pytest.mark.slow
@pytest.mark.xdist_group("replay_s1")  # the two tests of s1_log: one run, not one per worker
def test_verify_fails_on_altered_commands(
    s1_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = read_log(s1_log)
    step_channel = next(c.id for c in log.channels if c.topic == STEP_TOPIC)
    altered_k = 5000
    for i, m in enumerate(log.messages):
        if m.channel_id == step_channel:
            rec = json.loads(m.data)
            if rec["k"] == altered_k:
                rec["u_cmd"] += 0.01
                log.messages[i] = Message(
                    channel_id=m.channel_id,
                    sequence=m.sequence,
                    log_time=m.log_time,
                    publish_time=m.publish_time,
                    data=json.dumps(rec).encode(),
                )
    out = recover_log(log, tmp_path / "altered.mcap")
    assert cli_main(["replay", str(out), "--verify", "--json"]) == 1
    captured = capsys.readouterr()
    v = json.loads(captured.out)["verify"]
    assert v["ok"] is False and v["first_mismatch_k"] == altered_k
    assert v["max_abs_diff_v"] == pytest.approx(0.01)
    assert "commands differ" in captured.err


def test_verify_says_why_a_design_cannot_be_rebuilt(tmp_path: Path) -> None:
    bad = {**FIXED_CONFIG, "controller": {"name": "fixed", "fixed": {"volts": "high"}}}
    path = write_log(
        tmp_path, [step(0, [0.1] * 3, [0.1] * 3, 0.7, 0.7)], config=bad
    )  # not even an equilibrium
    v = verify_log(read_log(path))
    assert (
        v["ok"] is False
        and "cannot be rebuilt" in v["reason"]
        and "controller.fixed.volts" in v["reason"]
    )
    path2 = write_log(tmp_path / "no-config", [step(0, [0.1] * 3, [0.1] * 3, 0.7, 0.7)], config={})
    assert "no [controller] or [plant]" in verify_log(read_log(path2))["reason"]


def _other_version_log(path: Path) -> Path:
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata(
            "tankd", {"config": "{}", "design_hash": "", "versions": "{}", "schema_version": "99"}
        )
        w.finish()
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.write_bytes(b""), "is empty"),
        (lambda p: p.write_text("k,t,h1\n0,0.0,0.1\n"), "is not an MCAP file"),
        (lambda p: _other_version_log(p), "format version 99"),
        (lambda p: None, "cannot read"),
    ],
    ids=["empty", "not-mcap", "other-version", "missing"],
)
def test_unreadable_inputs_exit_with_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, message: str
) -> None:
    path = tmp_path / "log.mcap"
    make(path)
    assert cli_main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err


def test_mcap_without_tankd_metadata_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(LogError, match="not a tankd log"):
        read_log(path)


@pytest.mark.slow
def test_verify_reproduces_adp_exactly(tmp_path: Path) -> None:
    """ADP-2 on the plant model, logged by the real recorder: replay reproduces every command bit
    for bit."""
    from daemon.control.registry import make_controller
    from daemon.model import PlantParams, clamp_command, setpoint_from_spec
    from daemon.model import step as model_step

    p = PlantParams()
    config = {
        "plant": p.to_dict(),
        "loop": {"period": 0.01},
        "controller": {"name": "ADP-2", "adp": {"cache_dir": str(tmp_path / "designs")}},
        "service": {"scenario": "S1", "setpoint": ""},
    }
    ctrl = make_controller("ADP-2", config["controller"], p)
    refs = [setpoint_from_spec("H1=0.10", p), setpoint_from_spec("H1=0.15", p)]
    for ref in refs:
        ctrl.prepare(ref)
    ctrl.reset()
    rec = Recorder(
        RecorderSettings(dir=tmp_path / "logs", when_full="wait"),
        {"config": config, "design_hash": None},
    )
    rec.open()
    x = [0.03, 0.05, 0.05]
    for k in range(400):
        ref = refs[k >= 200]
        if k in (0, 200):
            rec.event(
                "setpoint",
                "scheduled",
                t=k * 0.01,
                spec="schedule",
                h_ref=list(ref.h),
                u_ref=ref.u,
                design_key=ctrl.design_key(ref),
            )
        cmd = ctrl.update(np.asarray(x), ref)
        u = clamp_command(cmd.u, p)
        rec.step(
            {
                "k": k,
                "t": k * 0.01,
                "h": list(x),
                "h_true": list(x),
                "h_ref": list(ref.h),
                "u": u,
                "u_cmd": cmd.u,
                "controller": "ADP-2",
                "compute_us": 1.0,
                "lateness_us": 0.0,
                "interlock": "ok",
                "status": 0,
                "diag": dict(cmd.diagnostics),
            }
        )
        x = model_step(
            x, u, 0.5, p
        ).tolist()  # half-second steps: the levels move enough to change u
    path = rec.close()
    log = read_log(path)
    assert len({s["u_cmd"] for s in log.steps}) > 5  # the commands do vary
    v = verify_log(log)
    assert v["ok"] is True and v["max_abs_diff_v"] == 0.0 and v["steps_compared"] == 400
    assert v["setpoints_exact"] is True
    log.steps[300]["u_cmd"] += 1e-6
    v = verify_log(log)
    assert (
        v["ok"] is False
        and v["first_mismatch_k"] == 300
        and v["max_abs_diff_v"] == pytest.approx(1e-6)
    )
    log.steps[300]["u_cmd"] -= 1e-6
    # a run made by another design (other code or settings) is refused with the reason, not compared
    ev = next(e for e in log.events if e.get("kind") == "setpoint")
    assert ev["design_key"] == ctrl.design_key(refs[0]) and len(ev["design_key"]) == 64
    ev["design_key"] = "0" * 64
    v = verify_log(log)
    assert v["ok"] is False and v["steps_compared"] == 0 and "design of ADP-2" in v["reason"]
    assert "differs from the logged run" in v["reason"]


def test_a_log_without_read_and_write_times_reports_them_as_missing(tmp_path: Path) -> None:
    # the loop wrote no read_us/write_us before it timed the driver's read and write apart
    one = [1.0, 1.0, 1.0]
    old = write_log(tmp_path / "old", [step(k, one, one, 0.7, 0.7) for k in range(4)])
    new = write_log(
        tmp_path / "new", [step(k, one, one, 0.7, 0.7, read=5.0, write=7.0) for k in range(4)]
    )
    m_old, m_new = log_metrics(read_log(old)), log_metrics(read_log(new))
    assert np.isnan(m_old["read_us_p50"]) and np.isnan(m_old["write_us_max"])
    assert (m_new["read_us_p50"], m_new["write_us_max"]) == (5.0, 7.0)
    table = format_table([m_old, m_new]).splitlines()
    row = next(line for line in table if line.startswith("driver read p50 (us)"))
    assert row.split()[-2:] == ["-", "5"]
    assert cli_main(["replay", str(old), "--csv", str(tmp_path / "old.csv")]) == 0
    header = (tmp_path / "old.csv").read_text().splitlines()[0].split(",")
    assert header.index("compute_us") + 1 == header.index("read_us")
