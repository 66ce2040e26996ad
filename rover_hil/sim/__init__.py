"""Simulation runs: emulator process, in-process runs, ``rover-hil sim``, netns, ground truth."""
