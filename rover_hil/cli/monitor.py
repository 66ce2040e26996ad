"""`rover-hil monitor`: live telemetry from zenoh."""

from __future__ import annotations

import sys

import click

from rover_hil.cli.common import SECONDS, console, err_console
from rover_hil.telemetry import MONITOR_WAIT_S


@click.command()
@click.option("--rover-id", default="lru", show_default=True,
              help="The <id> of the keys rover/<id>/** to show.")
@click.option("--connect", multiple=True, default=("tcp/127.0.0.1:7447",), show_default=True,
              help="zenoh endpoint(s) of the daemon (its telemetry.listen); repeatable.")
@click.option("--duration", type=SECONDS, default=None, help="Exit after this many seconds.")
@click.option("--wait", "wait_s", type=SECONDS, default=MONITOR_WAIT_S, show_default=True,
              help="Give up (exit 1) if nothing arrives from rover/<id>/** within this many seconds.")
def monitor(rover_id: str, connect: tuple[str, ...], duration: float | None, wait_s: float) -> None:
    """Live telemetry table from zenoh (another process or machine).

    Says what it waits for (rover/<id>/** on the endpoint), then asks the daemon for its current
    state: a monitor started late still shows the mode, why the rover is safe, and the recent
    events. Per drive: its CiA 402 state, fresh / STALE (did its TPDO1 answer the cycle's SYNC)
    and the age of its feedback in cycles. Exit 0 once something arrived, 1 if nothing did
    within --wait (or --duration), 2 if the zenoh session cannot be opened.
    """
    from rover_hil.telemetry.monitor import run_monitor

    sys.exit(run_monitor(rover_id, list(connect), duration_s=duration, console=console,
                         err_console=err_console, wait_s=wait_s))
