"""Controllers: pure computation behind one ``update(h, ref)`` call (no I/O, no clocks).

The interface is :mod:`daemon.control.base`; each control law is a module of its own.
"""
