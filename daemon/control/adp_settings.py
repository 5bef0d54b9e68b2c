"""``[controller.adp]``: the settings of the ADP-MPC design and of its online step.

Declared once here (:func:`daemon.config.setting`), read by the offline design
(:mod:`daemon.control.design`), by the controllers that run it (:mod:`daemon.control.adp`,
the NMPC's warm start) and by the tools; a design file records them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from daemon.config import Section, check, load_section, section_to_dict, setting

__all__ = ["AdpSettings", "load_settings"]


@dataclass(frozen=True)
class AdpSettings(Section):
    """``[controller.adp]``: the ADP-MPC design and its online step (one declaration per key
    below; docs/benchmarks/controllers.md gives the measured effect of each choice).

    Δ is much longer than the loop period because the plant's time constants are 40-150 s:
    over one loop period the input has almost no effect, and the horizon N Δ must cover the
    slowest tank. ``add_equilibrium`` lets the quantised inputs hold the set point without
    chattering between two levels. ``hold_margin`` is a switching hysteresis against
    measurement noise; the stability certificate evaluates the memoryless law.
    """

    SECTION = "controller.adp"

    delta: float = setting(
        20.0,
        lo=0.0,
        lo_open=True,
        hi=600.0,
        unit="s",
        allowed="a prediction step in seconds, 0 < delta <= 600 (e.g. 20)",
        doc="prediction step (s); the loop still calls the controller every period",
    )
    levels: int = setting(
        6,
        lo=2,
        hi=64,
        allowed="a number of quantised inputs from 2 to 64 (the paper uses 6)",
        doc="M quantised inputs, evenly spaced on [u_min, u_max]",
    )
    add_equilibrium: bool = setting(
        True, doc="add the set point's equilibrium input to the candidates"
    )
    q: tuple[float, float, float] = setting(
        (1.0, 1.0, 1.0),
        lo=0.0,
        unit="1/m^2",
        allowed="three weights >= 0, not all zero",
        doc="diagonal of Q, weight of the level deviations (1/m^2)",
    )
    r: float = setting(
        0.01,
        lo=0.0,
        lo_open=True,
        unit="1/V^2",
        allowed="a positive weight of the input deviation (1/V^2), e.g. 0.01",
        doc="R, weight of the input deviation (1/V^2)",
    )
    horizon: int = setting(
        10,
        lo=1,
        hi=200,
        allowed="a horizon from 1 to 200 steps of delta (e.g. 10)",
        doc="N, prediction horizon in steps of delta",
    )
    terminal: Literal["q", "lyapunov"] = setting(
        "q", doc='"q" (Q_N = Q) or "lyapunov" (the cost of the free response to infinity)'
    )
    epsilon: float = setting(
        1e-3,
        lo=0.0,
        allowed="a pruning tolerance >= 0 (relative to state_scale), e.g. 1e-3",
        doc="relaxed pruning tolerance, relative to state_scale",
    )
    state_scale: float = setting(
        0.1,
        lo=0.0,
        lo_open=True,
        unit="m",
        allowed="a positive state scale in metres, e.g. 0.1",
        doc="state scale (m) of the pruning bound",
    )
    prune: bool = setting(
        True, doc="prune the tree level by level (false: all M^(N-1) matrices, small N only)"
    )
    prune_test: Literal["structured", "general"] = setting(
        "structured", doc='"structured" or "general" (the paper\'s eigenvalue test)'
    )
    refine_w: int = setting(
        2,
        lo=0,
        hi=1000,
        allowed="a number of ADP-2 samples per side from 0 to 1000",
        doc="ADP-2: samples on each side of the stage-1 winner",
    )
    refine_du: float = setting(
        0.02,
        lo=0.0,
        lo_open=True,
        unit="V",
        allowed="a positive ADP-2 sample spacing in volts, e.g. 0.02",
        doc="ADP-2: spacing of those samples (V)",
    )
    predictor: Literal["nonlinear", "linear"] = setting(
        "nonlinear", doc='"nonlinear" (RK4 over delta) or "linear" (ZOH model)'
    )
    substeps: int = setting(
        2,
        lo=1,
        hi=1000,
        allowed="RK4 sub-steps over delta from 1 to 1000",
        doc="RK4 sub-steps of the nonlinear predictor",
    )
    grid: int = setting(
        21,
        lo=2,
        hi=201,
        allowed="ADP-3 grid points per axis from 2 to 201",
        doc="ADP-3: grid points per axis of the state box",
    )
    regions_per_axis: int = setting(
        2,
        lo=1,
        hi=10,
        allowed="ADP-3 regions per axis from 1 to 10 (z = n^3)",
        doc="ADP-3: regions per axis (z = n^3)",
    )
    region_of: Literal["next", "current"] = setting(
        "next",
        doc='ADP-3: reduced set of the region of the "next" (predicted) or "current" levels',
    )
    margin: float = setting(
        0.005,
        lo=0.0,
        unit="m",
        allowed="a level margin >= 0 in metres, e.g. 0.005",
        doc="ADP-3: predicted levels stay in [0, hmax - margin] (m)",
    )
    hold_margin: float = setting(
        0.01,
        lo=0.0,
        hi=1.0,
        allowed="a relative cost margin from 0 (no hysteresis) to 1, e.g. 0.01",
        doc="keep the previous command while its cost is within this share of the best (0: off)",
    )
    cache_dir: str = setting(
        "", doc='design cache; "" = $TANKD_DESIGN_CACHE or ~/.cache/tankd/designs'
    )

    def validate(self) -> None:
        """The checks that relate several keys: Q not all zero, the tree size, the grid."""
        check(max(self.q) > 0, "controller.adp.q", self.q, "three weights >= 0, not all zero")
        if not self.prune:
            m = self.levels + int(self.add_equilibrium)
            check(
                m ** (self.horizon - 1) <= 2_000_000,
                "controller.adp.prune",
                self.prune,
                f"false only for small trees: {m}^{self.horizon - 1} matrices is too many; "
                "prune, or lower horizon",
            )
        check(
            self.grid - 1 >= self.regions_per_axis,
            "controller.adp.grid",
            self.grid,
            f"at least regions_per_axis + 1 = {self.regions_per_axis + 1} ADP-3 grid points "
            "per axis, so that every region has some",
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (design metadata, hashing)."""
        return section_to_dict(self)


def load_settings(table: Mapping[str, Any]) -> AdpSettings:
    """``[controller.adp]`` from the whole ``[controller]`` table (missing table: defaults)."""
    return load_section(AdpSettings, table.get("adp", {}), "controller.adp")
