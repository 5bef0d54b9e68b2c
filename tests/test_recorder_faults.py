"""The recorder under write errors: a full disk (a small tmpfs when one can be mounted, else a
fault-injected file) and a failing one (EIO, injected), read back with the replay's reader."""

from __future__ import annotations

import errno
import os
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_recorder import CONFIG, make_step

import daemon.recorder as recorder_mod
from daemon.metrics import event_metrics
from daemon.recorder import Recorder, RecorderSettings, RecorderState
from daemon.replay import read_log, recover_log


class _Budget:
    """Bytes the injected disk still takes (None: unlimited) and the error it raises then."""

    def __init__(self) -> None:
        self.left: int | None = None
        self.code = errno.ENOSPC


class Disk:
    """A small disk that can be made full and given space back.

    A tmpfs of ``size`` mounted at ``root`` (filled with a filler file) when mounting works
    here, else the recorder's file layer with a byte budget injected (``kind`` says which).
    """

    def __init__(self, root: Path, monkeypatch: pytest.MonkeyPatch, size: str = "2m") -> None:
        self.root = root
        root.mkdir()
        self.budget = _Budget()
        try:
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(root)],
                check=True,
                capture_output=True,
                timeout=20,
            )
            self.kind = "tmpfs"
        except (OSError, subprocess.SubprocessError):
            self.kind = "injected"
            self._inject(monkeypatch)
        print(f"disk: {self.kind}")  # visible with -s / in the report of a failure

    def _inject(self, monkeypatch: pytest.MonkeyPatch) -> None:
        budget = self.budget

        class BudgetStream(recorder_mod._DiskStream):
            def write(self, data: bytes) -> int:
                if budget.left is not None and len(data) > budget.left:
                    if budget.left:  # a partial write, as a disk that fills mid-record does
                        os.write(self.fd, bytes(data[: budget.left]))
                        budget.left = 0
                    raise OSError(budget.code, os.strerror(budget.code))
                if budget.left is not None:
                    budget.left -= len(data)
                return super().write(data)

        monkeypatch.setattr(recorder_mod, "_DiskStream", BudgetStream)

    def fill(self, code: int = errno.ENOSPC) -> None:
        """No space left from now on (``code``: the error an injected disk raises)."""
        if self.kind == "injected":
            self.budget.left, self.budget.code = 0, code
            return
        fd = os.open(self.root / "filler", os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        try:
            block = b"\0" * 4096
            while True:  # unbuffered: nothing is left to flush (and fail) at close
                os.write(fd, block)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        finally:
            os.close(fd)

    def free(self) -> None:
        if self.kind == "injected":
            self.budget.left = None
        else:
            (self.root / "filler").unlink()

    def logs(self) -> Path:
        return self.root / "logs"

    def close(self) -> None:
        if self.kind == "tmpfs":
            subprocess.run(
                ["umount", "-l", str(self.root)], check=False, capture_output=True, timeout=20
            )


@pytest.fixture
def disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Disk]:
    d = Disk(tmp_path / f"disk-{uuid.uuid4().hex[:6]}", monkeypatch)
    try:
        yield d
    finally:
        d.close()


@pytest.fixture
def injected(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Disk:
    """Always the fault-injected file layer (for errors a tmpfs cannot produce, such as EIO)."""
    d = Disk.__new__(Disk)
    d.root, d.budget, d.kind = tmp_path / "eio", _Budget(), "injected"
    d.root.mkdir()
    d._inject(monkeypatch)
    return d


def wait_for(cond: Any, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def run_outage(
    disk: Disk, code: int = errno.ENOSPC, inline: bool = False
) -> tuple[Recorder, list[int]]:
    """Steps 0..2999: the disk fills after 1000 and gets space back after 2000 (the recorder has
    failed by then). ``inline``: the writer runs in ``step()`` (virtual time) every
    ``BATCH`` steps, so a flush or a retry that is due happens at the next batch."""
    settings = RecorderSettings(
        dir=disk.logs(),
        chunk_size=2048,
        flush_interval_s=0.05,
        retry_interval_s=0.1,
        compression="none",
        queue_size=100_000,
    )
    rec = Recorder(settings, {"config": CONFIG, "design_hash": None})
    rec.open(inline=inline)
    sent = []
    for k in range(3000):
        if k == 1000:
            wait_for(lambda: inline or not rec._queue, "the queue to drain")
            time.sleep(0.1)  # a flush: steps 0..999 are on disk
            disk.fill(code)
        if k == 2000:
            wait_for(lambda: rec.state is RecorderState.FAILED, "the write error")
            health = rec.health()
            assert health["state"] == "failed" and health["last_error"].startswith(
                errno.errorcode[code]
            )
            disk.free()
            if inline:  # the retry that is due by now resumes before the next batch is written
                time.sleep(2 * settings.retry_interval_s)
            else:
                wait_for(lambda: rec.state is RecorderState.OK, "the recorder to resume")
        assert rec.step(make_step(k))
        if k >= 2000 and not rec._queue:  # written: after the resume (inline: by this batch)
            assert rec.state is RecorderState.OK
        sent.append(k)
        if k % 50 == 0:
            time.sleep(0.002)
    rec.close()
    return rec, sent


def check_outage(rec: Recorder, sent: list[int], tmp: Path) -> None:
    """The logs and the counts against the steps sent: what is missing is exactly what was
    counted lost."""
    logs = [read_log(p) for p in rec.files]
    assert len(logs) == 2, rec.files
    broken, resumed = logs
    assert not broken.complete and resumed.complete
    read = [s["k"] for log in logs for s in log.steps]
    assert read == sorted(set(read))  # in order, nothing twice
    missing = sorted(set(sent) - set(read))
    assert missing == list(range(missing[0], missing[-1] + 1))  # one interval
    assert [s["k"] for s in broken.steps] == list(
        range(missing[0])
    )  # the cut file: a readable prefix
    assert 1000 <= missing[-1] + 1 <= 2000 + 1 and missing[0] <= 1000 + 64
    assert rec.lost_steps == len(missing) and rec.lost_events == 0 and rec.dropped == len(missing)
    assert rec.steps_written == len(read)
    first = resumed.events[0]
    assert (
        first["kind"] == "dropped"
        and first["count"] == len(missing)
        and first["steps"] == len(missing)
    )
    assert (
        first["t_first"] == make_step(missing[0])["t"]
        and first["t_last"] == make_step(missing[-1])["t"]
    )
    assert event_metrics([e for log in logs for e in log.events])["dropped_records"] == len(missing)
    fixed = read_log(recover_log(broken, tmp / "recovered.mcap"))  # tankd replay --recover
    assert fixed.complete and fixed.steps == broken.steps


@pytest.mark.parametrize("inline", [False, True], ids=["thread", "inline"])
def test_a_full_disk_loses_one_counted_interval_and_resumes_in_a_new_file(
    disk: Disk, tmp_path: Path, inline: bool
) -> None:
    rec, sent = run_outage(disk, inline=inline)
    check_outage(rec, sent, tmp_path)
    assert "ENOSPC" in (rec.last_error or "")


def test_an_io_error_is_survived_the_same_way(injected: Disk, tmp_path: Path) -> None:
    rec, sent = run_outage(injected, errno.EIO)
    check_outage(rec, sent, tmp_path)
    assert rec.last_error is not None and rec.last_error.startswith("EIO")


def test_a_disk_full_to_the_end_counts_every_record_in_the_summary(disk: Disk) -> None:
    settings = RecorderSettings(
        dir=disk.logs(),
        chunk_size=2048,
        flush_interval_s=0.05,
        retry_interval_s=0.1,
        compression="none",
    )
    rec = Recorder(settings, {"config": CONFIG, "design_hash": None})
    rec.open()
    for k in range(500):
        rec.step(make_step(k))
    wait_for(lambda: not rec._queue, "the queue to drain")
    time.sleep(0.1)
    disk.fill()
    for k in range(500, 1500):
        rec.step(make_step(k))
        if k % 50 == 0:
            time.sleep(0.002)
    rec.close()
    assert rec.error is None and rec.state is RecorderState.FAILED
    read = [s["k"] for s in read_log(rec.files[0]).steps]
    assert read == list(range(len(read))) and rec.dropped == 1500 - len(read) > 1000 - 64
    assert len(rec.files) == 1 and not list(
        disk.logs().glob("*-1.mcap")
    )  # failed retries leave no files


def test_the_daemon_runs_through_a_full_disk_and_its_summary_counts_exactly(
    disk: Disk, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The real service in real time on the FMU: the disk fills mid-run and gets space back."""
    import argparse
    import asyncio
    import threading

    from daemon.client import request
    from daemon.service import Service, build, summary
    from daemon.settings import load_settings

    cfg = tmp_path / "full.toml"
    sock = tmp_path / "full.sock"
    cfg.write_text(
        "[recorder]\nchunk_size = 2048\nflush_interval_s = 0.05\nretry_interval_s = 0.2\n"
        f'compression = "none"\n[service]\nsocket = "{sock}"\nstatus_line = "off"\nnotify = false\n'
    )
    args = argparse.Namespace(
        config=cfg,
        plant="fmu",
        port=None,
        controller="fixed",
        scenario="S1",
        setpoint=None,
        duration=5.0,
        fast=False,
        log_dir=disk.logs(),
        socket=None,
    )
    settings = load_settings(args)
    controller, driver, recorder = build(settings)
    service = Service(settings, controller, driver, recorder)
    seen: dict[str, Any] = {}

    def outside() -> None:
        try:
            time.sleep(1.5)
            disk.fill()
            wait_for(
                lambda: request(sock, {"cmd": "status"})["recorder"]["state"] == "failed",
                "status: failed",
            )
            seen["failed"] = request(sock, {"cmd": "status"})
            time.sleep(0.5)
            disk.free()
            wait_for(
                lambda: request(sock, {"cmd": "status"})["recorder"]["state"] == "ok",
                "status: ok again",
            )
            seen["resumed"] = request(sock, {"cmd": "status"})
        except BaseException as exc:
            seen["error"] = exc

    helper = threading.Thread(target=outside)
    helper.start()
    code, result = asyncio.run(service.run())
    helper.join()
    assert "error" not in seen, seen.get("error")
    assert code == 0 and result is not None and result.reason == "duration reached"
    assert (
        result.steps + result.skipped_ticks == 500
    )  # every tick of the 5 s ran or was skipped (a loaded host)
    text = summary(result, recorder, controller.name)
    logs = [read_log(p) for p in recorder.files]
    read = [s["k"] for log in logs for s in log.steps]
    missing = sorted(set(range(result.steps)) - set(read))
    assert len(logs) == 2 and not logs[0].complete and logs[1].complete
    assert missing and missing == list(range(missing[0], missing[-1] + 1))
    dropped = event_metrics([e for log in logs for e in log.events])["dropped_records"]
    # events lost in the outage count too; the steps missing from the logs are exactly the lost
    # steps
    assert recorder.lost_steps == len(missing) and dropped == recorder.dropped == recorder.lost
    assert f"dropped records {recorder.dropped} ({recorder.lost} lost to write errors)" in text
    assert seen["failed"]["dropped_records"] > 0 and seen["failed"]["recorder"][
        "last_error"
    ].startswith("ENOSPC")
    assert not [r for r in caplog.records if r.exc_info]  # no traceback anywhere
    journal = [r.getMessage() for r in caplog.records]
    assert any("cannot write" in m and "ENOSPC" in m for m in journal)
    assert any("logging resumed" in m for m in journal)
