"""Benchmarks (``rover-hil bench``): the control core per cycle and the loop figures."""
