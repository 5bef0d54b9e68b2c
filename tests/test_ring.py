"""The shared-memory ring between the loop process and the service, against a plain list as
the reference model: what goes in comes out in order and exact, what does not fit is
counted and never blocks the producer; a producer in another process (spawn) included."""

from __future__ import annotations

import multiprocessing
import os
import time
from typing import Any

from daemon.rt.ring import DROPPED_OTHER, DROPPED_STEPS, Ring


def _messages(n: int) -> list[tuple[Any, ...]]:
    """Steps with awkward floats, and events that marshal cannot encode (a set of enums)."""
    from daemon.rt.interlocks import Interlock

    out: list[tuple[Any, ...]] = []
    for i in range(n):
        if i % 5 == 4:
            out.append(("e", "interlock", f"event {i}", {"state": Interlock.HOLD}))
        else:
            out.append(("s", {"k": i, "t": i * 0.01, "h": [0.1 + i * 1e-17, None, 1 / 3]}))
    return out


def test_what_fits_comes_out_in_order_and_the_rest_is_counted() -> None:
    ring = Ring.create(slots=8, slot_size=256)
    producer = Ring.attach(ring.name, os.getpid())
    try:
        sent = _messages(12)
        kept = [m for m in sent if producer.put(m, step=m[0] == "s")]
        assert kept == sent[:8]  # full after 8: never waited
        lost = sent[8:]
        assert int(ring.header[DROPPED_STEPS]) == sum(m[0] == "s" for m in lost)
        assert int(ring.header[DROPPED_OTHER]) == sum(m[0] == "e" for m in lost)
        assert list(ring.drain()) == kept
        # drained slots are free again; a message larger than a slot is refused and counted
        assert producer.put(("s", {"k": 99}), step=True)
        assert not producer.put(("e", "big", "x" * 300, {}))
        assert int(ring.header[DROPPED_OTHER]) == sum(m[0] == "e" for m in lost) + 1
        assert list(ring.drain()) == [("s", {"k": 99})]
    finally:
        producer.close()
        ring.close()


def _produce(name: str, parent: int, n: int) -> None:
    ring = Ring.attach(name, parent)
    for m in _messages(n):
        ring.put(m, step=m[0] == "s", wait=True)  # lock step: waits for room, drops nothing
    ring.close()


def test_a_producer_in_another_process_in_lock_step_loses_nothing() -> None:
    ring = Ring.create(slots=16, slot_size=256)
    try:
        ctx = multiprocessing.get_context("spawn")
        proc = ctx.Process(target=_produce, args=(ring.name, os.getpid(), 500))
        proc.start()
        got: list[tuple[Any, ...]] = []
        while len(got) < 500:
            got.extend(ring.drain())
            time.sleep(0.001)  # a poll, as the service drains
            assert proc.exitcode in (None, 0)
        proc.join()
        assert got == _messages(500)
        assert int(ring.header[DROPPED_STEPS]) == int(ring.header[DROPPED_OTHER]) == 0
    finally:
        ring.close()
