"""``tankd emulate``: the FMU plant served as an MT-BOARD (``docs/protocol.md``) on a pty or TCP.

``tankd emulate [--link PATH | --tcp PORT] [--lockstep] [--faults SPEC] [--config FILE]``

This module is the process: its flags, the plant and the board it builds from the
configuration, and the loop that serves the board on its port until SIGTERM or SIGINT.
The parts it puts together are modules of their own: the board's protocol logic over the
plant (:mod:`drivers.emulator_board`), the pty or TCP port (:mod:`drivers.emulator_ports`),
the fault plan of ``--faults`` with its syntax (:mod:`drivers.emulator_faults`) and the
configuration, ``[emulator]`` and the plant tables (:mod:`drivers.emulator_settings`).

The plant is an FMU behind :class:`drivers.fmu.FmuDriver` (the project's, or any FMI 2.0
FMU mapped as for ``tankd run``: ``[emulator] fmu`` and ``[driver.fmu.variables]``); the
protocol is :mod:`drivers.mtboard`, the same codec the serial driver uses.

Time. By default the plant runs in real time: it advances by one period ``Ts`` at the
absolute times ``t0 + k*Ts`` with the pump as last set. With ``--lockstep`` it advances by
exactly one period per SET_READ (and not otherwise), so a daemon in fast mode runs a whole
scenario over a real pty in seconds and sees the same plant as over the FMU driver. The
*board time* (``t`` in fault windows) is the plant time.

One thread serves everything from a ``select`` loop (requests, plant steps, watchdog,
delayed replies, fault windows), so the board state needs no locks and every request is
answered as soon as it is read (well within the 2 ms of the spec).

``--trace FILE`` writes one JSON line per request, per sample (with the plant's true
levels) and per board event (for tests and debugging); ``--levels H1,H2,H3`` sets the
start levels. Each change of the plant is a ``plant_change`` line in the trace.
"""

from __future__ import annotations

import argparse
import logging
import math
import select
import signal
import sys
import time
from pathlib import Path
from typing import Any

from daemon.model import PlantParams
from drivers.emulator_board import Board
from drivers.emulator_faults import FaultPlan
from drivers.emulator_ports import PtyPort, TcpPort
from drivers.emulator_settings import EmulatorSettings, load_settings

__all__ = ["add_arguments", "make_plant", "main", "serve"]

log = logging.getLogger(__name__)


class _Shutdown(Exception):
    pass


def serve(board: Board, port: PtyPort | TcpPort) -> None:
    """Run the board on ``port`` until SIGTERM/SIGINT."""
    pending: list[tuple[float, bytes]] = []
    plugged = True
    while True:
        wall = time.monotonic()
        board.tick(wall)
        if board.unplugged(wall) == plugged:
            plugged = not plugged
            if plugged:
                port.plug()
                board.event("plug", f"port back: {port.describe()}")
            else:
                port.unplug()
                pending.clear()
                board.event("unplug", "port unplugged")
        while pending and pending[0][0] <= wall:
            port.send(pending.pop(0)[1])
        deadline = min(board.next_deadline(), pending[0][0] if pending else math.inf, wall + 0.05)
        fds = port.fds() if plugged else []
        board.flush_trace()
        ready, _, _ = select.select(fds, [], [], max(0.0, deadline - time.monotonic()))
        for fd in ready:
            data = port.readable(fd)
            if data:
                now = time.monotonic()
                board.tick(now)
                replies = board.handle(data, now)
                board.flush_trace()  # a host that has its reply finds the request in the trace
                for due, raw in replies:
                    if due <= now and not pending:
                        port.send(raw)
                    else:
                        pending.append((due, raw))
                pending.sort(key=lambda x: x[0])


# --------------------------------------------------------------------------------------
# Command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``tankd emulate``."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--link", type=Path, help="symlink to create to the pty's device (removed at exit)"
    )
    where.add_argument(
        "--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0: any free port)"
    )
    parser.add_argument(
        "--lockstep", action="store_true", help="advance the plant one period per SET_READ"
    )
    parser.add_argument(
        "--faults", help="fault injection spec, e.g. 'seed=1,garbage=0.05,unplug@5+1'"
    )
    parser.add_argument(
        "--levels", help="start levels H1,H2,H3 in m (default emulator.initial_levels)"
    )
    parser.add_argument("--config", type=Path, help="TOML file with [emulator] and [plant]")
    parser.add_argument(
        "--trace", type=Path, help="write every request and board event as JSON lines here"
    )


def make_plant(
    settings: EmulatorSettings, params: PlantParams, plant_table: dict[str, Any] | None = None
) -> Any:
    """The FMU plant (through the FMU driver), opened at the start levels.

    ``plant_table`` holds the :data:`~drivers.emulator_settings.PLANT_KEYS` of ``[driver.fmu]``
    (the plant's own parameters and changes).
    """
    from drivers.fmu import make as make_fmu

    table: dict[str, Any] = {
        **(plant_table or {}),
        "h0": list(settings.initial_levels),
        "substeps": settings.substeps,
    }
    if settings.fmu:
        table["fmu"] = settings.fmu
    plant = make_fmu(table, params)
    plant.period = settings.period
    plant.open()
    return plant


def main(args: argparse.Namespace) -> int:
    """``tankd emulate``: serve until SIGTERM or SIGINT."""
    logging.basicConfig(level=logging.INFO, format="tankd emulate: %(message)s", stream=sys.stderr)
    settings, params, plant_table = load_settings(args)
    faults = FaultPlan.parse(settings.faults)
    plant = make_plant(settings, params, plant_table)
    trace = open(args.trace, "a", encoding="utf-8") if args.trace else None  # noqa: SIM115 - closed in the finally below, with the port and the plant
    port: PtyPort | TcpPort = PtyPort(args.link) if args.link is not None else TcpPort(args.tcp)

    def shutdown(signum: int, frame: Any) -> None:
        raise _Shutdown(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, shutdown)
    signal.signal(signal.SIGINT, shutdown)
    board = Board(plant, settings, faults, args.lockstep, trace)
    try:
        port.plug()
        mode = "lockstep" if args.lockstep else "real time"
        board.event(
            "ready",
            f"serving MT-BOARD {settings.protocol_major}.{settings.protocol_minor} ({mode}) on "
            f"{port.describe()}",
            port=port.describe(),
        )
        print(f"ready {port.describe()}", flush=True)
        serve(board, port)
    except _Shutdown as exc:
        log.info("stopping on %s after %d plant steps (t = %.2f s)", exc, board.steps, board.t)
    finally:
        port.unplug()
        plant.close()
        if trace is not None:
            trace.close()
    return 0
