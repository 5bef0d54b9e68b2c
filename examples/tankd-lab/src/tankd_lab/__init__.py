"""A lab's own tankd plug-ins, installed with pip: a PI level controller (``lab-pi``) and a
Modbus TCP I/O driver (``lab-modbus``), with a Modbus server that serves tankd's FMU plant for
trying the driver without hardware (``tankd-lab-modbus-sim``)."""

__version__ = "0.1.0"
