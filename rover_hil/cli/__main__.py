"""``python -m rover_hil.cli``: the same as the ``rover-hil`` command."""

from rover_hil.cli import entry

entry()
