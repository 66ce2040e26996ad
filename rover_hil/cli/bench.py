"""`rover-hil bench`: control compute per stage, and with --loop the loop figures."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click

from rover_hil.cli.common import COUNT, OUT_FILE, SECONDS, console, err_console, load_config_option
from rover_hil.errors import EXIT_FAILURE
from rover_hil.fileio import write_text_atomic


@click.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False))
@click.option("--cycles", type=COUNT, default=3000, show_default=True)
@click.option("--json", "json_path", type=OUT_FILE, default=None, help="Write all figures here.")
@click.option("--no-baselines", is_flag=True, help="Skip the qpsolvers baselines.")
@click.option("--loop", is_flag=True,
              help="Also the loop figures: lock-step and replay speed, real-time periods, the daemon "
                   "against the lightest responder, in-loop compute (each beside its baseline; ~2 min).")
@click.option("--realtime-s", type=SECONDS, default=30.0, show_default=True, help="--loop: real-time run length.")
@click.option("--report", "report_path", type=OUT_FILE, default=None,
              help="--loop: write the figures as Markdown here (e.g. docs/performance.md).")
def bench(config: str | None, cycles: int, json_path: str | None, no_baselines: bool, loop: bool,
          realtime_s: float, report_path: str | None) -> None:
    """Control compute per stage (median/p99) against QP baselines on the same problem sequence."""
    from rich.table import Table

    from rover_hil.bench.compute import run_bench

    if loop:
        from rover_hil.sim import netns

        if not netns.inside():
            if not netns.available():
                err_console.print("bench --loop: needs a loopback-only network namespace (unshare -rn); "
                                  "this machine cannot make one")
                sys.exit(EXIT_FAILURE)
            argv = [sys.executable, "-m", "rover_hil.cli", *sys.argv[1:]]
            os.execvpe("unshare", netns.wrap(argv), netns.env())
    cfg, cfg_path = load_config_option(config)
    res = run_bench(cfg, cycles=cycles, baselines=not no_baselines)
    t = Table(title=f"rover-hil bench: {res.get('cycles')} cycles")
    for col in ("stage / baseline", "median us", "p99 us", "max us / max dev"):
        t.add_column(col)
    for name, f in res.get("stages", {}).items():
        t.add_row(name, f"{f['median_us']:.1f}", f"{f['p99_us']:.1f}", f"{f.get('max_us', 0):.1f}")
    for name, f in res.get("baselines", {}).items():
        t.add_row(f"baseline {name}", f"{f['median_us']:.1f}", f"{f['p99_us']:.1f}", f"{f.get('max_dev', 0):.2e}")
    console.print(t)
    if loop:
        from rover_hil.bench.loop import render_markdown, run_loop_bench

        res["loop"] = run_loop_bench(cfg_path, realtime_s=realtime_s,  # (LoopBenchError: exit 1)
                                     progress=lambda part: err_console.print(f"bench --loop: {part} ..."))
        md = render_markdown(res["loop"])
        console.print(md)
        if report_path:
            write_text_atomic(Path(report_path), md + "\n")
            console.print(f"wrote {report_path}")
    if json_path:
        write_text_atomic(Path(json_path), json.dumps(res, indent=2))
        console.print(f"wrote {json_path}")
