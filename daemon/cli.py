"""The ``tankd`` command line: one entry point, one module per subcommand.

Each subcommand lives in its own module, which provides ``add_<name>_arguments(parser)``
(or ``add_arguments``) and ``<name>_main(args) -> int`` (or ``main``). A new command is one
entry of :data:`COMMANDS`; this module imports its module only when that command runs.

Light commands (``--help``, ``status``, ``setpoint``, ``stop``, ``controller``) start within
a few tenths of a second because neither this module nor their command module imports
numpy, numba, scipy, mcap, casadi or dask at the top: heavy imports go inside the
functions that need them, and ``tests/test_cli_startup.py`` checks ``sys.modules`` of a
child process. Keep this module's imports to the standard library and
:mod:`daemon.config`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from daemon import __version__
from daemon.config import ConfigError, SetpointError

__all__ = ["main", "COMMANDS"]

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("daemon.service.run", "run the control loop against a plant (FMU or serial board)"),
    "design": ("daemon.tools.design_cli", "compute an ADP controller design offline and save it"),
    "certify": (
        "daemon.tools.certify_cli",
        "a posteriori stability certificate of an ADP design",
    ),
    "campaign": (
        "daemon.tools.campaign_cli",
        "robustness campaign: many fast closed-loop runs on a Dask cluster",
    ),
    "emulate": (
        "drivers.avrsim",
        "serve the FMU plant as an MT-BOARD over a pty or TCP, or the firmware on a simulated chip",
    ),
    "replay": ("daemon.logs.replay", "analyse MCAP logs: metrics, plots, CSV, verification"),
    "identify": ("daemon.tools.identify", "fit the plant model's parameters to MCAP logs"),
    "config": (
        "daemon.service.example_config",
        "print the example configuration: every key documented",
    ),
    "status": ("daemon.service.client", "ask a running daemon for its status"),
    "setpoint": ("daemon.service.client", "change a running daemon's set point"),
    "controller": ("daemon.service.client", "swap a running daemon's controller"),
    "stop": ("daemon.service.client", "stop a running daemon (the pump stopped, the log finished)"),
    "plugins": (
        "daemon.tools.plugins_cli",
        "list the controllers and drivers: built-in and installed",
    ),
}


def _build_parser(
    argv: Sequence[str],
) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser | None]:
    parser = argparse.ArgumentParser(
        prog="tankd",
        description="Hardware-in-the-loop control daemon for a three-tank process rig (ADP-MPC).",
    )
    parser.add_argument("--version", action="version", version=f"tankd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    chosen_parser = None
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            mod = importlib.import_module(module)
            adder = getattr(mod, f"add_{name}_arguments", None) or mod.add_arguments
            adder(p)
            p.set_defaults(_module=mod, _name=name)
            chosen_parser = p
    return parser, chosen_parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand; configuration errors exit with code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser, _ = _build_parser(argv)
    except ModuleNotFoundError as exc:
        print(
            f"tankd: this installation lacks a part of tankd ({exc.name}); "
            "reinstall with pip install -e .",
            file=sys.stderr,
        )
        return 2
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    mod = args._module
    runner = getattr(mod, f"{args._name}_main", None) or mod.main
    try:
        return int(runner(args) or 0)
    except (ConfigError, SetpointError) as exc:
        print(f"tankd {args._name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
