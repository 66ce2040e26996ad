"""`rover-hil log`: info, recover, export.

Errors leave through the CLI's boundary (:mod:`rover_hil.cli.boundary`): a missing, foreign or
damaged log is exit 1, an output that would overwrite the log (or another log) exit 2, each as
one stderr line naming the file. ``log info`` prints what it could read of a damaged file and
then fails (exit 1) with the line saying where it is damaged.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from rover_hil.cli.common import OUT_FILE, console, err_console
from rover_hil.errors import EXIT_USAGE

#: longest text (a topic, the run's metadata) printed from a log [characters]
_MAX_NAME_CHARS, _MAX_VALUE_CHARS = 200, 2000


def _shown(value: Any, limit: int = _MAX_NAME_CHARS) -> str:
    """``value`` as printable text: control characters escaped (no terminal escapes from a
    hostile log), at most ``limit`` characters."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(value))
    return text if len(text) <= limit else text[:limit] + "..."


@click.group("log")
def log_group() -> None:
    """Log tools: info, recover, export."""


@log_group.command("info")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
def log_info(log: str) -> None:
    """Topics, counts, duration, config summary, drops and cycle gaps; whether the file is complete.

    Exit 1 if the file is damaged (truncated or corrupt): what could be read is printed first.
    """
    from rich.markup import escape
    from rich.table import Table

    from rover_hil.recorder.logtools import DamagedLogError, info

    li = info(log)
    t = Table(title=escape(f"{_shown(log)}: {li.duration_s:.2f} s"))
    t.add_column("topic")
    t.add_column("messages", justify="right")
    for name, n in sorted(li.topics.items()):
        t.add_row(escape(_shown(name)), str(n))
    console.print(t)
    for k, v in _log_info_extras(li).items():
        console.print(f"{k}: {_shown(v, _MAX_VALUE_CHARS)}", markup=False)
    if li.damage:
        raise DamagedLogError(li.damage, path=li.path, offset=li.readable_bytes,
                              reason=li.stop_reason)


def _log_info_extras(li: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "complete": "yes" if li.complete else f"no ({li.stop_reason})",
        "size": f"{li.file_bytes} bytes ({li.readable_bytes} readable), {li.chunks} chunks, "
                f"{li.message_count} messages",
    }
    for k in ("cycle_gaps", "gaps", "drops", "recorder", "summary"):
        if hasattr(li, k):
            out[k] = getattr(li, k)
    md = getattr(li, "metadata", {}) or {}
    if "rover_hil" in md:
        out["run"] = md["rover_hil"]
    return out


@log_group.command("recover")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.argument("out", type=OUT_FILE)
@click.option("--force", is_flag=True, help="Replace OUT even if it is an existing MCAP log (never LOG itself).")
def log_recover(log: str, out: str, force: bool) -> None:
    """Rewrite a truncated log (as after a crash) into a complete, indexed file OUT.

    OUT is written atomically; it is never LOG itself (nor a link to it) and, without --force,
    never another existing MCAP log (exit 2).
    """
    from rover_hil.recorder.logtools import recover
    from rover_hil.recorder.reading import DamagedLogError

    rep = recover(log, out, replace_log=force)
    kept = (f"{rep.messages_kept} messages in {rep.chunks_kept} chunks, {rep.metadata_kept} metadata, "
            f"{rep.attachments_kept} attachments")
    if rep.status == "empty":  # (expected outcome, but the command did not do what was asked)
        raise DamagedLogError(f"nothing in {log} could be recovered ({rep.reason}); {out} is a valid "
                              "log without messages", path=Path(log), offset=0, reason=rep.reason)
    if rep.status == "complete":
        console.print(f"{log} was complete: copied to {out} ({kept})", markup=False)
    else:
        console.print(f"recovered {out}: {kept}; the {rep.bytes_discarded} bytes after the last complete "
                      f"record were discarded ({rep.reason})", markup=False)


def _iface_pairs(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict[str, str]:
    """``--iface BUS=IFACE`` (repeatable) as ``{bus: iface}``; a malformed or repeated one is a
    usage error (exit 2). Whether the bus exists and the name is an interface name is checked
    against the log (:func:`rover_hil.recorder.logtools.export_can`)."""
    out: dict[str, str] = {}
    for v in values:
        bus, eq, iface = v.partition("=")
        if not eq or not bus or not iface:
            raise click.BadParameter(f"{v!r} is not BUS=IFACE; valid: e.g. wheels=can0", ctx, param)
        if bus in out:
            raise click.BadParameter(f"bus {bus!r} is given twice; valid: one --iface per bus", ctx, param)
        out[bus] = iface
    return out


@log_group.command("export")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--can", "can_out", type=click.Path(), default=None,
              help="Raw CAN: a folder for one file per bus (<log stem>_<bus>.<ext>, created if "
                   "missing), or a .log/.asc/.blf file for all buses in time order.")
@click.option("--format", "can_format", type=click.Choice(["candump", "asc", "blf"]), default=None,
              help="Raw CAN format (python-can's writers): candump (candump -L text with R/T "
                   "direction; canplayer, log2asc), asc (Vector ASC), blf (Vector BLF). "
                   "Default: from the --can file's extension, else candump.")
@click.option("--candump", "candump", type=click.Path(), default=None,
              help="Same as --can PATH --format candump.")
@click.option("--iface", "ifaces", multiple=True, metavar="BUS=IFACE", callback=_iface_pairs,
              help="Interface name of a bus's frames (repeatable), e.g. --iface arm=vcan1. Default: "
                   "the rover's SocketCAN names: the log's own socketcan channel, else the one of "
                   "configs/lru.yaml (wheels=can0, arm=can1), whatever transport the log was on.")
@click.option("--csv", "csv_path", type=OUT_FILE, default=None, help="CSV of the cycle topic.")
@click.option("--topic", "topic", default=None,
              help="Topic of the CSV (default: the log's one /rover/<id>/tlm/cycle).")
@click.pass_context
def log_export(ctx: click.Context, log: str, can_out: str | None, can_format: str | None,
               candump: str | None, ifaces: dict[str, str], csv_path: str | None,
               topic: str | None) -> None:
    """Export raw CAN (candump, ASC or BLF, with python-can's writers) or the cycle topic (CSV).

    CAN frames get the rover's SocketCAN interface names (--iface to change them), their R/T
    direction and unix epoch times (docs/can.md, "Exports"). Outputs are written atomically,
    never over LOG or another MCAP log (exit 2).
    """
    from rover_hil.cli.common import OUT_DIR
    from rover_hil.recorder.logtools import can_output, export_can, export_csv

    def usage(line: str) -> None:
        err_console.print(f"log export: {line}", markup=False)
        sys.exit(EXIT_USAGE)

    if can_out and candump:
        usage("give --can OUT or --candump OUT, not both (--candump OUT is --can OUT --format candump)")
    if candump:
        if can_format not in (None, "candump"):
            usage(f"--candump writes candump; for --format {can_format} give --can OUT")
        can_out, can_format = candump, "candump"
    if not can_out and not csv_path:
        usage("give --can OUT (or --candump OUT) and/or --csv FILE")
    if not can_out and (can_format or ifaces):
        usage(f"{'--format' if can_format else '--iface'} applies to the raw CAN export: give --can OUT")
    if can_out:
        option = "--candump" if candump else "--can"
        fmt, single = can_output(can_out, can_format)
        param = next(p for p in ctx.command.params if p.name == ("candump" if candump else "can_out"))
        (OUT_FILE if single else OUT_DIR).convert(can_out, param, ctx)
        rep = export_can(log, can_out, fmt=fmt, bus_to_iface=ifaces)
        for p in rep.files:
            console.print(f"wrote {p}", markup=False, soft_wrap=True)
        console.print(f"{option} ({rep.fmt}): interfaces "
                      f"{', '.join(f'{b}={i}' for b, i in rep.ifaces.items())}; times: {rep.times}",
                      markup=False, soft_wrap=True)
    if csv_path:
        console.print(f"wrote {export_csv(log, csv_path, topic=topic)}", markup=False)
