"""`rover-hil sim`: the emulator in a child process and the daemon against it, one MCAP log.

The emulator writes its ground truth to a side file; after both stopped it is merged into the
daemon's log (``/rover/<id>/sim/truth``, every cycle), so the final file holds both.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from pathlib import Path

from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario, scenario_reference
from rover_hil.daemon.session import RunResult, run_daemon, spawn_emulator, stop_child
from rover_hil.daemon.timing import Clock
from rover_hil.errors import EXIT_FAILURE
from rover_hil.recorder.merge import merge_logs
from rover_hil.sim.truth import relabel_truth
from rover_hil.telemetry.schemas import topic

log = logging.getLogger(__name__)


def run_sim(config_path: Path, scenario_name: str, *, duration_s: float, clock: Clock, log_path: Path,
            progress: Callable[[int], None] | None = None, watchdog: str = "quick_stop",
            telemetry: bool = True) -> RunResult:
    """Run one scenario end to end. Returns the daemon's result (exit code as in DESIGN.md
    section 5). ``progress(k)`` is called after every control cycle ``k``."""
    base = load_config(config_path)
    sc = load_scenario(scenario_name)
    cfg = sc.apply(base)
    log_path = Path(log_path)
    part = log_path.with_name(log_path.name + ".daemon.part")
    truth = log_path.with_name(log_path.name + ".truth.part")
    for p in (part, truth):
        p.unlink(missing_ok=True)
    daemon_cpu, emu_cpu = cpu_split(cfg.loop.cpu)
    emu = spawn_emulator(Path(config_path), scenario_reference(scenario_name), truth, watchdog=watchdog,
                         clock="sync" if clock == "fast" else "wall", cpu=emu_cpu)
    try:
        res = run_daemon(cfg, scenario=sc, clock=clock, duration_s=duration_s, log_path=part,
                         base_yaml=base.source_yaml, telemetry=telemetry, cpu=daemon_cpu, progress=progress)
    finally:
        code = stop_child(emu)
        if code not in (0, -15, None):
            log.warning("emulator exited with %s", code)
    if not part.exists():
        return RunResult(EXIT_FAILURE, res.summary, None, res.message or "no log written")
    srcs = [part] + ([truth] if truth.exists() and truth.stat().st_size > 0 else [])
    offset = res.summary.sync_offset if res.summary is not None else 0
    try:
        merge_logs(log_path, srcs, rewrite={topic(cfg.rover_id, "sim", "truth"): truth_relabel(offset, cfg.period_ns, cfg.period_s)})
    except Exception as err:  # keep the parts: nothing recorded is lost
        log.error("merging %s failed (%s); the parts are kept", srcs, err)
        return RunResult(res.exit_code, res.summary, part, f"merge failed: {err}")
    for p in srcs:
        p.unlink(missing_ok=True)
    if res.summary is not None:
        res.summary.log_path = str(log_path)
    res.log_path = log_path
    return res


def cpu_split(daemon_cpu: int | None) -> tuple[int | None, int | None]:
    """CPUs for the daemon and the emulator: different ones where this process may use two or
    more (the daemon on ``loop.cpu`` if set, else the first), else no pinning."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return daemon_cpu, None
    if len(cpus) < 2:
        return daemon_cpu, None
    d = daemon_cpu if daemon_cpu in cpus else cpus[0]
    return d, next(c for c in cpus if c != d)


def truth_relabel(sync_offset: int, period_ns: int, period_s: float) -> Callable[[int, bytes], tuple[int, bytes] | None]:
    """Merge rewrite: the emulator's truth record on the daemon's cycle numbers (start-up dropped)."""

    def fn(log_time_ns: int, data: bytes) -> tuple[int, bytes] | None:
        del log_time_ns
        rec = relabel_truth(json.loads(data), sync_offset, period_s)
        if rec is None:
            return None
        return rec["cycle"] * period_ns, json.dumps(rec, separators=(",", ":")).encode()

    return fn
