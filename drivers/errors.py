"""Error types of the :mod:`drivers` package (one base: :class:`DriversError`).

Expected, recoverable conditions on the wire (bad frames, lost frames, bus errors) are
reported as values (events, counters, snapshot flags); these exceptions are for misuse
(invalid configuration, wrong call) and for start-up failures that stop the bring-up.
"""

from __future__ import annotations


class DriversError(Exception):
    """Base class of every exception raised by :mod:`drivers`."""


class SpecError(DriversError, ValueError):
    """An actuator or bus specification is invalid (the message names the field)."""


class FrameError(DriversError, ValueError):
    """A frame cannot be encoded/decoded (wrong length, out-of-type field)."""


class BusOpenError(DriversError):
    """A CAN bus could not be opened (the message names interface and channel)."""


class DriveStartupError(DriversError):
    """Configuration or enable sequence failed; the message names node and object/step."""
