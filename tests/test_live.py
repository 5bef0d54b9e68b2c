"""Live view (Foxglove WebSocket) and metrics (Prometheus) of a running ``tankd run`` child process.

A real WebSocket client (``websockets``, the protocol framed by hand in foxglove_client.py)
against the daemon's server, compared with the MCAP log of the same run; real HTTP
scrapes parsed with prometheus_client's own text parser; real ports in use.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import socket
import subprocess
import time
import tomllib
import urllib.request
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from foxglove_client import FoxgloveClient
from hil import Daemon, tankd
from mcap.reader import make_reader
from prometheus_client.parser import text_string_to_metric_families
from test_service import run_with_config

from daemon.model import PlantParams, setpoint_from_spec
from daemon.service.client import request
from daemon.service.wsgate import HELD_BYTES

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def mcap_messages(paths: list[Path]) -> dict[str, list[tuple[int, bytes]]]:
    """(log_time, data) of every message per topic, over the files of one run in order; and the
    schemas."""
    out: dict[str, list[tuple[int, bytes]]] = {"/tank/step": [], "/tank/event": []}
    for path in paths:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                out[channel.topic].append((message.log_time, message.data))
                out.setdefault(f"schema {channel.topic}", [(0, schema.data)])
    return out


# ------------------------------------------------------------------------ live view


@pytest.mark.slow
def test_live_messages_are_the_logs_bytes_and_match_the_advertised_schema(tmp_path: Path) -> None:
    port = free_port()
    with Daemon(tmp_path, "--duration", "0", "--live", f"127.0.0.1:{port}") as d:

        async def watch() -> FoxgloveClient:
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            await client.subscribe("/tank/step", "/tank/event")
            while sum(m.topic == "/tank/step" for m in client.messages) < 150:
                assert await client.receive(10), "no live message for 10 s"
            request(
                d.sock, {"cmd": "setpoint", "spec": "H3=0.20"}, timeout=30
            )  # an event while watching
            # the client reads on while the daemon stops, as a live client does: one that reads
            # nothing meanwhile is given what the sockets hold, and is cut after a bound
            stopping = asyncio.create_task(asyncio.to_thread(d.stop))
            await client.until_closed()
            await stopping
            return client

        client = asyncio.run(watch())
        code, _, err = d.stop()
        logs = d.logs()
    assert code == 0, err
    assert client.ws.subprotocol == "foxglove.sdk.v1"
    logged = mcap_messages(logs)
    advertised = {t: client.channels[t] for t in ("/tank/step", "/tank/event")}
    for topic, channel in advertised.items():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        # the schema the log carries, byte for byte
        assert channel["schema"].encode() == logged[f"schema {topic}"][0][1]
    validators = {
        t: jsonschema.Draft7Validator(json.loads(c["schema"])) for t, c in advertised.items()
    }
    by_time = {topic: dict(logged[topic]) for topic in ("/tank/step", "/tank/event")}
    steps = [m for m in client.messages if m.topic == "/tank/step"]
    events = [m for m in client.messages if m.topic == "/tank/event"]
    assert len(steps) >= 150
    for m in client.messages:
        validators[m.topic].validate(json.loads(m.data))
        assert by_time[m.topic].get(m.log_time) == m.data, (
            "a live message differs from the log's record"
        )
    ks = [json.loads(m.data)["k"] for m in steps]
    assert ks == list(range(ks[0], ks[0] + len(ks))), "a client that reads lost steps"
    kinds = [json.loads(m.data)["kind"] for m in events]
    assert "setpoint" in kinds and kinds[-1] == "stop"
    # every step logged after the first one received reached the client, up to the end
    logged_ks = [json.loads(data)["k"] for _, data in logged["/tank/step"]]
    assert ks[-1] == logged_ks[-1]


@pytest.mark.slow
def test_a_stalled_client_is_bounded_by_its_backlog_and_costs_the_log_nothing(
    tmp_path: Path,
) -> None:
    backlog, rcvbuf = 64, 16384
    port = free_port()
    cfg = f"[live]\nenabled = true\nport = {port}\nbacklog = {backlog}\n"
    with Daemon(tmp_path, "--fast", "--duration", "0", config=cfg) as d:

        async def stall() -> tuple[int, int, FoxgloveClient]:
            client = await FoxgloveClient.connect(
                f"ws://127.0.0.1:{port}", rcvbuf=rcvbuf, max_queue=1
            )
            await client.subscribe("/tank/step")
            k_sub = d.status()["k"]
            k_resume = d.wait_k(k_sub + 40000, timeout=120)  # the client reads nothing meanwhile
            # read again: what was queued during the stall, until the first step after it
            while not client.messages or json.loads(client.messages[-1].data)["k"] <= k_resume:
                assert await client.receive(10), (
                    "the stalled client gets nothing once it reads again"
                )
            await client.close()
            return k_sub, k_resume, client

        k_sub, k_resume, client = asyncio.run(stall())
        code, out, err = d.stop()
        logs = d.logs()
    assert code == 0, err
    ks = [json.loads(m.data)["k"] for m in client.messages]
    stale = [k for k in ks if k <= k_resume]
    # what reached the client from the stall: at most its backlog plus what the sockets hold
    # (the kernel's largest send buffer, the client's receive buffer) and the live view's
    # gate in between, in the smallest messages of the run
    wmem_max = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
    smallest = min(len(m.data) for m in client.messages)
    bound = backlog + (wmem_max + 2 * rcvbuf + HELD_BYTES) // smallest
    assert 0 < len(stale) <= bound < k_resume - k_sub
    assert ks == sorted(ks)
    # the log has every step, none dropped
    assert "dropped records 0" in out
    logged_ks = [json.loads(data)["k"] for _, data in mcap_messages(logs)["/tank/step"]]
    assert logged_ks == list(range(len(logged_ks))) and logged_ks[-1] >= k_resume


@pytest.mark.slow
def test_live_commands_are_refused_unless_allowed(tmp_path: Path) -> None:
    port = free_port()
    with Daemon(tmp_path, "--duration", "0", "--live", str(port)) as d:

        async def refused() -> dict[str, Any]:
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            reply = await client.call("/tank/setpoint", {"spec": "H3=0.20"})
            await client.close()
            return reply

        reply = asyncio.run(refused())
        status = d.status()
        d.stop()
    assert "allow_commands" in reply.get("failure", ""), reply
    assert status["setpoint"] != "H3=0.20"
    assert status["h_ref"] == pytest.approx(
        list(setpoint_from_spec("H1=0.10", PlantParams()).h), abs=1e-12
    )


@pytest.mark.slow
def test_live_commands_when_allowed_go_through_the_control_sockets_validation(
    tmp_path: Path,
) -> None:
    port = free_port()
    cfg = f"[live]\nenabled = true\nport = {port}\nallow_commands = true\n"
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:

        async def commands() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            ok = await client.call("/tank/setpoint", {"spec": "H3=0.20"}, call_id=1)
            bad = await client.call("/tank/setpoint", {"spec": "H3=0.90"}, call_id=2)
            malformed = await client.call("/tank/setpoint", {"level": 0.2}, call_id=3)
            await client.close()
            return ok, bad, malformed

        ok, bad, malformed = asyncio.run(commands())
        status = d.status()
        socket_bad = request(d.sock, {"cmd": "setpoint", "spec": "H3=0.90"}, timeout=30)
        socket_malformed = request(d.sock, {"cmd": "setpoint"}, timeout=30)
        d.stop()
    expected = setpoint_from_spec("H3=0.20", PlantParams(), h_limit=0.34)
    assert ok["ok"]["ok"] is True and ok["ok"]["applied_k"] >= ok["ok"]["requested_k"]
    assert status["setpoint"] == "H3=0.20"
    assert status["h_ref"] == pytest.approx(list(expected.h), abs=1e-12)
    # the same refusal, word for word, as the control socket's
    assert (
        bad == {"failure": f"SetpointRefused: {socket_bad['error']}"} and socket_bad["ok"] is False
    )
    assert malformed == {"failure": f"SetpointRefused: {socket_malformed['error']}"}


@pytest.mark.slow
def test_max_rate_hz_thins_the_steps_on_their_log_times(tmp_path: Path) -> None:
    port = free_port()
    mport = free_port()
    cfg = (
        f"[live]\nenabled = true\nport = {port}\nmax_rate_hz = 20.0\n"
        f"[metrics]\nenabled = true\nport = {mport}\n"
    )
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:

        async def watch() -> FoxgloveClient:
            client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
            await client.subscribe("/tank/step")
            while len(client.messages) < 30:
                assert await client.receive(10)
            await client.close()
            return client

        client = asyncio.run(watch())
        metrics = scrape(mport)
        d.stop()
    # the live view's own counters: about four steps of five left out
    sent = metrics["tankd_live_messages_total", (("topic", "/tank/step"),)]
    left_out = metrics["tankd_live_downsampled_total", ()]
    assert sent >= len(client.messages) and 3 * sent <= left_out <= 5 * sent + 10
    assert metrics["tankd_live_failures_total", ()] == 0
    times = [m.log_time for m in client.messages]
    ks = [json.loads(m.data)["k"] for m in client.messages]
    # on a 50 ms grid, one sent step per grid interval at most, whatever the loop's
    # lateness: any 11 sent steps span more than 10 - 1 intervals; and one per interval on
    # average (100 Hz steps reach every grid point)
    iv = 50e6
    assert all(times[i + 10] - times[i] > 9 * iv for i in range(len(times) - 10))
    assert 0.9 * iv <= (times[-1] - times[0]) / (len(times) - 1) <= 1.5 * iv
    assert ks[-1] - ks[0] >= 4 * (len(ks) - 1)


# ------------------------------------------------------------------------ metrics


def scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        assert resp.status == 200
        text = resp.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[sample.name, tuple(sorted(sample.labels.items()))] = sample.value
    return out


@pytest.mark.slow
def test_metrics_counters_move_and_survive_a_log_rotation(tmp_path: Path) -> None:
    port = free_port()
    cfg = f"[metrics]\nenabled = true\nport = {port}\n"
    with Daemon(tmp_path, "--duration", "0", config=cfg) as d:
        first = scrape(port)
        d.wait_k(int(first["tankd_steps_total", ()]) + 50)
        second = scrape(port)
        assert d.proc is not None
        os.kill(d.proc.pid, signal.SIGHUP)  # a new log file: the counters go on
        deadline = time.monotonic() + 30
        while len(d.logs()) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        request(d.sock, {"cmd": "setpoint", "spec": "H3=0.20"}, timeout=30)
        d.wait_k(int(second["tankd_steps_total", ()]) + 50)
        third = scrape(port)
        code, _, err = d.stop()
        logs = d.logs()
    assert code == 0, err
    assert all(name.startswith("tankd_") for name, _ in third)
    steps = [m["tankd_steps_total", ()] for m in (first, second, third)]
    assert steps[0] < steps[1] < steps[2]
    lateness = [m["tankd_lateness_seconds_count", ()] for m in (first, second, third)]
    assert lateness[0] < lateness[1] < lateness[2]
    assert third["tankd_lateness_seconds_bucket", (("le", "+Inf"),)] == lateness[2]
    # each cycle reads and writes once, and computes while no interlock holds the pump (a
    # scrape may fall between one histogram's update and the next)
    count = {n: third[f"tankd_{n}_seconds_count", ()] for n in ("read", "compute", "write", "io")}
    assert abs(count["read"] - lateness[2]) <= 1 and abs(count["write"] - lateness[2]) <= 1
    assert abs(count["io"] - lateness[2]) <= 1 and 0 < count["compute"] <= count["read"] + 1
    assert third["tankd_events_total", (("kind", "rotate"),)] == 2  # "continued in" and "continues"
    assert third["tankd_design_swaps_total", (("kind", "setpoint"),)] == 1
    assert third["tankd_overruns_total", ()] >= 0 and ("tankd_overruns_total", ()) in first
    assert third["tankd_dropped_records_total", (("kind", "step"),)] == 0
    assert third["tankd_uptime_seconds", ()] > first["tankd_uptime_seconds", ()]
    assert third["tankd_setpoint_meters", (("tank", "3"),)] == pytest.approx(0.20, abs=1e-9)
    # the gauges are the loop's records: the levels scraped are those of a step in the log near
    # steps_total
    logged = [json.loads(data) for _, data in mcap_messages(logs)["/tank/step"]]
    assert [r["k"] for r in logged] == list(range(len(logged))) and len(logged) >= steps[2]
    k = int(steps[2])
    scraped = [third["tankd_level_meters", (("tank", str(i)),)] for i in (1, 2, 3)]
    assert any(r["h"] == scraped for r in logged[max(0, k - 5) : k + 5])
    assert len(logs) == 2


# ------------------------------------------------------------------ listeners and configuration


@pytest.mark.parametrize("table", ["live", "metrics"])
def test_a_port_in_use_is_refused_before_the_loop_starts(tmp_path: Path, table: str) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        cfg = tmp_path / "c.toml"
        cfg.write_text(f"[{table}]\nenabled = true\nport = {port}\n")
        proc = subprocess.run(
            tankd(
                "run",
                "--controller",
                "fixed",
                "--fast",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / "logs"),
                "--socket",
                str(tmp_path / "s.sock"),
            ),
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 2, proc.stderr
    assert f"{table}.port = {port}" in proc.stderr and "in use" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list((tmp_path / "logs").glob("*.mcap"))  # refused before the log and the loop


@pytest.mark.parametrize(
    "args, key",
    [
        (["--live", "localhost"], "--live 'localhost'"),
        (["--live", ":8765"], "--live ':8765'"),
    ],
)
def test_bad_live_flag_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], key: str
) -> None:
    from daemon.cli import main

    code = main(
        ["run", *args, "--log-dir", str(tmp_path / "logs"), "--socket", str(tmp_path / "s")]
    )
    assert code == 2
    assert key in capsys.readouterr().err


@pytest.mark.parametrize(
    "text, key",
    [
        ("[live]\nport = 70000\n", "live.port"),
        ("[live]\nmax_rate_hz = -1.0\n", "live.max_rate_hz"),
        ('[live]\nallow_commands = "yes"\n', "live.allow_commands"),
        ("[live]\nbacklog = 0\n", "live.backlog"),
        ("[metrics]\nport = -1\n", "metrics.port"),
        ("[metrics]\nenable = true\n", "metrics.enable"),
    ],
)
def test_bad_live_and_metrics_keys_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, key: str
) -> None:
    code, err = run_with_config(tmp_path, capsys, text)
    assert code == 2
    assert key in err


def test_live_flag_addresses() -> None:
    from daemon.service.live import apply_live_flag

    cases = {
        "8765": ("127.0.0.1", 8765),
        "0.0.0.0:9000": ("0.0.0.0", 9000),
        "[::1]:8765": ("::1", 8765),
        "localhost:1234": ("localhost", 1234),
    }
    for flag, (host, port) in cases.items():
        table: dict[str, Any] = {"host": "127.0.0.1"}
        apply_live_flag(table, flag)
        assert table == {"enabled": True, "host": host, "port": port}, flag


def test_only_loopback_listeners_go_without_a_warning() -> None:
    from daemon.service.listen import exposure_warning

    for host in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"):
        assert exposure_warning("live", host, 8765) is None, host
    for host in ("0.0.0.0", "::", "192.168.1.10", "rig.example"):
        warning = exposure_warning("metrics", host, 9108)
        assert warning is not None and "metrics.host" in warning and "SSH tunnel" in warning


def test_decimator_keeps_one_stamp_per_interval_and_no_burst_after_a_pause() -> None:
    import random

    from daemon.service.live import Decimator

    rng = random.Random(3)
    period, jitter, pause = 10_000_000, 300_000, 5 * 10**9
    for rate in (1.0, 7.0, 20.0, 33.0):
        dec = Decimator(rate)
        iv = round(1e9 / rate)
        stamps, t = [], 10**9
        for i in range(3000):  # a 100 Hz stream with jitter and one long pause in the middle
            t += period + rng.randint(-jitter, jitter) + (pause if i == 1500 else 0)
            stamps.append(t)
        kept = [s for s in stamps if dec.keep(s)]
        assert (
            kept[0] == stamps[0] and stamps[1500] in kept
        )  # the first stamp, and the first after the pause
        assert dec.dropped == len(stamps) - len(kept)
        for a, b in itertools.pairwise(kept):
            # never two within an interval less one jittered period, never a gap an interval and
            # a period wide
            assert iv - period - 2 * jitter <= b - a < iv + period + 2 * jitter or b - a > pause
        for segment in (stamps[:1500], stamps[1500:]):  # one kept stamp per interval on average
            n = sum(segment[0] <= s <= segment[-1] for s in kept)
            assert abs(n - (segment[-1] - segment[0]) / iv) <= 1.5


def test_the_example_configuration_documents_live_and_metrics() -> None:
    import dataclasses

    from daemon.service.live import LiveSettings
    from daemon.service.prom import MetricsSettings

    data = tomllib.loads((ROOT / "deploy" / "tankd.toml").read_text())
    for table, cls in (("live", LiveSettings), ("metrics", MetricsSettings)):
        assert set(data[table]) == {f.name for f in dataclasses.fields(cls)}, table
        assert data[table]["enabled"] is False and data[table]["host"] == "127.0.0.1"
    # the unit's sandboxing lets the service listen on localhost: no private network, no
    # address deny without localhost allowed, no address families without AF_INET
    directives = [
        line.split("=", 1)
        for line in (ROOT / "deploy" / "tankd.service").read_text().splitlines()
        if "=" in line and not line.startswith("#")
    ]
    unit = {key.strip(): value.strip() for key, value in directives}
    assert unit.get("PrivateNetwork", "no") == "no"
    assert "IPAddressDeny" not in unit or "localhost" in unit.get("IPAddressAllow", "")
    assert "RestrictAddressFamilies" not in unit or "AF_INET" in unit["RestrictAddressFamilies"]
