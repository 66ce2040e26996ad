"""Telemetry: record types, schemas and keys, the zenoh link, operator commands, the monitor."""

#: Default wait [s] of ``rover-hil monitor`` for the first sample or state answer before it gives
#: up (exit 1); here, light, for the CLI's option default (the monitor module imports zenoh).
MONITOR_WAIT_S = 10.0
