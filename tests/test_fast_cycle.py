"""The fast cycle's cheaper forms against the plain ones they replace: the plant clock against
``round(tick * period, 9)``."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from test_loop import REF, Proportional, Sink, fmu_driver

from daemon.config import load_section
from daemon.loop import EXACT_CLOCK_S, ControlLoop, LoopSettings
from daemon.model import PlantParams

P = PlantParams()


def loop_at(fmu_path: Path, period: float) -> ControlLoop:
    settings = load_section(LoopSettings, {"fast": True, "period": period}, "loop")
    drv = fmu_driver(fmu_path, period)
    drv.close()  # the clock needs no plant
    sink = Sink()
    return ControlLoop(drv, Proportional(), P, settings, [(0.0, REF)], sink.record, sink.event)


@pytest.mark.parametrize(
    "period", [0.01, 0.001, 0.0001, 0.02, 0.05, 0.1, 0.3, 1.0, 0.0025, 0.007, 0.123456789, 1 / 300]
)
def test_the_plant_clock_is_round_of_tick_times_period(fmu_path: Path, period: float) -> None:
    """Every tick of the first 20 000, 20 000 drawn up to four times the exact clock's bound and
    the ticks around the bound: the same double as ``round(tick * period, 9)``."""
    loop = loop_at(fmu_path, period)
    bound = round(EXACT_CLOCK_S / period)
    rng = random.Random(14)
    ticks = [*range(20_000), *(rng.randrange(4 * bound) for _ in range(20_000))]
    ticks += range(bound - 1_000, bound + 1_000)
    for tick in ticks:
        loop.tick = tick
        t = loop.plant_time()
        assert t == round(tick * period, 9) and type(t) is float, (period, tick)


def test_the_exact_clock_covers_whole_nanosecond_periods_only(fmu_path: Path) -> None:
    """A period of whole nanoseconds takes the integer form up to the bound; another period
    (1/300 s) takes ``round`` at every tick, and so do the ticks past the bound."""
    assert loop_at(fmu_path, 0.01)._exact_ticks == round(EXACT_CLOCK_S / 0.01)
    assert loop_at(fmu_path, 1 / 300)._exact_ticks == 0
