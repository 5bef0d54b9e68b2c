"""``lab-modbus``: the plant behind a Modbus TCP I/O unit (a PLC or a DAQ), on pymodbus.

``[driver.lab-modbus]``: ``host`` (default ``"127.0.0.1"``), ``port`` (502), ``device_id`` (1),
``timeout_s`` (0.5). The register map is :mod:`tankd_lab.registers`. A cycle is one read of
the sample registers and one write of the command registers, each a single request. No
request is retried: a late answer in a control loop is a fault (:class:`PlantTimeout`), not
something to wait out.

On virtual time (``tankd run --fast``) the unit must advance one period per command, which it
says in its lock-step register; any other unit is refused when the driver opens.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from drivers.base import (
    ConfigError,
    Driver,
    LinkLost,
    PlantParams,
    PlantTimeout,
    ProtocolError,
    Reading,
    SensorFault,
    Status,
)
from tankd_lab import registers as rg

__all__ = ["ModbusDriver", "make"]

#: the keys of ``[driver.lab-modbus]``, their defaults and types
DEFAULTS: dict[str, Any] = {"host": "127.0.0.1", "port": 502, "device_id": 1, "timeout_s": 0.5}


class ModbusDriver(Driver):
    """The read/write lifecycle of :class:`drivers.base.Driver` over Modbus TCP."""

    name = "lab-modbus"

    def __init__(self, host: str, port: int, device_id: int, timeout_s: float) -> None:
        self.host, self.port, self.device_id = host, port, device_id
        self.timeout_s = timeout_s
        self._client: ModbusTcpClient | None = None
        self._seq = 0
        self._k = 0
        self.lockstep = False

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "host": self.host,
            "port": self.port,
            "device_id": self.device_id,
        }

    def open(self) -> None:
        client = ModbusTcpClient(self.host, port=self.port, timeout=self.timeout_s, retries=0)
        if not client.connect():
            raise LinkLost(f"no Modbus TCP unit answers at {self.host}:{self.port}")
        self._client = client
        _, _, _, self.lockstep = rg.decode_sample(self._request("read"))
        if self.virtual_time and not self.lockstep:
            self.close()
            raise ConfigError(
                f"loop.fast = true needs a unit that advances one period per command, and the "
                f"one at {self.host}:{self.port} runs on its own clock; run without --fast"
            )
        self.stop()
        self._k = 0

    def _request(self, kind: str, values: list[int] | None = None) -> list[int]:
        """One request; pymodbus's failures become the plant fault family."""
        if self._client is None:
            raise LinkLost("the Modbus driver is not open")
        where = f"Modbus unit {self.host}:{self.port}"
        try:
            if kind == "read":
                rr = self._client.read_holding_registers(
                    rg.SAMPLE, count=rg.SAMPLE_COUNT, device_id=self.device_id
                )
            else:
                assert values is not None
                rr = self._client.write_registers(rg.COMMAND, values, device_id=self.device_id)
        except ConnectionException as exc:
            raise LinkLost(f"{where}: the connection is gone ({exc})") from exc
        except ModbusIOException as exc:
            raise PlantTimeout(f"{where}: no answer within {self.timeout_s} s ({exc})") from exc
        except ModbusException as exc:
            raise ProtocolError(f"{where}: {exc}") from exc
        except OSError as exc:  # pymodbus lets the socket's own errors through (a reset)
            raise LinkLost(f"{where}: the connection is gone ({exc})") from exc
        if rr.isError():
            raise ProtocolError(f"{where} refused the {kind}: {rr}")
        return list(rr.registers) if kind == "read" else []

    def read(self) -> Reading:
        h, status, seq, _ = rg.decode_sample(self._request("read"))
        t = self._k * self.period if self.lockstep else time.monotonic()
        dead = rg.dead_channels(h)
        reading = Reading(t, np.array(h), Status(status), seq)
        if dead:
            raise SensorFault(f"level sensor(s) {dead} read NaN", dead, reading)
        return reading

    def _command(self, u: float, enabled: bool) -> None:
        self._seq = (self._seq + 1) & 0xFFFF
        self._request("write", rg.encode_command(u, enabled, self._seq))
        self._k += 1

    def write(self, u: float) -> None:
        self._command(u, True)

    def stop(self) -> None:
        self._command(0.0, False)

    def close(self) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        try:
            client.write_registers(
                rg.COMMAND, rg.encode_command(0.0, False, self._seq + 1), device_id=self.device_id
            )
        except (ModbusException, OSError):
            pass  # the unit is gone: its own watchdog stops the pump
        finally:
            client.close()


def _checked(name: str, table: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(table) - set(DEFAULTS))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'driver.{name}.{k}' for k in unknown)}; "
            f"allowed: {', '.join(DEFAULTS)}"
        )
    values = {**DEFAULTS, **table}
    for key, default in DEFAULTS.items():
        value = values[key]
        ok = isinstance(value, type(default)) and not isinstance(value, bool)
        if isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
        if key == "port":
            ok = ok and 0 < value < 65536
        if not ok:
            raise ConfigError(
                f"driver.{name}.{key} = {value!r} is not allowed: a {type(default).__name__} "
                f"like {default!r}"
            )
    return values


def make(table: Mapping[str, Any], params: PlantParams) -> Driver:
    """The driver from ``[driver.lab-modbus]`` (no connection yet: :meth:`ModbusDriver.open`)."""
    v = _checked("lab-modbus", table)
    return ModbusDriver(str(v["host"]), int(v["port"]), int(v["device_id"]), float(v["timeout_s"]))
