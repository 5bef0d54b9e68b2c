"""How a run of the loop ends: its exit code and reason, and the :class:`RunResult` it returns.

The exit codes are the service's too (``tankd run`` exits with the loop's, and the service
ends with :data:`EXIT_FAULT` when the loop process dies), so they are declared once, here,
below both; :func:`ending` is the one rule that turns how the loop stopped into a code and
a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["EXIT_OK", "EXIT_ERROR", "EXIT_FAULT", "RunResult", "ending"]

#: the duration was reached or a stop was asked for
EXIT_OK = 0
#: an unexpected error in the loop (a controller or driver bug): pump stopped, log finished
EXIT_ERROR = 1
#: a plant fault that persisted past ``fault_timeout_s``: pump stopped, log finished
EXIT_FAULT = 3


def ending(
    error: BaseException | None, fatal: str | None, stop_reason: str | None
) -> tuple[int, str, str | None]:
    """The exit code, the reason and the ``problem`` of the run's last ``fault`` event (None:
    the run ended without one), from the loop's ``error`` (a controller or driver bug), the
    interlocks' ``fatal`` fault and the ``stop_reason`` asked for, in that order."""
    if error is not None:
        return EXIT_ERROR, f"error: {type(error).__name__}: {error}", "error"
    if fatal is not None:
        return EXIT_FAULT, fatal, "timeout"
    if stop_reason is not None:
        return EXIT_OK, stop_reason, None
    return EXIT_OK, "duration reached", None


@dataclass
class RunResult:
    """What a run did: its end, the statistics and the metrics for the summary."""

    exit_code: int
    reason: str
    steps: int
    overruns: int
    skipped_ticks: int
    lateness: dict[str, float]
    compute: dict[str, float]
    metrics: dict[str, Any]
    wall_s: float
    plant_s: float
    #: CPU time of the whole process (all threads) while the loop ran (s)
    cpu_s: float = 0.0
    #: the driver's read plus write per cycle (µs percentiles)
    io: dict[str, float] | None = None
    #: the driver's read, and its write (or stop), per cycle (µs percentiles)
    read: dict[str, float] | None = None
    write: dict[str, float] | None = None
    #: the spin at the end of the run (µs; learned unless ``loop.spin_us`` fixes it), None off
    #: the thread tick
    spin_us: float | None = None
    #: rehearsals of the compute run and skipped (too late for their budget) before the
    #: deadlines (``loop.warm``); None when none were asked for
    rehearsals: int | None = None
    rehearsals_skipped: int | None = None
    #: the rehearsal's learned budget at the end of the run (µs), None without rehearsals
    rehearsal_budget_us: float | None = None

    @property
    def cpu_percent(self) -> float:
        """CPU use of the process during the run, in % of one core."""
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else math.nan
