"""Offline tools: ``tankd design``, ``certify``, ``campaign``, ``identify`` and ``plugins``.

They use the loop, the drivers and the controllers; none is a second implementation of them.
"""
