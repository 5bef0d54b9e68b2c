"""The rig's sensors and pump drive around the FMU plant (``[driver.fmu.sensor]``,
``[driver.fmu.pump]``), each against a reference of its own: a brute-force ADC, the levels
a period apart, the lag's ODE integrated by scipy, the volume balance of the plant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from test_plant_clock import integrate_over_log, plant_md_rates

from daemon.config import ConfigError
from daemon.model import PlantParams
from daemon.model.noise import MeasurementNoise
from drivers.fmu import FmuDriver, make
from drivers.rig_io import PumpLag, quantise

P = PlantParams()
TS = 0.01
H0 = [0.10, 0.17, 0.18]


def open_driver(fmu_path: Path, **table: Any) -> FmuDriver:
    drv = make({"fmu": str(fmu_path), "h0": H0, **table}, P)
    drv.period = TS
    drv.open()
    return drv


def run(drv: FmuDriver, u: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Readings and true levels of one cycle per command."""
    h, h_true = [], []
    for v in u:
        r = drv.read()
        h.append(r.h)
        h_true.append(r.h_true)
        drv.write(v)
    return np.array(h), np.array(h_true)


def test_the_adc_gives_the_nearest_code_clipped_to_its_range() -> None:
    bits, full = 6, 0.35
    codes = np.arange(1 << bits) * full / (1 << bits)
    h = np.concatenate([np.linspace(-0.02, 0.4, 1001), [0.0, codes[5], full]])
    got = quantise(h, bits, full)
    nearest = codes[np.argmin(np.abs(h[:, None] - codes[None, :]), axis=1)]  # brute force
    assert np.allclose(got, nearest, rtol=0, atol=1e-15)


def test_the_sensor_chain_is_offset_noise_adc_then_delay(fmu_path: Path) -> None:
    sensor = {"bits": 10, "delay_cycles": 2, "bias_m": [0.001, -0.0005, 0.0]}
    drv = open_driver(fmu_path, sensor=sensor, noise_std=5e-4, noise_seed=11)
    try:
        h, h_true = run(drv, [0.9] * 40)
    finally:
        drv.close()
    # the reference: the same noise stream, one draw per plant period from the start
    noise = MeasurementNoise(5e-4, 11)
    measured = [
        quantise(ht + np.array(sensor["bias_m"]) + noise.sample(), 10, P.hmax) for ht in h_true
    ]
    for k in range(40):
        assert np.array_equal(h[k], measured[max(k - 2, 0)]), k


def test_noise_before_the_adc_dithers_it() -> None:
    # a constant level between two codes: without noise every reading is one code; with noise
    # before the ADC the readings' mean finds the level to well within a code
    lsb = P.hmax / 1024
    level = 0.10
    noise = MeasurementNoise(5e-4, 4)
    readings = np.array(
        [quantise(np.full(3, level) + noise.sample(), 10, P.hmax) for _ in range(4000)]
    )
    assert abs(float(np.mean(readings)) - level) < 0.1 * lsb
    assert abs(float(quantise(np.array([level]), 10, P.hmax)[0]) - level) > 0.2 * lsb


def test_the_pump_lag_pumps_what_its_ode_pumps() -> None:
    tau = 0.3
    lag = PumpLag(tau, TS)
    commands = [0.9] * 30 + [0.6] * 30 + [0.0] * 20
    means = [lag.step(u) for u in commands]
    # the reference: dv/dt = (u - v) / tau and its integral over each period, by scipy
    v, ref = 0.0, []
    for u in commands:
        sol = solve_ivp(
            lambda _t, x, u=u: [(u - x[0]) / tau, x[0]], (0, TS), [v, 0.0], rtol=1e-12, atol=1e-14
        )
        v = sol.y[0, -1]
        ref.append(sol.y[1, -1] / TS)
    assert np.allclose(means, ref, rtol=0, atol=1e-10)
    assert lag.speed == pytest.approx(v, abs=1e-10)


def test_a_running_start_holds_the_first_command_and_lags_the_changes() -> None:
    running, at_rest = PumpLag(0.3, TS, running=True), PumpLag(0.3, TS)
    assert [running.step(0.75) for _ in range(3)] == [0.75] * 3
    assert at_rest.step(0.75) < 0.75 * TS / 0.3  # spinning up from rest
    after = running.step(0.9)
    assert 0.75 < after < 0.9 and after == pytest.approx(PumpLag(0.3, TS).step(0.15) + 0.75)


def _with_lag(u: list[float], tau: float) -> np.ndarray:
    """The reference: the plant's balances with the pump's speed as a fourth state,
    dv/dt = (u - v) / tau, solved by scipy; the levels at the start of every period."""

    def rates(_t: float, x: np.ndarray, uk: float) -> list[float]:
        return [*plant_md_rates(x[:3], x[3], P), (uk - x[3]) / tau]

    x = np.array([*H0, 0.0])
    out = []
    for uk in u:
        out.append(x[:3].copy())
        sol = solve_ivp(rates, (0, TS), x, args=(uk,), method="DOP853", rtol=1e-12, atol=1e-14)
        x = sol.y[:, -1]
    return np.array(out)


def test_a_lagged_pump_is_the_plant_with_the_pumps_speed_as_a_state(fmu_path: Path) -> None:
    u = [0.9] * 200 + [0.6] * 200
    direct = open_driver(fmu_path)
    lagged = open_driver(fmu_path, pump={"tau_s": 0.3})
    try:
        _, h_direct = run(direct, u)
        _, h_lagged = run(lagged, u)
    finally:
        direct.close()
        lagged.close()
    # the true levels are the FMU's own: the lag is of the pump, not of the level readings
    assert np.max(np.abs(h_lagged - _with_lag(u, 0.3))) < 1e-5
    assert np.max(np.abs(h_direct - h_lagged)) > 1e-3  # the lag is no small effect
    assert (
        np.max(np.abs(h_direct - integrate_over_log(TS * np.arange(400), u, h_direct[0], P))) < 1e-6
    )


def test_sensor_and_pump_tables_off_are_the_plain_driver_bit_for_bit(fmu_path: Path) -> None:
    u = [0.9] * 50 + [0.7] * 50
    plain = open_driver(fmu_path, noise_std=5e-4, noise_seed=3)
    off = open_driver(
        fmu_path,
        noise_std=5e-4,
        noise_seed=3,
        sensor={"bits": 0, "range_m": 0.0, "delay_cycles": 0, "bias_m": [0.0, 0.0, 0.0]},
        pump={"tau_s": 0.0},
    )
    try:
        a, at = run(plain, u)
        b, bt = run(off, u)
    finally:
        plain.close()
        off.close()
    assert np.array_equal(a, b) and np.array_equal(at, bt)


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"sensor": {"bits": 40}}, ["driver.fmu.sensor.bits = 40", "1..24 bits", "bits = 10"]),
        ({"sensor": {"bits": 10.5}}, ["driver.fmu.sensor.bits", "whole number"]),
        ({"sensor": {"range_m": -1.0}}, ["driver.fmu.sensor.range_m = -1.0", "range_m = 0.4"]),
        ({"sensor": {"delay_cycles": -2}}, ["driver.fmu.sensor.delay_cycles = -2", "0..1000"]),
        ({"sensor": {"bias_m": [0.0, 0.5, 0.0]}}, ["driver.fmu.sensor.bias_m", "-0.1 .. 0.1"]),
        ({"sensor": {"bias_m": [0.0, 0.0]}}, ["driver.fmu.sensor.bias_m", "exactly 3 values"]),
        ({"sensor": {"bit": 10}}, ["driver.fmu.sensor.bit", "allowed keys", "bits"]),
        ({"pump": {"tau_s": -0.3}}, ["driver.fmu.pump.tau_s = -0.3", "tau_s = 0.3"]),
    ],
)
def test_bad_sensor_and_pump_values_name_key_value_range_and_fix(
    fmu_path: Path, table: dict[str, Any], words: list[str]
) -> None:
    with pytest.raises(ConfigError) as exc:
        make({"fmu": str(fmu_path), **table}, P)
    for word in words:
        assert word in str(exc.value), (word, str(exc.value))


#: the rig of the goal: a 10-bit ADC, two periods of delay, a 0.3 s pump lag (S3's 0.5 mm noise);
#: S3 starts at an equilibrium, so the pump is running at the start, and the estimator is told
#: that the model's parameters are known to 1 % (they are: the FMU runs [plant]), not 10 %
RIG_S3 = """\
[driver.fmu.sensor]
bits = 10
delay_cycles = 2
[driver.fmu.pump]
tau_s = 0.3
running_start = true
[estimator]
p0_param = 0.01
"""


@pytest.mark.slow
def test_s3_holds_h1_within_half_a_millimetre_on_a_quantised_delayed_lagged_rig(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from daemon.cli import main as cli_main
    from daemon.logs.read import read_log

    cfg = tmp_path / "rig.toml"
    cfg.write_text(RIG_S3)
    code = cli_main(
        [
            "run",
            *("--plant", "fmu", "--scenario", "S3", "--fast", "--config", str(cfg)),
            *("--log-dir", str(tmp_path), "--socket", str(tmp_path / "s.sock")),
        ]
    )
    assert code == 0, capsys.readouterr().err
    (path,) = tmp_path.glob("*.mcap")
    steps = read_log(path).steps
    assert len(steps) == 25000
    h, h_true = np.array([s["h"] for s in steps]), np.array([s["h_true"] for s in steps])
    # the readings are the ADC's codes (0.34 mm apart), two periods late
    lsb = P.hmax / 1024
    assert np.allclose(h / lsb, np.rint(h / lsb), rtol=0, atol=1e-6)
    assert np.abs(h[2:] - h_true[:-2]).max() < 4e-3
    u = [s["u"] for s in steps]
    assert None not in u and {s["interlock"] for s in steps} == {"ok"}  # never a stop
    changes = int(np.count_nonzero(np.abs(np.diff(u)) > 1e-3))
    assert changes < 250  # fewer than one a second over the 250 s
    assert np.abs(h_true[:, 0] - steps[0]["h_ref"][0]).max() < 0.5e-3


def test_the_emulated_board_counts_what_the_sensors_show(fmu_path: Path) -> None:
    from drivers.emulator import make_plant
    from drivers.emulator_board import Board
    from drivers.emulator_faults import FaultPlan
    from drivers.emulator_settings import EmulatorSettings
    from drivers.mtboard_calibration import Calibration, volts_to_duty

    settings = EmulatorSettings(initial_levels=(0.10, 0.17, 0.18))
    table = {"sensor": {"bias_m": [0.004, 0.0, -0.002], "delay_cycles": 3}, "pump": {"tau_s": 0.3}}
    plant = make_plant(settings, P, {**table, "variables": {}})
    board = Board(plant, settings, FaultPlan([]), lockstep=True)
    try:
        true_levels = []
        for _ in range(10):
            true_levels.append(plant.levels)
            board.enable, board.duty = True, volts_to_duty(0.9)
            board._step()
        reply = board._data(0.0)
        now = plant.levels
    finally:
        plant.close()
    cal = Calibration(settings.gains, settings.biases)
    # the counts of the levels three periods ago, offset: the board's input is the sensors'
    assert reply.counts == cal.to_counts(true_levels[-3] + np.array([0.004, 0.0, -0.002]))
    assert reply.counts != cal.to_counts(now)  # not the true levels now
