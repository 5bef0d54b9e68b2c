"""The fast cycle's cheaper forms against the plain ones they replace: the plant clock against
``round(tick * period, 9)``, and the logged estimate against a second estimator driven by
hand with the logged measurements and inputs."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from test_loop import REF, Proportional, Sink, fmu_driver, run_fast

from daemon.config import load_section
from daemon.control.registry import make_controller
from daemon.estimation import _estimator_jit as jit
from daemon.estimation.estimator import EstimatorKind, EstimatorSettings, make_estimator
from daemon.estimation.offset_free import with_estimator
from daemon.model import PlantParams, setpoint_from_spec
from daemon.rt.loop import ControlLoop
from daemon.rt.settings import LoopSettings
from daemon.rt.ticks import EXACT_CLOCK_S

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


@pytest.mark.parametrize("kind", ["ekf", "lowpass"])
def test_the_logged_estimate_is_the_state_after_each_correction(fmu_path: Path, kind: str) -> None:
    """A noisy run on a plant with a weaker pump and a set point change, re-designs included:
    each step's ``h_est`` and ``d_est`` are, to the bit, the state of a second estimator of
    the same kind corrected with that step's logged levels (and predicted with the logged
    applied voltage after it)."""
    settings = EstimatorSettings(kind=EstimatorKind(kind))
    first, second = setpoint_from_spec("H1=0.10", P), setpoint_from_spec("H1=0.12", P)
    inner = make_controller("ADP-2", {}, P)
    for ref in (first, second):
        inner.prepare(ref)
    ctl = with_estimator(inner, settings, P, 0.01, 0.34)
    _, sink, _ = run_fast(
        fmu_path,
        ctl,
        20.0,
        setpoints=[(0.0, first), (10.0, second)],
        noise_std=0.001,
        h0=list(first.h),
        plant={"kq": P.kq * 0.9},
    )
    hand = make_estimator(settings, P, 0.01)
    assert hand is not None
    cfg, out = np.zeros(jit.N_CFG), np.zeros(jit.N_OUT)  # the state's correction needs neither
    assert len(sink.steps) == 2000
    for rec in sink.steps:
        hand.cycle(cfg, np.array(rec["h"]), out)
        assert rec["h_est"] == list(hand.levels()), rec["k"]
        assert rec["d_est"] == list(hand.disturbances()), rec["k"]
        hand.predict(0.0 if rec["u"] is None else rec["u"])
    assert sink.steps[-1]["h_est"] != sink.steps[0]["h_est"]
