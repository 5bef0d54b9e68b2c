"""``tankd certify``: the command line of the stability certificate.

The arguments choose the design (a file, or one computed per set point from a
configuration), the grid and the executor (local processes or a Dask cluster); ``main``
runs :func:`daemon.tools.certify.certify` and prints the certificate, or with
``--setpoints`` the envelope of a range of set points. The exit code says whether the
design is certified on the grid.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from daemon.config import ConfigError, read_toml
from daemon.control.adp_settings import load_settings
from daemon.control.design import get_design
from daemon.control.design_file import load_design
from daemon.model import PlantParams, setpoint_from_spec
from daemon.tools.certify import certify, setpoint_range
from daemon.tools.certify_chunks import CertificateResult, Grid

__all__ = ["add_arguments", "main"]

#: set point used without --design or --setpoint
DEFAULT_SETPOINT = "H1=0.10"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``tankd certify``."""
    _add_design_arguments(parser)
    _add_grid_arguments(parser)
    parser.add_argument(
        "--method",
        choices=("ADP-1", "ADP-2", "ADP-3"),
        default="ADP-1",
        help="which ADP law's value J* and closed loop are certified (default ADP-1, the paper's)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: all cores)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="run the chunks (and with --setpoints the designs) on this Dask scheduler's workers",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _add_design_arguments(parser: argparse.ArgumentParser) -> None:
    """Which design is certified: a file, or one computed per set point from a configuration."""
    parser.add_argument(
        "--design",
        type=Path,
        help="design file (.npz from 'tankd design'); default: design from --config",
    )
    parser.add_argument(
        "--config",
        type=Path,
        help="TOML file with [plant], [controller.adp] and [cluster] (used without --design)",
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--setpoint",
        help=f"set point without --design, 'H1=0.10' or three levels (default {DEFAULT_SETPOINT})",
    )
    which.add_argument(
        "--setpoints",
        metavar="Hk=FROM:TO:STEP",
        help="certify the design of every set point of a range, e.g. H1=0.05:0.18:0.005",
    )


def _add_grid_arguments(parser: argparse.ArgumentParser) -> None:
    """The grid of states: its step or size, and its box."""
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--step",
        type=float,
        help="grid step in metres on each axis (e.g. 0.001 for the paper's grid)",
    )
    size.add_argument(
        "--points", type=int, help="about this many grid points in all (default 1000000)"
    )
    parser.add_argument(
        "--box",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        help="level range of the grid on every axis in metres (default 0 .. hmax)",
    )


def _grid(args: argparse.Namespace, hmax: float) -> Grid:
    lo, hi = (0.0, hmax) if args.box is None else (float(args.box[0]), float(args.box[1]))
    if not 0.0 <= lo < hi <= hmax:
        raise ConfigError(f"--box {lo} {hi} is not allowed: need 0 <= LO < HI <= hmax = {hmax} m")
    box_lo, box_hi = (lo, lo, lo), (hi, hi, hi)
    if args.step is not None:
        return Grid.from_step(box_lo, box_hi, args.step)
    return Grid.from_points(box_lo, box_hi, args.points if args.points is not None else 1_000_000)


def _cluster(data: dict[str, Any], args: argparse.Namespace) -> Any:
    """The cluster settings when the chunks go to Dask (``--scheduler`` or ``[cluster] scheduler``),
    else None.
    """
    from daemon.cluster import ClusterSettings
    from daemon.config import load_section

    settings = load_section(ClusterSettings, data.get("cluster", {}), "cluster")
    scheduler = args.scheduler or settings.scheduler
    return (
        ClusterSettings(scheduler, settings.workers, settings.timeout_s, settings.dashboard)
        if scheduler
        else None
    )


def _envelope(
    args: argparse.Namespace, data: dict[str, Any], params: PlantParams, cluster: Any
) -> int:
    """``--setpoints``: a certificate per set point of the range, a table (or --json) of them
    all.
    """
    specs = setpoint_range(args.setpoints)
    table = data.get("controller", {})
    settings = load_settings(table)
    for spec in specs:
        setpoint_from_spec(spec, params)  # an unreachable set point is an error before any work
    grid = _grid(args, params.hmax)
    bar = sys.stderr.isatty()
    if cluster is not None:
        from daemon.cluster import open_client
        from daemon.tools import certify_dask

        with open_client(cluster) as client:
            results = certify_dask.certify_envelope(
                client, params, specs, table, grid, args.method, progress=bar
            )
    else:
        results = [
            certify(
                get_design(params, setpoint_from_spec(spec, params), settings),
                grid,
                workers=args.workers,
                method=args.method,
                progress=bar,
            )
            for spec in specs
        ]
    rows = [{"spec": spec, **r.to_dict()} for spec, r in zip(specs, results)]
    if args.json:
        print(json.dumps({"setpoints": rows}, indent=1))
    else:
        _print_envelope(rows, grid, args.method)
    return 0 if all(r.max_c < 0 for r in results) else 1


def _print_envelope(rows: list[dict[str, Any]], grid: Grid, method: str) -> None:
    """The ``--setpoints`` table: one line per set point, then the verdict."""
    print(f"grid {grid.n[0]}x{grid.n[1]}x{grid.n[2]} = {grid.size} points per set point ({method})")
    print(
        f"{'set point':<14} {'H1':>7} {'H2':>7} {'H3':>7} {'c2':>12} {'worst h (m)':>26} "
        f"{'c < 0':>9}"
    )
    for r in rows:
        h = ", ".join(f"{v:.4f}" for v in r["worst_h"])
        sp = r["setpoint"]
        print(
            f"{r['spec']:<14} {sp[0]:7.4f} {sp[1]:7.4f} {sp[2]:7.4f} "
            f"{r['c2']:12.6g} {h:>26} {100 * r['share_negative']:8.4f}%"
        )
    bad = [r["spec"] for r in rows if not r["max_c"] < 0]
    print(
        "certified on the grid at every set point"
        if not bad
        else f"NOT certified at {', '.join(bad)}"
    )


def main(args: argparse.Namespace) -> int:
    """Run the certificate; exit code 0 if max c < 0 (certified on the grid), 1 otherwise."""
    data = read_toml(args.config) if args.config else {}
    cluster = _cluster(data, args)
    if args.setpoints:
        if args.design is not None:
            raise ConfigError(
                "--setpoints computes a design per set point: give --config (or nothing), not "
                "--design"
            )
        return _envelope(args, data, PlantParams.from_mapping(data.get("plant", {})), cluster)
    if args.design is not None:
        if args.setpoint or args.config:
            raise ConfigError(
                "--design fixes the plant, settings and set point: give either --design or "
                "--config/--setpoint"
            )
        design = load_design(args.design)
    else:
        params = PlantParams.from_mapping(data.get("plant", {}))
        table = data.get("controller", {})
        ref = setpoint_from_spec(args.setpoint or DEFAULT_SETPOINT, params)
        design = get_design(params, ref, load_settings(table))
    grid = _grid(args, design.params.hmax)
    if cluster is not None:
        from daemon.cluster import open_client

        with open_client(cluster) as client:
            res = certify(
                design, grid, method=args.method, progress=sys.stderr.isatty(), client=client
            )
    else:
        res = certify(
            design, grid, workers=args.workers, method=args.method, progress=sys.stderr.isatty()
        )
    if args.json:
        print(json.dumps(res.to_dict(), indent=1))
    else:
        _print_result(res)
    return 0 if res.max_c < 0 else 1


def _print_result(res: CertificateResult) -> None:
    """The certificate of one set point as text: design, grid, worst point, rate, verdict."""
    print(
        f"design {res.design_key[:12]} at set point H = "
        f"{', '.join(f'{v:.4f}' for v in res.setpoint)} m ({res.method})"
    )
    print(
        f"grid {res.grid_n[0]}x{res.grid_n[1]}x{res.grid_n[2]} = {res.points} points over "
        f"[{res.grid_lo[0]:.4f}, {res.grid_hi[0]:.4f}] m per axis ({res.excluded} at the set "
        "point excluded)"
    )
    print(
        f"max c(x) = {res.max_c:.6g}  (c2 = {res.c2:.6g}) at h = "
        f"({', '.join(f'{v:.4f}' for v in res.worst_h)}) m"
    )
    print(f"share of points with c < 0: {100 * res.share_negative:.4f} %")
    print(
        f"{res.points_per_s / 1e6:.3f} M points/s on {res.workers} worker(s), {res.seconds:.1f} s"
    )
    print(
        "certified on the grid: J* decreases at every point"
        if res.max_c < 0
        else "NOT certified: J* does not decrease at the worst point"
    )
