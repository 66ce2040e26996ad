"""`rover-hil check-config`: what start-up would check, without starting."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rover_hil.cli.common import console, err_console, fail_config, load_config_option
from rover_hil.errors import EXIT_USAGE, ConfigError


@click.command("check-config")
@click.argument("path", type=click.Path(dir_okay=False))
def check_config(path: str) -> None:
    """Validate a config: fields, CAN bus load at the configured rate, command-channel security."""
    from rich.table import Table

    from drivers.load import bus_frame_set, bus_load, max_rate_hz
    from rover_hil.config.drives import actuator_spec

    cfg, _ = load_config_option(path)
    ok = True
    t = Table(title=f"{path}: bus load at {cfg.rate_hz:g} Hz")
    for col in ("bus", "bitrate", "load", "budget", "highest rate"):
        t.add_column(col)
    for name, bus in cfg.buses.items():
        specs = [actuator_spec(a) for a in cfg.actuators if a.bus == name]
        fs = bus_frame_set(specs)
        load = bus_load(fs, cfg.rate_hz, bus.bitrate)
        top = max_rate_hz(fs, bus.bitrate, bus.load_budget)
        bad = load > bus.load_budget
        ok = ok and not bad
        t.add_row(name, f"{bus.bitrate}", f"[{'red' if bad else 'green'}]{load * 100:.1f} %[/]",
                  f"{bus.load_budget * 100:.0f} %", f"{top:.0f} Hz")
    console.print(t)
    from rover_hil.telemetry.commands import check_zenoh_security, load_zenoh_config

    try:
        zc = load_zenoh_config(cfg.resolve(cfg.telemetry.zenoh_config)) if cfg.telemetry.zenoh_config else None
    except ConfigError as err:
        fail_config(err)
    findings = check_zenoh_security(cfg.telemetry, zc, base_dir=Path.cwd())
    for f in findings:
        err_console.print(f"[red]security:[/] {f}")
    if not ok:
        err_console.print("[bold red]bus load exceeds the budget[/]: lower rate_hz to the highest rate shown, "
                          "or send TPDO2 less often (tpdo2_every)")
    if not ok or findings:
        sys.exit(EXIT_USAGE)
    console.print("[green]config ok[/]")
