"""The remote side of ``loop_timing.py --live``: one Foxglove client and a Prometheus scraper, in
their own process.

Connects to the live view (retrying until it listens), subscribes to ``/tank/step`` and
``/tank/event`` and reads them, or with ``--stall`` stops reading right after
subscribing; scrapes ``/metrics`` once a second; samples the daemon's resident memory
(``/proc/PID/status``). Prints one JSON object at the end (and writes it to ``--json FILE``).

    python bench/live_client.py --url ws://127.0.0.1:8765 --metrics http://127.0.0.1:9108/metrics \\
        --pid 1234 --seconds 30 [--stall] [--json client.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
import urllib.request
from pathlib import Path
from typing import Any

import websockets

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def rss_kb(pid: int) -> int:
    """Resident memory of process ``pid`` (kB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


async def _connect(url: str, timeout: float) -> Any:
    end = time.monotonic() + timeout
    while True:
        try:
            return await websockets.connect(
                url, subprotocols=SUBPROTOCOLS, max_queue=1, compression=None
            )
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.1)


async def _scrape(url: str, until: float, pid: int, out: dict[str, Any]) -> None:
    while time.monotonic() < until:
        await asyncio.sleep(1.0)
        try:
            body = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=5).read())
            out["scrapes"] += 1
            out["scrape_bytes"] = len(body)
        except OSError:
            out["scrape_errors"] += 1
        out["rss_max_kb"] = max(out["rss_max_kb"], rss_kb(pid))


async def main_async(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {
        "messages": 0,
        "scrapes": 0,
        "scrape_errors": 0,
        "scrape_bytes": 0,
        "rss_start_kb": rss_kb(args.pid),
        "rss_max_kb": 0,
    }
    until = time.monotonic() + args.seconds
    if args.no_live:
        await _scrape(args.metrics, until, args.pid, out)
        out["rss_end_kb"] = rss_kb(args.pid)
        return out
    ws = await _connect(args.url, 60)
    channels: dict[str, int] = {}
    while len(channels) < 2:
        op = json.loads(await ws.recv())
        if op["op"] == "advertise":
            channels.update({c["topic"]: c["id"] for c in op["channels"]})
    await ws.send(
        json.dumps(
            {
                "op": "subscribe",
                "subscriptions": [
                    {"id": 1, "channelId": channels["/tank/step"]},
                    {"id": 2, "channelId": channels["/tank/event"]},
                ],
            }
        )
    )
    out["rss_start_kb"] = rss_kb(args.pid)
    until = time.monotonic() + args.seconds
    scraper = asyncio.create_task(
        _scrape(args.metrics, until if not args.no_scrape else 0.0, args.pid, out)
    )
    if args.stall:
        await scraper  # subscribed, and never reads
    else:
        while time.monotonic() < until:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.01, until - time.monotonic()))
            except (TimeoutError, websockets.ConnectionClosed):
                break
            out["messages"] += isinstance(frame, bytes) and frame[0] == 1
        await scraper
    out["rss_end_kb"] = rss_kb(args.pid)
    ws.transport.abort()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", required=True, help="live view, ws://HOST:PORT")
    ap.add_argument("--metrics", required=True, help="metrics, http://HOST:PORT/metrics")
    ap.add_argument(
        "--pid", type=int, required=True, help="the daemon's process id (memory samples)"
    )
    ap.add_argument("--seconds", type=float, required=True, help="how long to watch and scrape")
    ap.add_argument("--stall", action="store_true", help="subscribe, then never read")
    ap.add_argument("--no-scrape", action="store_true", help="watch only, do not scrape")
    ap.add_argument(
        "--no-live", action="store_true", help="scrape only, do not connect to the live view"
    )
    ap.add_argument("--json", type=Path, help="also write the result to this file")
    args = ap.parse_args()
    result = json.dumps(asyncio.run(main_async(args)))
    print(result)
    if args.json:
        args.json.write_text(result + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
