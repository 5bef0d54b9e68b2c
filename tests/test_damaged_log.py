"""Damaged logs: bytes flipped in real MCAP logs of real ``tankd run --fast`` child processes.

A damaged log is reported as damaged, not as unfinished: replay says which chunk or
section does not read and how many messages are lost, exits 1, and ``--verify`` never
says ok on it; the records of the intact chunks are all read. The reference is the
undamaged file, split into its chunks by the mcap library's own record parser.
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from daemon.logs.read import read_log

# one worker runs this module: its fixtures (the runs of the logs)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("damaged_log")


def run_fast(folder: Path, config: str = "") -> Path:
    """A 60 s fast run of the daemon (the fixed controller) logged in ``folder``; its log."""
    extra: list[str] = []
    if config:
        (folder / "c.toml").write_text(config)
        extra = ["--config", str(folder / "c.toml")]
    cmd = [sys.executable, "-m", "daemon", "run", "--fast", "--duration", "60", *extra]
    cmd += ["--controller", "fixed", "--log-dir", str(folder), "--socket", str(folder / "s.sock")]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "NOTIFY_SOCKET": ""}
    )
    assert proc.returncode == 0, proc.stderr
    (path,) = folder.glob("*.mcap")
    return path


def chunks(data: bytes) -> list[tuple[int, int, list[int]]]:
    """(start, end, step k's) of every chunk record of an undamaged file, in file order."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    (step_channel,) = [c.id for c in summary.channels.values() if c.topic == "/tank/step"]
    out = []
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if opcode == 0x06:
            chunk = next(
                StreamReader(io.BytesIO(data[pos:end]), skip_magic=True, emit_chunks=True).records
            )
            assert isinstance(chunk, Chunk)
            ks = [
                json.loads(m.data)["k"]
                for m in breakup_chunk(chunk, validate_crc=True)
                if isinstance(m, Message) and m.channel_id == step_channel
            ]
            out.append((pos, end, ks))
        pos = end
    return out


def replay(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "daemon", "replay", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="module")
def zstd_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_fast(tmp_path_factory.mktemp("zstd"))


@pytest.fixture(scope="module")
def plain_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("plain")
    return run_fast(folder, '[recorder]\ncompression = "none"\n')


def flipped(data: bytes, at: int, n: int) -> bytes:
    out = bytearray(data)
    for i in range(at, at + n):
        out[i] ^= 0xFF
    return bytes(out)


def hit_chunk(data: bytes, at: int) -> tuple[int, list[int]]:
    """The chunk that holds byte ``at`` (its index) and the step k's of every other chunk."""
    cs = chunks(data)
    (i,) = [j for j, (a, b, _) in enumerate(cs) if a <= at < b]
    return i, [k for j, (_, _, ks) in enumerate(cs) if j != i for k in ks]


@pytest.mark.slow
def test_a_finished_log_with_flipped_bytes_is_damaged_and_never_verified(
    zstd_log: Path, tmp_path: Path
) -> None:
    data = zstd_log.read_bytes()
    intact = replay(str(zstd_log), "--verify", "--json")
    assert intact.returncode == 0 and json.loads(intact.stdout)["verify"]["ok"] is True
    cs = chunks(data)
    at = (cs[len(cs) // 2][0] + cs[len(cs) // 2][1]) // 2 - 100  # 200 bytes amid the file
    damaged_path = tmp_path / "damaged.mcap"
    damaged_path.write_bytes(flipped(data, at, 200))
    i, expected = hit_chunk(data, at)
    log = read_log(damaged_path)
    assert log.complete is True and log.damaged
    assert [s["k"] for s in log.steps] == expected
    lost = len(chunks(data)[i][2])
    assert any(f"the chunk at byte {chunks(data)[i][0]}" in d for d in log.damage)
    proc = replay(str(damaged_path), "--verify", "--json")
    assert proc.returncode == 1, proc.stderr
    assert "damaged log" in proc.stderr and "unfinished" not in proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["verify"]["ok"] is False and "damaged" in doc["verify"]["reason"]
    assert doc["steps"] == len(expected) and lost > 0


@pytest.mark.slow
def test_a_chunk_failing_its_crc_is_damage(plain_log: Path, tmp_path: Path) -> None:
    data = plain_log.read_bytes()
    start, end, _ = chunks(data)[len(chunks(data)) // 2]
    at = (start + end) // 2  # inside the messages: uncompressed, so only the CRC tells
    damaged_path = tmp_path / "crc.mcap"
    damaged_path.write_bytes(flipped(data, at, 8))
    _, expected = hit_chunk(data, at)
    log = read_log(damaged_path)
    assert log.damaged and any("crc" in d.lower() for d in log.damage), log.damage
    assert [s["k"] for s in log.steps] == expected
    proc = replay(str(damaged_path))
    assert proc.returncode == 1 and "damaged log" in proc.stderr


@pytest.mark.slow
def test_a_damaged_summary_is_damage_and_the_chunks_are_all_read(
    zstd_log: Path, tmp_path: Path
) -> None:
    data = zstd_log.read_bytes()
    _, _, summary_start, _, _ = struct.unpack_from("<BQQQI", data, len(data) - 8 - 29)
    damaged_path = tmp_path / "summary.mcap"
    damaged_path.write_bytes(flipped(data, summary_start + 40, 16))
    log = read_log(damaged_path)
    assert log.complete is True and log.damaged
    assert any("summary" in d for d in log.damage)
    assert [s["k"] for s in log.steps] == [k for _, _, ks in chunks(data) for k in ks]


@pytest.mark.slow
def test_an_unfinished_log_with_a_damaged_chunk_says_both(zstd_log: Path, tmp_path: Path) -> None:
    data = zstd_log.read_bytes()
    cs = chunks(data)
    at = (cs[1][0] + cs[1][1]) // 2
    cut = (cs[-2][0] + cs[-2][1]) // 2  # in the middle of the second last chunk
    path = tmp_path / "both.mcap"
    path.write_bytes(flipped(data, at, 50)[:cut])
    log = read_log(path)
    assert log.complete is False and log.damaged
    assert log.cut_offset == cs[-2][0]  # after the last complete chunk's message indexes
    assert [s["k"] for s in log.steps] == [
        k for j, (_, _, ks) in enumerate(cs[:-2]) if j != 1 for k in ks
    ]
    # a cut alone is no damage
    (tmp_path / "cut.mcap").write_bytes(data[:cut])
    cut_log = read_log(tmp_path / "cut.mcap")
    assert not cut_log.damaged and cut_log.cut_offset == cs[-2][0]
    proc = replay(str(path))
    assert proc.returncode == 1 and "unfinished log" in proc.stderr and "damaged" in proc.stderr
