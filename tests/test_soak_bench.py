"""The soak benchmark's memory instruments: the per-process RSS breakdown (real child
processes, as the daemon has them) and the allocation tracer it can put into the daemon."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import soak  # noqa: E402  # a script of bench/, importable once bench/ is on the path

#: a parent that starts a spawn child (with multiprocessing's resource tracker, through a
#: shared-memory block, as the daemon's service starts its loop process) and says when
#: both are up
PARENT = """
import multiprocessing as mp, sys
from multiprocessing import shared_memory
def child(conn):
    conn.send("up")
    conn.recv()
if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    shm = shared_memory.SharedMemory(create=True, size=4096)
    a, b = ctx.Pipe()
    p = ctx.Process(target=child, args=(b,))
    p.start()
    b.close()
    a.recv()  # EOFError, and so an exit, if the child dies
    print("ready", flush=True)
    sys.stdin.readline()
    a.send("stop")
    p.join()
    shm.close()
    shm.unlink()
"""


def test_tree_rss_names_the_service_the_loop_and_the_tracker(tmp_path: Path) -> None:
    script = tmp_path / "parent.py"  # a file: spawn's child imports its __main__ from it
    script.write_text(PARENT)
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdin is not None
        assert proc.stdout.readline().strip() == "ready"
        by = soak.tree_rss(proc.pid)
        kids = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert set(by) == {"service", "loop", "tracker"}
        assert len(kids) == 2
        for parts in by.values():
            assert parts["VmRSS"] > 0
            assert parts["RssAnon"] + parts["RssFile"] + parts["RssShmem"] == parts["VmRSS"]
            # smaps_rollup's count of the same anonymous pages (its own walk of the mappings)
            assert abs(parts["Anonymous"] - parts["RssAnon"]) <= 2**20
            assert 0 < parts["Private_Dirty"] <= parts["VmRSS"]
        # the same figure, read again: up to the few pages the live process touched meanwhile
        assert abs(soak.rss_bytes(proc.pid) - by["service"]["VmRSS"]) <= 16 * 4096
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert soak.tree_rss(proc.pid) == {"service": {}}


def test_rss_fields_fit_each_process_and_the_sum() -> None:
    # a known answer: the service grows by 1 MiB/h and the loop is flat after the warm-up;
    # the first sample (before the warm-up) is far off the line and must be left out
    mib = 2**20
    samples = []
    for i in range(13):
        t = i * 300.0
        service = 100 * mib + int(mib * t / 3600.0) + (50 * mib if i == 0 else 0)
        samples.append(
            (t, {"service": {"VmRSS": service, "RssAnon": service}, "loop": {"VmRSS": 80 * mib}})
        )
    r = soak._rss_fields(samples, warm=300.0)
    assert r["rss_by_process"]["service"]["rss_slope_bytes_per_h"] == pytest.approx(mib, rel=1e-6)
    assert r["rss_by_process"]["service"]["rssanon_slope_bytes_per_h"] == pytest.approx(
        mib, rel=1e-6
    )
    assert r["rss_by_process"]["loop"]["rss_slope_bytes_per_h"] == pytest.approx(0.0, abs=1e-3)
    assert r["rss_slope_bytes_per_h"] == pytest.approx(mib, rel=1e-6)
    assert r["rss_start_mb"] == pytest.approx(230.0)
    assert r["rss_samples"][1]["by_process"] == {
        "service": 100 * mib + mib // 12,
        "loop": 80 * mib,
    }
    assert r["rss_samples"][1]["rss_bytes"] == 180 * mib + mib // 12


#: a process that keeps what it allocates after the tracer starts, in a list that grows
GROWER = """
import sys, time
kept = []
while True:
    kept.append(bytearray(10_000))  # the growth the tracer must name
    time.sleep(0.01)
"""


def test_the_tracer_names_the_line_that_grows(tmp_path: Path) -> None:
    (tmp_path / "trace").mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": str(BENCH / "soak_trace"),
        "TANKD_SOAK_TRACE_DIR": str(tmp_path / "trace"),
        "TANKD_SOAK_TRACE_S": "0.5",
        "TANKD_SOAK_TRACE_WARMUP_S": "0",
    }
    script = tmp_path / "grower.py"  # a file: the dump quotes its source line
    script.write_text(GROWER)
    proc = subprocess.Popen([sys.executable, str(script)], env=env)
    out = tmp_path / "trace" / f"{proc.pid}.txt"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # synchronised on the dumps the process writes
            if out.exists() and out.read_text().count("== dump") >= 2:
                break
            time.sleep(0.1)
        text = out.read_text()
    finally:
        proc.kill()
        proc.wait()
    first = text.split("== dump 2")[1].split("\n", 2)
    assert "held=" in first[0]
    assert "kept.append(bytearray(10_000))" in first[2].split("\n+")[0]
    assert int(first[1].split()[0]) > 10_000  # the top growth, in bytes, is that line's


def test_a_compared_tree_is_the_one_its_daemon_imports(tmp_path: Path) -> None:
    """``--compare TREE``: a process started as the soak starts its daemon imports TREE's
    ``daemon`` (its service and a spawned child alike), not the checkout the benchmark runs
    from; and this tree's without ``--compare``."""
    other = tmp_path / "other"
    (other / "daemon").mkdir(parents=True)
    (other / "daemon" / "__init__.py").write_text("")
    probe = (
        "import multiprocessing as mp, daemon\n"
        "def child(q):\n"
        "    import daemon\n"
        "    q.put(daemon.__file__)\n"
        "if __name__ == '__main__':\n"
        "    q = mp.get_context('spawn').Queue()\n"
        "    p = mp.get_context('spawn').Process(target=child, args=(q,))\n"
        "    p.start()\n"
        "    print(daemon.__file__, q.get())\n"
        "    p.join()\n"
    )
    (tmp_path / "probe.py").write_text(probe)

    def imported(tree: Path | None) -> set[Path]:
        # run as the soak runs its daemon: ``python -m``, from the folder it is given
        proc = soak.start_daemon(
            [sys.executable, "-m", "probe"], tree, tmp_path, {}, subprocess.DEVNULL
        )
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0
        return {Path(p) for p in out.split()}

    assert imported(other) == {other / "daemon" / "__init__.py"}
    assert imported(None) == {BENCH.parent / "daemon" / "__init__.py"}
