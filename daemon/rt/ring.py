"""A single-producer, single-consumer ring of messages in shared memory.

The real-time loop process is the producer: each step record, event and notice it hands
to the service is encoded into one fixed-size slot of a :mod:`multiprocessing.shared_memory`
block; the service process is the consumer and drains the ring on its event loop. The
producer never waits: when every slot is still unread, the message is dropped and counted
(by kind, in the header), as the recorder's own queue counts what it drops. A lock-step
run (virtual time in the loop process) may wait for space instead (:meth:`Ring.put` with
``wait``), since nothing is late there.

Layout: a header of int64 words (the write and read indices, the drop counters and the
loop's counters that the service reads without a message: cycles done, ticks, overruns,
skipped ticks, the spin; the service's: whether it still runs, the commands it has sent),
then ``slots`` slots of ``slot_size`` bytes, each a 4-byte length, a codec byte and the
message. Each index is written by one side only, and a slot is written before the
index that publishes it (an aligned 8-byte store; on x86-64 stores are seen in program
order). Messages are tuples of plain values, encoded with :mod:`marshal` (exact floats,
a few microseconds) or :mod:`pickle` for what marshal cannot encode.

The producer runs once per cycle of the real-time loop, after a sleep that leaves its
caches cold, so :meth:`Ring.put` does the least it can: the header's words through a
plain ``memoryview`` (not numpy's scalar indexing), marshal's format 2 (format 3 and later
track every shared object in a table, which costs about as much again and which plain
records do not need), the slot's length and codec byte in one ``pack_into`` and the
message in one copy. The loop's side touches every page of the block once as it
attaches, so that no cycle takes the page fault of a slot's first use.
"""

from __future__ import annotations

import marshal
import os
import pickle
import struct
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from typing import Any

import numpy as np

__all__ = ["Ring", "HEADER_WORDS", "W", "R", "DROPPED_STEPS", "DROPPED_OTHER", "CYCLES", "SENT"]

#: header words: write index, read index, drops (steps, other messages), the loop's counters,
#: whether the service still runs, and the commands the service has sent through its pipe
#: (counted before each is sent: the loop asks the pipe only while it has received fewer)
W, R, DROPPED_STEPS, DROPPED_OTHER, CYCLES, TICK = range(6)
OVERRUNS, SKIPPED, SPIN_NS, ALIVE, SENT = range(6, 11)
HEADER_WORDS = 16
_HEADER_BYTES = HEADER_WORDS * 8
_LEN = 4
#: the first byte of an encoded message: which codec wrote it
_MARSHAL, _PICKLE = 0x6D, 0x70
#: marshal's format: 2 has exact binary floats and no table of shared objects (see above)
_MARSHAL_VERSION = 2
#: a slot's start: the length of what follows (codec byte and message), the codec byte
_SLOT_HEAD = struct.Struct("<IB")
#: the page size the loop's side touches the block by
_PAGE = 4096
#: the producer's poll interval while a lock-step run waits for space (s)
_WAIT_S = 0.0005


class Ring:
    """One ring over a shared-memory block: :meth:`create` it in the service, :meth:`attach`
    to it by name in the loop process."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool, parent: int = 0) -> None:
        self.shm = shm
        self.owner = owner
        #: the consumer's pid, on the producer's side (a lock-step wait ends if it is gone)
        self._parent = parent
        self.header: np.ndarray[Any, np.dtype[np.int64]] = np.ndarray(
            (HEADER_WORDS,), np.int64, shm.buf, 0
        )
        self.slots = int(self.header[HEADER_WORDS - 2])
        self.slot_size = int(self.header[HEADER_WORDS - 1])
        self._buf: memoryview = shm.buf  # type: ignore[assignment]  # None only once closed
        #: the header's words as a plain memoryview: the producer's every-cycle reads and
        #: writes (numpy's scalar indexing costs about twice as much)
        self.words = self._buf[:_HEADER_BYTES].cast("q")

    @classmethod
    def create(cls, slots: int, slot_size: int) -> Ring:
        """A new zeroed ring of ``slots`` slots of ``slot_size`` bytes (the service's side)."""
        shm = shared_memory.SharedMemory(create=True, size=_HEADER_BYTES + slots * slot_size)
        header: np.ndarray[Any, np.dtype[np.int64]] = np.ndarray(
            (HEADER_WORDS,), np.int64, shm.buf, 0
        )
        header[:] = 0
        header[HEADER_WORDS - 2], header[HEADER_WORDS - 1] = slots, slot_size
        header[ALIVE] = 1
        del header
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str, parent: int) -> Ring:
        """The ring ``name`` created by the other process, ``parent`` (the loop's side). The
        creator alone unlinks it (a spawned process shares its creator's resource tracker,
        which unlinks the block if both die)."""
        ring = cls(shared_memory.SharedMemory(name=name), owner=False, parent=parent)
        ring._touch()
        return ring

    def _touch(self) -> None:
        """Map every page of the block into this process now (a write of a byte of each, as
        it is), so that the producer's first pass over the slots takes no page fault."""
        buf = self._buf
        for off in range(0, len(buf), _PAGE):
            buf[off] = buf[off]

    @property
    def name(self) -> str:
        return self.shm.name

    # ---------------------------------------------------------------- the producer

    def put(self, message: tuple[Any, ...], step: bool = False, wait: bool = False) -> bool:
        """Append ``message``; False (and counted) when the ring is full or the message is
        larger than a slot. With ``wait`` a full ring is waited on instead (lock-step runs)."""
        words = self.words
        w = words[W]
        while w - words[R] >= self.slots:
            if not wait or not words[ALIVE] or os.getppid() != self._parent:
                words[DROPPED_STEPS if step else DROPPED_OTHER] += 1
                return False
            time.sleep(_WAIT_S)
        try:
            data, codec = marshal.dumps(message, _MARSHAL_VERSION), _MARSHAL
        except ValueError:  # a type marshal does not know (an enum, a dataclass)
            data, codec = pickle.dumps(message, pickle.HIGHEST_PROTOCOL), _PICKLE
        n = len(data) + 1  # the codec byte and the message
        if n + _LEN > self.slot_size:
            words[DROPPED_STEPS if step else DROPPED_OTHER] += 1
            return False
        off = _HEADER_BYTES + (w % self.slots) * self.slot_size
        buf = self._buf
        _SLOT_HEAD.pack_into(buf, off, n, codec)
        buf[off + _LEN + 1 : off + _LEN + n] = data
        words[W] = w + 1  # publishes the slot
        return True

    # ---------------------------------------------------------------- the consumer

    def drain(self) -> Iterator[tuple[Any, ...]]:
        """The messages written since the last drain, oldest first (each slot is released as
        soon as it is decoded)."""
        header, buf = self.header, self._buf
        r, w = int(header[R]), int(header[W])
        while r < w:
            off = _HEADER_BYTES + (r % self.slots) * self.slot_size
            n = int.from_bytes(buf[off : off + _LEN], "little")
            data = bytes(buf[off + _LEN : off + _LEN + n])
            r += 1
            header[R] = r
            yield marshal.loads(data[1:]) if data[0] == _MARSHAL else pickle.loads(data[1:])

    def pending(self) -> int:
        """Messages written and not yet drained."""
        return int(self.header[W]) - int(self.header[R])

    def close(self) -> None:
        """Unmap the block (and unlink it, on the creator's side)."""
        del self.header
        self.words.release()
        del self.words
        del self._buf
        self.shm.close()
        if self.owner:
            self.shm.unlink()
