"""``rover-hil``: the command line (click). The only module that prints.

Exit codes (DESIGN.md section 5): 0 ok, 1 runtime failure, 2 bad usage or bad config (the message
names the field and the allowed values), 3 safety stop.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import click
from rich.console import Console

from rover_hil import __version__
from rover_hil.errors import ConfigError, RoverHilError
from rover_hil.fileio import write_text_atomic

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_SAFE = 0, 1, 2, 3
console = Console(stderr=False, highlight=False)
err_console = Console(stderr=True, highlight=False)


def _fail_config(err: Exception) -> None:
    err_console.print(f"[bold red]config error:[/] {err}")
    sys.exit(EXIT_USAGE)


def _load(config: str | None) -> tuple[Any, Path]:
    from rover_hil.config.rover import default_config_path, load_config

    path = Path(config) if config else default_config_path("sim.yaml")
    try:
        return load_config(path), path
    except ConfigError as err:
        _fail_config(err)
        raise  # unreachable


def _scenario(name: str | None, cfg: Any) -> tuple[Any | None, Any]:
    if name is None:
        return None, cfg
    from rover_hil.config.scenario import load_scenario

    try:
        sc = load_scenario(name)
        sc.check_against(cfg)
        return sc, sc.apply(cfg)
    except ConfigError as err:
        _fail_config(err)
        raise


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else (logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if verbose < 2:
        # canopen logs every SDO timeout at ERROR; start-up retries them and reports its own error
        logging.getLogger("canopen").setLevel(logging.CRITICAL)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="rover-hil")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """rover_hil: whole-body impedance control of a rover with an arm, over CANopen CiA 402.

    Start with `rover-hil sim`: the emulator and the daemon on the embedded default config.
    """
    _setup_logging(verbose)


# ---------------------------------------------------------------------------------- run / sim
def _print_summary(res: Any, title: str) -> None:
    from rich.table import Table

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
    if s.recorder:
        t.add_row("recorded", f"{s.recorder.get('written', s.recorder.get('recorded', '?'))} msgs, "
                               f"{s.recorder.get('dropped', 0)} dropped")
    if s.counters:
        t.add_row("counters", ", ".join(f"{k}={v}" for k, v in s.counters.items() if v))
    if s.log_path:
        t.add_row("log", s.log_path)
    console.print(t)


@main.command()
@click.option("--config", "config", required=True, type=click.Path(dir_okay=False), help="Rover config YAML.")
@click.option("--scenario", default=None, help="Scenario whose setpoint trajectory to follow (default: hold).")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds (default: until SIGTERM).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False), default=None, help="MCAP log path.")
@click.option("--fast/--realtime", default=False, help="Lock-step clock (only against an emulator).")
def run(config: str, scenario: str | None, duration: float | None, log_path: str | None, fast: bool) -> None:
    """The daemon on real CAN (the rover): `rover-hil run --config configs/lru.yaml`."""
    from rover_hil.daemon.session import run_daemon

    cfg, _ = _load(config)
    base_yaml = cfg.source_yaml
    sc, cfg = _scenario(scenario, cfg)
    from rover_hil.daemon.loop import default_log_path

    lp = Path(log_path) if log_path else default_log_path(scenario)
    res = run_daemon(cfg, scenario=sc, clock="fast" if fast else "realtime", duration_s=duration,
                     log_path=lp, base_yaml=base_yaml)
    _print_summary(res, "rover-hil run")
    sys.exit(res.exit_code)


@main.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False),
              help="Rover config (default: the shipped configs/sim.yaml).")
@click.option("--scenario", default="tcp-regulation", show_default=True, help="Scenario name or file.")
@click.option("--duration", type=float, default=None, help="Seconds of control time (default: the scenario's).")
@click.option("--realtime/--fast", default=False, show_default=True,
              help="Real-time clock, or lock-step (default: reproducible at any wall-clock speed).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False), default=None, help="MCAP log path.")
@click.option("--isolate/--no-isolate", default=True, show_default=True,
              help="Run inside a loopback-only network namespace when the machine allows it.")
def sim(config: str | None, scenario: str, duration: float | None, realtime: bool, log_path: str | None,
        isolate: bool) -> None:
    """Emulator (child process) + daemon over udp_multicast: the embedded default, no argument needed.

    Lock-step (--fast) by default: the emulator steps on every SYNC, so the run is the same at any
    wall-clock speed. --realtime runs the daemon on its real-time clock against the emulator.
    """
    from rover_hil.sim import netns

    if isolate and not netns.inside() and netns.available():
        argv = [sys.executable, "-m", "rover_hil.cli", *sys.argv[1:]]
        os.execvpe("unshare", netns.wrap(argv), netns.env())
    from rover_hil.sim.launch import run_sim

    cfg, cfg_path = _load(config)
    sc, _ = _scenario(scenario, cfg)
    dur = duration if duration is not None else sc.duration_s
    from rover_hil.daemon.loop import default_log_path

    lp = Path(log_path) if log_path else default_log_path(sc.name)
    res = run_sim(cfg_path, sc.name, duration_s=dur, clock="realtime" if realtime else "fast", log_path=lp,
                  show_progress=not realtime, console=console)
    _print_summary(res, f"rover-hil sim: {sc.name}")
    sys.exit(res.exit_code)


@main.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False),
              help="Rover config (default: configs/sim.yaml).")
@click.option("--scenario", default="tcp-regulation", show_default=True)
@click.option("--truth-log", type=click.Path(dir_okay=False), default=None, help="MCAP file for the ground truth.")
@click.option("--watchdog", type=click.Choice(["off", "quick_stop", "brake"]), default="quick_stop", show_default=True,
              help="Drive reaction when the master heartbeat stops.")
@click.option("--idle-timeout", type=float, default=30.0, show_default=True, help="Exit after this long without SYNC.")
@click.option("--clock", type=click.Choice(["sync", "wall"]), default="sync", show_default=True,
              help="Drive timers on simulated time (lock-step: the SYNC count) or on the wall clock "
                   "(against a daemon in --realtime).")
@click.option("--cpu", type=int, default=None, help="Pin the emulator to this CPU (best effort).")
def emulator(config: str | None, scenario: str, truth_log: str | None, watchdog: str, idle_timeout: float,
             clock: str, cpu: int | None) -> None:
    """The pybullet emulator: all 14 drives on the config's buses, stepped on SYNC."""
    from rover_hil.sim.emulator_process import run_emulator_process

    cfg, cfg_path = _load(config)
    _scenario(scenario, cfg)
    sys.exit(run_emulator_process(str(cfg_path), scenario, truth_log=truth_log, watchdog=watchdog,
                                  idle_timeout_s=idle_timeout, clock=clock, cpu=cpu))


@main.command()
@click.option("--rover-id", default="lru", show_default=True)
@click.option("--connect", multiple=True, default=("tcp/127.0.0.1:7447",), show_default=True,
              help="zenoh endpoint(s) of the daemon.")
@click.option("--duration", type=float, default=None, help="Exit after this many seconds.")
def monitor(rover_id: str, connect: tuple[str, ...], duration: float | None) -> None:
    """Live telemetry table from zenoh (another process or machine)."""
    from rover_hil.telemetry.monitor import run_monitor

    sys.exit(run_monitor(rover_id, list(connect), duration_s=duration, console=console))


# ---------------------------------------------------------------------------------- checks
@main.command("check-config")
@click.argument("path", type=click.Path(dir_okay=False))
def check_config(path: str) -> None:
    """Validate a config: fields, CAN bus load at the configured rate, command-channel security."""
    from rich.table import Table

    from drivers.load import bus_frame_set, bus_load, max_rate_hz
    from rover_hil.config.drives import actuator_spec

    cfg, _ = _load(path)
    ok = True
    t = Table(title=f"{path}: bus load at {cfg.rate_hz:g} Hz")
    for col in ("bus", "bitrate", "load", "budget", "highest rate"):
        t.add_column(col)
    for name, bus in cfg.buses.items():
        specs = [actuator_spec(a) for a in cfg.actuators if a.bus == name]
        fs = bus_frame_set(specs)
        load = bus_load(fs, cfg.rate_hz, bus.bitrate)
        top = max_rate_hz(fs, bus.bitrate, bus.load_budget)
        bad = load > bus.load_budget
        ok = ok and not bad
        t.add_row(name, f"{bus.bitrate}", f"[{'red' if bad else 'green'}]{load * 100:.1f} %[/]",
                  f"{bus.load_budget * 100:.0f} %", f"{top:.0f} Hz")
    console.print(t)
    from rover_hil.telemetry.commands import check_zenoh_security, load_zenoh_config

    try:
        zc = load_zenoh_config(cfg.resolve(cfg.telemetry.zenoh_config)) if cfg.telemetry.zenoh_config else None
    except ConfigError as err:
        _fail_config(err)
    findings = check_zenoh_security(cfg.telemetry, zc, base_dir=Path.cwd())
    for f in findings:
        err_console.print(f"[red]security:[/] {f}")
    if not ok:
        err_console.print("[bold red]bus load exceeds the budget[/]: lower rate_hz to the highest rate shown, "
                          "or send TPDO2 less often (tpdo2_every)")
    if not ok or findings:
        sys.exit(EXIT_USAGE)
    console.print("[green]config ok[/]")


@main.command()
@click.option("--config", "config", default=None, type=click.Path(dir_okay=False))
@click.option("--cycles", type=int, default=3000, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Write all figures here.")
@click.option("--no-baselines", is_flag=True, help="Skip the qpsolvers baselines.")
@click.option("--loop", is_flag=True,
              help="Also the loop figures: lock-step and replay speed, real-time periods, the daemon "
                   "against the lightest responder, in-loop compute (each beside its baseline; ~2 min).")
@click.option("--realtime-s", type=float, default=30.0, show_default=True, help="--loop: real-time run length.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None,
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
    cfg, cfg_path = _load(config)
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
        from rover_hil.bench.loop import LoopBenchError, render_markdown, run_loop_bench

        try:
            res["loop"] = run_loop_bench(cfg_path, realtime_s=realtime_s,
                                         progress=lambda part: err_console.print(f"bench --loop: {part} ..."))
        except LoopBenchError as err:
            err_console.print(f"bench --loop: {err}")
            sys.exit(EXIT_FAILURE)
        md = render_markdown(res["loop"])
        console.print(md)
        if report_path:
            write_text_atomic(Path(report_path), md + "\n")
            console.print(f"wrote {report_path}")
    if json_path:
        write_text_atomic(Path(json_path), json.dumps(res, indent=2))
        console.print(f"wrote {json_path}")


# ---------------------------------------------------------------------------------- logs
@main.group("log")
def log_group() -> None:
    """Log tools: info, recover, export."""


@log_group.command("info")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
def log_info(log: str) -> None:
    """Topics, counts, duration, config summary, drops and cycle gaps."""
    from rich.table import Table

    from rover_hil.recorder.logtools import info

    try:
        li = info(log)
    except RoverHilError as err:
        err_console.print(f"[red]{err}[/]")
        sys.exit(EXIT_FAILURE)
    except ValueError as err:
        err_console.print(f"[red]{err}[/]")
        sys.exit(EXIT_FAILURE)
    t = Table(title=f"{log}: {li.duration_s:.2f} s")
    t.add_column("topic")
    t.add_column("messages", justify="right")
    for name, n in sorted(li.topics.items()):
        t.add_row(name, str(n))
    console.print(t)
    for k, v in _log_info_extras(li).items():
        console.print(f"{k}: {v}")


def _log_info_extras(li: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k in ("cycle_gaps", "gaps", "drops", "recorder", "summary"):
        if hasattr(li, k):
            out[k] = getattr(li, k)
    md = getattr(li, "metadata", {}) or {}
    if "rover_hil" in md:
        out["run"] = md["rover_hil"]
    return out


@log_group.command("recover")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.argument("out", type=click.Path(dir_okay=False))
def log_recover(log: str, out: str) -> None:
    """Rewrite a truncated log (as after a crash) into a complete, indexed file."""
    from rover_hil.recorder.logtools import recover

    rep = recover(log, out)
    console.print(rep)


@log_group.command("export")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--candump", "candump", type=click.Path(), default=None, help="Directory for one candump -l file per bus.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), default=None, help="CSV of the cycle topic.")
def log_export(log: str, candump: str | None, csv_path: str | None) -> None:
    """Export raw CAN (candump -l format, for canplayer) or the cycle topic (CSV)."""
    from rover_hil.recorder.logtools import export_candump, export_csv

    if not candump and not csv_path:
        err_console.print("give --candump DIR and/or --csv FILE")
        sys.exit(EXIT_USAGE)
    if candump:
        for p in export_candump(log, candump):
            console.print(f"wrote {p}")
    if csv_path:
        console.print(f"wrote {export_csv(log, csv_path)}")


# ---------------------------------------------------------------------------------- replay, golden
PROGRESS_MIN_CYCLES = 1000  # logs with at least this many cycles get a progress bar


@main.command()
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("--check", is_flag=True, help="Compare the replayed RPDOs, modes and events with the recorded ones (exit 1 if they differ).")
@click.option("--config", "config", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Replace the config stored in the log (the scenario's overrides still apply).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False), default=None, help="Write the report as JSON here.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None, help="Also record the replay as MCAP here.")
@click.option("--transport", type=click.Choice(["sync", "virtual", "network"]), default="sync", show_default=True,
              help="How the recorded drives reach the daemon: sync (in the daemon's thread), virtual (a thread "
                   "per python-can virtual bus), network (the config's own buses; only inside a loopback-only namespace).")
def replay(log: str, check: bool, config: str | None, report_path: str | None, out_path: str | None,
           transport: str) -> None:
    """Re-run the daemon (lock-step) against the drive answers recorded in LOG."""
    from rover_hil.errors import ReplayError
    from rover_hil.replay.compare import summary_lines
    from rover_hil.replay.input import load_replay_input

    try:
        inp = load_replay_input(log, config_path=config)
    except ConfigError as err:
        _fail_config(err)
        return
    except ReplayError as err:
        err_console.print(f"[red]{err}[/]")
        sys.exit(EXIT_USAGE)
    try:
        rep = _run_replay_with_progress(log, inp, transport, out_path)
    except RoverHilError as err:  # e.g. a --config whose drives the player cannot bring up
        err_console.print(f"[red]replay failed:[/] {err}")
        sys.exit(EXIT_FAILURE)
    for line in summary_lines(rep, max_channels=None if check else 0):
        console.print(line, markup=False)
    if report_path:
        Path(report_path).write_text(json.dumps(rep.as_dict(), indent=2) + "\n")
        console.print(f"wrote {report_path}")
    if check:
        sys.exit(rep.exit_code)
    sys.exit(EXIT_FAILURE if any(n.startswith("player:") for n in rep.notes) else EXIT_OK)


def _run_replay_with_progress(log: str, inp: Any, transport: str, out_path: str | None) -> Any:
    from rover_hil.replay.run import replay_log

    cycles = inp.cycles
    if cycles < PROGRESS_MIN_CYCLES or not console.is_terminal:
        return replay_log(log, inp=inp, transport=transport, out_path=out_path)[0]
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("[bold]replay"), BarColumn(), TextColumn("{task.completed}/{task.total} cycles"),
                  TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task("replay", total=cycles)
        return replay_log(log, inp=inp, transport=transport, out_path=out_path,
                          progress=lambda k: bar.update(task, completed=k) if k % 25 == 0 else None)[0]


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="logs", show_default=True,
              help="Folder of the golden logs.")
@click.option("--duration", type=float, default=None,
              help="Seconds of control time for every scenario (default: per scenario, 2-3 s).")
@click.option("--scenario", "scenarios", multiple=True, help="Only these scenarios (repeatable; default: all shipped).")
def golden(out_dir: str, duration: float | None, scenarios: tuple[str, ...]) -> None:
    """Regenerate the golden logs (one short lock-step run per shipped scenario) and their sidecars."""
    from rover_hil.replay.golden import MAX_LOG_BYTES, regenerate

    try:
        results = regenerate(out_dir, duration, scenarios=scenarios or None,
                             progress=lambda n: console.print(f"running {n} ...", markup=False))
    except ConfigError as err:
        _fail_config(err)
        return
    too_big = False
    for r in results:
        m = r.sidecar.get("measured", {})
        console.print(f"{r.log_path}: {r.sidecar['cycles']} cycles, {r.size_bytes / 1e6:.2f} MB, "
                      f"final mode {m.get('final_mode')}", markup=False)
        too_big = too_big or r.size_bytes >= MAX_LOG_BYTES
    if too_big:
        err_console.print(f"[red]a golden log is larger than {MAX_LOG_BYTES} bytes[/]")
        sys.exit(EXIT_FAILURE)


# ---------------------------------------------------------------------------------- plot / experiments
# (issue 6 part 4 and issue 7: figures of a log, the paper's experiments end to end)
@main.command("plot")
@click.argument("log", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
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


@main.command("experiments")
@click.option("--out", "out_dir", default="experiments-out", show_default=True,
              type=click.Path(file_okay=False), help="Directory for results.md and figures/.")
@click.option("--logs", "logs_dir", default=None, type=click.Path(file_okay=False),
              help="Directory for the MCAP logs (default: OUT/logs).")
@click.option("--duration-scale", type=float, default=1.0, show_default=True,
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


if __name__ == "__main__":
    main()
