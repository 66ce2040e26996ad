"""The ``rover-hil`` command line (click): the only place that prints."""

from rover_hil.cli.app import main

__all__ = ["main"]
