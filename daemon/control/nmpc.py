"""Nonlinear MPC baseline with CasADi: multiple shooting on the one plant model.

The optimal control problem is the one the ADP design approximates: prediction step
``dt`` (Δ), horizon ``N``, stage cost ``x'Qx + R (u - u_eq)^2`` in deviation coordinates
``x = h - h_ref`` around the set point, and the ADP's terminal weight. The model is
:func:`daemon.model.casadi_rhs`, integrated over Δ with fixed-step RK4 sub-steps inside
the NLP; the input lies in ``[u_min, u_max]`` and every predicted level in
``[level_min, hmax - level_margin]``.

The NLP is built once (on the first ``prepare`` or ``update``) with the measured levels,
the set point and its terminal weight as NLP parameters, so a set point change never
rebuilds it. Each solve is warm started, primal and dual, from the previous solution
shifted by one loop period. A failed solve (or a non-finite measurement) returns the
previous command and says so in the diagnostics.

Two solvers, as the names in the registry: ``NMPC-ipopt`` (interior point) and
``NMPC-sqp`` (CasADi ``sqpmethod`` with the ``qrqp`` active-set QP solver).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from daemon.config import ConfigError, Section, load_section, setting
from daemon.control.adp_settings import load_settings
from daemon.control.base import Command, Controller
from daemon.control.design import get_design
from daemon.model import Equilibrium, PlantParams, casadi_rhs

__all__ = ["NmpcSettings", "NmpcProblem", "NmpcController", "make", "SOLVERS"]

#: controller name -> CasADi NLP solver plugin
SOLVERS: dict[str, str] = {"NMPC-ipopt": "ipopt", "NMPC-sqp": "sqpmethod"}


@dataclass(frozen=True)
class NmpcSettings(Section):
    """The ``[controller.nmpc]`` table: solver details of the NMPC baseline.

    The optimal control problem itself (prediction step, horizon, Q, R, terminal weight)
    is the ADP design's, read from ``[controller.adp]``, so the two always solve the same
    problem; this table only holds what is particular to the NLP. With ``jit``, CasADi
    writes the generated C source and the library to the working directory and deletes
    them with the solver (at exit), so run from a writable directory; a killed process
    leaves them.
    """

    SECTION = "controller.nmpc"

    rk4_substeps: int = setting(
        0,
        lo=0,
        allowed="use a whole number >= 1, or 0 for the ADP predictor's substeps",
        doc="RK4 sub-steps per prediction step in the NLP; 0 = the ADP predictor's",
    )
    level_min: float = setting(
        0.0,
        lo=0,
        unit="m",
        allowed="levels cannot be negative, use >= 0",
        doc="lower bound of every predicted level (m)",
    )
    level_margin: float = setting(
        0.0,
        lo=0,
        unit="m",
        allowed="a margin below hmax is >= 0 m",
        doc="upper bound of every predicted level is hmax - level_margin (m)",
    )
    max_iter: int = setting(
        100,
        lo=0,
        allowed="use a whole number >= 0",
        doc="iteration limit of one solve (a solve that reaches it is not applied)",
    )
    tol: float = setting(
        1e-8,
        lo=0,
        lo_open=True,
        allowed="the tolerance must be > 0",
        doc="convergence tolerance (IPOPT tol; SQP primal and dual tolerance)",
    )
    loop_period: float = setting(
        0.01,
        lo=0,
        lo_open=True,
        unit="s",
        allowed="use a period > 0 s",
        doc="time between two updates (s) for the warm-start shift; keep it equal to loop.period",
    )
    jit: bool = setting(
        False, doc="compile the NLP's functions to C first (slower start, faster solves)"
    )


@dataclass(frozen=True)
class NmpcProblem:
    """The optimal control problem shared with the ADP design (``[controller.adp]``).

    Attributes:
        dt: prediction step Δ (s) (``delta``).
        horizon: number of prediction steps N (``horizon``).
        q: diagonal of the state weight Q (1/m^2) (``q``).
        r: input weight R (1/V^2) (``r``).
        substeps: RK4 sub-steps over Δ, as the ADP's nonlinear predictor (``substeps``);
            ``[controller.nmpc] rk4_substeps`` overrides it for the NLP.
    """

    dt: float
    horizon: int
    q: tuple[float, float, float]
    r: float
    substeps: int


def _rk4(f: Any, h: Any, u: Any, dt: float, substeps: int) -> Any:
    """Fixed-step RK4 over ``dt`` in ``substeps`` steps, symbolically (the NLP's shooting map)."""
    hs = dt / substeps
    for _ in range(substeps):
        k1 = f(h, u)
        k2 = f(h + 0.5 * hs * k1, u)
        k3 = f(h + 0.5 * hs * k2, u)
        k4 = f(h + hs * k3, u)
        h = h + (hs / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return h


def _transcribe(problem: NmpcProblem, settings: NmpcSettings, p: PlantParams) -> dict[str, Any]:
    """The symbolic NLP of :class:`_Nlp` (variables, cost, shooting constraints, parameters)."""
    import casadi as ca

    n, N = 3, problem.horizon
    f = casadi_rhs(p)
    hk = ca.SX.sym("h", n)
    uk = ca.SX.sym("u")
    substeps = settings.rk4_substeps or problem.substeps
    F = ca.Function("F", [hk, uk], [_rk4(f, hk, uk, problem.dt, substeps)])
    X = [ca.SX.sym(f"X{k}", n) for k in range(N + 1)]
    U = [ca.SX.sym(f"U{k}") for k in range(N)]
    par = ca.SX.sym("p", 2 * n + 1 + n * n)
    h_meas, h_ref, u_ref = par[0:n], par[n : 2 * n], par[2 * n]
    PN = ca.reshape(par[2 * n + 1 :], n, n)
    Q = ca.diag(ca.DM(problem.q))
    cost: Any = 0
    g = [X[0] - h_meas]
    w = []
    for k in range(N):
        e = X[k] - h_ref
        cost += ca.dot(e, ca.mtimes(Q, e)) + problem.r * (U[k] - u_ref) ** 2
        g.append(X[k + 1] - F(X[k], U[k]))
        w += [X[k], U[k]]
    w.append(X[N])
    e = X[N] - h_ref
    cost += ca.dot(e, ca.mtimes(PN, e))
    return {"x": ca.vertcat(*w), "f": cost, "g": ca.vertcat(*g), "p": par}


def _solver_options(solver: str, settings: NmpcSettings) -> dict[str, Any]:
    """CasADi options of ``solver`` (``ipopt`` or ``sqpmethod``): quiet, warm-started, bounded."""
    common: dict[str, Any] = {"print_time": False, "record_time": True, "error_on_fail": False}
    if settings.jit:
        common.update(
            {
                "jit": True,
                "compiler": "shell",
                "jit_options": {"flags": ["-O2"], "verbose": False},
            }
        )
    if solver == "ipopt":
        return {
            **common,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": settings.max_iter,
            "ipopt.tol": settings.tol,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
            "ipopt.mu_init": 1e-6,
        }
    quiet_qp = {
        "print_iter": False,
        "print_header": False,
        "print_info": False,
        "error_on_fail": False,
    }
    return {
        **common,
        "qpsol": "qrqp",
        "qpsol_options": quiet_qp,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "max_iter": settings.max_iter,
        "tol_pr": settings.tol,
        "tol_du": settings.tol,
    }


def _variable_bounds(
    N: int, settings: NmpcSettings, p: PlantParams
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lower and upper bounds of ``[X0, U0, ..., X_N]``: X0 free (it equals the measurement)."""
    n, inf = 3, np.inf
    lo_h = np.full(n, settings.level_min)
    hi_h = np.full(n, p.hmax - settings.level_margin)
    lbx: list[ArrayLike] = [np.full(n, -inf), [p.u_min]]
    ubx: list[ArrayLike] = [np.full(n, inf), [p.u_max]]
    for _ in range(1, N):
        lbx += [lo_h, [p.u_min]]
        ubx += [hi_h, [p.u_max]]
    lbx.append(lo_h)
    ubx.append(hi_h)
    return np.concatenate(lbx), np.concatenate(ubx)


class _Nlp:
    """The multiple-shooting NLP, built once; variables ``[X0, U0, X1, U1, ..., X_N]``.

    Parameters ``[h_meas (3), h_ref (3), u_ref, vec(P_N) (9)]``; constraints
    ``[X0 - h_meas, X1 - F(X0, U0), ..., X_N - F(X_(N-1), U_(N-1))]``.
    """

    def __init__(
        self, solver: str, problem: NmpcProblem, settings: NmpcSettings, p: PlantParams
    ) -> None:
        import casadi as ca

        self.N = problem.horizon
        nlp = _transcribe(problem, settings, p)
        opts = _solver_options(solver, settings)
        self.solver = ca.nlpsol(f"nmpc_{solver}", solver, nlp, opts)
        self.lbx, self.ubx = _variable_bounds(self.N, settings, p)
        self.ng = 3 * (self.N + 1)

    def split(self, w: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """States ``(N+1, 3)`` and inputs ``(N,)`` of a variable vector."""
        N = self.N
        body = w[: 4 * N].reshape(N, 4)
        X = np.vstack([body[:, :3], w[4 * N :].reshape(1, 3)])
        return X, body[:, 3].copy()

    def join(self, X: NDArray[np.float64], U: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse of :meth:`split`."""
        return np.concatenate([np.column_stack([X[:-1], U]).ravel(), X[-1]])


def _shift(a: NDArray[np.float64], s: float) -> NDArray[np.float64]:
    """Move a trajectory (rows = prediction steps) ``s`` steps ahead, linearly interpolated; the
    last row is held.
    """
    if len(a) < 2 or s <= 0:
        return a.copy()
    whole = int(math.floor(s))
    frac = s - whole
    idx = np.minimum(np.arange(len(a)) + whole, len(a) - 1)
    nxt = np.minimum(idx + 1, len(a) - 1)
    return (1 - frac) * a[idx] + frac * a[nxt]


class NmpcController(Controller):
    """The NMPC baseline; ``update(h, ref)`` solves the NLP from the measured levels.

    Diagnostics: ``status`` (the solver's return status, or ``invalid_measurement``),
    ``success``, ``fallback`` (the previous command was returned), ``iterations``,
    ``solve_s`` (the solver's own wall time), ``cost`` and ``u_plan_end`` (the last
    planned input).
    """

    def __init__(
        self,
        name: str,
        problem: NmpcProblem,
        settings: NmpcSettings,
        params: PlantParams,
        terminal_weight: Callable[[Equilibrium], ArrayLike],
    ) -> None:
        """``terminal_weight(ref) -> (3, 3) array`` gives the terminal weight P_N at a set point."""
        if name not in SOLVERS:
            raise ConfigError(
                f"controller.name = {name!r} is not an NMPC: choose one of {', '.join(SOLVERS)}"
            )
        if params.hmax - settings.level_margin <= settings.level_min:
            raise ConfigError(
                f"controller.nmpc.level_margin = {settings.level_margin!r} leaves no room: the "
                "upper level bound "
                f"hmax - level_margin = {params.hmax - settings.level_margin} m must exceed "
                f"level_min = {settings.level_min} m"
            )
        if settings.loop_period > problem.dt:
            raise ConfigError(
                f"controller.nmpc.loop_period = {settings.loop_period!r} is not allowed: it must "
                "not exceed the "
                f"prediction step Δ = {problem.dt} s"
            )
        self.name = name
        self.problem = problem
        self.settings = settings
        self.params = params
        self._terminal_weight = terminal_weight
        self._nlp: _Nlp | None = None
        self._weights: dict[Equilibrium, NDArray[np.float64]] = {}
        self._lock = threading.Lock()
        #: how many times the NLP was built (once per controller)
        self.builds = 0
        self.reset()

    def reset(self) -> None:
        """Drop the warm start and the previous command."""
        self._w: NDArray[np.float64] | None = None
        self._lam_g: NDArray[np.float64] | None = None
        self._lam_x: NDArray[np.float64] | None = None
        self._age = 0  # update calls since the stored solution was found
        self._u_prev: float | None = None

    @property
    def plan(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The last successful solution: predicted levels ``(N+1, 3)`` and inputs ``(N,)``."""
        if self._w is None or self._nlp is None:
            return None
        return self._nlp.split(self._w)

    def _ensure_nlp(self) -> _Nlp:
        nlp = self._nlp
        if nlp is None:
            with self._lock:
                if self._nlp is None:
                    self._nlp = _Nlp(SOLVERS[self.name], self.problem, self.settings, self.params)
                    self.builds += 1
                nlp = self._nlp
        return nlp

    def prepare(self, ref: Equilibrium) -> None:
        """Build the NLP (first call only) and the terminal weight of ``ref``.

        Safe from a worker thread while ``update`` serves another set point: the weights
        are swapped in as a new dictionary.
        """
        self._ensure_nlp()
        if ref not in self._weights:
            P = np.asarray(self._terminal_weight(ref), dtype=float).reshape(3, 3)
            with self._lock:
                self._weights = {**self._weights, ref: P}

    def is_prepared(self, ref: Equilibrium) -> bool:
        return self._nlp is not None and ref in self._weights

    def forget(self, ref: Equilibrium) -> None:
        """Drop ``ref``'s terminal weight (prepared again if ``ref`` is served again)."""
        with self._lock:
            self._weights = {k: v for k, v in self._weights.items() if k != ref}

    def _initial_guess(
        self, nlp: _Nlp, h: NDArray[np.float64], ref: Equilibrium
    ) -> tuple[Any, Any, Any]:
        if self._w is None:
            X = np.tile(h, (nlp.N + 1, 1))
            U = np.full(nlp.N, ref.u)
            return nlp.join(X, U), np.zeros(nlp.ng), np.zeros(len(nlp.lbx))
        # the stored solution is `_age` loop periods old (more than one after failed solves)
        s = self._age * self.settings.loop_period / self.problem.dt
        X, U = nlp.split(self._w)
        X = _shift(X, s)
        X[0] = h
        w0 = nlp.join(X, _shift(U, s))
        LX, LU = nlp.split(self._lam_x)  # type: ignore[arg-type]  # set by the first solve, which runs before any warm start
        lam_x = nlp.join(_shift(LX, s), _shift(LU, s))
        lam_g = _shift(self._lam_g.reshape(nlp.N + 1, 3), s).ravel()  # type: ignore[union-attr]  # set by the first solve, which runs before any warm start
        return w0, lam_g, lam_x

    def _fallback(self, ref: Equilibrium) -> float:
        # before any successful solve, the set point's equilibrium input is the previous command
        return ref.u if self._u_prev is None else self._u_prev

    def update(self, h: NDArray[np.float64], ref: Equilibrium) -> Command:
        """Solve the NLP at measured levels ``h`` for set point ``ref``; fall back on failure."""
        h = np.asarray(h, dtype=float).reshape(3)
        self._age += 1
        if not np.all(np.isfinite(h)):
            return Command(
                self._fallback(ref),
                {
                    "status": "invalid_measurement",
                    "success": False,
                    "fallback": True,
                    "iterations": 0,
                    "solve_s": 0.0,
                    "cost": float("nan"),
                    "u_plan_end": float("nan"),
                },
            )
        self.prepare(ref)
        nlp = self._nlp
        assert nlp is not None
        w0, lam_g0, lam_x0 = self._initial_guess(nlp, h, ref)
        par = np.concatenate([h, ref.h_arr, [ref.u], self._weights[ref].ravel(order="F")])
        sol = nlp.solver(
            x0=w0, p=par, lbx=nlp.lbx, ubx=nlp.ubx, lbg=0.0, ubg=0.0, lam_g0=lam_g0, lam_x0=lam_x0
        )
        stats = nlp.solver.stats()
        w = np.asarray(sol["x"], dtype=float).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        diag = {
            "status": str(stats.get("return_status", "unknown")),
            "success": ok,
            "fallback": not ok,
            "iterations": int(stats.get("iter_count", -1)),
            "solve_s": float(stats.get("t_wall_total", float("nan"))),
            "cost": float(sol["f"]),
        }
        if not ok:
            diag["u_plan_end"] = float("nan")
            return Command(self._fallback(ref), diag)
        self._w, self._age = w, 0
        self._lam_g = np.asarray(sol["lam_g"], dtype=float).ravel()
        self._lam_x = np.asarray(sol["lam_x"], dtype=float).ravel()
        _, U = nlp.split(w)
        u = float(U[0])
        self._u_prev = u
        diag["u_plan_end"] = float(U[-1])
        return Command(u, diag)


def make(name: str, table: Mapping[str, Any], params: PlantParams) -> Controller:
    """Build ``NMPC-ipopt`` or ``NMPC-sqp`` from the ``[controller]`` table.

    The problem (Δ, N, Q, R, terminal weight) comes from ``[controller.adp]``, the solver
    details from ``[controller.nmpc]``.
    """
    settings = load_section(NmpcSettings, table.get("nmpc", {}), "controller.nmpc")
    adp = load_settings(table)
    problem = NmpcProblem(
        dt=adp.delta, horizon=adp.horizon, q=adp.q, r=adp.r, substeps=adp.substeps
    )

    def terminal_weight(ref: Equilibrium) -> NDArray[np.float64]:
        # the design's own terminal weight (Q, or its Lyapunov weight at ref): one definition
        return get_design(params, ref, adp).QN

    return NmpcController(name, problem, settings, params, terminal_weight)
