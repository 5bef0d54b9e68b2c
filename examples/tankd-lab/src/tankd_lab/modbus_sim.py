"""``tankd-lab-modbus-sim``: tankd's FMU plant served as a Modbus TCP I/O unit, on pymodbus's
own server, for trying the ``lab-modbus`` driver (and a lab's tests) without the rig.

The unit is lock-step: every command (a write of registers 0..3, :mod:`tankd_lab.registers`)
advances the plant by one period with that command held, or with the pump stopped, and the
sample registers then hold the levels after it. The plant is tankd's FMU driver
(``drivers.registry.make_driver("fmu", ...)``), started at the scenario's levels with its
measurement noise, so that a run over Modbus meets the plant a run with ``--plant fmu``
meets.

    tankd-lab-modbus-sim --port 5020 --scenario S1

It prints ``listening on HOST:PORT`` once it accepts connections (``--port 0``: a free port,
the one printed) and serves until it is terminated, or, with ``--stop-after N``, until it has
served N commands: then it goes away mid-run as an unplugged unit does.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from daemon.model import PlantParams
from daemon.model.scenarios import SCENARIOS
from drivers.base import Driver
from drivers.registry import make_driver
from tankd_lab import registers as rg

__all__ = ["PlantUnit", "main"]


class PlantUnit:
    """The plant behind the registers: steps it on each command, publishes each sample."""

    def __init__(self, plant: Driver, stop: asyncio.Event, stop_after: int = 0) -> None:
        self.plant = plant
        self.samples = 0
        self.commands = 0
        self.stop, self.stop_after = stop, stop_after

    def publish(self, registers: list[int]) -> None:
        """The plant's current measurement into the sample registers."""
        reading = self.plant.read()
        sample = rg.encode_sample(
            [float(v) for v in reading.h], int(reading.status), self.samples, True
        )
        registers[rg.SAMPLE : rg.SAMPLE + len(sample)] = sample
        self.samples += 1

    async def action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: Any,
    ) -> ExcCodes | None:
        """pymodbus's hook on every request: a command steps the plant, then the sample."""
        if values is None or address != rg.COMMAND:
            return None
        if count != 4 or start_address != 0:
            return ExcCodes.ILLEGAL_ADDRESS
        u, enabled, _ = rg.decode_command(list(values))
        if enabled:
            self.plant.write(u)
        else:
            self.plant.stop()
        self.commands += 1
        self.publish(registers)
        if self.commands == self.stop_after:
            self.stop.set()
        return None


def _plant(scenario: str, period: float) -> Driver:
    p = PlantParams()
    sc = SCENARIOS[scenario]
    table = {
        "h0": [float(v) for v in sc.initial_levels(p)],
        "noise_std": sc.noise_std,
        "noise_seed": sc.seed,
    }
    plant = make_driver("fmu", table, p)
    plant.period = period
    plant.virtual_time = True
    return plant


async def serve(host: str, port: int, scenario: str, period: float, stop_after: int = 0) -> None:
    """Serve the plant of ``scenario`` until SIGTERM or SIGINT (or ``stop_after`` commands)."""
    plant = _plant(scenario, period)
    plant.open()
    stop = asyncio.Event()
    unit = PlantUnit(plant, stop, stop_after)
    # the first sample, before any command: the plant at its start levels
    registers: list[int] = [0] * rg.SIZE
    unit.publish(registers)
    block = SimData(0, values=registers, datatype=DataType.REGISTERS)
    server = ModbusTcpServer(
        SimDevice(1, simdata=[block], action=unit.action), address=(host, port)
    )
    await server.serve_forever(background=True)
    # the listener is up after serve_forever(background=True): its socket has the bound port
    bound = server.transport.sockets[0].getsockname()  # type: ignore[union-attr]  # set by listen
    print(f"listening on {bound[0]}:{bound[1]}", flush=True)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await server.shutdown()
    plant.close()
    print(f"served {unit.commands} commands", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    ap.add_argument("--port", type=int, default=5020, help="TCP port (0: a free one), 5020")
    ap.add_argument("--scenario", default="S1", choices=sorted(SCENARIOS), type=str.upper)
    ap.add_argument("--period", type=float, default=0.01, help="plant time per command (s)")
    ap.add_argument(
        "--stop-after", type=int, default=0, help="go away after this many commands (0: never)"
    )
    args = ap.parse_args(argv)
    asyncio.run(serve(args.host, args.port, args.scenario, args.period, args.stop_after))
    return 0


if __name__ == "__main__":
    sys.exit(main())
