"""`rover-hil log`: info, recover, export."""

from __future__ import annotations

import sys
from typing import Any

import click

from rover_hil.cli.common import console, err_console
from rover_hil.errors import EXIT_FAILURE, EXIT_USAGE, RoverHilError


@click.group("log")
def log_group() -> None:
    """Log tools: info, recover, export."""


@log_group.command("info")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
def log_info(log: str) -> None:
    """Topics, counts, duration, config summary, drops and cycle gaps."""
    from rich.table import Table

    from rover_hil.recorder.logtools import info

    try:
        li = info(log)
    except RoverHilError as err:
        err_console.print(f"[red]{err}[/]")
        sys.exit(EXIT_FAILURE)
    except ValueError as err:
        err_console.print(f"[red]{err}[/]")
        sys.exit(EXIT_FAILURE)
    t = Table(title=f"{log}: {li.duration_s:.2f} s")
    t.add_column("topic")
    t.add_column("messages", justify="right")
    for name, n in sorted(li.topics.items()):
        t.add_row(name, str(n))
    console.print(t)
    for k, v in _log_info_extras(li).items():
        console.print(f"{k}: {v}")


def _log_info_extras(li: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in ("cycle_gaps", "gaps", "drops", "recorder", "summary"):
        if hasattr(li, k):
            out[k] = getattr(li, k)
    md = getattr(li, "metadata", {}) or {}
    if "rover_hil" in md:
        out["run"] = md["rover_hil"]
    return out


@log_group.command("recover")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.argument("out", type=click.Path(dir_okay=False))
def log_recover(log: str, out: str) -> None:
    """Rewrite a truncated log (as after a crash) into a complete, indexed file."""
    from rover_hil.recorder.logtools import recover

    rep = recover(log, out)
    console.print(rep)


@log_group.command("export")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--candump", "candump", type=click.Path(), default=None, help="Directory for one candump -l file per bus.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), default=None, help="CSV of the cycle topic.")
def log_export(log: str, candump: str | None, csv_path: str | None) -> None:
    """Export raw CAN (candump -l format, for canplayer) or the cycle topic (CSV)."""
    from rover_hil.recorder.logtools import export_candump, export_csv

    if not candump and not csv_path:
        err_console.print("give --candump DIR and/or --csv FILE")
        sys.exit(EXIT_USAGE)
    if candump:
        for p in export_candump(log, candump):
            console.print(f"wrote {p}")
    if csv_path:
        console.print(f"wrote {export_csv(log, csv_path)}")
