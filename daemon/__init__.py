"""tankd: hardware-in-the-loop control daemon for a three-tank process rig."""

__version__ = "0.1.0"
