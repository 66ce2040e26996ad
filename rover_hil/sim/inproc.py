"""Daemon and emulator in one process over python-can ``virtual`` buses.

The same CAN frames as between processes, without a network: the emulator serves its drives from
a thread, the daemon runs lock-step (``fast``) in the caller's thread. Used by tests, by
`rover-hil experiments` and to make the golden logs. Bus channel names are unique per run, so
runs in one process never hear each other.
"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.bus import open_bus
from rover_hil.config.drives import bus_spec
from rover_hil.config.rover import RoverConfig
from rover_hil.daemon.loop import Daemon
from rover_hil.daemon.realtime import limit_blas_threads
from rover_hil.sim.truth import relabel_truth

_run_ids = itertools.count()


@dataclass
class InprocRun:
    """What :func:`run_inprocess` returns: the daemon's run summary, the emulator's statistics
    (None if it did not finish) and its ground truth on the daemon's cycle numbers."""

    summary: Any
    emulator_stats: Any
    truth: list[dict[str, Any]]


def virtual_config(cfg: RoverConfig) -> RoverConfig:
    """The config with every bus on its own, run-unique ``virtual`` channel."""
    rid = f"{os.getpid()}-{next(_run_ids)}"
    return cfg.with_overrides({
        f"buses.{name}": {"interface": "virtual", "channel": f"rover-hil-{rid}-{name}", "port": None,
                          "bitrate": b.bitrate, "load_budget": b.load_budget}
        for name, b in cfg.buses.items()})


def run_inprocess(cfg: RoverConfig, scenario: Any, *, duration_s: float | None = None,
                  recorder: Any | None = None, truth_sink: Callable[[int, int, dict], None] | None = None,
                  watchdog: str = "quick_stop", daemon_hook: Callable[[Any], None] | None = None,
                  max_cycles: int | None = None, progress: Callable[[int], None] | None = None,
                  daemon_cls: type | None = None, emulator_clock: str | None = None,
                  **daemon_kwargs: Any) -> InprocRun:
    """Run ``scenario`` (its overrides already applied to ``cfg``) to the end; returns the summary.

    ``daemon_hook(daemon)`` is called after start-up, before the loop; ``progress(cycle)`` after every
    cycle (tests use both to inject commands); ``daemon_cls`` replaces :class:`rover_hil.daemon.loop.Daemon`
    (e.g. a subclass); ``daemon_kwargs`` go to the daemon (e.g. ``controller_factory=``).
    ``emulator_clock``: the drives' timers, ``sync`` or ``wall`` (default: ``sync`` for a lock-step
    daemon, ``wall`` for a real-time one; a lock-step daemon against wall-clock drives is how a
    test freezes the master while the drives' watchdogs keep counting).
    """
    # (pybullet: imported only where an emulator runs, not by replay, which uses virtual_config)
    from sim_backend.emulator import Emulator

    limit_blas_threads(1)
    vcfg = virtual_config(cfg)
    truth: list[dict[str, Any]] = []
    holder: dict[str, Any] = {}

    def sink(cycle: int, t_ns: int, rec: dict) -> None:
        """Relabel the emulator's truth with the daemon's cycle numbers (start-up ones dropped)."""
        del t_ns
        d = holder.get("daemon")
        if d is None or d.sync_offset is None:
            return
        ours = relabel_truth({**rec, "cycle": cycle}, d.sync_offset, cfg.period_s)
        if ours is None:
            return
        truth.append(ours)
        if truth_sink is not None:
            truth_sink(ours["cycle"], d.out.log_time_ns(ours["cycle"]), ours)

    daemon = (daemon_cls or Daemon)(cfg, scenario=scenario, clock="fast", bus_config=vcfg, recorder=recorder,
                                    **daemon_kwargs)
    holder["daemon"] = daemon
    emu_buses: dict[str, Any] = {}
    try:
        for name, b in vcfg.buses.items():
            emu_buses[name] = open_bus(bus_spec(name, b))
        emu = Emulator(vcfg, scenario, buses=emu_buses, truth_sink=sink, watchdog=watchdog,
                       clock=emulator_clock or ("sync" if daemon.clock == "fast" else "wall"))  # type: ignore[arg-type]
    except BaseException:  # nothing opened here outlives a failed construction
        for bus in emu_buses.values():
            bus.shutdown()
        daemon.stop()
        raise
    stop = threading.Event()
    stats: dict[str, Any] = {}

    def serve() -> None:
        stats["emu"] = emu.run(stop=stop, idle_timeout_s=30.0)

    th = threading.Thread(target=serve, name="rover_hil-emulator", daemon=True)
    th.start()
    try:
        daemon.start()
        if daemon_hook is not None:
            daemon_hook(daemon)
        dur = duration_s if duration_s is not None else scenario.duration_s
        summary = daemon.run(duration_s=dur, max_cycles=max_cycles, progress=progress)
    finally:
        daemon.stop()
        stop.set()
        th.join(10)
        emu.close()
        for b in emu_buses.values():
            b.shutdown()
    return InprocRun(summary, stats.get("emu"), truth)
