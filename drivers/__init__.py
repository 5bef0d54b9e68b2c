"""Drivers: the hardware interface of the plant (FMU simulation, serial I/O board)."""

from drivers.base import (
    Driver,
    LinkLost,
    PlantFault,
    PlantTimeout,
    ProtocolError,
    Reading,
    SensorFault,
    Status,
)

__all__ = [
    "Driver",
    "LinkLost",
    "PlantFault",
    "PlantTimeout",
    "ProtocolError",
    "Reading",
    "SensorFault",
    "Status",
]
