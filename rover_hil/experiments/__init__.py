"""The paper's experiments (``rover-hil experiments``), the clipped baseline, and the plots."""
