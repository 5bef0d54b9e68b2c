"""The FMU driver's cycle: it keeps the interpreter lock, and its faults are checked only when due.

The cycle calls the FMI functions without releasing the interpreter lock and looks at the
fault schedule only in the cycles its next due cycle says. The references here are a
second thread that can only run when the cycle lets go of the lock, and the fault
windows written out by hand against a faultless run of the same plant.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.model import PlantParams
from drivers.base import LinkLost, SensorFault, Status
from drivers.fmu import FmuDriver, make
from plant_fmu.build import build_fmu, foreign_source

P = PlantParams()
START = [0.03, 0.05, 0.05]
RIG = {  # TankRig's mapping (as in test_fmu_mapping.py)
    "levels": [{"name": n, "scale": 0.01} for n in ("level_top", "level_mid", "level_bottom")],
    "input": {"name": "duty", "scale": 0.01},
    "overflow": "spilling",
    "start_levels": [
        {"name": f"{n}_start", "scale": 0.01} for n in ("level_top", "level_mid", "level_bottom")
    ],
}


def open_driver(fmu_path: Path, **table: Any) -> FmuDriver:
    drv = make({"fmu": str(fmu_path), "h0": START, **table}, P)
    drv.period = 0.01
    drv.open()
    return drv


def u_at(k: int) -> float:
    return 0.75 + 0.1 * math.sin(k / 40.0)


class Rival:
    """A thread that counts while it holds the interpreter lock and hands it back at once.

    With a long switch interval it can run only when the main thread releases the lock
    itself (a blocking call, or a ctypes call that releases it).
    """

    def __init__(self) -> None:
        self.count = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop:
            self.count += 1
            time.sleep(0)  # hands the lock back

    def __enter__(self) -> Rival:
        self._thread.start()
        while self.count < 10:
            time.sleep(0.001)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop = True
        self._thread.join()


def _rival_turns(cycle: Any, n: int) -> int:
    """How often the rival thread ran during ``n`` calls of ``cycle``."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    try:
        with Rival() as rival:
            time.sleep(0.01)  # the rival now waits for the lock
            before = rival.count
            for k in range(n):
                cycle(k)
            after = rival.count
    finally:
        sys.setswitchinterval(old)
    return after - before


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """TankRig.fmu, the foreign FMU (levels in cm, the input a duty, a Boolean flag)."""
    return build_fmu(foreign_source(), tmp_path_factory.mktemp("rig"))


@pytest.mark.parametrize("which", ["project", "rig"])
def test_the_cycle_keeps_the_interpreter_lock(fmu_path: Path, rig: Path, which: str) -> None:
    drv = open_driver(fmu_path) if which == "project" else open_driver(rig, variables=RIG)

    def cycle(k: int) -> None:
        drv.read()
        drv.write(u_at(k))

    try:
        turns = _rival_turns(cycle, 500)
    finally:
        drv.close()
    # 500 cycles of getReal, getBoolean, setReal and doStep: 2000 FMI calls, and the rival
    # got in at most once or twice (a forced switch already asked for when the test began)
    assert turns <= 2, turns


def test_a_call_that_releases_the_lock_lets_the_rival_run() -> None:
    """The reference of the test above: a cycle that releases the lock is seen."""
    assert _rival_turns(lambda k: time.sleep(0), 200) >= 100


FAULTS = [
    {"kind": "bias", "channel": 1, "value": 0.004, "start_cycle": 20, "cycles": 15},
    {"kind": "stuck", "channel": 2, "start_s": 0.5, "duration_s": 0.3},  # cycles 50..79
    {"kind": "stuck", "channel": 2, "start_cycle": 120, "cycles": 10},  # latches anew
    {"kind": "nan", "channel": 3, "start_cycle": 60, "cycles": 5},
    {"kind": "dead", "channel": 3, "start_cycle": 90, "cycles": 3},
    {"kind": "step_fail", "start_cycle": 140, "cycles": 2},
    {"kind": "bias", "channel": 3, "value": -0.002, "start_cycle": 170},  # to the end
]


def _expected(k: int, truth: np.ndarray, latched: dict[int, float]) -> np.ndarray:
    """The measurement of cycle ``k`` from the true levels, the windows written out by hand."""
    h = truth.copy()
    if 20 <= k < 35:
        h[0] += 0.004
    if 50 <= k < 80 or 120 <= k < 130:
        first = 50 if k < 80 else 120
        h[1] = latched.setdefault(first, float(truth[1]) if k == first else math.nan)
    if 60 <= k < 65 or 90 <= k < 93:
        h[2] = math.nan
    if k >= 170:
        h[2] += -0.002
    return h


def test_faults_act_in_their_windows_and_nowhere_else(fmu_path: Path) -> None:
    n = 200
    faulty = open_driver(fmu_path, faults=FAULTS)
    clean = open_driver(fmu_path)
    latched: dict[int, float] = {}
    steps = 0
    try:
        for k in range(n):
            truth = clean.levels
            if 90 <= k < 93:
                with pytest.raises(SensorFault, match="H3") as info:
                    faulty.read()
                assert info.value.reading is not None
                got = info.value.reading
            else:
                got = faulty.read()
            np.testing.assert_array_equal(got.h_true, truth)
            np.testing.assert_array_equal(got.h, _expected(k, truth, latched))
            assert got.seq == steps
            if 140 <= k < 142:
                with pytest.raises(LinkLost, match="injected"):
                    faulty.write(u_at(k))
                continue  # the plant did not advance: neither does the reference
            faulty.write(u_at(k))
            clean.write(u_at(k))
            steps += 1
    finally:
        faulty.close()
        clean.close()
    assert steps == n - 2


def test_a_real_overflow_flag_comes_with_the_levels(fmu_path: Path) -> None:
    """A Real output as the flag (here the pump's flow ``q``): true while non-zero."""
    drv = open_driver(fmu_path, variables={"overflow": "q"})
    ref = open_driver(fmu_path, variables={"overflow": ""})  # no flag: levels alone
    try:
        for k in range(60):
            got, want = drv.read(), ref.read()
            np.testing.assert_array_equal(got.h, want.h)
            pumping = k > 0 and k % 20 < 10  # below the dead zone (0 V) the pump gives nothing
            assert bool(got.status & Status.OVERFLOW) == pumping, k
            assert not want.status & Status.OVERFLOW
            for d in (drv, ref):
                if k % 20 < 9 or k % 20 == 19:
                    d.write(0.8)
                else:
                    d.stop()
    finally:
        drv.close()
        ref.close()
