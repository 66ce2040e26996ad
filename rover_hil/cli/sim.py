"""`rover-hil sim`: the emulator in a child process and the daemon against it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from rover_hil.cli.common import (
    OUT_FILE,
    SECONDS,
    cycle_progress,
    load_config_option,
    print_summary,
    scenario_option,
)


@click.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False),
              help="Rover config (default: the shipped configs/sim.yaml).")
@click.option("--scenario", default="tcp-regulation", show_default=True, help="Scenario name or file.")
@click.option("--duration", type=SECONDS, default=None, help="Seconds of control time (default: the scenario's).")
@click.option("--realtime/--fast", default=False, show_default=True,
              help="Real-time clock, or lock-step (default: reproducible at any wall-clock speed).")
@click.option("--log", "log_path", type=OUT_FILE, default=None, help="MCAP log path.")
@click.option("--isolate/--no-isolate", default=True, show_default=True,
              help="Run inside a loopback-only network namespace when the machine allows it.")
def sim(config: str | None, scenario: str, duration: float | None, realtime: bool, log_path: str | None,
        isolate: bool) -> None:
    """Emulator (child process) + daemon over the emulated buses: the embedded default, no argument needed.

    Lock-step (--fast) by default: the emulator steps on every SYNC, so the run is the same at any
    wall-clock speed. --realtime runs the daemon on its real-time clock against the emulator.
    """
    from rover_hil.sim import netns

    if isolate and not netns.inside() and netns.available():
        argv = [sys.executable, "-m", "rover_hil.cli", *sys.argv[1:]]
        os.execvpe("unshare", netns.wrap(argv), netns.env())
    from rover_hil.sim.launch import run_sim

    cfg, cfg_path = load_config_option(config)
    sc, _ = scenario_option(scenario, cfg)
    dur = duration if duration is not None else sc.duration_s
    from rover_hil.daemon.loop import default_log_path

    lp = Path(log_path) if log_path else default_log_path(sc.name)
    total = 0 if realtime else int(round(dur * cfg.rate_hz))  # (real time: the clock is the bar)
    with cycle_progress(sc.name, total) as progress:
        res = run_sim(cfg_path, scenario, duration_s=dur, clock="realtime" if realtime else "fast",
                      log_path=lp, progress=progress)
    print_summary(res, f"rover-hil sim: {sc.name}")
    sys.exit(res.exit_code)
