"""``[recorder]``: where and how the MCAP logs are written, and what a log file is named."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from daemon.config import Section, setting

__all__ = ["RecorderSettings", "WAIT_QUEUE_SIZE", "log_file_name"]

#: the queue's length when the caller waits for room (``when_full = "wait"``, fast mode)
WAIT_QUEUE_SIZE = 512


@dataclass(frozen=True)
class RecorderSettings(Section):
    """The ``[recorder]`` table: where and how the MCAP logs are written (one declaration per
    key below).

    ``rotate_s`` bounds memory: the MCAP writer keeps one index entry per chunk until the file
    is finished, and a chunk is closed every ``flush_interval_s``, so a new file every ten
    minutes bounds that memory in a service that runs for months.
    """

    SECTION = "recorder"

    dir: Path = setting(
        Path("logs"), flag="--log-dir", doc="folder of the MCAP logs (created if missing)"
    )
    queue_size: int = setting(
        8192,
        lo=1,
        allowed="a whole number >= 1",
        doc="records queued before the recorder drops (and counts) them; with "
        'when_full = "wait" (fast mode) at most 512: the caller waits anyway',
    )
    flush_interval_s: float = setting(
        0.5,
        lo=0.0,
        lo_open=True,
        hi=1.0,
        unit="s",
        allowed="a number of seconds in (0, 1.0]: a crash must lose at most 1 s of records",
        doc="a chunk is written at least this often: what a crash can lose (<= 1 s)",
    )
    rotate_bytes: int = setting(
        0,
        lo=0,
        allowed="0 (off) or a size in bytes > 0",
        doc="start a new file at this size (0 = never); SIGHUP rotates too",
    )
    rotate_s: float = setting(
        600.0,
        lo=0.0,
        unit="s",
        allowed="0 (off) or an age in seconds > 0",
        doc="start a new file at this age in s (0 = never): bounds the MCAP index kept in memory",
    )
    compression: Literal["zstd", "lz4", "none"] = setting("zstd", doc='"zstd", "lz4" or "none"')
    chunk_size: int = setting(
        256 * 1024,
        lo=1024,
        allowed="a size in bytes >= 1024",
        doc="a chunk is also closed at this many bytes",
    )
    when_full: Literal["drop", "wait"] = setting(
        "drop", doc='"drop" (the loop never waits) or "wait"; fast mode waits unless set here'
    )
    fsync: bool = setting(
        False,
        doc="fsync at every flush so a power loss keeps what was flushed (a slow disk then "
        "delays the writer)",
    )
    retry_interval_s: float = setting(
        5.0,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="a time in seconds > 0",
        doc="after a write error (disk full, EIO): lost records are counted, a new file tried "
        "this often (s)",
    )


def log_file_name(when: float, pid: int, n: int = 0) -> str:
    """``tankd-YYYYmmddTHHMMSS-<pid>[-N].mcap`` with the UTC time ``when`` (s since the epoch)."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(when))
    return f"tankd-{stamp}-{pid}{f'-{n}' if n else ''}.mcap"
