"""Recording: the MCAP recorder, the in-memory recorder, log merging and the log tools."""
