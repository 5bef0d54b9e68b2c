"""The recorder under write errors: a full disk (the kernel refusing every write, in a child
process whose file-size limit is set to 0) and a failing one (EIO, injected), read back with
the replay's reader."""

from __future__ import annotations

import contextlib
import errno
import multiprocessing
import os
import resource
import signal
import time
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TypeVar, cast

import pytest
from test_recorder import CONFIG, make_step

import daemon.logs.log_file as recorder_mod
from daemon.logs.read import read_log
from daemon.logs.recorder import Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.logs.recorder_writer import RecorderState
from daemon.logs.replay import recover_log
from daemon.metrics import event_metrics

T = TypeVar("T")


class _Budget:
    """Bytes the injected disk still takes (None: unlimited) and the error it raises then."""

    def __init__(self) -> None:
        self.left: int | None = None
        self.code = errno.ENOSPC


class Disk:
    """A disk that can be made full and given space back, without mounting anything.

    ``kind`` ``"rlimit"``: the kernel refuses the writes. :meth:`fill` sets this process's
    ``RLIMIT_FSIZE`` to 0, so every write to a regular file fails with ``EFBIG`` (and
    ``SIGXFSZ``, ignored), as a full disk fails with ``ENOSPC``; :meth:`free` restores the
    limit. The limit covers every file of the process, so such a disk is used only in a child
    process of its own (:func:`in_child`). ``kind`` ``"injected"``: the recorder's file layer
    with a byte budget injected, for errors the kernel cannot be made to give here (EIO).
    """

    def __init__(self, root: Path, kind: str = "rlimit") -> None:
        self.root = root
        root.mkdir()
        self.kind = kind
        self.budget = _Budget()
        self._limit = resource.getrlimit(resource.RLIMIT_FSIZE)

    @property
    def error(self) -> str:
        """The errno name a write on the full disk fails with."""
        return "EFBIG" if self.kind == "rlimit" else errno.errorcode[self.budget.code]

    def inject(self, monkeypatch: pytest.MonkeyPatch) -> None:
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
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, self._limit[1]))

    def free(self) -> None:
        if self.kind == "injected":
            self.budget.left = None
        else:
            resource.setrlimit(resource.RLIMIT_FSIZE, self._limit)

    def logs(self) -> Path:
        return self.root / "logs"


def in_child(fn: Callable[[], T]) -> T:
    """``fn()`` in a forked child process (its writes may be refused by :class:`Disk` without
    touching this process); its result, or its exception's traceback as an AssertionError.

    The child's standard output and error go to /dev/null (the test's capture files are
    regular files, which the limit would refuse too) and it ends with ``os._exit``, running
    none of this process's exit handlers.
    """
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(fn, child))
    proc.start()
    child.close()
    try:
        ok, value = parent.recv()
    except EOFError:
        ok, value = False, "the child process died without a result"
    proc.join(timeout=60)
    if not ok:
        raise AssertionError(f"in the child process:\n{value}")
    return cast(T, value)


def _child_main(fn: Callable[[], Any], conn: Any) -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a refused write is an error, not a kill
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.dup2(null, 2)
    try:
        result: tuple[bool, Any] = (True, fn())
    except BaseException:
        result = (False, traceback.format_exc())
    try:
        conn.send(result)
    finally:
        os._exit(0)


@pytest.fixture
def disk(tmp_path: Path) -> Disk:
    return Disk(tmp_path / f"disk-{uuid.uuid4().hex[:6]}")


@pytest.fixture
def injected(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Disk:
    """Always the fault-injected file layer (for errors the kernel does not give here: EIO)."""
    d = Disk(tmp_path / "eio", kind="injected")
    d.inject(monkeypatch)
    return d


def wait_for(cond: Any, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def outcome(rec: Recorder) -> SimpleNamespace:
    """What the checks read of a recorder, in a form a child process can send back."""
    return SimpleNamespace(
        files=list(rec.files),
        lost=rec.lost,
        lost_steps=rec.lost_steps,
        lost_events=rec.lost_events,
        dropped=rec.dropped,
        steps_written=rec.steps_written,
        last_error=rec.last_error,
        error=None if rec.error is None else repr(rec.error),
        state=rec.state,
    )


def run_outage(
    disk: Disk, code: int = errno.ENOSPC, inline: bool = False
) -> tuple[SimpleNamespace, list[int]]:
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
            assert health["state"] == "failed" and health["last_error"].startswith(disk.error)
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
    return outcome(rec), sent


def check_outage(rec: SimpleNamespace, sent: list[int], tmp: Path) -> None:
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
    rec, sent = in_child(lambda: run_outage(disk, inline=inline))
    check_outage(rec, sent, tmp_path)
    assert (rec.last_error or "").startswith("EFBIG")


def test_an_io_error_is_survived_the_same_way(injected: Disk, tmp_path: Path) -> None:
    rec, sent = in_child(lambda: run_outage(injected, errno.EIO))
    check_outage(rec, sent, tmp_path)
    assert rec.last_error is not None and rec.last_error.startswith("EIO")


def test_a_disk_full_to_the_end_counts_every_record_in_the_summary(disk: Disk) -> None:
    def run() -> SimpleNamespace:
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
        return outcome(rec)

    rec = in_child(run)
    assert rec.error is None and rec.state is RecorderState.FAILED
    read = [s["k"] for s in read_log(rec.files[0]).steps]
    assert read == list(range(len(read))) and rec.dropped == 1500 - len(read) > 1000 - 64
    assert len(rec.files) == 1 and not list(
        disk.logs().glob("*-1.mcap")
    )  # failed retries leave no files


def _run_daemon(disk: Disk, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> dict[str, Any]:
    """The service on the FMU in real time; a helper fills the disk once the loop runs, gives
    the space back once the recorder has failed and 50 cycles more were lost, and stops the
    daemon over the socket once it logs again; each step waits on what the status reports."""
    import argparse
    import asyncio
    import threading

    from daemon.service.client import request
    from daemon.service.parts import build
    from daemon.service.run import Service
    from daemon.service.settings import load_settings
    from daemon.service.status_reply import summary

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
        duration=600.0,  # an upper bound: the helper stops the run
        fast=False,
        log_dir=disk.logs(),
        socket=None,
    )
    settings = load_settings(args)
    controller, driver, recorder = build(settings)
    service = Service(settings, controller, driver, recorder)
    seen: dict[str, Any] = {}

    def status() -> dict[str, Any]:
        return request(sock, {"cmd": "status"})

    def cycles_after(k: int) -> None:
        wait_for(lambda: status()["k"] >= k + 50, f"cycle {k + 50}", timeout=60)

    def outside() -> None:
        try:
            wait_for(sock.exists, "the control socket", timeout=60)
            cycles_after(0)
            disk.fill()
            wait_for(lambda: status()["recorder"]["state"] == "failed", "status: failed")
            seen["failed"] = status()
            cycles_after(seen["failed"]["k"])
            disk.free()
            wait_for(lambda: status()["recorder"]["state"] == "ok", "status: ok again")
            cycles_after(status()["k"])
        except BaseException as exc:
            seen["error"] = repr(exc)
        finally:
            with contextlib.suppress(Exception):
                request(sock, {"cmd": "stop"})

    helper = threading.Thread(target=outside)
    helper.start()
    code, result = asyncio.run(service.run())
    helper.join()
    assert "error" not in seen, seen.get("error")
    assert result is not None
    return {
        "code": code,
        "reason": result.reason,
        "steps": result.steps,
        "summary": summary(result, recorder, controller.name),
        "recorder": outcome(recorder),
        "failed": seen["failed"],
        "tracebacks": len([r for r in caplog.records if r.exc_info]),
        "journal": [r.getMessage() for r in caplog.records],
    }


@pytest.mark.slow
def test_the_daemon_runs_through_a_full_disk_and_its_summary_counts_exactly(
    disk: Disk, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The real service in real time on the FMU: the disk fills mid-run and gets space back."""
    run = in_child(lambda: _run_daemon(disk, tmp_path, caplog))
    recorder = run["recorder"]
    assert run["code"] == 0 and run["reason"] == "stop request on the control socket"
    logs = [read_log(p) for p in recorder.files]
    read = [s["k"] for log in logs for s in log.steps]
    missing = sorted(set(range(run["steps"])) - set(read))
    assert len(logs) == 2 and not logs[0].complete and logs[1].complete
    assert missing and missing == list(range(missing[0], missing[-1] + 1))
    assert len(missing) >= 50  # at least the cycles the helper let pass on the full disk
    dropped = event_metrics([e for log in logs for e in log.events])["dropped_records"]
    # events lost in the outage count too; the steps missing from the logs are exactly the lost
    # steps
    assert recorder.lost_steps == len(missing) and dropped == recorder.dropped == recorder.lost
    text = run["summary"]
    assert f"dropped records {recorder.dropped} ({recorder.lost} lost to write errors)" in text
    assert run["failed"]["dropped_records"] > 0
    assert run["failed"]["recorder"]["last_error"].startswith(disk.error)
    assert run["tracebacks"] == 0  # no traceback anywhere
    journal = run["journal"]
    assert any("cannot write" in m and disk.error in m for m in journal)
    assert any("logging resumed" in m for m in journal)
