"""Error base of :mod:`sim_backend` (misuse and start-up failures; expected faults are values)."""

from __future__ import annotations


class SimError(Exception):
    """Base of every exception raised by :mod:`sim_backend`; the message names the valid choices."""
