"""`rover-hil monitor`: live telemetry from zenoh."""

from __future__ import annotations

import sys

import click

from rover_hil.cli.common import SECONDS, console


@click.command()
@click.option("--rover-id", default="lru", show_default=True)
@click.option("--connect", multiple=True, default=("tcp/127.0.0.1:7447",), show_default=True,
              help="zenoh endpoint(s) of the daemon.")
@click.option("--duration", type=SECONDS, default=None, help="Exit after this many seconds.")
def monitor(rover_id: str, connect: tuple[str, ...], duration: float | None) -> None:
    """Live telemetry table from zenoh (another process or machine)."""
    from rover_hil.telemetry.monitor import run_monitor

    sys.exit(run_monitor(rover_id, list(connect), duration_s=duration, console=console))
