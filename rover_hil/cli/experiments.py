"""`rover-hil plot` and `rover-hil experiments`: figures of a log, the paper's experiments."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rover_hil.cli.common import OUT_DIR, Positive, console, err_console
from rover_hil.errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE


@click.command("plot")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", "out_dir", required=True, type=OUT_DIR,
              help="Directory for the PNGs (created).")
def plot_cmd(log: str, out_dir: str) -> None:
    """PNGs of a run log: trajectories vs setpoints, wheels, torques, sqrt(J_R), sqrt(J_N)."""
    from rover_hil.experiments.plots import PlotError, plot_log

    try:
        paths = plot_log(log, out_dir)
    except PlotError as err:
        err_console.print(f"[bold red]plot error:[/] {err}")
        sys.exit(EXIT_USAGE)
    for p in paths:
        console.print(f"wrote {p}")


@click.command("experiments")
@click.option("--out", "out_dir", default="experiments-out", show_default=True,
              type=OUT_DIR, help="Directory for results.md and figures/.")
@click.option("--logs", "logs_dir", default=None, type=OUT_DIR,
              help="Directory for the MCAP logs (default: OUT/logs).")
@click.option("--duration-scale", type=Positive(), default=1.0, show_default=True,
              help="Multiply every scenario's duration by this (e.g. 0.5 for a quick look).")
@click.option("--baseline/--no-baseline", default=True, show_default=True,
              help="Also run the plain clipped-Jacobian baseline (no QP) for comparison.")
@click.option("--only", multiple=True, help="Run only these experiments (repeatable).")
@click.option("--reuse-logs", is_flag=True, default=False,
              help="Evaluate the logs already in the logs directory instead of running again.")
def experiments_cmd(out_dir: str, logs_dir: str | None, duration_scale: float, baseline: bool,
                    only: tuple[str, ...], reuse_logs: bool) -> None:
    """Run the paper's experiments (in-process, fast) and write OUT/results.md with PASS/FAIL."""
    from rover_hil.experiments.plots import PlotError
    from rover_hil.experiments.run import run_all

    try:
        results = run_all(out_dir, duration_scale=duration_scale, baseline=baseline,
                          logs_dir=logs_dir, only=list(only) or None, reuse_logs=reuse_logs,
                          progress=lambda msg: err_console.print(msg))
    except PlotError as err:
        err_console.print(f"[bold red]experiments error:[/] {err}")
        sys.exit(EXIT_USAGE)
    for r in results:
        n_ok = sum(x.passed for x in r.relations)
        console.print(f"{r.name}: {n_ok}/{len(r.relations)} relations pass")
    console.print(f"wrote {Path(out_dir) / 'results.md'}")
    sys.exit(EXIT_OK if all(r.passed for r in results) else EXIT_FAILURE)
