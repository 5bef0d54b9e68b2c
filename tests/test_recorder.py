"""The MCAP recorder: real files written on the writer thread and read back with the mcap reader."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from daemon.config import ConfigError, load_section
from daemon.logs.read import read_log
from daemon.logs.recorder import BATCH, Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.logs.schema import (
    EVENT_SCHEMA,
    EVENT_TOPIC,
    METADATA_NAME,
    SCHEMA_VERSION,
    STEP_SCHEMA,
    STEP_TOPIC,
    decode_metadata,
)

CONFIG = {
    "plant": {},
    "controller": {"name": "fixed", "fixed": {"volts": 0.7}},
    "loop": {"ts": 0.01},
}


def make_step(k: int, **over: Any) -> dict[str, Any]:
    """A step record as the loop writes it."""
    rec = {
        "k": k,
        "t": k * 0.01,
        "h": [0.1 + 1e-6 * k, 0.173, 0.182],
        "h_true": [0.1, 0.173, 0.182],
        "h_ref": [0.1, 0.173, 0.182],
        "u": 0.745,
        "u_cmd": 0.7451234567890123,
        "controller": "fixed",
        "compute_us": 12.5,
        "lateness_us": 40.0 + k % 7,
        "interlock": "none",
        "status": 0,
        "diag": {"candidate": k % 3, "cost": 1e-3 / (k + 1)},
    }
    rec.update(over)
    return rec


def read_finished(path: Path) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]], Any]:
    """Metadata, (topic, message) pairs in file order and the summary, via the seeking reader."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None, f"{path} has no summary: not finished"
        md = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
        msgs = [
            (ch.topic, json.loads(m.data))
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
    assert len(md) == 1
    return decode_metadata(md[0].metadata), msgs, summary


def read_streaming(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """Messages of an unfinished file: stream its records up to the cut (the last complete one)."""
    channels: dict[int, Channel] = {}
    out = []
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    out.append((channels[rec.channel_id].topic, json.loads(rec.data)))
        except (McapError, struct.error):
            pass  # the cut: a record that was only partly written
    return out


def open_recorder(tmp_path: Path, inline: bool = False, **settings: Any) -> Recorder:
    rec = Recorder(
        RecorderSettings(dir=tmp_path, **settings), {"config": CONFIG, "design_hash": "abc123"}
    )
    rec.open(inline=inline)
    return rec


#: the recorder's two writers: its thread (real time) and inline (virtual time)
WRITERS = pytest.mark.parametrize("inline", [False, True], ids=["thread", "inline"])


@WRITERS
def test_records_round_trip(tmp_path: Path, inline: bool) -> None:
    rec = open_recorder(tmp_path, inline)
    assert rec.event("start", "run started", t=0.0, scenario="S1")
    sent = [make_step(k) for k in range(1000)]
    for r in sent:
        assert rec.step(r)
    assert rec.event("setpoint", "H1=0.15", h_ref=[0.15, 0.259, 0.273])
    path = rec.close()
    assert path.name.startswith("tankd-") and path.name.endswith(f"-{os.getpid()}.mcap")
    md, msgs, summary = read_finished(path)
    steps = [m for topic, m in msgs if topic == STEP_TOPIC]
    events = [m for topic, m in msgs if topic == EVENT_TOPIC]
    assert steps == sent  # floats survive exactly
    assert [e["kind"] for e in events] == ["start", "setpoint"]
    assert events[0]["scenario"] == "S1"
    assert events[1]["t"] == sent[-1]["t"]  # an event without t takes the last step's
    assert md["config"] == CONFIG and md["design_hash"] == "abc123"
    assert md["schema_version"] == SCHEMA_VERSION
    assert {"tankd", "python", "numpy", "fmpy", "casadi"} <= set(md["versions"])
    assert summary.statistics.message_count == 1002
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert rec.dropped == 0 and rec.steps_written == 1000 and rec.events_written == 2


def test_records_validate_against_the_schemas(tmp_path: Path) -> None:
    rec = open_recorder(tmp_path)
    rec.event("start", "go", t=0.0)
    rec.step(make_step(0))
    rec.step(
        make_step(1, h=[float("nan"), 0.17, math.inf], u=None, interlock="overflow")
    )  # stopped, bad sensor
    rec.step(make_step(2, h_true=None))
    rec.event("fault", "sensor 1 NaN", sensor=1)
    _, msgs, summary = read_finished(rec.close())
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert list(schemas.values()) == [STEP_SCHEMA, EVENT_SCHEMA]
    step_v = jsonschema.Draft7Validator(STEP_SCHEMA)
    event_v = jsonschema.Draft7Validator(EVENT_SCHEMA)
    for topic, m in msgs:
        (step_v if topic == STEP_TOPIC else event_v).validate(m)
    assert msgs[2][1]["h"] == [None, 0.17, None]  # NaN is not JSON: logged as null
    # the schema does reject what the replay could not use
    for bad in (
        make_step(3, h=[0.1, 0.2]),
        {**make_step(3), "k": -1},
        {k: v for k, v in make_step(3).items() if k != "u"},
    ):
        assert not step_v.is_valid(bad)
    assert not event_v.is_valid({"kind": "explosion", "message": "", "t": 0})


def test_full_queue_drops_counts_and_logs_an_event(tmp_path: Path) -> None:
    rec = open_recorder(tmp_path, queue_size=10)
    # hold the interpreter lock for the burst so that the writer cannot drain in between
    old = sys.getswitchinterval()
    sys.setswitchinterval(5.0)
    try:
        accepted = [rec.step(make_step(k)) for k in range(100)]
        accepted.append(rec.event("overrun", "late"))
    finally:
        sys.setswitchinterval(old)
    assert accepted == [True] * 10 + [False] * 91
    assert rec.dropped == 91 and rec.dropped_steps == 90 and rec.dropped_events == 1
    deadline = time.monotonic() + 30
    while rec.steps_written < 10 and time.monotonic() < deadline:  # the writer drains: room again
        time.sleep(0.01)
    for k in range(100, 110):
        assert rec.step(make_step(k))
    _, msgs, _ = read_finished(rec.close())
    steps = [m["k"] for topic, m in msgs if topic == STEP_TOPIC]
    assert steps == list(range(10)) + list(range(100, 110))
    dropped = [m for topic, m in msgs if topic == EVENT_TOPIC and m["kind"] == "dropped"]
    assert len(dropped) == 1
    assert (dropped[0]["count"], dropped[0]["steps"], dropped[0]["events"]) == (91, 90, 1)


@WRITERS
def test_wait_mode_loses_nothing(tmp_path: Path, inline: bool) -> None:
    rec = open_recorder(tmp_path, inline, queue_size=10, when_full="wait")
    for k in range(1000):
        assert rec.step(make_step(k))
    _, msgs, _ = read_finished(rec.close())
    assert [m["k"] for _, m in msgs] == list(range(1000))
    assert rec.dropped == 0


def _steps_of(paths: list[Path]) -> list[int]:
    ks = []
    for p in paths:
        _, msgs, _ = read_finished(p)
        ks += [m["k"] for topic, m in msgs if topic == STEP_TOPIC]
    return ks


@WRITERS
def test_rotate_on_request(tmp_path: Path, inline: bool) -> None:
    rec = open_recorder(tmp_path, inline)
    first = rec.path
    for k in range(50):
        rec.step(make_step(k))
    second = rec.rotate()
    assert second != first and second.parent == tmp_path
    for k in range(50, 80):
        rec.step(make_step(k))
    assert rec.close() == second
    assert rec.files == [first, second]
    md1, msgs1, _ = read_finished(first)
    md2, msgs2, _ = read_finished(second)
    assert [m["k"] for t, m in msgs1 if t == STEP_TOPIC] == list(range(50))
    assert [m["k"] for t, m in msgs2 if t == STEP_TOPIC] == list(range(50, 80))
    assert msgs1[-1][1]["kind"] == "rotate" and msgs1[-1][1]["next"] == second.name
    assert msgs2[0][1]["kind"] == "rotate" and msgs2[0][1]["previous"] == first.name
    assert (md1["file_index"], md2["file_index"]) == ("0", "1")
    assert md1["config"] == md2["config"] == CONFIG


@WRITERS
def test_rotations_keep_no_reserved_names(tmp_path: Path, inline: bool) -> None:
    # a name is reserved from rotate() until its file exists; a service that rotates every
    # minute for months must not keep one per file
    rec = open_recorder(tmp_path, inline)
    for k in range(40):
        rec.step(make_step(k))
        rec.rotate()
    rec.step(make_step(40))
    rec.close()
    assert len(rec.files) == 41 == len(set(rec.files)) == len(list(tmp_path.iterdir()))
    assert len(rec._writer._reserved) == 0
    assert _steps_of(rec.files) == list(range(41))


@WRITERS
def test_a_service_that_rotates_for_months_keeps_no_list_of_every_file(
    tmp_path: Path, inline: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # half a million files a year at one a minute: the recorder names the first and the
    # newest, counts them all, and the folder (the reference) holds every one
    import daemon.logs.recorder_writer as recorder_writer

    monkeypatch.setattr(recorder_writer, "KEPT_FILES", 3)
    rec = open_recorder(tmp_path, inline)
    for k in range(6):
        rec.step(make_step(k))
        rec.rotate()
    rec.close()
    on_disk = sorted(tmp_path.iterdir(), key=lambda p: int(read_finished(p)[0]["file_index"]))
    assert len(on_disk) == 7 == rec.files_opened
    assert rec.files == [on_disk[0], on_disk[-2], on_disk[-1]]
    assert _steps_of(on_disk) == list(range(6))


@WRITERS
def test_a_rotation_allocates_no_chunk_block(tmp_path: Path, inline: bool) -> None:
    # the chunk's block is the recorder's, as its compressor is: a block made per file would
    # be a chunk's size of fresh memory at every rotation, and a hole of that size left in
    # the writer thread's heap (tracemalloc's peak sees it, whichever thread allocates)
    chunk = 8 << 20
    # a first rotation's one-off allocations (the file machinery's code paths), in another
    # recorder, closed (its thread joined) before the count starts
    warm = open_recorder(tmp_path / "warm", inline, chunk_size=1024, when_full="wait")
    warm.step(make_step(0))
    warm.rotate()
    warm.close()
    rec = open_recorder(tmp_path / "run", inline, chunk_size=chunk, when_full="wait")
    tracemalloc.start()  # counts from here: what the rotations below allocate
    try:
        for k in range(4):
            rec.step(make_step(k))
            rec.rotate()
        rec.step(make_step(4))
        rec.close()  # every rotation done (the thread joined) and the last file finished
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(rec.files) == 5 and _steps_of(rec.files) == list(range(5))
    assert peak < chunk // 4, (peak, chunk)


def test_the_versions_are_looked_up_once_not_at_every_rotation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a lookup walks every folder of sys.path (about a millisecond) and grows importlib's
    # caches: a service that rotates every minute for months does it once
    import daemon.logs.schema as schema

    real, looked_up = schema.importlib_metadata.version, []

    def counted(dist: str) -> str:
        looked_up.append(dist)
        return real(dist)

    monkeypatch.setattr(schema.importlib_metadata, "version", counted)
    schema.software_versions.cache_clear()  # from here: as a fresh process
    rec = Recorder(RecorderSettings(dir=tmp_path), {"config": CONFIG, "design_hash": None})
    rec.open(inline=True)
    for k in range(5):
        rec.step(make_step(k))
        rec.rotate()
    rec.close()
    versions = [read_finished(p)[0]["versions"] for p in rec.files]
    assert looked_up and len(looked_up) == len(set(looked_up)) and len(versions) == 6
    assert all(v["numpy"] == real("numpy") and v == versions[0] for v in versions)


def test_a_rotation_frees_the_old_file_before_it_makes_the_new_one(tmp_path: Path) -> None:
    """The new file's index and records take the old file's memory again, not more of the
    writer's heap: when the new file is made (a rotation by size, through the writer's own
    housekeeping), nothing holds the old one any more."""
    import weakref

    from daemon.logs.recorder_writer import STEP, Writer

    w = Writer(
        RecorderSettings(dir=tmp_path, rotate_bytes=4000, chunk_size=1024),
        {"config": CONFIG, "design_hash": "abc123"},
    )
    w.open_first()
    made, old_alive = w._open_raw, []

    def open_raw(path: Path) -> Any:
        old_alive.append(old() is not None)
        return made(path)

    w._open_raw = open_raw  # type: ignore[method-assign]  # watching the real method
    for k in range(200):
        old = weakref.ref(w._file)
        w.take(STEP, make_step(k), time.time_ns())
        w.tend(time.monotonic(), True)
    w.finish()
    assert len(old_alive) >= 3 and not any(old_alive)
    assert _steps_of(w.files) == list(range(200))


@WRITERS
def test_rotate_by_size(tmp_path: Path, inline: bool) -> None:
    rec = open_recorder(tmp_path, inline, rotate_bytes=8000, chunk_size=2048, when_full="wait")
    for k in range(3000):
        rec.step(make_step(k))
    rec.close()
    assert len(rec.files) >= 3
    assert sorted(tmp_path.iterdir()) == sorted(rec.files)
    assert _steps_of(rec.files) == list(range(3000))


@WRITERS
def test_rotate_by_age(tmp_path: Path, inline: bool) -> None:
    rec = open_recorder(tmp_path, inline, rotate_s=0.05)
    rec.step(make_step(0))
    time.sleep(0.3)
    rec.step(make_step(1))
    rec.close()
    assert len(rec.files) >= 2
    assert _steps_of(rec.files) == [0, 1]


def test_inline_writes_each_batch_in_the_handing_call_and_threads_do_not_interleave(
    tmp_path: Path,
) -> None:
    # inline, no writer thread exists: the BATCH-th step handed over writes the batch in the
    # handing call, and the next write closes its chunk (the flush is due); events handed over
    # by another thread meanwhile land whole, in order
    rec = open_recorder(tmp_path, True, flush_interval_s=1e-6, chunk_size=1 << 20)
    assert not any(t.name == "tankd-recorder" for t in threading.enumerate())
    for k in range(BATCH - 1):
        rec.step(make_step(k))
    assert rec.steps_written == 0  # queued in the caller's batch
    rec.step(make_step(BATCH - 1))
    assert rec.steps_written == BATCH  # written, into the chunk in progress
    rec.event("overrun", "late", n=-1)
    assert [m["k"] for topic, m in read_streaming(rec.path) if topic == STEP_TOPIC] == list(
        range(BATCH)
    )

    def events() -> None:
        for i in range(500):
            rec.event("overrun", f"late {i}", n=i)

    other = threading.Thread(target=events)
    other.start()
    for k in range(BATCH, 3000):
        rec.step(make_step(k))
    other.join()
    _, msgs, _ = read_finished(rec.close())
    assert [m["k"] for topic, m in msgs if topic == STEP_TOPIC] == list(range(3000))
    assert [m["n"] for topic, m in msgs if topic == EVENT_TOPIC] == [-1, *range(500)]
    assert rec.dropped == 0 and rec.error is None


def test_settings_reject_bad_values() -> None:
    with pytest.raises(ConfigError, match="recorder.flush_interval_s"):
        load_section(RecorderSettings, {"flush_interval_s": 2.0}, "recorder")
    with pytest.raises(ConfigError, match="recorder.compression"):
        load_section(RecorderSettings, {"compression": "gzip"}, "recorder")
    with pytest.raises(ConfigError, match="recorder.queue_size"):
        load_section(RecorderSettings, {"queue_size": 0}, "recorder")
    with pytest.raises(ConfigError, match="recorder.colour"):
        load_section(RecorderSettings, {"colour": "red"}, "recorder")
    s = load_section(
        RecorderSettings, {"dir": "/var/log/tankd", "rotate_bytes": 1 << 26}, "recorder"
    )
    assert s.dir == Path("/var/log/tankd") and s.rotate_bytes == 1 << 26


def test_unwritable_dir_is_a_config_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ConfigError, match="recorder.dir"):
        Recorder(RecorderSettings(dir=blocker / "logs"), {"config": {}}).open()


CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from daemon.logs.recorder import Recorder
    from daemon.logs.recorder_settings import RecorderSettings
    rec = Recorder(RecorderSettings(dir=Path(sys.argv[1])), {"config": {}, "design_hash": None})
    print(rec.open(), flush=True)
    k = 0
    while True:
        rec.step({"k": k, "t": time.time(), "h": [0.1, 0.2, 0.3], "h_true": None,
                  "h_ref": [0.1, 0.2, 0.3], "u": 0.7, "u_cmd": 0.7, "controller": "fixed",
                  "compute_us": 1.0, "lateness_us": 1.0, "interlock": "none", "status": 0,
                  "diag": {}})
        k += 1
        if k % 10 == 0:
            print(k, flush=True)  # the parent looks at the file after each such line
        time.sleep(0.01)
    """
)


def test_sigkill_loses_nothing_that_was_flushed(tmp_path: Path) -> None:
    # what a kill can lose is what the writer had not flushed yet; how much time that is
    # (flush_interval_s) is the writer's timing, not asserted here
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        path = Path(child.stdout.readline().strip())
        flushed: list[dict[str, Any]] = []
        while len(flushed) < 100:
            assert child.stdout.readline(), "the child ended"  # 10 more steps handed over
            # the file is read while the child is stopped, never while its writer writes it
            os.kill(child.pid, signal.SIGSTOP)
            os.waitpid(child.pid, os.WUNTRACED)
            flushed = [m for topic, m in read_streaming(path) if topic == STEP_TOPIC]
            if len(flushed) < 100:
                os.kill(child.pid, signal.SIGCONT)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    # unfinished: the seeking reader finds no footer
    with open(path, "rb") as fh, pytest.raises((McapError, struct.error)):
        make_reader(fh).get_summary()
    steps = [m for topic, m in read_streaming(path) if topic == STEP_TOPIC]
    assert [m["k"] for m in steps] == list(range(len(steps)))
    assert steps[: len(flushed)] == flushed  # every record on disk before the kill is still there
    log = read_log(path)  # replay's reader finds the same records and says where the cut is
    assert not log.complete and log.steps == steps and log.cut_offset is not None
    assert log.size - log.cut_offset < 64 * 1024  # at most the chunk in flight is lost
    with open(path, "rb") as fh:
        first = next(r for r in StreamReader(fh).records if isinstance(r, Metadata))
    assert (
        first.name == METADATA_NAME
        and decode_metadata(first.metadata)["schema_version"] == SCHEMA_VERSION
    )
