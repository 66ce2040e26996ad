"""The emulator as a process (``rover-hil emulator``): signals, the ground-truth log, exit code.

Wiring only: :class:`sim_backend.emulator.Emulator` does the drive side and the physics; this
module gives it the config's buses, records its ground truth to an MCAP side file with the
normal recorder and stops it in order on SIGTERM/SIGINT.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from typing import Any

from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.daemon.realtime import apply_realtime_settings, limit_blas_threads
from rover_hil.recorder.writer import Recorder
from rover_hil.telemetry.records import TruthRecord
from rover_hil.telemetry.schemas import TRUTH_SCHEMA, topic
from sim_backend.emulator import Emulator, TruthSink

log = logging.getLogger(__name__)

#: truth records handed to the recorder's thread at once (0.1 s of control time at 250 Hz)
TRUTH_BATCH = 25


def run_emulator_process(config_path: str, scenario_name: str, *, truth_log: str | None = None,
                         watchdog: str = "quick_stop", idle_timeout_s: float = 30.0,
                         max_cycles: int | None = None, clock: str = "sync",
                         cpu: int | None = None) -> int:
    """Entry point of ``rover-hil emulator``: run until SIGTERM/SIGINT or idle; 0 on success.

    The ground truth goes to ``truth_log`` (MCAP, topic ``/rover/<id>/sim/truth``, log time =
    the cycle's control time ``cycle * period_ns``) through :class:`rover_hil.recorder.writer.Recorder`.
    ``clock``: ``sync`` (lock-step) or ``wall`` (see :class:`sim_backend.emulator.Emulator`);
    ``cpu``: pin the process to this CPU where permitted.
    """
    cfg = load_config(config_path)
    sc = load_scenario(scenario_name)
    limit_blas_threads(1)
    for w in apply_realtime_settings(cpu, False, 1):
        log.warning(w)
    stop = threading.Event()
    # the truth recorder's thread must not hold the GIL for long when a SYNC comes in
    sys.setswitchinterval(2e-4)

    def _on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, _on_signal)
    rec = None
    sink: TruthSink | None = None
    batch: list[tuple[str, int, TruthRecord]] = []
    if truth_log is not None:
        rec = Recorder(truth_log, metadata={"rover_hil": {"rover_id": cfg.rover_id, "source": "emulator",
                                                          "scenario": sc.name}},
                       chunk_size_bytes=cfg.recorder.chunk_size_bytes,
                       max_chunk_duration_ns=int(cfg.recorder.max_chunk_duration_s * 1e9),
                       queue_size=max(cfg.recorder.queue_size, 16))
        tp = topic(cfg.rover_id, "sim", "truth")
        rec.register(tp, "rover_hil.Truth", TRUTH_SCHEMA)

        def sink(cycle: int, t_ns: int, truth: dict[str, Any]) -> None:
            # handed to the writer thread in batches (one wake-up per TRUTH_BATCH cycles) and
            # encoded there: the drive side never waits for the log
            batch.append((tp, t_ns, TruthRecord(**truth)))
            if len(batch) >= TRUTH_BATCH:
                hand_over()

        def hand_over() -> None:
            if batch and not rec.record_many(batch):
                log.error("truth of cycles %d..%d dropped (recorder queue full)",
                          batch[0][2].cycle, batch[-1][2].cycle)
            batch.clear()

    try:
        emu = Emulator(cfg, sc, truth_sink=sink, watchdog=watchdog, clock=clock)  # type: ignore[arg-type]
    except Exception:
        if rec is not None:
            rec.close()
        raise
    try:
        stats = emu.run(stop=stop, max_cycles=max_cycles, idle_timeout_s=idle_timeout_s)
        cost = stats.summary()
        log.info("emulator: %d cycles (%s), cost median %.0f us p99 %.0f us, faults %d",
                 stats.cycles, stats.exit_reason, cost["median_us"], cost["p99_us"], len(stats.faults))
    finally:
        emu.close()
        if rec is not None:
            hand_over()
            rec.close()
    return 0
