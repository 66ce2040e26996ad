"""`rover-hil check-config`: what start-up would check, without starting."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rover_hil.cli.common import console, err_console
from rover_hil.errors import EXIT_USAGE


@click.command("check-config")
@click.argument("path", type=click.Path(dir_okay=False))
def check_config(path: str) -> None:
    """Validate a config as start-up would, without opening a bus: every field, the URDF
    (pinocchio) and the actuators' joints and limits against it, the EDS files, the zenoh
    endpoints and config, the CAN bus load at the configured rate and the command channel's
    security. Exit 0 when all is well, 2 naming the file and field otherwise."""
    from rich.markup import escape
    from rich.table import Table

    from rover_hil.config.preflight import preflight
    from rover_hil.config.rover import load_config
    from rover_hil.telemetry.commands import check_zenoh_security, load_zenoh_config

    # a ConfigError leaves through the CLI's boundary: one line naming file and field, exit 2
    cfg = load_config(path)
    report = preflight(cfg)
    zc = load_zenoh_config(cfg.resolve(cfg.telemetry.zenoh_config)) if cfg.telemetry.zenoh_config else None

    t = Table(title=f"{path}: bus load at {cfg.rate_hz:g} Hz")
    for col in ("bus", "bitrate", "load", "budget", "highest rate"):
        t.add_column(col)
    for b in report.bus_loads:
        t.add_row(b.name, f"{b.bitrate}", f"[{'red' if b.over_budget else 'green'}]{b.load * 100:.1f} %[/]",
                  f"{b.budget * 100:.0f} %", f"{b.max_rate_hz:.0f} Hz")
    console.print(t)
    for f in report.findings:
        err_console.print(f"[bold red]bus load:[/] {escape(f)}")
    security = check_zenoh_security(cfg.telemetry, zc, base_dir=Path.cwd())
    for f in security:
        err_console.print(f"[red]security:[/] {escape(f)}")
    if report.findings or security:
        sys.exit(EXIT_USAGE)
    console.print("[green]config ok[/]")
