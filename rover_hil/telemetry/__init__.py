"""Telemetry: record types, schemas and keys, the zenoh link, operator commands, the monitor."""
