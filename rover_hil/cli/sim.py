"""`rover-hil sim`: the emulator in a child process and the daemon against it."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

import click

from rover_hil.cli.common import (
    OUT_FILE,
    SECONDS,
    console,
    cycle_progress,
    err_console,
    load_config_option,
    print_summary,
    scenario_option,
)

#: the Foxglove layout shipped in configs/ (its 3-D, plot and log panels on our topics)
FOXGLOVE_LAYOUT = "foxglove-layout.json"


@click.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False),
              help="Rover config (default: the shipped configs/sim.yaml).")
@click.option("--scenario", default="tcp-regulation", show_default=True, help="Scenario name or file.")
@click.option("--duration", type=SECONDS, default=None, help="Seconds of control time (default: the scenario's).")
@click.option("--realtime/--fast", default=False, show_default=True,
              help="Real-time clock, or lock-step (default: reproducible at any wall-clock speed).")
@click.option("--log", "log_path", type=OUT_FILE, default=None,
              help="MCAP log path (default: runs/rover-hil-SCENARIO-YYYYmmdd-HHMMSS.mcap, the folder "
                   "runs/ of the current directory created if missing).")
@click.option("--isolate/--no-isolate", default=True, show_default=True,
              help="Run inside a loopback-only network namespace when the machine allows it (not for "
                   "a config with SocketCAN buses, whose interfaces are the host's).")
def sim(config: str | None, scenario: str, duration: float | None, realtime: bool, log_path: str | None,
        isolate: bool) -> None:
    """Emulator (child process) + daemon over the emulated buses: the embedded default, no argument needed.

    Lock-step (--fast) by default: the emulator steps on every SYNC, so the run is the same at any
    wall-clock speed. --realtime runs the daemon on its real-time clock against the emulator.
    The summary ends with the commands to look at the log (log info, plot, Foxglove).
    """
    from rover_hil.sim import netns

    cfg, cfg_path = load_config_option(config)
    # SocketCAN interfaces (vcan0, can0) live in the host's network namespace: a new one has none
    socketcan = sorted(n for n, b in cfg.buses.items() if b.interface == "socketcan")
    if isolate and socketcan and not netns.inside():
        err_console.print(f"sim: not isolated: buses {', '.join(socketcan)} are on SocketCAN, whose "
                          "interfaces a new network namespace would not have", markup=False)
    elif isolate and not netns.inside() and netns.available():
        argv = [sys.executable, "-m", "rover_hil.cli", *sys.argv[1:]]
        os.execvpe("unshare", netns.wrap(argv), netns.env())
    from rover_hil.sim.launch import run_sim

    sc, run_cfg = scenario_option(scenario, cfg)
    dur = duration if duration is not None else sc.duration_s
    from rover_hil.daemon.loop import default_log_path

    lp = Path(log_path) if log_path else default_log_path(sc.name)
    console.print(f"log: {lp}", markup=False)
    total = 0 if realtime else int(round(dur * cfg.rate_hz))  # (real time: the clock is the bar)
    with cycle_progress(sc.name, total) as progress:
        res = run_sim(cfg_path, scenario, duration_s=dur, clock="realtime" if realtime else "fast",
                      log_path=lp, progress=progress)
    print_summary(res, f"rover-hil sim: {sc.name}")
    if res.summary is not None:
        late = late_frame_note(res.summary.counters, realtime=realtime,
                               receive_timeout_ms=run_cfg.loop.receive_timeout_ms, drive_side="the emulator",
                               hint="Lock-step (--fast, the default) has none.")
        if late:
            console.print(late, markup=False, soft_wrap=True)
        if lp.exists():
            console.print("\n".join(next_steps(lp)), markup=False, soft_wrap=True)
    sys.exit(res.exit_code)


def late_frame_note(counters: Mapping[str, int], *, realtime: bool, receive_timeout_ms: float,
                    drive_side: str, hint: str = "") -> str:
    """One line saying what the run's ``ev_late_frame`` count means ("" when there is none).

    A ``late_frame`` is a drive's TPDO that came after the receive window of its SYNC (or a second
    TPDO1 of one node in one window: the older one was late). On the real-time clock the window is
    ``loop.receive_timeout_ms`` after the SYNC: frames of ``drive_side`` answering later are used
    one cycle late (the cycle keeps those drives' previous values, counted in
    ``stale_node_cycles``), a sign of a machine not keeping up. In lock-step the window closes on
    the drive side's TIME frame, after all its answers: none is expected there, unless the drive
    side hung (a ``hang`` event). ``hint`` ends the real-time line.
    """
    n = int(counters.get("ev_late_frame", 0))
    if n == 0:
        return ""
    if realtime:
        return (f"ev_late_frame={n}: drive frames that came after the {receive_timeout_ms:g} ms receive "
                f"window of their SYNC ({drive_side} answered late); those cycles used the drives' "
                f"previous feedback (stale_node_cycles).{' ' + hint if hint else ''}")
    return (f"ev_late_frame={n}: drive frames that came after the lock-step answer of their SYNC was "
            f"closed; none is expected in lock-step unless {drive_side} hung (see the log's events)")


def next_steps(log: Path) -> list[str]:
    """The lines that end the summary: the commands a user runs next on ``log``."""
    from rover_hil.config.rover import shipped_configs_dir

    plots = log.with_name(log.stem + "-plots")
    lines = ["next (what the log holds; its plots; Foxglove):",
             f"  rover-hil log info {log}",
             f"  rover-hil plot {log} -o {plots}"]
    layout = shipped_configs_dir() / FOXGLOVE_LAYOUT
    if layout.is_file():
        lines.append(f"  Foxglove: Open local file {log}, layout: import {_short(layout)}")
    else:
        lines.append(f"  Foxglove: Open local file {log}")
    return lines


def _short(p: Path) -> str:
    """``p`` relative to the current directory when it lies under it, else absolute."""
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p.resolve())
