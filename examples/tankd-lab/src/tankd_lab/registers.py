"""The Modbus register map of the lab's I/O unit, one codec for the driver and the simulator.

One block of holding registers (a device whose registers are shared also answers reads of
input registers from the same block):

======  ======  =========================================================================
start   count   content
======  ======  =========================================================================
0       2       pump command (V), IEEE-754 float32, high word first (written)
2       1       pump enable: 1 on, 0 stopped, the safe state (written)
3       1       command sequence, counts the commands modulo 2^16 (written)
8       6       levels H1, H2, H3 (m), three float32, high word first; NaN: a dead sensor
14      1       status bits (:class:`drivers.base.Status`)
15      1       sample sequence, counts the samples modulo 2^16
16      1       1 if the unit advances one period per command (a lock-step simulator), else 0
======  ======  =========================================================================

A command is one write of registers 0..3 (function 16), so that the voltage and the enable
arrive together; a sample is one read of registers 8..16 (function 3).
"""

from __future__ import annotations

import math
import struct

__all__ = [
    "COMMAND",
    "SAMPLE",
    "SAMPLE_COUNT",
    "SIZE",
    "encode_command",
    "decode_command",
    "encode_sample",
    "decode_sample",
]

COMMAND = 0
SAMPLE = 8
SAMPLE_COUNT = 9
SIZE = 20


def _f32(value: float) -> list[int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return [hi, lo]


def _from_f32(hi: int, lo: int) -> float:
    return float(struct.unpack(">f", struct.pack(">HH", hi, lo))[0])


def encode_command(u: float, enabled: bool, seq: int) -> list[int]:
    """Registers 0..3 for pump voltage ``u`` (V), enabled or stopped, command number ``seq``."""
    return [*_f32(u if enabled else 0.0), int(enabled), seq & 0xFFFF]


def decode_command(regs: list[int]) -> tuple[float, bool, int]:
    """``(u, enabled, seq)`` from registers 0..3."""
    return _from_f32(regs[0], regs[1]), bool(regs[2]), regs[3]


def encode_sample(h: list[float], status: int, seq: int, lockstep: bool) -> list[int]:
    """Registers 8..16 for levels ``h`` (m), status bits, sample number and the lock-step flag."""
    out: list[int] = []
    for v in h:
        out += _f32(v)
    return [*out, status & 0xFFFF, seq & 0xFFFF, int(lockstep)]


def decode_sample(regs: list[int]) -> tuple[list[float], int, int, bool]:
    """``(h, status, seq, lockstep)`` from registers 8..16 (a dead sensor's level is NaN)."""
    h = [_from_f32(regs[i], regs[i + 1]) for i in (0, 2, 4)]
    return h, regs[6], regs[7], bool(regs[8])


def dead_channels(h: list[float]) -> tuple[int, ...]:
    """The 1-based channels whose level is not a number."""
    return tuple(i + 1 for i, v in enumerate(h) if not math.isfinite(v))
