"""Throughput of the log path: the MCAP recorder's writer thread and ``tankd replay``.

Recorder: ``--records`` step records like the loop's are handed to a real
:class:`daemon.logs.recorder.Recorder` (``when_full = "wait"``, as in fast mode, so nothing is
dropped) and the clock stops when ``close()`` has finished the file: records per second
from hand-over to a finished file, per chunk compression, through the writer thread (real
time) and, for zstd, inline (fast mode), the two alternated run by run. The producer runs
in the same process, as the loop does, so both share the interpreter lock as in the daemon.

Writer: the same step records, encoded once, written by mcap's ``Writer`` and by tankd's
:class:`daemon.logs.mcapwrite.McapWriter` into memory, chunks uncompressed (so that what differs is
the per-message path), alternated run by run: messages per second.

Replay: the zstd file is read back with the seeking reader (finished), then a copy cut
at 90 % by streaming (unfinished), then the metrics and ``--verify`` (fixed controller).

Each figure is the median of ``--repeats`` runs; the machine may be shared, so compare
the rows of one run with each other rather than with another machine.

    python bench/log_throughput.py
    python bench/log_throughput.py --records 25000 --repeats 5 --json log.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from daemon.logs.mcapwrite import McapWriter
from daemon.logs.read import read_log
from daemon.logs.recorder import Recorder
from daemon.logs.recorder_settings import RecorderSettings
from daemon.logs.replay import log_metrics
from daemon.logs.schema import encode_json
from daemon.logs.verify import verify_log

CONFIG = {
    "plant": {},
    "loop": {"period": 0.01},
    "controller": {"name": "fixed", "fixed": {"volts": 0.745}},
    "service": {"scenario": "S3", "setpoint": ""},
}
H_REF = [0.1, 0.17272700617850998, 0.18213870891496217]


def _record(k: int) -> dict[str, Any]:
    return {
        "k": k,
        "t": k * 0.01,
        "h": [0.1 + 1e-7 * (k % 97), 0.1727, 0.1821],
        "h_true": [0.1, 0.1727, 0.1821],
        "h_ref": H_REF,
        "u": 0.745,
        "u_cmd": 0.745,
        "controller": "fixed",
        "compute_us": 3.2 + (k % 5),
        "lateness_us": 41.0 + (k % 13),
        "interlock": "ok",
        "status": 1,
        "diag": {"candidate": k % 4, "cost": 1e-4 * (k % 11), "matrix": k % 8},
    }


def _write(folder: Path, n: int, compression: str, inline: bool = False) -> tuple[float, Path]:
    records = [_record(k) for k in range(n)]
    rec = Recorder(
        RecorderSettings(dir=folder, compression=compression, when_full="wait"),
        {"config": CONFIG, "design_hash": None},
    )
    rec.open(inline=inline)
    t0 = time.perf_counter()
    rec.event("start", "bench", t=0.0)
    for r in records:
        rec.step(r)
    path = rec.close()
    return time.perf_counter() - t0, path


class _Null:
    """A stream that counts bytes and keeps none."""

    def __init__(self) -> None:
        self.n = 0

    def write(self, data: bytes) -> int:
        self.n += len(data)
        return len(data)

    def tell(self) -> int:
        return self.n


def _writer_only(make: Callable[[_Null], Any], datas: list[bytes]) -> float:
    """Seconds for one writer to write ``datas`` as step messages and finish the file."""
    w = make(_Null())
    w.start(profile="", library="bench")
    channel = w.register_channel("/tank/step", "json", w.register_schema("S", "jsonschema", b"{}"))
    t0 = time.perf_counter()
    for k, data in enumerate(datas):
        w.add_message(channel, log_time=k, data=data, publish_time=k, sequence=k)
    w.finish()
    return time.perf_counter() - t0


def _writers(n: int, repeats: int) -> list[dict[str, Any]]:
    datas = [encode_json(_record(k)) for k in range(n)]
    makers: dict[str, Callable[[_Null], Any]] = {
        "MCAP writer only, mcap.Writer": lambda s: Writer(s, compression=CompressionType.NONE),
        "MCAP writer only, tankd McapWriter": lambda s: McapWriter(s, compression=""),
    }
    times: dict[str, list[float]] = {k: [] for k in makers}
    for _ in range(repeats):
        for name, make in makers.items():
            times[name].append(_writer_only(make, datas))
    return [
        {"what": name, "records_per_s": n / statistics.median(t), "bytes_per_record": None}
        for name, t in times.items()
    ]


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(n: int, repeats: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        paths: dict[str, Path] = {}
        # the writer thread (real time) and inline (fast mode), alternated run by run
        writers = [("zstd", False), ("zstd", True), ("lz4", False), ("none", False)]
        times: dict[tuple[str, bool], list[float]] = {w: [] for w in writers}
        for i in range(repeats):
            for comp, inline in writers:
                name = f"{comp}{'-inline' if inline else ''}"
                dt, paths[name] = _write(base / f"{name}-{i}", n, comp, inline)
                times[comp, inline].append(dt)
        for comp, inline in writers:
            name = f"{comp}{'-inline' if inline else ''}"
            rows.append(
                {
                    "what": f"recorder, {comp} chunks, {'inline' if inline else 'writer thread'}",
                    "records_per_s": n / statistics.median(times[comp, inline]),
                    "bytes_per_record": paths[name].stat().st_size / n,
                }
            )
        rows += _writers(n, repeats)
        finished = paths["zstd"]
        cut = base / "cut.mcap"
        cut.write_bytes(finished.read_bytes()[: int(finished.stat().st_size * 0.9)])
        log = read_log(finished)
        partial = read_log(cut)
        for what, fn, count in (
            ("replay read, finished (seeking reader)", lambda: read_log(finished), n),
            (
                "replay read, unfinished (streamed to the cut)",
                lambda: read_log(cut),
                len(partial.steps),
            ),
            ("replay metrics", lambda: log_metrics(log), n),
            ("replay --verify (fixed controller)", lambda: verify_log(log), n),
        ):
            rows.append(
                {
                    "what": what,
                    "records_per_s": count / _median_time(fn, repeats),
                    "bytes_per_record": None,
                }
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--records", type=int, default=25000, help="step records per run (default 25000: S1)"
    )
    parser.add_argument(
        "--repeats", type=int, default=5, help="runs per figure; the median is reported"
    )
    parser.add_argument("--json", type=Path, help="also write the rows as JSON to this file")
    args = parser.parse_args()
    rows = run(args.records, args.repeats)
    width = max(len(r["what"]) for r in rows)
    print(f"{'':{width}}  {'records/s':>10}  {'bytes/record':>12}")
    for r in rows:
        b = "" if r["bytes_per_record"] is None else f"{r['bytes_per_record']:.1f}"
        print(f"{r['what']:{width}}  {r['records_per_s']:10.0f}  {b:>12}")
    print(f"({args.records} records, median of {args.repeats} runs)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
