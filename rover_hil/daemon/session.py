"""Wiring of one daemon run: config + scenario -> recorder, telemetry, daemon; used by the CLI.

This is glue, no maths: it builds the parts from the validated config, runs the daemon with an
orderly stop on SIGTERM/SIGINT, and returns the summary with the exit code of DESIGN.md section 5
(0 ok, 1 runtime failure, 3 safety stop).
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rover_hil.config.rover import RoverConfig
from rover_hil.daemon.loop import Daemon
from rover_hil.daemon.realtime import limit_blas_threads, realtime_settings
from rover_hil.daemon.safety import Mode
from rover_hil.daemon.timing import Clock
from rover_hil.errors import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_SAFE,
    StartupError,
    StartupInterrupted,
)
from rover_hil.provenance import provenance
from rover_hil.recorder.writer import Recorder

log = logging.getLogger(__name__)



@dataclass
class RunResult:
    """A daemon run's outcome: exit code (``EXIT_*``), the run summary, the log path, a message."""

    exit_code: int
    summary: Any | None
    log_path: Path | None
    message: str = ""


#: Name of the metadata record with the run's outcome (written when the run ends).
RUN_METADATA_NAME = "rover_hil.run"


def run_metadata(summary: Any) -> dict[str, str]:
    """How the run went, as MCAP metadata (string values): cycles, final mode, every safety
    reason, and the loop's timing -- overruns, late periods and their distribution (JSON)."""
    tm = summary.timing
    return {
        "cycles": str(summary.cycles), "final_mode": summary.final_mode,
        "safety_reasons": json.dumps(summary.safety_reasons),
        "overruns": str(tm.get("overruns", 0)),
        "max_consecutive_misses": str(tm.get("max_consecutive_misses", 0)),
        "late_periods": str(tm.get("late_periods", 0)),
        "late_fraction": f"{tm.get('late_fraction', 0.0):.6f}",
        "late_histogram": json.dumps(tm.get("late_histogram", {})),
        "period_us": json.dumps(tm.get("period", {})),
        "counters": json.dumps(summary.counters),
    }


def log_metadata(cfg: RoverConfig, scenario: Any | None, clock: str, base_config_yaml: str) -> dict[str, dict[str, str]]:
    """MCAP metadata of a run: what ran, with which config (the exact text) and scenario."""
    return {
        "rover_hil": {
            **provenance(), "rover_id": cfg.rover_id, "config_hash": cfg.config_hash,
            "scenario": scenario.name if scenario is not None else "", "clock": clock,
            # which TPDOs a cycle used: lock-step, or the real-time rule of loop.realtime_feedback
            "feedback": "lockstep" if clock == "fast" else cfg.loop.realtime_feedback,
            "rate_hz": str(cfg.rate_hz), "controller_mode": cfg.controller.mode,
        },
        # the exact text the user gave, and what ran (defaults and the scenario's overrides applied)
        "config": {"yaml": base_config_yaml, "resolved_json": cfg.resolved_json()},
        "scenario": {"yaml": getattr(scenario, "source_yaml", "") if scenario is not None else ""},
    }


def log_attachments(cfg: RoverConfig) -> dict[str, bytes]:
    """The files a log must carry to be understood later: config, URDF, EDS."""
    out = {"config.yaml": cfg.source_yaml.encode()}
    for rel in (cfg.urdf, cfg.eds.cst, cfg.eds.csp):
        p = cfg.resolve(rel)
        if p.exists():
            out[Path(rel).name] = p.read_bytes()
    return out


def open_recorder(cfg: RoverConfig, path: Path, scenario: Any | None, clock: str, base_yaml: str) -> Any:
    """A started MCAP recorder at ``path`` with the run's metadata and attachments."""
    return Recorder(path, metadata=log_metadata(cfg, scenario, clock, base_yaml),
                    attachments=log_attachments(cfg), chunk_size_bytes=cfg.recorder.chunk_size_bytes,
                    max_chunk_duration_ns=int(cfg.recorder.max_chunk_duration_s * 1e9),
                    queue_size=cfg.recorder.queue_size)


def open_telemetry(cfg: RoverConfig) -> Any | None:
    """The zenoh telemetry publisher of ``cfg.telemetry``, or None when telemetry is disabled."""
    if not cfg.telemetry.enabled:
        return None
    from rover_hil.telemetry.link import TelemetryPublisher  # (zenoh: only when telemetry is on)

    t = cfg.telemetry
    summary = {"config_hash": cfg.config_hash, "rate_hz": cfg.rate_hz, "controller_mode": cfg.controller.mode,
               "buses": sorted(cfg.buses), "commands_enabled": cfg.telemetry.commands.enabled}
    return TelemetryPublisher(cfg.rover_id, mode=t.mode, listen=t.listen, connect=t.connect,
                              multicast_scouting=t.multicast_scouting, decimation=t.decimation,
                              zenoh_config_path=str(cfg.resolve(t.zenoh_config)) if t.zenoh_config else None,
                              config_summary=summary)


def make_validator(cfg: RoverConfig) -> Any | None:
    """The operator command validator of the config, or None when commands are disabled."""
    if not cfg.telemetry.commands.enabled:
        return None
    from rover_hil.telemetry.commands import CommandValidator  # (zenoh: only when commands are on)

    return CommandValidator(rover_id=cfg.rover_id, ttl_max_s=cfg.safety.setpoint_ttl_max_s,
                            workspace_center_m=(0.0, 0.0, 0.6),  # moved with the base every cycle by the daemon
                            workspace_radius_m=cfg.safety.workspace_radius_m,
                            setpoint_kinds=("tcp",) if cfg.controller.mode == "whole_body" else ("platform",))


class StopFlag:
    """Set by SIGTERM/SIGINT; the loop polls it once per cycle (orderly stop)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        #: the name of the signal that set the flag ("" before one arrived)
        self.signal_name = ""
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        """Handle SIGTERM/SIGINT by setting the flag (main thread only; elsewhere a no-op)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.signal_name = self.signal_name or signal.Signals(signum).name
        self.event.set()

    def check_startup(self) -> None:
        """Raise :class:`StartupInterrupted` if a stop was requested (start-up's own check)."""
        if self.event.is_set():
            raise StartupInterrupted(f"start-up interrupted by {self.signal_name or 'a stop request'}: "
                                     "no control cycle ran, every drive was left disabled")

    def restore(self) -> None:
        """Put back the signal handlers :meth:`install` replaced."""
        for sig, h in self._old.items():
            signal.signal(sig, h)
        self._old.clear()

    def __call__(self) -> bool:
        """Whether a stop was requested (a signal arrived or ``event`` was set)."""
        return self.event.is_set()


def run_daemon(cfg: RoverConfig, *, scenario: Any | None, clock: Clock, duration_s: float | None,
               log_path: Path | None, base_yaml: str, bus_factory: Callable[[str], Any] | None = None,
               progress: Callable[[int], None] | None = None, startup_wait_s: float = 20.0,
               telemetry: bool = True, cpu: int | None = None,
               drive_side_alive: Callable[[], bool] | None = None) -> RunResult:
    """Start the daemon, run it, stop it in order. Never leaves a drive enabled on error.

    ``cpu``: pin the daemon to this CPU (default ``loop.cpu``). Start-up is retried for
    ``startup_wait_s`` while the drives do not answer yet; ``drive_side_alive()`` false (e.g. the
    emulator process exited) ends the waiting at once."""
    from rover_hil.config.preflight import preflight  # what check-config checks, before any bus

    preflight(cfg, warn=log.warning)
    if telemetry and cfg.telemetry.enabled and cfg.telemetry.zenoh_config:  # (a bad one: exit 2, not 1)
        from rover_hil.telemetry.commands import load_zenoh_config

        load_zenoh_config(cfg.resolve(cfg.telemetry.zenoh_config))
    limit_blas_threads(1)
    # the recorder / telemetry threads must not keep the loop thread waiting for the GIL
    sys.setswitchinterval(2e-4)
    with realtime_settings(cfg.loop.cpu if cpu is None else cpu, cfg.loop.sched_fifo,
                           cfg.loop.sched_priority) as warnings:
        for w in warnings:
            log.warning(w)
        return _run_daemon(cfg, scenario=scenario, clock=clock, duration_s=duration_s, log_path=log_path,
                           base_yaml=base_yaml, bus_factory=bus_factory, progress=progress,
                           startup_wait_s=startup_wait_s, telemetry=telemetry,
                           drive_side_alive=drive_side_alive)


def _run_daemon(cfg: RoverConfig, *, scenario: Any | None, clock: Clock, duration_s: float | None,
                log_path: Path | None, base_yaml: str, bus_factory: Callable[[str], Any] | None,
                progress: Callable[[int], None] | None, startup_wait_s: float, telemetry: bool,
                drive_side_alive: Callable[[], bool] | None = None) -> RunResult:

    recorder = open_recorder(cfg, log_path, scenario, clock, base_yaml) if (log_path and cfg.recorder.enabled) else None
    tel = open_telemetry(cfg) if telemetry else None
    stop = StopFlag()
    stop.install()
    daemon = None
    try:
        daemon = Daemon(cfg, scenario=scenario, clock=clock, bus_factory=bus_factory, recorder=recorder,
                        telemetry=tel, command_validator=make_validator(cfg))
        deadline = time.monotonic() + startup_wait_s
        while True:
            stop.check_startup()
            try:
                daemon.start(stop.check_startup)
                break
            except StartupInterrupted:
                raise
            except StartupError as err:
                stop.check_startup()
                if time.monotonic() > deadline:
                    raise
                if drive_side_alive is not None and not drive_side_alive():
                    raise StartupError(f"{err} (and the drive side exited: nothing left to wait for)") from err
                log.info("drives not ready yet (%s); retrying", err)
                daemon.supervisor.mode = Mode.INIT
                stop.event.wait(0.5)
        stop.check_startup()
        summary = daemon.run(duration_s=duration_s, should_stop=stop, progress=progress)
        daemon.stop()
        if recorder is not None:
            recorder.add_metadata(RUN_METADATA_NAME, run_metadata(summary))
            recorder.close()
            summary.recorder = _stats_dict(recorder.stats)
        summary.log_path = str(log_path) if log_path else None
        code = EXIT_SAFE if summary.final_mode == Mode.SAFE.value else EXIT_OK
        return RunResult(code, summary, log_path)
    except StartupInterrupted as err:
        return RunResult(EXIT_INTERRUPTED, None, log_path, str(err))
    except StartupError as err:
        return RunResult(EXIT_FAILURE, None, log_path, f"start-up failed: {err}")
    finally:
        stop.restore()
        if daemon is not None:
            daemon.stop()
        if recorder is not None:
            recorder.close()
        if tel is not None:
            tel.close()


def _stats_dict(stats: Any) -> dict[str, Any]:
    if hasattr(stats, "__dataclass_fields__"):
        return {k: getattr(stats, k) for k in stats.__dataclass_fields__}
    return dict(vars(stats))


def spawn_emulator(config_path: Path, scenario: str, truth_log: Path | None, *, watchdog: str = "quick_stop",
                   clock: str = "sync", cpu: int | None = None) -> subprocess.Popen:
    """Start ``rover-hil emulator`` as a child process (same interpreter, same namespace)."""
    level = logging.getLogger().getEffectiveLevel()  # the child logs as verbosely as we do
    verbose = ["-vv"] if level <= logging.DEBUG else ["-v"] if level <= logging.INFO else []
    argv = [sys.executable, "-m", "rover_hil.cli", *verbose, "emulator", "--config", str(config_path),
            "--scenario", scenario, "--watchdog", watchdog, "--idle-timeout", "10", "--clock", clock]
    if cpu is not None:
        argv += ["--cpu", str(cpu)]
    if truth_log is not None:
        argv += ["--truth-log", str(truth_log)]
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL)


def stop_child(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM, wait, then SIGKILL. Idempotent; returns the exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode
