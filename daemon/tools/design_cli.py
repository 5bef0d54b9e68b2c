"""``tankd design``: compute (or fetch from the cache) an ADP-MPC design and save it.

    tankd design [--config FILE] [--setpoint H1=0.10] [-o FILE] [--json]

Reads ``[plant]`` and ``[controller.adp]`` from the configuration file (defaults without
one), prints the matrices kept per level of the tree, μ, the ADP-3 sizes and the time, and
writes the design file with ``-o``. Progress goes to stderr when stderr is a terminal.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from daemon.config import ConfigError, read_toml
from daemon.control.adp_settings import load_settings
from daemon.control.design import default_cache_dir, get_design
from daemon.control.design_file import Design, save_design
from daemon.model import PlantParams, setpoint_from_spec

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``tankd design``."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="TOML file with [plant] and [controller.adp] (default: built-in defaults)",
    )
    parser.add_argument(
        "--setpoint",
        default="H1=0.10",
        metavar="SPEC",
        help="set point: one tank's level 'H3=0.18' or a full equilibrium 'H1,H2,H3' in metres "
        "(default H1=0.10)",
    )
    parser.add_argument("-o", "--output", metavar="FILE", help="write the design file (.npz) here")
    parser.add_argument(
        "--json", action="store_true", help="print the design's metadata as JSON instead of a table"
    )


class _Progress:
    """A one-line progress bar on stderr, shown only on a terminal."""

    def __init__(self) -> None:
        self.enabled = sys.stderr.isatty()

    def __call__(self, level: int, levels: int, size: int) -> None:
        if not self.enabled:
            return
        width = 30
        filled = int(width * level / max(levels, 1))
        sys.stderr.write(
            f"\rtree level {level}/{levels} [{'#' * filled}{'.' * (width - filled)}] {size} "
            "matrices"
        )
        if level == levels:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _summary(design: Design, wall_s: float, output: str | None) -> str:
    m = design.meta
    lines = [
        f"set point      {design.ref.describe()}",
        f"inputs U_v     {', '.join(f'{v:.4f}' for v in m['u_levels'])} V",
        f"delta, N       {design.settings.delta:g} s, {design.settings.horizon}",
        "level  generated  kept",
    ]
    for i, (c, k) in enumerate(zip(m["level_candidates"], m["level_sizes"])):
        lines.append(f"{i:5d}  {c:9d}  {k:4d}")
    lines += [
        f"mu             {m['mu']}",
        f"ADP-3 subset   {m['mu_adp3']} (regions {m['regions']}: sizes "
        f"{', '.join(map(str, m['region_sizes']))})",
        f"design time    {m['design_time_s']:.3f} s (this call {wall_s:.3f} s)",
        f"key            {m['key']}",
    ]
    if output:
        lines.append(f"written        {output}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """Run ``tankd design``; configuration and set point errors propagate as
    ConfigError/SetpointError.
    """
    cfg: dict[str, Any] = read_toml(args.config) if args.config else {}
    try:
        params = PlantParams.from_mapping(cfg.get("plant", {}))
    except ValueError as exc:
        raise ConfigError(f"[plant] {exc}") from None
    settings = load_settings(cfg.get("controller", {}))
    ref = setpoint_from_spec(args.setpoint, params)
    t0 = time.perf_counter()
    design = get_design(params, ref, settings, progress=_Progress())
    wall = time.perf_counter() - t0
    if args.output:
        save_design(design, args.output)
    if args.json:
        out = dict(design.meta)
        out["call_time_s"] = wall
        out["cache_dir"] = str(settings.cache_dir or default_cache_dir())
        if args.output:
            out["output"] = args.output
        print(json.dumps(out, indent=1, sort_keys=True))
    else:
        print(_summary(design, wall, args.output))
    return 0
