"""rover_hil: hardware-in-the-loop bridge and whole-body impedance controller for planetary rovers."""

__version__ = "0.1.0"
