"""The real-time loop: read, interlocks, estimate, control, clamp, write, once a period.

Nothing here serves a client, encodes a log or computes a design: the service process
(:mod:`daemon.service`) runs this loop in a process of its own and talks to it through
:mod:`daemon.rt.ring` and a command pipe.
"""
