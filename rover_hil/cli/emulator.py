"""`rover-hil emulator`: the pybullet emulator as a process."""

from __future__ import annotations

import sys

import click

from rover_hil.cli.common import OUT_FILE, SECONDS, load_config_option, scenario_option


@click.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False),
              help="Rover config (default: configs/sim.yaml).")
@click.option("--scenario", default="tcp-regulation", show_default=True)
@click.option("--truth-log", type=OUT_FILE, default=None, help="MCAP file for the ground truth.")
@click.option("--watchdog", type=click.Choice(["off", "quick_stop", "brake"]), default="quick_stop", show_default=True,
              help="Drive reaction when the master heartbeat stops.")
@click.option("--idle-timeout", type=SECONDS, default=30.0, show_default=True, help="Exit after this long without SYNC.")
@click.option("--clock", type=click.Choice(["sync", "wall"]), default="sync", show_default=True,
              help="Drive timers on simulated time (lock-step: the SYNC count) or on the wall clock "
                   "(against a daemon in --realtime).")
@click.option("--cpu", type=int, default=None, help="Pin the emulator to this CPU (best effort).")
def emulator(config: str | None, scenario: str, truth_log: str | None, watchdog: str, idle_timeout: float,
             clock: str, cpu: int | None) -> None:
    """The pybullet emulator: all 14 drives on the config's buses, stepped on SYNC."""
    from rover_hil.sim.emulator_process import run_emulator_process

    cfg, cfg_path = load_config_option(config)
    scenario_option(scenario, cfg)
    sys.exit(run_emulator_process(str(cfg_path), scenario, truth_log=truth_log, watchdog=watchdog,
                                  idle_timeout_s=idle_timeout, clock=clock, cpu=cpu))
