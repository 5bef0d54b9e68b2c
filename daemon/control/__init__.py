"""Controllers: pure computation behind one ``update(h, ref)`` call (no I/O, no clocks)."""

from daemon.control.base import Command, Controller, FixedVoltage

__all__ = ["Command", "Controller", "FixedVoltage"]
