"""The NMPC baseline: bounds, one NLP build per controller, fallback on failure, settings errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.config import ConfigError
from daemon.control.nmpc import NmpcController, make
from daemon.control.registry import make_controller
from daemon.model import PlantParams, clamp_command, setpoint_from_spec, step
from daemon.model.scenarios import get_scenario
from daemon.tools.simulate import run_closed_loop

# one worker runs this module: its fixtures (the designs of the private cache)
# are made once, not on each worker
pytestmark = pytest.mark.xdist_group("nmpc")

P = PlantParams()
SOLVERS = ["NMPC-ipopt", "NMPC-sqp"]
# IPOPT may relax bounds by up to its bound_relax_factor (1e-8 relative): allow 1e-6 m
TOL = 1e-6


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A [controller] table with the default problem and a private design cache."""
    return {"adp": {"cache_dir": str(tmp_path_factory.mktemp("designs"))}}


def _with(table: dict[str, Any], **nmpc: Any) -> dict[str, Any]:
    return {**table, "nmpc": nmpc}


def _nmpc(name: str, table: dict[str, Any], **nmpc: Any) -> NmpcController:
    c = make(name, _with(table, **nmpc), P)
    assert isinstance(c, NmpcController)
    return c


@pytest.mark.parametrize("name", SOLVERS)
def test_closed_loop_s1_respects_input_and_level_bounds(name: str, table: dict[str, Any]) -> None:
    c = make_controller(name, table, P)
    res = run_closed_loop(c, get_scenario("S1"), P, duration=3.0, keep_diagnostics=True)
    assert all(d["success"] for d in res.diagnostics)
    assert all(d["solve_s"] > 0 and d["iterations"] >= 1 for d in res.diagnostics)
    # the raw command (before the loop's clamp) already lies in the control range
    assert np.all(res.u_cmd >= P.u_min - TOL) and np.all(res.u_cmd <= P.u_max + TOL)
    # from low levels towards H1=0.10 the optimum is full pump: the input bound is active
    assert res.u_cmd[0] == pytest.approx(P.u_max, abs=1e-4)
    X, U = c.plan  # type: ignore[misc]  # plan is set once the controller has run
    assert np.all(X[1:] >= -TOL) and np.all(X[1:] <= P.hmax + TOL)
    assert np.all((P.u_min - TOL <= U) & (P.u_max + TOL >= U))


@pytest.mark.parametrize("name", SOLVERS)
def test_level_bound_holds_near_the_upper_bound(name: str, table: dict[str, Any]) -> None:
    # set point H1=0.15 wants H2, H3 at 0.26-0.27 m; a bound of 0.20 m must stop the plan there
    ref = setpoint_from_spec("H1=0.15", P)
    bounded = _nmpc(name, table, level_margin=P.hmax - 0.20)
    free = _nmpc(name, table)
    h = np.array([0.15, 0.19, 0.19])
    highest = 0.0
    for _ in range(50):
        cmd = bounded.update(h, ref)
        assert cmd.diagnostics["success"], cmd.diagnostics
        X, _ = bounded.plan  # type: ignore[misc]  # plan is set once the controller has run
        highest = max(highest, float(X[1:].max()))
        h = step(h, clamp_command(cmd.u, P), 0.01, P, 1)
    assert highest <= 0.20 + TOL
    assert highest == pytest.approx(0.20, abs=1e-4)  # the bound is active, not just slack
    assert np.all(h <= 0.20)
    # without the bound the same problem plans far above it: the bound is what holds it
    free.update(np.array([0.15, 0.19, 0.19]), ref)
    X, _ = free.plan  # type: ignore[misc]  # plan is set once the controller has run
    assert X[1:].max() > 0.22


def test_both_solvers_find_the_same_optimum(table: dict[str, Any]) -> None:
    ref = setpoint_from_spec("H1=0.10", P)
    h = np.array([0.12, 0.15, 0.20])
    u = [_nmpc(name, table).update(h, ref).u for name in SOLVERS]
    assert P.u_min < u[0] < P.u_max  # an interior optimum, so the comparison means something
    assert u[0] == pytest.approx(u[1], abs=1e-5)


def test_setpoint_change_does_not_rebuild_the_solver(table: dict[str, Any]) -> None:
    c = _nmpc("NMPC-sqp", table)
    lo, hi = setpoint_from_spec("H1=0.10", P), setpoint_from_spec("H1=0.15", P)
    c.prepare(lo)
    solver = c._nlp.solver  # type: ignore[union-attr]  # the NLP is built by the first update
    h = np.array([0.10, 0.17, 0.18])
    first = c.update(h, lo)
    second = c.update(h, hi)  # not prepared for hi: only its terminal weight is new
    third = c.update(h, setpoint_from_spec("H1=0.12", P))
    assert c.builds == 1 and c._nlp.solver is solver  # type: ignore[union-attr]  # the NLP is built by the first update
    assert all(cmd.diagnostics["success"] for cmd in (first, second, third))
    # the parameter really changed the problem: a higher set point asks for more inflow
    assert second.u > first.u + 0.05


@pytest.mark.parametrize("name", SOLVERS)
def test_iteration_limit_counts_as_failure(name: str, table: dict[str, Any]) -> None:
    ref = setpoint_from_spec("H1=0.10", P)
    failing = _nmpc(name, table, max_iter=0)
    cmd = failing.update(np.array([0.03, 0.05, 0.05]), ref)
    # no previous command yet: the set point's equilibrium input stands in for it
    assert cmd.u == ref.u
    assert cmd.diagnostics["fallback"] is True and cmd.diagnostics["success"] is False
    assert cmd.diagnostics["status"] == "Maximum_Iterations_Exceeded"
    assert failing.plan is None


@pytest.mark.parametrize("name", SOLVERS)
def test_infeasible_problem_returns_the_previous_command(name: str, table: dict[str, Any]) -> None:
    ref = setpoint_from_spec("H1=0.10", P)
    c = _nmpc(name, table, level_margin=0.10)  # levels bounded by 0.25 m
    good = c.update(np.array([0.08, 0.15, 0.16]), ref)
    assert good.diagnostics["success"] and good.u != ref.u
    # tank 3 at 0.345 m cannot fall below 0.25 m within one prediction step: no feasible plan
    bad = c.update(np.array([0.10, 0.20, 0.345]), ref)
    assert bad.diagnostics["fallback"] is True and bad.diagnostics["success"] is False
    assert bad.u == good.u
    assert bad.diagnostics["status"] not in ("Solve_Succeeded", "SUCCESS")


def test_nan_measurement_returns_the_previous_command(table: dict[str, Any]) -> None:
    ref = setpoint_from_spec("H1=0.10", P)
    c = _nmpc("NMPC-sqp", table)
    good = c.update(np.array([0.03, 0.05, 0.05]), ref)
    assert good.diagnostics["success"] and good.u != ref.u
    bad = c.update(np.array([0.03, np.nan, 0.05]), ref)
    assert bad.u == good.u
    assert (
        bad.diagnostics["status"] == "invalid_measurement" and bad.diagnostics["fallback"] is True
    )
    # the controller recovers on the next finite measurement
    assert c.update(np.array([0.03, 0.05, 0.05]), ref).diagnostics["success"]


@pytest.mark.parametrize(
    ("nmpc", "key"),
    [
        ({"max_iter": -1}, "controller.nmpc.max_iter"),
        ({"tol": 0.0}, "controller.nmpc.tol"),
        ({"rk4_substeps": -2}, "controller.nmpc.rk4_substeps"),
        ({"level_margin": -0.01}, "controller.nmpc.level_margin"),
        ({"level_margin": 0.35}, "controller.nmpc.level_margin"),
        ({"loop_period": 60.0}, "controller.nmpc.loop_period"),
        ({"max_iter": "many"}, "controller.nmpc.max_iter"),
        ({"solver": "ipopt"}, "controller.nmpc.solver"),
    ],
)
def test_bad_settings_are_rejected_by_key(
    nmpc: dict[str, Any], key: str, table: dict[str, Any]
) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        make("NMPC-sqp", {**table, "nmpc": nmpc}, P)


def test_problem_comes_from_the_adp_settings(table: dict[str, Any], tmp_path: Path) -> None:
    c = _nmpc(
        "NMPC-sqp", {"adp": {"delta": 4.0, "horizon": 6, "r": 0.5, "cache_dir": str(tmp_path)}}
    )
    assert (c.problem.dt, c.problem.horizon, c.problem.r) == (4.0, 6, 0.5)
    c.update(np.array([0.05, 0.08, 0.08]), setpoint_from_spec("H1=0.10", P))
    X, U = c.plan  # type: ignore[misc]  # plan is set once the controller has run
    assert X.shape == (7, 3) and U.shape == (6,)
