"""`rover-hil plot` and `rover-hil experiments`: figures of a log, the paper's experiments."""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import click

from rover_hil.cli.common import OUT_DIR, Positive, console, err_console
from rover_hil.errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

if TYPE_CHECKING:  # (the CLI imports heavy parts inside the commands)
    from rover_hil.experiments.run import RunProgress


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
    """Run the paper's experiments (in-process, fast) and write OUT/results.md with PASS/FAIL.

    On a terminal a progress bar counts the control cycles of all runs (each run's name printed
    above it as it starts); otherwise each run is one line on stderr.
    """
    from rover_hil.experiments.plots import PlotError
    from rover_hil.experiments.run import run_all
    from rover_hil.sim.emulator_process import import_pybullet_quietly

    import_pybullet_quietly()  # (its banner would print over the bar)
    try:
        with experiments_progress() as progress:
            results = run_all(out_dir, duration_scale=duration_scale, baseline=baseline,
                              logs_dir=logs_dir, only=list(only) or None, reuse_logs=reuse_logs,
                              progress=progress)
    except PlotError as err:
        err_console.print(f"[bold red]experiments error:[/] {err}")
        sys.exit(EXIT_USAGE)
    for r in results:
        n_ok = sum(x.passed for x in r.relations)
        console.print(f"{r.name}: {n_ok}/{len(r.relations)} relations pass")
    console.print(f"wrote {Path(out_dir) / 'results.md'}")
    sys.exit(EXIT_OK if all(r.passed for r in results) else EXIT_FAILURE)


@contextmanager
def experiments_progress() -> Iterator[RunProgress]:
    """How ``experiments`` shows its progress: on a terminal (stdout) a bar over the cycles of all
    runs, with each run's line and any log message printed above it (never over it); otherwise
    no bar, one line per run on stderr."""
    from rover_hil.experiments.run import RunProgress

    class Lines(RunProgress):
        """One line per run on stderr (stdout is no terminal)."""

        runs = 0

        def planned(self, runs: int, cycles: int) -> None:
            self.runs = runs

        def run_started(self, label: str, index: int, cycles: int, *, reused: bool) -> None:
            verb = "reusing the log of" if reused else "running"
            err_console.print(f"{verb} {label} [{index}/{self.runs}]", markup=False)

    if not console.is_terminal:
        yield Lines()
        return
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    class Bar(Lines):
        """The bar: ``completed`` = cycles of the finished runs + cycle ``k`` of the current one."""

        def __init__(self, bar: Progress) -> None:
            self.bar, self.base, self.end = bar, 0, 0

        def planned(self, runs: int, cycles: int) -> None:
            self.runs = runs
            self.task = self.bar.add_task("experiments", total=cycles)

        def run_started(self, label: str, index: int, cycles: int, *, reused: bool) -> None:
            self.base, self.end = self.end, self.end + cycles
            verb = "reusing the log of" if reused else "running"
            self.bar.console.print(f"{verb} {label} [{index}/{self.runs}]", markup=False)
            self.bar.update(self.task, description=f"{index}/{self.runs} {label}",
                            completed=self.end if reused else self.base)

        def cycle(self, k: int) -> None:
            if k % 25 == 0:
                self.bar.update(self.task, completed=min(self.base + k, self.end))

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} cycles"), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=console, transient=True) as bar, _log_to(sys.stderr):
        yield Bar(bar)


@contextmanager
def _log_to(stream: IO[Any]) -> Iterator[None]:
    """The root logger's stream handlers write to ``stream`` while the block runs (the live bar's
    stderr, which prints above the bar; a handler keeps the stream it was made with)."""
    handlers = [h for h in logging.getLogger().handlers
                if type(h) is logging.StreamHandler]  # (not file handlers)
    old = [h.setStream(stream) for h in handlers]
    try:
        yield
    finally:
        for h, o in zip(handlers, old, strict=True):
            if o is not None:
                h.setStream(o)
