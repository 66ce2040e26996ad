"""`rover-hil run`: the daemon on real CAN (the rover)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rover_hil.cli.common import (
    OUT_FILE,
    SECONDS,
    console,
    load_config_option,
    print_summary,
    scenario_option,
)


@click.command()
@click.option("--config", "config", required=True, type=click.Path(dir_okay=False), help="Rover config YAML.")
@click.option("--scenario", default=None, help="Scenario whose setpoint trajectory to follow (default: hold).")
@click.option("--duration", type=SECONDS, default=None, help="Stop after this many seconds (default: until SIGTERM).")
@click.option("--log", "log_path", type=OUT_FILE, default=None,
              help="MCAP log path (default: runs/rover-hil-SCENARIO-YYYYmmdd-HHMMSS.mcap, 'run' for no "
                   "scenario, in the folder runs/ of the current directory, created if missing).")
@click.option("--fast/--realtime", default=False, help="Lock-step clock (only against an emulator).")
def run(config: str, scenario: str | None, duration: float | None, log_path: str | None, fast: bool) -> None:
    """The daemon on real CAN (the rover): `rover-hil run --config configs/lru.yaml`.

    Without --log the log goes to runs/ under the current directory (on the rover: wherever the
    daemon is started from, e.g. its service's working directory).
    """
    from rover_hil.daemon.session import run_daemon

    cfg, _ = load_config_option(config)
    base_yaml = cfg.source_yaml
    sc, cfg = scenario_option(scenario, cfg)
    from rover_hil.daemon.loop import default_log_path

    lp = Path(log_path) if log_path else default_log_path(sc.name if sc is not None else None)
    console.print(f"log: {lp}", markup=False)
    res = run_daemon(cfg, scenario=sc, clock="fast" if fast else "realtime", duration_s=duration,
                     log_path=lp, base_yaml=base_yaml)
    print_summary(res, "rover-hil run")
    if res.summary is not None:
        from rover_hil.cli.sim import late_frame_note, next_steps

        late = late_frame_note(res.summary.counters, realtime=not fast,
                               receive_timeout_ms=cfg.loop.receive_timeout_ms, drive_side="the drives")
        if late:
            console.print(late, markup=False, soft_wrap=True)
        if lp.exists():
            console.print("\n".join(next_steps(lp)), markup=False, soft_wrap=True)
    sys.exit(res.exit_code)
