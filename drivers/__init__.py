"""Drivers: the hardware interface of the plant (FMU simulation, serial I/O board).

The driver contract (:class:`~drivers.base.Driver`, its readings and its faults) is
:mod:`drivers.base`, the import path for plug-in drivers.
"""
