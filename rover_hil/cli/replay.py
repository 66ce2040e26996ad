"""`rover-hil replay` and `rover-hil golden`: log-driven regression."""

from __future__ import annotations

import gc
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import click

from rover_hil.cli.common import OUT_DIR, OUT_FILE, SECONDS, cycle_progress
from rover_hil.errors import EXIT_FAILURE, EXIT_OK
from rover_hil.fileio import write_text_atomic


@click.command()
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--check", is_flag=True, help="Compare the replayed RPDOs, modes and events with the recorded ones (exit 1 if they differ).")
@click.option("--config", "config", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Replace the config stored in the log (the scenario's overrides still apply).")
@click.option("--report", "report_path", type=OUT_FILE, default=None, help="Write the report as JSON here.")
@click.option("--out", "out_path", type=OUT_FILE, default=None, help="Also record the replay as MCAP here.")
@click.option("--transport", type=click.Choice(["sync", "virtual", "network"]), default="sync", show_default=True,
              help="How the recorded drives reach the daemon: sync (in the daemon's thread), virtual (a thread "
                   "per python-can virtual bus), network (the config's own buses; only inside a loopback-only namespace).")
def replay(log: str, check: bool, config: str | None, report_path: str | None, out_path: str | None,
           transport: str) -> None:
    """Re-run the daemon (lock-step) against the drive answers recorded in LOG.

    Ctrl-C or SIGTERM stops the replay after the current cycle (exit 130, nothing compared, no
    report; ``--out`` keeps the cycles replayed)."""
    from rover_hil.cli import skip_teardown_at_exit
    from rover_hil.daemon.session import StopFlag
    from rover_hil.errors import Interrupted
    from rover_hil.replay.compare import summary_lines
    from rover_hil.replay.input import load_replay_input
    from rover_hil.replay.run import replay_log

    skip_teardown_at_exit()  # (all that is left at exit is freeing memory)
    with _modules_frozen():
        inp = load_replay_input(log, config_path=config)
        stop = StopFlag()
        stop.install()
        try:
            with cycle_progress("replay", inp.cycles) as progress:
                rep = replay_log(log, inp=inp, transport=transport, out_path=out_path, progress=progress,
                                 should_stop=stop)[0]
        finally:
            stop.restore()
    if stop():
        kept = f"; {out_path} holds the cycles replayed" if out_path else ""
        raise Interrupted(f"replay of {log} interrupted by {stop.signal_name or 'a stop request'}: "
                          f"nothing compared, no report written{kept}")
    for line in summary_lines(rep, max_channels=None if check else 0):
        _echo(line)
    if report_path:
        write_text_atomic(Path(report_path), json.dumps(rep.as_dict(), indent=2) + "\n")
        _echo(f"wrote {report_path}")
    if check:
        sys.exit(rep.exit_code)
    sys.exit(EXIT_FAILURE if any(n.startswith("player:") for n in rep.notes) else EXIT_OK)


def _echo(line: str) -> None:
    """Print one plain line (rich's console would cut it at the terminal's width, or at 80
    columns in a pipe); a reader that went away (``| head``) ends the command with exit 1 and
    nothing more said, as rich's console does."""
    try:
        click.echo(line)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(EXIT_FAILURE)


@contextmanager
def _modules_frozen() -> Iterator[None]:
    """While the block runs, the garbage collector leaves alone every object that exists now
    (:func:`gc.freeze`: the modules the command imported, which live as long as the process);
    its collections during the replay (the daemon's before its loop among them) scan only what
    the replay makes. Afterwards they are collected as usual again (:func:`gc.unfreeze`)."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


@click.command()
@click.option("--out", "out_dir", type=OUT_DIR, default="logs", show_default=True,
              help="Folder of the golden logs.")
@click.option("--duration", type=SECONDS, default=None,
              help="Seconds of control time for every scenario (default: each scenario's whole duration_s).")
@click.option("--scenario", "scenarios", multiple=True, help="Only these scenarios (repeatable; default: all shipped).")
def golden(out_dir: str, duration: float | None, scenarios: tuple[str, ...]) -> None:
    """Regenerate the golden logs (one lock-step run of each shipped scenario, with its ground
    truth) and their sidecars."""
    from rover_hil.cli.common import console, err_console
    from rover_hil.replay.golden import MAX_LOG_BYTES, regenerate

    results = regenerate(out_dir, duration, scenarios=scenarios or None,
                         progress=lambda n: console.print(f"running {n} ...", markup=False))
    too_big = False
    for r in results:
        m = r.sidecar.get("measured", {})
        console.print(f"{r.log_path}: {r.sidecar['cycles']} cycles, {r.size_bytes / 1e6:.2f} MB, "
                      f"final mode {m.get('final_mode')}", markup=False)
        too_big = too_big or r.size_bytes >= MAX_LOG_BYTES
    if too_big:
        err_console.print(f"[red]a golden log is larger than {MAX_LOG_BYTES} bytes[/]")
        sys.exit(EXIT_FAILURE)
