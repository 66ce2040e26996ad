"""Log-driven regression: re-run the daemon against the drive answers recorded in an MCAP log.

``rover-hil replay LOG [--check]`` rebuilds the run from the log
(:func:`rover_hil.replay.input.load_replay_input`), plays the drive side from the recorded raw
frames (:mod:`rover_hil.replay.player`) and compares the daemon's commands with the recorded
ones (:func:`rover_hil.replay.compare.compare`).

The daemon is :class:`rover_hil.daemon.loop.Daemon` with ``clock="fast"``: lock-step, time is the
SYNC count (for a log recorded in real time ``period_source`` gives it the recorded
``period_us`` of every cycle, so the estimator integrates the same dt; a real-time log recorded
with ``previous_sync`` feedback is replayed with that same feedback rule). Its output goes to an
in-memory recorder.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.bus import open_bus
from rover_hil.config.drives import bus_spec, drive_bus_factory
from rover_hil.daemon.loop import Daemon
from rover_hil.daemon.session import open_recorder
from rover_hil.errors import ReplayError
from rover_hil.recorder.memory import MemoryRecorder
from rover_hil.replay.compare import ReplayReport, ReplayRun, compare
from rover_hil.replay.input import ReplayInput, load_replay_input
from rover_hil.replay.player import PlayerBus, RecordedDrives, ThreadedPlayer
from rover_hil.sim.inproc import virtual_config

#: Heartbeat/TPDO timeout of the replay's master [ms]: staleness comes from the recorded frames
#: (a node missing from the log for ``safety.stale_cycles`` cycles), never from replay speed.
REPLAY_HEARTBEAT_TIMEOUT_MS = 60_000
#: ``safety.master_heartbeat_ms`` of the replayed daemon [ms]: it only sets the drives' watchdog
#: (the player's is off).
REPLAY_MASTER_HEARTBEAT_MS = 60_000
#: Receive window of the replay's master on the wall clock (real-time ``previous_sync`` logs) [s].
REPLAY_RECEIVE_TIMEOUT_S = 0.1
#: How the drive side reaches the replayed daemon: ``sync`` (the synchronous player, the
#: default), ``virtual`` (a thread per python-can virtual bus: the baseline of the benchmark),
#: ``network`` (the config's own buses, e.g. rover_hil_burst; inside a loopback-only namespace).
TRANSPORTS = ("sync", "virtual", "network")


def run_replay(inp: ReplayInput, *, transport: str = "sync",
               progress: Callable[[int], None] | None = None, forward: Any | None = None,
               should_stop: Callable[[], bool] | None = None) -> ReplayRun:
    """Run the daemon against the recorded drive answers of ``inp`` (see :data:`TRANSPORTS`).

    ``progress(k)`` is called after every cycle ``k``; ``forward`` is an optional real recorder;
    ``should_stop()`` true ends the run after the current cycle (a stop signal).
    """
    if transport not in TRANSPORTS:
        raise ReplayError(f"transport={transport!r}: choose one of {list(TRANSPORTS)}")
    cfg = inp.cfg.with_overrides({"safety.master_heartbeat_ms": REPLAY_MASTER_HEARTBEAT_MS})
    # a real-time log taken with previous_sync feedback is replayed with that rule (wall clock,
    # which a synchronous player answers at once); every other log in lock-step
    lockstep = inp.feedback != "previous_sync"
    drives = RecordedDrives(cfg, inp.buses)
    threaded: ThreadedPlayer | None = None
    bcfg = cfg if transport == "network" else virtual_config(cfg)
    players: dict[str, PlayerBus] = {}
    if transport == "sync":
        players.update({name: PlayerBus(name, drives) for name in cfg.buses})
    else:
        threaded = ThreadedPlayer(drives, lambda n: open_bus(bus_spec(n, bcfg.buses[n])))
    factory = drive_bus_factory(bcfg, heartbeat_timeout_ms=REPLAY_HEARTBEAT_TIMEOUT_MS,
                                receive_timeout_s=REPLAY_RECEIVE_TIMEOUT_S,
                                feedback="same_sync" if lockstep else "previous_sync", lockstep=lockstep,
                                open_raw=players.__getitem__ if players else None)
    period_source = None
    if inp.clock == "realtime" and inp.period_ns:
        table = dict(inp.period_ns)
        default = cfg.period_ns
        period_source = lambda k: table.get(k, default)  # noqa: E731
    rec = MemoryRecorder(forward=forward)
    daemon = Daemon(cfg, scenario=inp.scenario, clock="fast", bus_factory=factory, recorder=rec,
                    period_source=period_source)
    if threaded is not None:
        threaded.start()
    t0 = time.monotonic()
    summary = None
    try:
        daemon.start()
        if threaded is not None:
            threaded.begin_playback()
        else:
            for name, msgs in drives.begin_playback().items():
                players[name].deliver(msgs)
        summary = daemon.run(max_cycles=inp.cycles, progress=progress, should_stop=should_stop)
    finally:
        daemon.stop()
        if threaded is not None:
            threaded.stop()
        for pb in players.values():
            pb.shutdown()
        rec.close()
    wall = time.monotonic() - t0
    return ReplayRun(rec, summary, summary.wall_s if summary is not None else wall, inp.cycles,
                     list(threaded.errors) if threaded is not None else [], drives.syncs_unmatched)


def replay_log(log_path: str | Path, *, config_path: str | Path | None = None,
               transport: str = "sync", progress: Callable[[int], None] | None = None,
               out_path: str | Path | None = None, inp: ReplayInput | None = None,
               should_stop: Callable[[], bool] | None = None) -> tuple[ReplayReport, ReplayRun]:
    """Load, replay and compare ``log_path``; ``out_path`` also writes the replay as MCAP;
    ``should_stop`` as in :func:`run_replay`.

    ``inp``: an already loaded :func:`load_replay_input` of the same log (its ``workdir`` is
    removed afterwards either way)."""
    if inp is None:
        inp = load_replay_input(log_path, config_path=config_path)
    forward = None
    try:
        if out_path is not None:
            forward = open_recorder(inp.cfg, Path(out_path), inp.scenario, "fast", inp.cfg.source_yaml)
        try:
            run = run_replay(inp, transport=transport, progress=progress, forward=forward, should_stop=should_stop)
        except BaseException:
            if forward is not None:  # (run_replay closes it once its run started; not before)
                forward.close()
            raise
        return compare(inp, run), run
    finally:
        shutil.rmtree(inp.workdir, ignore_errors=True)
