"""A write error's outage: what the recorder lost while the disk refused the log, and the
``dropped`` event that opens the next file once it accepts it again."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Outage"]


@dataclass
class Outage:
    """A period in which the disk refused the log (monotonic times ``since``, ``next_retry``).

    ``steps`` and ``events`` count the records lost, ``t_first`` and ``t_last`` the plant
    times of the first and last lost step.
    """

    error: str
    since: float
    next_retry: float
    steps: int = 0
    events: int = 0
    t_first: Any = None
    t_last: Any = None

    @property
    def lost(self) -> int:
        return self.steps + self.events

    def lose_step(self, t: Any) -> None:
        """A step at plant time ``t`` that arrived while the disk refused it."""
        self.steps += 1
        self.t_first = t if self.t_first is None else self.t_first
        self.t_last = t

    def lose_event(self) -> None:
        """An event that arrived while the disk refused it."""
        self.events += 1

    def resumed_event(self, file_name: str, total: int, now: float) -> dict[str, Any]:
        """The ``dropped`` event of the file ``file_name`` that ends the outage at ``now``:
        how many records were lost, between which plant times and why (``total``: every
        record not in the log so far)."""
        lost = self.lost
        return {
            "kind": "dropped",
            "t": self.t_first,
            "message": f"{lost} record(s) lost to a write error ({self.error}) "
            f"between t={self.t_first} and "
            f"t={self.t_last} s; logging resumed in {file_name}",
            "count": lost,
            "total": total,
            "steps": self.steps,
            "events": self.events,
            "cause": self.error,
            "t_first": self.t_first,
            "t_last": self.t_last,
            "outage_s": round(now - self.since, 3),
        }
