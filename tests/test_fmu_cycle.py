"""The FMU driver's cycle: one C call or separate calls, the same bits; it keeps the interpreter
lock, and its faults are checked only when due.

The cycle calls the FMI functions without releasing the interpreter lock and looks at the
fault schedule only in the cycles its next due cycle says. The references here are a
second thread that can only run when the cycle lets go of the lock, the fault windows
written out by hand against a faultless run of the same plant, and for the one-call
cycle (``drivers/fmi_cycle.c``) the driver making the same FMI calls one by one
(``c_cycle = false``): whole S1 runs of the daemon must log the same records.
"""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import tankd
from test_fmu_mapping import RIG_TOML

from daemon.logs.read import read_log
from daemon.model import PlantParams
from drivers.base import LinkLost, SensorFault, Status
from drivers.fmi import FmiError
from drivers.fmi_cycle import load_ctypes_cycle, load_cycle
from drivers.fmu import FmuDriver, make
from plant_fmu.build import build_fmu, foreign_source

# one worker runs this module: its fixtures (the foreign FMU, compiled)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("fmu_cycle")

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
        self._running = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop:
            self.count += 1
            if self.count == 10:
                self._running.set()
            time.sleep(0)  # hands the lock back

    def __enter__(self) -> Rival:
        self._thread.start()
        self._running.wait()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop = True
        self._thread.join()


def _rival_turns(cycle: Any, n: int) -> int:
    """How often the rival thread ran during ``n`` calls of ``cycle``."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    try:
        with Rival() as rival:  # it now waits for the lock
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


def open_which(which: str, fmu_path: Path, rig: Path, **table: Any) -> FmuDriver:
    """The project's FMU or TankRig through its mapping."""
    if which == "project":
        return open_driver(fmu_path, **table)
    return open_driver(rig, variables=RIG, **table)


@pytest.mark.parametrize("c_cycle", [True, False], ids=["one-call", "separate"])
@pytest.mark.parametrize("which", ["project", "rig"])
def test_the_cycle_keeps_the_interpreter_lock(
    fmu_path: Path, rig: Path, which: str, c_cycle: bool
) -> None:
    drv = open_which(which, fmu_path, rig, c_cycle=c_cycle)
    assert drv.one_call is c_cycle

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
    """The reference of the test above: a cycle that releases the lock (for a millisecond, so
    that a loaded host's scheduler gets the rival onto a core meanwhile) is seen, far more
    often than the test above allows."""
    assert _rival_turns(lambda k: time.sleep(0.001), 200) >= 20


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


@pytest.mark.parametrize("c_cycle", [True, False], ids=["one-call", "separate"])
def test_faults_act_in_their_windows_and_nowhere_else(fmu_path: Path, c_cycle: bool) -> None:
    n = 200
    faulty = open_driver(fmu_path, faults=FAULTS, c_cycle=c_cycle)
    clean = open_driver(fmu_path, c_cycle=c_cycle)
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


@pytest.mark.parametrize("c_cycle", [True, False], ids=["one-call", "separate"])
def test_a_real_overflow_flag_comes_with_the_levels(fmu_path: Path, c_cycle: bool) -> None:
    """A Real output as the flag (here the pump's flow ``q``): true while non-zero."""
    drv = open_driver(fmu_path, variables={"overflow": "q"}, c_cycle=c_cycle)
    ref = open_driver(fmu_path, variables={"overflow": ""}, c_cycle=c_cycle)  # levels alone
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


# ---------------------------------------------------------------- one C call or separate calls


def _s1_steps(logs: Path) -> list[dict[str, Any]]:
    """The step records of the one log in ``logs``, without their timings (``*_us``)."""
    (path,) = sorted(logs.glob("*.mcap"))
    return [{k: v for k, v in r.items() if not k.endswith("_us")} for r in read_log(path).steps]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["project", "rig"])
def test_one_c_call_and_separate_calls_run_s1_to_the_same_bits(
    fmu_path: Path, rig: Path, tmp_path: Path, which: str
) -> None:
    """Two daemons run S1 in fast mode, one per way of calling the FMU: every record the same
    (levels, inputs, controller and estimator), to the last bit."""
    head = "[driver.fmu]\n" if which == "project" else f'[driver.fmu]\nfmu = "{rig}"\n'
    mapping = "" if which == "project" else RIG_TOML
    procs = {}
    for c_cycle in ("true", "false"):
        cfg = tmp_path / f"{c_cycle}.toml"
        cfg.write_text(f"{head}c_cycle = {c_cycle}\n{mapping}")
        procs[c_cycle] = subprocess.Popen(
            tankd(
                "run",
                "--scenario",
                "S1",
                "--fast",
                "--config",
                str(cfg),
                "--log-dir",
                str(tmp_path / c_cycle),
                "--socket",
                str(tmp_path / f"{c_cycle}.sock"),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    for proc in procs.values():
        _out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        assert "separate FMI calls" not in err  # the one-call cycle was built and used
    one, separate = _s1_steps(tmp_path / "true"), _s1_steps(tmp_path / "false")
    assert len(one) == len(separate) > 20000
    assert one == separate  # floats compared exactly: the same bits
    assert one[-1]["h"] != one[0]["h"]


@pytest.mark.parametrize("c_cycle", [True, False], ids=["one-call", "separate"])
@pytest.mark.parametrize("which", ["project", "rig"])
def test_a_step_the_fmu_refuses_is_a_typed_error_naming_fmi2dostep(
    fmu_path: Path, rig: Path, which: str, c_cycle: bool
) -> None:
    """Both FMUs refuse a communication step of 0 s with status error and a message."""
    drv = open_which(which, fmu_path, rig, c_cycle=c_cycle)
    try:
        for k in range(5):
            drv.read()
            drv.write(u_at(k))
        before = drv.read()
        drv.period = 0.0
        with pytest.raises(FmiError) as info:
            drv.write(0.8)
        assert (info.value.function, info.value.status) == ("fmi2DoStep", 3)
        assert "must be > 0" in str(info.value), info.value
        after = drv.read()  # the plant did not advance
        assert after.seq == before.seq == 5
        np.testing.assert_array_equal(after.h_true, before.h_true)
    finally:
        drv.close()


@pytest.mark.parametrize("cc", ["/nonexistent/cc", "false"], ids=["no-compiler", "failing"])
def test_without_a_working_compiler_the_cycle_makes_separate_calls_after_one_warning(
    fmu_path: Path,
    rig: Path,
    cc: str,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    one = open_driver(rig, variables=RIG)
    assert one.one_call
    monkeypatch.setenv("CC", cc)
    with caplog.at_level(logging.WARNING, logger="drivers.fmi_cycle"):
        fallback = open_driver(rig, variables=RIG)
        again = open_driver(fmu_path)
    warnings = [r.getMessage() for r in caplog.records if r.name == "drivers.fmi_cycle"]
    assert len(warnings) == 1, warnings  # once per process and compiler
    assert "separate FMI calls" in warnings[0] and "\n" not in warnings[0]
    assert not fallback.one_call and not again.one_call
    try:
        for k in range(300):
            a, b = one.read(), fallback.read()
            np.testing.assert_array_equal(a.h, b.h)
            assert a.status == b.status
            one.write(u_at(k))
            fallback.write(u_at(k))
    finally:
        for d in (one, fallback, again):
            d.close()


def _cycle_in_step(a: FmuDriver, b: FmuDriver, n: int) -> None:
    """``n`` cycles of both drivers on the same inputs: the same levels and status bits."""
    for k in range(n):
        ra, rb = a.read(), b.read()
        np.testing.assert_array_equal(ra.h, rb.h)
        assert ra.status == rb.status and ra.seq == rb.seq
        a.write(u_at(k))
        b.write(u_at(k))


@pytest.mark.parametrize("which", ["project", "rig"])
def test_the_extension_module_and_ctypes_make_the_same_cycle(
    fmu_path: Path, rig: Path, which: str
) -> None:
    """The driver's one call is the extension module's (Python's headers are installed here);
    the plain library's ctypes call on a second instance gives the same levels and status
    bits, and the same typed error for a step the FMU refuses."""
    assert type(load_cycle()).__name__ == "builtin_function_or_method"
    ext, plain = open_which(which, fmu_path, rig), open_which(which, fmu_path, rig)
    try:
        assert ext.one_call and plain.one_call and plain._cs is not None
        plain._cs.call = load_ctypes_cycle()
        _cycle_in_step(ext, plain, 300)
        for drv in (ext, plain):
            drv.period = 0.0
            with pytest.raises(FmiError) as info:
                drv.write(0.8)
            assert (info.value.function, info.value.status) == ("fmi2DoStep", 3)
    finally:
        ext.close()
        plain.close()


def test_without_the_extension_module_the_cycle_calls_through_ctypes_after_one_warning(
    fmu_path: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A compiler that refuses the extension module's build (as one without Python's headers
    would) and builds the plain library: one warning, and the ctypes call makes the same
    cycle as the extension module's."""
    cc = tmp_path / "cc-without-python"
    cc.write_text(
        '#!/bin/sh\ncase "$*" in *-DTANKD_PYTHON*) echo "Python.h: not here" >&2; exit 1;; esac\n'
        'exec gcc "$@"\n'
    )
    cc.chmod(0o755)
    one = open_driver(fmu_path)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("TANKD_FMU_DIR", str(tmp_path / "out"))  # this compiler's library
    with caplog.at_level(logging.WARNING, logger="drivers.fmi_cycle"):
        fallback, again = open_driver(fmu_path), open_driver(fmu_path)
    warnings = [r.getMessage() for r in caplog.records if r.name == "drivers.fmi_cycle"]
    assert len(warnings) == 1, warnings  # once per process and compiler
    assert "through ctypes" in warnings[0] and "Python.h: not here" in warnings[0]
    assert (
        fallback._cs is not None
        and type(fallback._cs.call).__name__ != "builtin_function_or_method"
    )
    try:
        _cycle_in_step(one, fallback, 300)
    finally:
        for d in (one, fallback, again):
            d.close()


@pytest.mark.parametrize("c_cycle", [True, False], ids=["one-call", "separate"])
@pytest.mark.parametrize("which", ["project", "rig"])
def test_levels_the_fmu_cannot_give_after_a_step_fail_the_next_read(
    fmu_path: Path, rig: Path, which: str, c_cycle: bool
) -> None:
    """The step succeeded, so ``write`` returns and the plant's clock advances; ``read`` then
    raises the typed error naming fmi2GetReal, with the FMU's message. (The FMU is made to
    fail by a value reference it does not know, put into the cycle's prepared references.)"""
    drv = open_which(which, fmu_path, rig, c_cycle=c_cycle)
    try:
        drv.read()
        drv.write(0.8)
        refs = drv._session.buf.out_refs.vr
        good, refs[2] = refs[2], 999
        drv.write(0.8)
        for _ in range(2):  # it stays failed: no stale levels
            with pytest.raises(FmiError) as info:
                drv.read()
            assert (info.value.function, info.value.status) == ("fmi2GetReal", 3)
            assert "999" in str(info.value), info.value
        with pytest.raises(FmiError, match="fmi2GetReal"):
            drv.levels  # noqa: B018 - the property's read is the test
        refs[2] = good
        if which == "rig":  # TankRig is in its error state now and refuses the next input
            with pytest.raises(FmiError, match="fmi2SetReal"):
                drv.write(0.8)
        else:  # the project's FMU goes on
            drv.write(0.8)
            assert drv.read().seq == 3  # the failed cycle's step counted
    finally:
        drv.close()
