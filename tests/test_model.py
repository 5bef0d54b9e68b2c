"""The Python plant model (daemon.model): physics, saturation, equilibria, linearisation,
parameters.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import simpson, solve_ivp

from daemon import model as m
from daemon.config import SetpointError, read_toml
from daemon.model import PlantParams

P = PlantParams()
S1_START = np.array([0.03, 0.05, 0.05])


def simulate(
    h0: np.ndarray, u: np.ndarray, dt: float, p: PlantParams = P, substeps: int = 10
) -> np.ndarray:
    """Levels at t = 0, dt, ..., len(u)*dt under the zero-order-hold inputs ``u``."""
    out = [np.asarray(h0, dtype=float)]
    for uk in u:
        out.append(m.step(out[-1], float(uk), dt, p, substeps=substeps))
    return np.array(out)


def sine_input(n: int, dt: float) -> np.ndarray:
    """A varying input in [0.57, 0.87] V that keeps every tank below hmax."""
    t = np.arange(n) * dt
    return 0.72 + 0.15 * np.sin(2 * np.pi * t / 90.0)


# ---------------------------------------------------------------- mass balance


def test_stored_volume_changes_by_inflow_minus_outflow() -> None:
    dt, n = 0.1, 3000
    u = sine_input(n, dt)
    h = simulate(S1_START, u, dt)
    assert np.all(h < P.hmax) and np.all(h > 0), "the balance is tested without overflow"
    v = m.volumes(h, P)
    dv = v[-1] - v[0]
    q_in = float(np.sum(m.inflow(u, P) * dt))  # the inflow is constant over each step
    out = simpson(m.outflows(h, P), dx=dt, axis=0)
    assert dv.sum() == pytest.approx(q_in - out[2], rel=1e-9)
    np.testing.assert_allclose(dv, [q_in - out[0], out[0] - out[1], out[1] - out[2]], rtol=1e-5)
    # the check has teeth: the inflow alone is far from the change of storage
    assert abs(dv.sum() - q_in) > 0.1 * abs(dv.sum())


def test_volumes_integrate_the_sections() -> None:
    """d(volume)/dH equals beta(H), including below the bottom tank's floor level."""
    for level in (0.0004, 0.002, 0.1, 0.3):
        h = np.full(3, level)
        eps = 1e-7
        dvdh = (m.volumes(h + eps, P) - m.volumes(h - eps, P)) / (2 * eps)
        np.testing.assert_allclose(dvdh, m.sections(h, P), rtol=1e-6)


# ---------------------------------------------------------------- saturation and robustness


def test_empty_start_stays_finite_and_non_negative() -> None:
    h = simulate(np.zeros(3), np.full(200, P.u_min), 0.01)
    assert np.all(np.isfinite(h)) and np.all(h >= 0)
    assert np.all(h[-1] > 0), "the pump fills the tanks from empty"


def test_low_input_for_hours_settles_without_nan_or_negative_level() -> None:
    h = simulate(np.zeros(3), np.full(1440, P.u_min), 10.0)  # four hours
    assert np.all(np.isfinite(h)) and np.all(h >= 0)
    np.testing.assert_allclose(h[-1], [0.018, 0.032, 0.033], atol=1e-3)  # docs/plant.md, u = 0.54 V
    np.testing.assert_allclose(
        h[-1], m.reachable_range(P)[0].h, rtol=1e-6
    )  # the equilibrium at u_min


def test_pump_off_drains_to_exactly_empty_never_negative() -> None:
    h = simulate(np.full(3, 0.2), np.full(600, 0.0), 10.0)
    assert np.all(h >= 0)
    np.testing.assert_array_equal(h[-1], 0.0)


def test_overflow_saturates_at_hmax() -> None:
    h = simulate(S1_START, np.full(300, P.u_max), 10.0)
    np.testing.assert_array_equal(h[-1][1:], P.hmax)  # docs/plant.md: tanks 2 and 3 overflow at 1 V
    assert h[-1][0] == pytest.approx(0.293, abs=1e-3)
    assert h.max() == P.hmax
    # a full tank's rate is zero while filling, so the state never exceeds hmax
    assert np.all(m.rhs(h[-1], P.u_max, P)[1:] == 0.0)


def test_rhs_saturation_blocks_only_the_blocked_direction() -> None:
    full = np.array([0.1, P.hmax, P.hmax])
    assert np.all(m.rhs(full, 0.6, P)[1:] <= 0)  # can drain
    assert m.rhs(np.zeros(3), 0.0, P).tolist() == [0.0, 0.0, 0.0]  # cannot go below empty


def test_rhs_is_vectorised_like_the_single_state() -> None:
    rng = np.random.default_rng(1)
    h = rng.uniform(0.0, P.hmax, size=(50, 3))
    u = rng.uniform(P.u_min, P.u_max, size=50)
    batch = m.rhs(h, u, P)
    np.testing.assert_array_equal(batch, np.array([m.rhs(hk, uk, P) for hk, uk in zip(h, u)]))


def test_step_rejects_zero_substeps() -> None:
    with pytest.raises(ValueError, match="substeps"):
        m.step(S1_START, 0.7, 0.01, P, substeps=0)


# ---------------------------------------------------------------- steady state and set points


def test_steady_state_at_0_85_volt_matches_plant_table() -> None:
    h = simulate(S1_START, np.full(300, 0.85), 10.0)
    np.testing.assert_allclose(h[-1], [0.167, 0.289, 0.305], atol=1e-3)


@pytest.mark.parametrize(
    ("h1", "levels", "u"),
    [(0.10, (0.100, 0.173, 0.182), 0.745), (0.15, (0.150, 0.259, 0.273), 0.826)],
)
def test_equilibria_of_plant_md(h1: float, levels: tuple[float, float, float], u: float) -> None:
    eq = m.equilibrium(P, 1, h1)
    np.testing.assert_allclose(eq.h, levels, atol=5e-4)
    assert eq.u == pytest.approx(u, abs=5e-4)
    np.testing.assert_allclose(m.rhs(eq.h_arr, eq.u, P), 0.0, atol=1e-12)
    assert m.setpoint_from_spec(f"H1={h1}", P).h == eq.h
    assert m.setpoint_from_spec("{:.6f},{:.6f},{:.6f}".format(*eq.h), P).u == pytest.approx(
        eq.u, abs=1e-6
    )


def _nearest_in_message(exc: SetpointError) -> tuple[float, float, float, float]:
    text = str(exc)
    assert "Nearest reachable set point" in text
    tail = text.split("Nearest reachable set point:")[1]
    parts = dict(item.split("=") for item in tail.replace(" m at ", " ").replace(" V", "").split())
    return float(parts["H1"]), float(parts["H2"]), float(parts["H3"]), float(parts["u"])


def test_set_point_above_reach_names_the_highest_reachable() -> None:
    with pytest.raises(SetpointError, match="not reachable") as info:
        m.setpoint_from_spec("H3=0.40", P)
    h1, h2, h3, u = _nearest_in_message(info.value)
    hi = m.reachable_range(P)[1]
    assert (h1, h2, h3, u) == pytest.approx((*hi.h, hi.u), abs=1e-4)
    assert hi.h[2] < P.hmax and u <= P.u_max


def test_set_point_below_u_min_names_the_lowest_reachable() -> None:
    with pytest.raises(SetpointError, match="below u_min") as info:
        m.setpoint_from_spec("H1=0.005", P)
    *_, u = _nearest_in_message(info.value)
    assert u == pytest.approx(P.u_min, abs=1e-4)


def test_non_equilibrium_triple_is_rejected_with_the_nearest_equilibrium() -> None:
    with pytest.raises(SetpointError, match="not an equilibrium") as info:
        m.setpoint_from_spec("0.10,0.20,0.10", P)
    h1, h2, h3, u = _nearest_in_message(info.value)
    near = m.equilibrium(P, 1, h1)
    assert (h2, h3, u) == pytest.approx((near.h[1], near.h[2], near.u), abs=1e-4)


@pytest.mark.parametrize("tank", [1, 2, 3])
def test_the_reachable_range_ends_are_accepted_as_set_points(tank: int) -> None:
    """The lowest and highest reachable equilibria, which error messages offer as the nearest
    set point, must themselves be accepted when given by one tank's level."""
    for end in m.reachable_range(P):
        assert m.equilibrium(P, tank, end.h[tank - 1]).u == pytest.approx(end.u, abs=1e-9)


def test_a_too_low_set_point_is_not_said_to_overflow() -> None:
    """Just below the lowest reachable level the reason must be the input range, not the level
    limit.
    """
    lo = m.reachable_range(P)[0]
    with pytest.raises(SetpointError) as info:
        m.equilibrium(P, 1, lo.h[0] * (1 - 1e-6))
    assert "at or above the limit" not in str(info.value)


@pytest.mark.parametrize("spec", ["H4=0.1", "H1=abc", "0.1,0.2", "nonsense"])
def test_malformed_set_points_are_rejected(spec: str) -> None:
    with pytest.raises(SetpointError, match="set point"):
        m.setpoint_from_spec(spec, P)


# ---------------------------------------------------------------- linearisation


@pytest.mark.parametrize(
    ("h0", "u0"),
    [(m.equilibrium(P, 1, 0.10).h, m.equilibrium(P, 1, 0.10).u), ((0.12, 0.2, 0.08), 0.9)],
)
def test_linearisation_matches_finite_differences_of_rhs(
    h0: tuple[float, float, float], u0: float
) -> None:
    lin = m.linearize(P, h0, u0)
    x0 = np.asarray(h0)
    eps = 1e-7
    a_fd = np.column_stack(
        [(m.rhs(x0 + eps * e, u0, P) - m.rhs(x0 - eps * e, u0, P)) / (2 * eps) for e in np.eye(3)]
    )
    b_fd = (m.rhs(x0, u0 + eps, P) - m.rhs(x0, u0 - eps, P)) / (2 * eps)
    np.testing.assert_allclose(lin.A, a_fd, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(lin.B[:, 0], b_fd, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(lin.f0, m.rhs(x0, u0, P), rtol=1e-12, atol=1e-15)
    # the cascade: each tank feels itself and the one above, nothing else
    assert np.all(np.diag(lin.A) < 0) and np.all(np.diag(lin.A, -1) > 0)
    assert lin.A[2, 0] == 0 and np.all(np.triu(lin.A, 1) == 0)


def test_discretisation_matches_fine_simulation_of_linear_system() -> None:
    lin = m.linearize(P, (0.12, 0.2, 0.08), 0.9)  # not an equilibrium: f0 matters
    dt = 2.0
    ad, bd, cd = m.discretize(lin.A, lin.B, dt, lin.f0)
    x0, du = np.array([0.01, -0.02, 0.005]), 0.03
    sol = solve_ivp(
        lambda _t, x: lin.A @ x + lin.B[:, 0] * du + lin.f0,
        (0.0, dt),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-15,
    )
    np.testing.assert_allclose(ad @ x0 + bd[:, 0] * du + cd, sol.y[:, -1], rtol=1e-9, atol=1e-14)


def test_casadi_twin_equals_rhs_away_from_saturation() -> None:
    f = m.casadi_rhs(P)
    rng = np.random.default_rng(7)
    for _ in range(50):
        h = rng.uniform(0.005, P.hmax - 0.005, size=3)
        u = rng.uniform(P.u_min, P.u_max)
        np.testing.assert_allclose(
            np.array(f(h, u)).ravel(), m.rhs(h, u, P), rtol=1e-13, atol=1e-18
        )


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"a": -0.1}, ["'a'", "positive"]),
        ({"w": 0.0}, ["'w'", "positive"]),
        ({"b": -0.01}, ["'b'"]),
        ({"alpha": (0.5, 1.2, 0.5)}, ["'alpha'", "tank 2", "(0, 1]"]),
        ({"alpha": (0.0, 0.5, 0.5)}, ["'alpha'", "tank 1"]),
        ({"C": (1e-4, -1e-5, 1e-4)}, ["'C'", "tank 2"]),
        ({"u_min": 1.0, "u_max": 0.54}, ["'u_min'", "'u_max'", "reversed"]),
        ({"hmax": float("nan")}, ["'hmax'", "finite"]),
        ({"alpha": (0.5, 0.5)}, ["'alpha'", "3 values"]),
    ],
)
def test_bad_parameters_are_rejected_by_name(kwargs: dict[str, object], names: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        PlantParams(**kwargs)  # type: ignore[arg-type]  # wrong types are the input under test
    for name in names:
        assert name in str(info.value)


def test_unknown_parameter_key_is_rejected_by_name() -> None:
    with pytest.raises(ValueError, match="'hmaxx'") as info:
        PlantParams.from_mapping({"hmaxx": 0.4})
    assert "allowed" in str(info.value) and "hmax" in str(info.value)


def _from_toml(path: Path) -> PlantParams:
    return PlantParams.from_mapping(read_toml(path)["plant"])


def test_the_plant_table_of_a_file_is_read_and_bad_values_rejected(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[plant]\nhmax = 0.4\nalpha = [0.5, 0.6, 0.7]\nC = 1e-4\n")
    p = _from_toml(good)
    assert p.hmax == 0.4 and p.alpha == (0.5, 0.6, 0.7) and p.C == (1e-4, 1e-4, 1e-4)
    assert p.kq == P.kq  # unspecified keys keep their defaults
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nu_min = 0.9\nu_max = 0.6\n")
    with pytest.raises(ValueError, match="'u_min'"):
        _from_toml(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[plant]\nradius = 0.3\n")
    with pytest.raises(ValueError, match="'radius'"):
        _from_toml(unknown)


def test_clamp_command_keeps_the_pump_in_range() -> None:
    assert m.clamp_command(0.2, P) == P.u_min
    assert m.clamp_command(1.5, P) == P.u_max
    assert m.clamp_command(0.7, P) == 0.7
    assert m.clamp_command(math.nan, P) == P.u_min
    assert m.clamp_command(math.inf, P) == P.u_max
