"""What every subcommand shares: the consoles, exit codes, config/scenario options, summaries.

The CLI is the only part of rover_hil that prints. Exit codes (DESIGN.md section 5): 0 ok,
1 runtime failure, 2 bad usage or bad config (the message names the field and the allowed
values), 3 safety stop. Subcommand modules import heavy parts of rover_hil inside the command
(``rover-hil --help`` and the emulator child start without loading the control stack). The rich
consoles :data:`console` and :data:`err_console` are made on first use (a module attribute
looked up by name: ``from rover_hil.cli.common import console`` makes them): a command that
prints plain lines, like ``replay``, does not import rich.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, overload

import click

if TYPE_CHECKING:  # (the CLI imports heavy parts inside the commands)
    from rich.console import Console

    from rover_hil.config.scenario import Scenario

    console: Console
    err_console: Console

#: runs with at least this many cycles get a progress bar (on a terminal)
PROGRESS_MIN_CYCLES = 1000


def _console(name: str) -> Console:
    """The rich console ``name``: ``console`` (stdout) or ``err_console`` (stderr, one message on
    one line); both are made on the first call."""
    made = globals()
    if "console" not in made:
        from rich.console import Console

        made["console"] = Console(stderr=False, highlight=False)
        made["err_console"] = Console(stderr=True, highlight=False, soft_wrap=True)
    return made[name]


def __getattr__(name: str) -> Any:
    """``console`` / ``err_console``: made on first use (:func:`_console`)."""
    if name in ("console", "err_console"):
        return _console(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class Positive(click.ParamType):
    """A finite number above ``low`` (``nan``, ``inf`` and values at or below ``low`` are refused
    with the option named); ``integer``: whole numbers only. ``unit`` goes into the message."""

    def __init__(self, *, integer: bool = False, low: float = 0.0, unit: str = "") -> None:
        self.integer, self.low, self.unit = integer, low, unit
        self.name = "integer" if integer else "float"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """The number, or a usage error (exit 2) naming what is valid."""
        kind = "a whole number" if self.integer else "a finite number"
        valid = f"{kind} above {self.low:g}{(' ' + self.unit) if self.unit else ''}"
        try:
            x = int(value) if self.integer else float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not {kind}; valid: {valid}", param, ctx)
        if not math.isfinite(x) or x <= self.low:
            self.fail(f"{value!r} is out of range; valid: {valid}", param, ctx)
        return x


class Output(click.ParamType):
    """A path the command will write: a file (``folder=False``) whose folder exists and is
    writable, or a folder (``folder=True``, created if missing) under a writable existing
    parent. Refused at parse time (exit 2, option named), before any work is done."""

    name = "path"

    def __init__(self, *, folder: bool = False) -> None:
        self.folder = folder

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        """``value`` as given, or a usage error naming the path and what is wrong with it."""
        p = Path(value)
        if self.folder:
            if p.exists() and not p.is_dir():
                self.fail(f"{value} exists and is not a folder", param, ctx)
            probe = p
            while not probe.exists():
                probe = probe.parent
        else:
            if p.is_dir():
                self.fail(f"{value} is a folder; give a file name", param, ctx)
            probe = p.parent
            if not probe.is_dir():
                self.fail(f"folder {probe} does not exist (create it, or write elsewhere)", param, ctx)
        if not os.access(probe, os.W_OK | os.X_OK):
            self.fail(f"folder {probe} is not writable", param, ctx)
        return value


#: the seconds of a run (``--duration``): finite, above 0
SECONDS = Positive(unit="s")
#: a count (``--cycles``): a whole number above 0
COUNT = Positive(integer=True)
#: a file / a folder the command writes
OUT_FILE, OUT_DIR = Output(), Output(folder=True)


def load_config_option(config: str | None) -> tuple[Any, Path]:
    """The ``--config`` of a command (default: the shipped ``configs/sim.yaml``); a bad one
    raises :class:`ConfigError` (the boundary's exit 2)."""
    from rover_hil.config.rover import default_config_path, load_config

    path = Path(config) if config else default_config_path("sim.yaml")
    return load_config(path), path


@overload
def scenario_option(name: str, cfg: Any) -> tuple[Scenario, Any]: ...
@overload
def scenario_option(name: None, cfg: Any) -> tuple[None, Any]: ...
def scenario_option(name: str | None, cfg: Any) -> tuple[Scenario | None, Any]:
    """The ``--scenario`` of a command checked against ``cfg``: (scenario, cfg with its
    overrides), ``(None, cfg)`` without one; a bad one raises :class:`ConfigError` (exit 2)."""
    if name is None:
        return None, cfg
    from rover_hil.config.scenario import load_scenario

    sc = load_scenario(name)
    sc.check_against(cfg)
    return sc, sc.apply(cfg)


def setup_logging(verbose: int) -> None:
    """WARNING by default, INFO with -v, DEBUG with -vv."""
    level = logging.WARNING if verbose == 0 else (logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if verbose < 2:
        # canopen logs every SDO timeout at ERROR; start-up retries them and reports its own error
        logging.getLogger("canopen").setLevel(logging.CRITICAL)


@contextmanager
def cycle_progress(label: str, total: int) -> Iterator[Callable[[int], None] | None]:
    """A progress bar over ``total`` cycles while the block runs, as a ``progress(k)`` callback
    (None when the output is not a terminal or the run is short)."""
    if total < PROGRESS_MIN_CYCLES:
        yield None
        return
    out = _console("console")
    if not out.is_terminal:
        yield None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(f"[bold]{label}"), BarColumn(), TextColumn("{task.completed}/{task.total} cycles"),
                  TimeRemainingColumn(), console=out, transient=True) as bar:
        task = bar.add_task(label, total=total)
        yield lambda k: bar.update(task, completed=k) if k % 25 == 0 else None


def print_summary(res: Any, title: str) -> None:
    """The run summary table of ``run`` / ``sim`` (or the failure in one line)."""
    from rich.table import Table

    console, err_console = _console("console"), _console("err_console")
    s = res.summary
    if s is None:
        err_console.print(f"[bold red]{title} failed:[/] {res.message}")
        return
    t = Table(title=title, show_header=False)
    t.add_row("cycles", f"{s.cycles} ({s.duration_s:.2f} s control time, {s.wall_s:.2f} s wall)")
    if s.wall_s > 0:
        t.add_row("speed", f"{s.duration_s / s.wall_s:.2f}x real time")
    t.add_row("final mode", s.final_mode)
    if s.safety_reasons:
        t.add_row("safety", "; ".join(f"{a}: {b}" for a, b in s.safety_reasons[:4]))
    t.add_row("TCP error (final)", f"{s.tcp_error_m * 1000:.1f} mm")
    c = s.timing.get("stages", {}).get("compute", {})
    t.add_row("compute", f"median {c.get('median_us', 0):.0f} us, p99 {c.get('p99_us', 0):.0f} us")
    t.add_row("overruns", str(s.timing.get("overruns", 0)))
    late = s.timing.get("late_periods", 0)
    if late:
        hist = ", ".join(f"{k}: {v}" for k, v in s.timing.get("late_histogram", {}).items() if v)
        p99 = s.timing.get("period", {}).get("p99_us", 0.0) / 1000
        t.add_row("late periods", f"{late} of {s.cycles} ({100 * s.timing.get('late_fraction', 0.0):.2f} %; "
                                  f"{hist}); period p99 {p99:.2f} ms")
    if s.recorder:
        t.add_row("recorded", f"{s.recorder.get('written', s.recorder.get('recorded', '?'))} msgs, "
                               f"{s.recorder.get('dropped', 0)} dropped")
    if s.counters:
        t.add_row("counters", ", ".join(f"{k}={v}" for k, v in s.counters.items() if v))
    if s.log_path:
        t.add_row("log", s.log_path)
    if getattr(res, "message", ""):  # (sim: what the log kept, e.g. truth cut off by a killed emulator)
        t.add_row("note", res.message)
    console.print(t)
    held = holding_the_rate(s)
    if held:
        err_console.print(f"[bold yellow]{held}[/]")


def holding_the_rate(s: Any) -> str:
    """One line when a real-time run did not hold its rate (more than 1 % of periods late, or
    deadline misses), naming the figures; "" when it did (or for lock-step, which has no clock)."""
    tm = s.timing
    frac, misses = tm.get("late_fraction", 0.0), tm.get("overruns", 0)
    if frac <= 0.01 and misses == 0:
        return ""
    nominal_ms = tm.get("nominal_period_us", 0.0) / 1000
    why = [f"{100 * frac:.1f} % of periods more than +10 % late"] if frac > 0.01 else []
    if misses:
        why.append(f"{misses} deadline misses (longest run {tm.get('max_consecutive_misses', 0)})")
    return (f"this machine did not hold the {nominal_ms:.1f} ms period: {'; '.join(why)}. "
            "Pin the daemon (loop.cpu), raise its priority (loop.sched_fifo) or lower rate_hz; "
            "lock-step (--fast) is exact at any load.")
