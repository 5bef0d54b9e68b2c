"""``tankd identify``: fit the plant model's parameters to the levels and inputs of tankd logs.

The fit is an output-error (simulation-error) least-squares problem. Each log is cut into
segments of consecutive valid samples; each segment is simulated from its own start
levels with the logged input held over each cycle (the loop applies ``u`` of step ``k``
from ``t_k`` to ``t_{k+1}``), by the compiled RK4 step of :mod:`daemon.model._jit` (the
model's own functions, so the fitted parameters mean exactly what ``[plant]`` means),
and the residuals are simulated minus measured levels, summed over blocks of
:data:`~daemon.tools.identify_fit.BLOCK_S` (the simulation itself runs sample by sample).

Samples and gaps:

- a stopped pump (``u`` null: the overflow interlock, or a stop after bad readings) is
  zero inflow; while its readings stay valid (``interlock`` ``ok`` or ``overflow``) the
  segment goes on, draining the tanks;
- a bad reading or a failed write (``interlock`` ``hold`` or ``fault``, a level null), a
  gap in the cycle index ``k`` (dropped records) or a non-increasing time ends the
  segment; the next valid sample starts a new one, simulated again from its measured
  levels;
- segments shorter than :data:`~daemon.tools.identify_segments.MIN_SEGMENT_S` are left out.

Time. The simulation runs over the log's own times ``t``, so the ticks a real-time
overrun skipped pass in it as they passed on the plant. Whether the log's clock supports
that is checked per log (:mod:`daemon.tools.identify_timing`): the report says how many ticks
were skipped, a log whose plant was off its clock is cut at every skip with a warning (and
refused, naming the cause, when nothing is left), and commands that reached a rig's pump
late are warned about.

The start levels of every segment are fitted along with the parameters (three nuisance
parameters per segment), so measurement noise on the first sample does not bias the fit.
Several logs are fitted jointly: one parameter set, each log's segments with their own
start levels.

What the data determine. Standard errors come from the Jacobian at the solution and the
residual variance, with the start levels projected out (the marginal covariance of the
parameters). The same projected Jacobian, in relative units, gives the fit's condition
number and its singular directions; a parameter whose relative standard error would
exceed :data:`~daemon.tools.identify_fit.REL_SD_LIMIT` even at a residual noise of only
:data:`~daemon.tools.identify_fit.NOISE_FLOOR_M` is not identifiable from these logs, and the
fit is refused (:class:`~daemon.tools.identify_fit.NotIdentifiable`, exit
code 2) naming the parameters, the combination the data leave free, the ``--fit`` that
the data do determine, and the experiment that would excite the rest. The pump gain
``kq`` and dead zone ``u0`` enter only through the inflow ``kq * (u - u0)``: they are told
apart only by an input that takes several values.

Exit codes: 0 done; 2 bad input (flags, a file that is not a tankd log, a log without a
usable segment) or parameters the logs do not identify.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daemon.config import ConfigError
from daemon.logs.figures import save_figure
from daemon.logs.read import read_log
from daemon.tools.identify_fit import Fit, NotIdentifiable, identify
from daemon.tools.identify_segments import (
    DEFAULT_FIT,
    FIT_NAMES,
    LogData,
    log_data,
    parse_fit,
    simulate,
    start_plant,
)

__all__ = [
    "fit_to_json",
    "plant_toml",
    "format_report",
    "plot_fit",
    "add_arguments",
    "main",
]

FloatArray = NDArray[np.float64]


# ----------------------------------------------------------------------------- output


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def fit_to_json(fit: Fit) -> dict[str, Any]:
    """The JSON document of ``tankd identify --json``.

    ``params`` maps each fitted name to its ``value``, ``stderr`` (the same unit), the
    ``start`` value and the relative standard error; ``correlation`` maps pairs of names
    to the parameters' correlation; ``plant`` is the full ``[plant]`` table written by
    ``--toml``. ``logs`` lists per log the samples and segments used, what was left out,
    and a simulated plant's own parameters and changes when the metadata has them.
    ``residual_rms_m`` is over every sample used; ``true_levels_rms_m``
    compares the fitted model's levels with the plant's true ones (FMU logs; null when
    a log has none); ``iterations`` counts the solver's residual evaluations.
    """
    return {
        "params": _params_json(fit),
        "residual_rms_m": fit.residual_rms_m,
        "residual_rms_start_m": fit.residual_rms_start_m,
        "true_levels_rms_m": fit.true_levels_rms_m,
        "condition": _finite(fit.condition),
        "singular_values": [float(x) for x in fit.singular_values],
        "correlation": {
            a: {b: float(fit.correlation[i, j]) for j, b in enumerate(fit.names)}
            for i, a in enumerate(fit.names)
        },
        "n_samples": fit.n_samples,
        "n_segments": fit.n_segments,
        "iterations": fit.iterations,
        "jacobians": fit.jacobians,
        "time_s": fit.time_s,
        "start_source": fit.start_source,
        "solver": fit.message,
        "logs": [
            {
                "path": str(d.path),
                "samples": d.samples,
                "segments": len(d.segments),
                "skipped_invalid": d.skipped_invalid,
                "skipped_short": d.skipped_short,
                "simulated_plant": d.simulated_plant,
                "plant_changes_t": list(d.plant_changes),
                **_timing_json(d),
            }
            for d in fit.logs
        ],
        "plant": fit.plant.to_dict(),
    }


def _timing_json(d: LogData) -> dict[str, Any]:
    """A log's clock in :func:`fit_to_json`: overruns, ticks skipped, notes and warnings."""
    t = d.timing
    if t is None:
        return {}
    return {
        "overruns": t.overruns,
        "skipped_ticks": t.skipped_ticks,
        "plant_on_ticks": t.on_ticks,
        "timing_notes": t.notes(),
        "timing_warnings": t.warnings(),
    }


def _params_json(fit: Fit) -> dict[str, dict[str, float | None]]:
    """``params`` of :func:`fit_to_json`: value, standard error, start, relative error."""
    return {
        n: {
            "value": float(v),
            "stderr": float(s),
            "start": float(v0),
            "rel_stderr": _finite(s / abs(v)) if v else None,
        }
        for n, v, s, v0 in zip(fit.names, fit.values, fit.stderr, fit.start)
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def plant_toml(fit: Fit) -> str:
    """A ``[plant]`` table with the fitted values (the rest from the start), for a configuration
    file.
    """
    lines = [
        f"# fitted by tankd identify from {', '.join(d.path.name for d in fit.logs)}",
        f"# start: {fit.start_source}; residual RMS {fit.residual_rms_m * 1e3:.4g} mm",
        "# standard errors: " + ", ".join(f"{n} {s:.3g}" for n, s in zip(fit.names, fit.stderr)),
        "[plant]",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in fit.plant.to_dict().items()]
    return "\n".join(lines) + "\n"


def format_report(fit: Fit) -> str:
    """The fit for people: one row per parameter, then the fit's figures."""
    rows = [("parameter", "start", "fitted", "std. error", "rel. error", "change")]
    for n, v0, v, s in zip(fit.names, fit.start, fit.values, fit.stderr):
        rows.append(
            (
                n,
                f"{v0:.6g}",
                f"{v:.6g}",
                f"{s:.3g}",
                f"{100 * s / abs(v):.3g} %" if v else "-",
                f"{100 * (v / v0 - 1):+.3f} %" if v0 else "-",
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "-" * len(lines[0]))
    corr = np.abs(fit.correlation - np.eye(len(fit.names)))
    i, j = np.unravel_index(int(np.argmax(corr)), corr.shape) if corr.size > 1 else (0, 0)
    lines += [
        "",
        f"residual RMS {fit.residual_rms_m * 1e3:.4g} mm (at the start "
        f"{fit.residual_rms_start_m * 1e3:.4g} mm); "
        f"condition {fit.condition:.3g}",
        f"{fit.n_samples} samples in {fit.n_segments} segment(s) of {len(fit.logs)} log(s); "
        f"{fit.iterations} evaluations in {fit.time_s:.2f} s; start: {fit.start_source}",
    ]
    if corr.size > 1:
        lines.append(
            f"strongest correlation: {fit.names[i]} / {fit.names[j]} {fit.correlation[i, j]:+.3f}"
        )
    for d in fit.logs:
        skipped = d.timing.skipped_ticks if d.timing is not None else 0
        lines.append(f"{d.path.name}: {skipped} tick(s) skipped")
        lines += [f"  {note}" for note in (d.timing.notes() if d.timing is not None else [])]
    return "\n".join(lines)


def _pyplot() -> Any:
    """matplotlib's pyplot on the file backend, or a ConfigError saying how to install it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError(
            "--plot needs matplotlib: install it with pip install 'tankd[plot]'"
        ) from None
    return plt


def plot_fit(fit: Fit, path: Path) -> Path:
    """Measured levels against the levels simulated with the fitted and with the start parameters,
    and the input.
    """
    plt = _pyplot()
    segments = [s for d in fit.logs for s in d.segments]
    fitted = simulate(fit.plant, segments, fit.h0)
    started = simulate(fit.start_plant, segments, fit.h0)
    n_logs = len(fit.logs)
    fig, axes = plt.subplots(
        2 * n_logs, 1, figsize=(9, 5.5 * n_logs), constrained_layout=True, squeeze=False
    )
    colours = ["tab:blue", "tab:orange", "tab:green"]
    for li, d in enumerate(fit.logs):
        ax_h, ax_u = axes[2 * li, 0], axes[2 * li + 1, 0]
        ax_u.sharex(ax_h)
        labelled = False
        for seg, lf, ls in zip(segments, fitted, started):
            if seg.log != li:
                continue
            for c in range(3):
                for levels, style, what in (
                    (seg.h, {"lw": 0.6, "alpha": 0.6}, "measured"),
                    (lf, {"lw": 1.2, "ls": "--"}, "fitted"),
                    (ls, {"lw": 0.8, "ls": ":"}, "start"),
                ):
                    ax_h.plot(
                        seg.t,
                        levels[:, c],
                        color=colours[c],
                        label=None if labelled else f"H{c + 1} {what}",
                        **style,
                    )
            labelled = True
            ax_u.step(seg.t, seg.u, where="post", color="k", lw=0.8)
        ax_h.set(
            ylabel="level (m)",
            title=f"{d.path.name}: measured, fitted (--) and start (:) parameters",
        )
        ax_u.set(ylabel="pump (V)", xlabel="t (s)")
        ax_h.legend(fontsize=7, ncol=3)
        for ax in (ax_h, ax_u):
            ax.grid(alpha=0.3)
    return save_figure(fig, path, ConfigError)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``tankd identify``."""
    parser.add_argument(
        "logs", nargs="+", type=Path, metavar="LOG.mcap", help="tankd MCAP log(s), fitted jointly"
    )
    parser.add_argument(
        "--fit",
        default=",".join(DEFAULT_FIT),
        metavar="NAMES",
        help=f"comma-separated parameters to fit, from {', '.join(FIT_NAMES)} "
        f"(default {','.join(DEFAULT_FIT)}); the others stay at their start values",
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="take the starting guess from this file's [plant] (default: the first log's plant)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--toml", type=Path, metavar="OUT", help="write the fitted [plant] table to OUT"
    )
    parser.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="save measured against simulated levels (needs matplotlib)",
    )


def main(args: argparse.Namespace) -> int:
    """Run ``tankd identify``; returns the exit code (bad input and unidentifiable parameters
    raise).
    """
    names = parse_fit(args.fit)
    read = [read_log(p) for p in args.logs]
    for log in read:
        if not log.complete:
            print(log.describe_cut(), file=sys.stderr)
    data = [log_data(log, i) for i, log in enumerate(read)]
    for d in data:
        for warning in d.timing.warnings() if d.timing is not None else []:
            print(f"{d.path}: warning: {warning}", file=sys.stderr)
        if d.plant_changes:
            times = ", ".join(f"{t:g}" for t in d.plant_changes)
            print(
                f"{d.path}: warning: the simulated plant's parameters change during this log (at t "
                f"= {times} s): "
                "the fit finds one parameter set for the whole log",
                file=sys.stderr,
            )
    start, source = start_plant(args.config, data)
    try:
        fit = identify(data, names, start, source)
    except NotIdentifiable as exc:
        if args.json:
            print(
                json.dumps(
                    {
                        "error": str(exc),
                        "unidentifiable": list(exc.names),
                        "suggested_fit": list(exc.suggested_fit),
                    },
                    indent=2,
                )
            )
        raise
    if args.toml is not None:
        try:
            args.toml.write_text(plant_toml(fit))
        except OSError as exc:
            raise ConfigError(f"--toml {args.toml}: {exc.strerror or exc}") from None
        print(f"wrote the fitted [plant] table to {args.toml}", file=sys.stderr)
    if args.plot is not None:
        print(f"wrote the figure {plot_fit(fit, args.plot)}", file=sys.stderr)
    print(json.dumps(fit_to_json(fit), indent=2) if args.json else format_report(fit))
    return 0
