"""``tankd replay --verify``: re-run a log's controller(s) on its measurements.

The controller is rebuilt from the configuration in the log's metadata, fed the logged
measurements with the logged set points (and the re-designs the run swapped in, at their
cycles), and its commands are compared with the logged ``u_cmd``: a deterministic
controller (ADP) gives 0. The controllers' modules are imported when a verification
runs, so that reading a log does not load them.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.config import load_section
from daemon.logs.read import Log

__all__ = ["verify_log"]

SetpointMap = dict[tuple[float, ...], Any]


def _setpoint_candidates(log: Log, params: Any) -> list[Any]:
    """The set points the run may have had: the scenario's schedule, the configured set
    point and the specs of the set point events."""
    from daemon.model import setpoint_from_spec
    from daemon.model.scenarios import get_scenario

    service = (log.metadata.get("config") or {}).get("service", {})
    specs = [ev.get("spec") for ev in log.events if ev.get("kind") == "setpoint"]
    specs.append(service.get("setpoint"))
    candidates: list[Any] = []
    if service.get("scenario"):
        with contextlib.suppress(ValueError):  # a scenario this tankd does not know
            candidates += [eq for _, eq in get_scenario(service["scenario"]).setpoints(params)]
    for spec in specs:
        if spec and spec != "schedule":
            with contextlib.suppress(ValueError):  # a spec this plant cannot reach
                candidates.append(setpoint_from_spec(spec, params))
    return candidates


def _rebuild_setpoints(log: Log, params: Any) -> tuple[SetpointMap, bool]:
    """The Equilibrium behind every logged set point, and whether each was rebuilt exactly.

    Candidates: the scenario schedule and fixed set point of the configuration, the set
    point specs of the events and an equilibrium through each tank's logged level; a
    candidate is exact when its levels (and the event's ``u_ref``, when logged) equal the
    logged ones bit for bit.
    """
    from daemon.model import Equilibrium, equilibrium, equilibrium_from_levels, inflow

    u_refs = {
        tuple(ev["h_ref"]): ev.get("u_ref")
        for ev in log.events
        if ev.get("kind") == "setpoint" and "h_ref" in ev
    }
    candidates = _setpoint_candidates(log, params)
    out: SetpointMap = {}
    exact = True
    for h_ref in {tuple(r["h_ref"]) for r in log.steps}:
        u_ref = u_refs.get(h_ref)
        local = list(candidates)
        for tank in (1, 2, 3):
            with contextlib.suppress(ValueError):  # no equilibrium through this level
                local.append(equilibrium(params, tank, h_ref[tank - 1]))
        match = next(
            (eq for eq in local if eq.h == h_ref and (u_ref is None or eq.u == u_ref)), None
        )
        if match is None:
            exact = False
            if u_ref is not None:
                match = Equilibrium(h=h_ref, u=u_ref, q=float(inflow(u_ref, params)))
            else:
                match = equilibrium_from_levels(params, h_ref)
        out[h_ref] = match
    return out, exact


def _logged_redesigns(log: Log) -> dict[int, list[tuple[Any, Any]]]:
    """The re-designs the run swapped in, by cycle: ``k -> [(estimated model, target), ...]``."""
    from daemon.model import Equilibrium, PlantParams

    out: dict[int, list[tuple[Any, Any]]] = {}
    for ev in log.events:
        if ev.get("kind") == "redesign" and ev.get("phase") == "applied":
            target = Equilibrium(
                h=tuple(ev["h_target"]), u=ev["u_target"], q=ev["q_target"], tank=ev["tank"]
            )
            out.setdefault(int(ev["k"]), []).append(
                (PlantParams.from_mapping(ev["params"]), target)
            )
    return out


@dataclass
class _Rebuilt:
    """What a verification re-runs: the controllers by name, the set points, the re-designs."""

    controllers: dict[str, Any]
    refs: SetpointMap
    exact: bool
    redesigns: dict[int, list[tuple[Any, Any]]]


def _rebuild(log: Log, config: dict[str, Any]) -> _Rebuilt:
    """The logged run's controllers, set points and re-designs (raises what a rebuild raises)."""
    from daemon.control.registry import make_controller
    from daemon.estimation.estimator import EstimatorSettings
    from daemon.estimation.offset_free import DesignMode, with_estimator
    from daemon.model import PlantParams

    params = PlantParams.from_mapping(config["plant"])
    names = sorted({r["controller"] for r in log.steps if r.get("u_cmd") is not None})
    est = load_section(EstimatorSettings, config.get("estimator", {"kind": "none"}), "estimator")
    loop_t = config.get("loop", {})
    period, h_limit = float(loop_t.get("period", 0.01)), float(loop_t.get("high_limit", 0.34))
    controllers = {
        name: with_estimator(
            make_controller(name, config["controller"], params),
            est,
            params,
            period,
            h_limit,
            DesignMode.SCRIPTED,
        )
        for name in names
    }
    redesigns = _logged_redesigns(log)
    refs, exact = _rebuild_setpoints(log, params)
    for ctrl in controllers.values():
        for ref in refs.values():
            ctrl.prepare(ref)
        ctrl.reset()
    return _Rebuilt(controllers, refs, exact, redesigns)


def _design_mismatch(log: Log, rebuilt: _Rebuilt) -> str | None:
    """Why the rebuilt designs cannot reproduce the run (a set point's design key differs from
    the logged one), or None."""
    for ev in log.events:
        logged_key = ev.get("design_key") if ev.get("kind") == "setpoint" else None
        ref = rebuilt.refs.get(tuple(ev.get("h_ref") or ()))
        if not logged_key or ref is None:
            continue
        for name, ctrl in rebuilt.controllers.items():
            key = ctrl.design_key(ref)
            if key is not None and key != logged_key:
                return (
                    f"the design of {name} for set point {ref.describe()} differs from the logged "
                    f"run's (log {logged_key[:16]}, rebuilt {key[:16]}): the design algorithm or "
                    "its settings changed since the run, so its commands cannot be reproduced"
                )
    return None


def _compare(log: Log, rebuilt: _Rebuilt, tolerance: float, result: dict[str, Any]) -> float:
    """Re-run the steps in order; count them into ``result``; returns the largest difference."""
    from daemon.estimation.offset_free import OffsetFreeController

    worst = 0.0
    current: str | None = None
    for r in log.steps:
        ctrl = rebuilt.controllers.get(r["controller"])
        if ctrl is None:
            continue
        if r["controller"] != current and current is not None:
            ctrl.reset()
        current = r["controller"]
        for p_est, target in rebuilt.redesigns.get(r["k"], ()):
            assert isinstance(ctrl, OffsetFreeController)
            ctrl.install(p_est, target)
        if r.get("u_cmd") is None:
            ctrl.applied(r.get("u"))
            continue
        cmd = ctrl.update(np.asarray(r["h"], dtype=float), rebuilt.refs[tuple(r["h_ref"])])
        ctrl.applied(r.get("u"))
        diff = abs(float(cmd.u) - float(r["u_cmd"]))
        if not math.isfinite(diff):
            diff = math.inf
        if diff > tolerance and result["first_mismatch_k"] is None:
            result["first_mismatch_k"] = r["k"]
        worst = max(worst, diff)
        result["steps_compared"] += 1
    return worst


def verify_log(log: Log, tolerance: float = 1e-9) -> dict[str, Any]:
    """Re-run the logged controller(s) on the logged measurements; compare with the logged
    ``u_cmd``.

    Returns ``ok`` (largest difference within ``tolerance`` V), ``max_abs_diff_v``,
    ``steps_compared``, ``first_mismatch_k``, ``setpoints_exact`` and, when the design
    cannot be rebuilt, ``reason`` (``ok`` false).
    """
    result: dict[str, Any] = {
        "ok": False,
        "max_abs_diff_v": None,
        "steps_compared": 0,
        "first_mismatch_k": None,
    }
    config = log.metadata.get("config") or {}
    if "controller" not in config or "plant" not in config:
        result["reason"] = (
            "the log's metadata has no [controller] or [plant] configuration to rebuild the "
            "controller from"
        )
        return result
    t0 = time.perf_counter()
    try:
        rebuilt = _rebuild(log, config)
    except Exception as exc:  # any failure to rebuild is the answer, with its reason
        result["reason"] = (
            "the design cannot be rebuilt from the log's configuration: "
            f"{type(exc).__name__}: {exc}"
        )
        return result
    mismatch = _design_mismatch(log, rebuilt)
    if mismatch is not None:
        result["reason"] = mismatch
        return result
    result["setpoints_exact"] = rebuilt.exact
    worst = _compare(log, rebuilt, tolerance, result)
    result["max_abs_diff_v"] = worst
    result["ok"] = result["steps_compared"] > 0 and worst <= tolerance
    result["seconds"] = time.perf_counter() - t0
    if result["steps_compared"] == 0:
        result["reason"] = "no step of the log has a controller command to compare"
    if log.damaged:  # the lost records' commands are not verified: never ok
        result["ok"] = False
        result["reason"] = f"the log is damaged ({'; '.join(log.damage)}): its lost records "
        result["reason"] += "cannot be verified"
    return result
