"""The control daemon: lifecycle, read -> update -> write cycle, safety, and its parts."""
