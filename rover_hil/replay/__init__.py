"""Replay: re-run the daemon against a log's recorded drive answers and compare (``rover-hil replay``).

:mod:`~rover_hil.replay.input` reads a log back, :mod:`~rover_hil.replay.player` plays its drive
side, :mod:`~rover_hil.replay.run` runs the daemon against it, :mod:`~rover_hil.replay.compare`
compares, :mod:`~rover_hil.replay.golden` makes the golden logs of ``logs/``.
"""
