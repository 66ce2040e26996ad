"""`rover-hil sim`: the emulator in a child process and the daemon against it, one MCAP log.

The daemon writes its log at the named path ``LOG`` from the first cycle (flushed chunk by chunk,
so a killed run leaves a file ``rover-hil log recover`` makes whole). The emulator writes its
ground truth to the side file ``LOG.truth.part``; after both stopped, :func:`finish_log` merges it
into the daemon's log (``/rover/<id>/sim/truth``, every cycle, on the daemon's cycle numbers) in a
temporary file that replaces ``LOG`` atomically, only when the merge succeeded. A truncated truth
part (the emulator was killed) is merged as far as it is readable; a failed merge (a full disk)
leaves ``LOG`` as the daemon wrote it and keeps the truth part. One line says what was kept
(:class:`LogOutcome`).

Before it starts, the run claims its buses and telemetry port on this host
(:func:`rover_hil.sim.emulator_process.claim_endpoints`) and refuses to start beside another sim
on the same ones (only possible with ``--no-isolate``: an isolated sim has a namespace of its own).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rover_hil.config.preflight import preflight
from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario, scenario_reference
from rover_hil.daemon.session import RunResult, run_daemon, spawn_emulator, stop_child
from rover_hil.daemon.timing import Clock
from rover_hil.errors import EXIT_FAILURE, EXIT_INTERRUPTED
from rover_hil.recorder.merge import MergeReport, is_complete, merge_logs
from rover_hil.sim.emulator_process import claim_endpoints, run_endpoints
from rover_hil.sim.truth import relabel_truth
from rover_hil.telemetry.schemas import topic

log = logging.getLogger(__name__)

#: How long ``sim`` waits for its emulator to answer the daemon's start-up [s] (while it runs).
EMULATOR_STARTUP_WAIT_S = 120.0


def truth_part_path(log_path: Path) -> Path:
    """The emulator's ground-truth side file of the log ``log_path`` (``LOG.truth.part``)."""
    return log_path.with_name(log_path.name + ".truth.part")


def run_sim(config_path: Path, scenario_name: str, *, duration_s: float, clock: Clock, log_path: Path,
            progress: Callable[[int], None] | None = None, watchdog: str = "quick_stop",
            telemetry: bool = True) -> RunResult:
    """Run one scenario end to end. Returns the daemon's result (exit code as in DESIGN.md
    section 5; :data:`~rover_hil.errors.EXIT_INTERRUPTED` when a signal cut the merge short) with
    ``message`` = the one line of :class:`LogOutcome` (also logged: a warning unless all was
    kept). ``progress(k)`` is called after every control cycle ``k``. Another run on the same
    buses or telemetry port is refused (exit 1, ``message`` names the endpoint)."""
    base = load_config(config_path)
    sc = load_scenario(scenario_name)
    cfg = sc.apply(base)
    preflight(cfg)  # (before the emulator, which looks joints up by name)
    log_path = Path(log_path)
    truth = truth_part_path(log_path)
    claim = claim_endpoints(run_endpoints(cfg, telemetry=telemetry), exclusive=True)
    if isinstance(claim, str):  # (before anything is written: an existing LOG stays as it is)
        return RunResult(EXIT_FAILURE, None, None, claim)
    truth.unlink(missing_ok=True)
    try:
        daemon_cpu, emu_cpu = cpu_split(cfg.loop.cpu)
        emu = spawn_emulator(Path(config_path), scenario_reference(scenario_name), truth, watchdog=watchdog,
                             clock="sync" if clock == "fast" else "wall", cpu=emu_cpu)
        try:
            # the emulator's start (pybullet, the URDF) takes seconds, minutes in a slow VM: wait
            # for it generously while it lives, and not at all once it exited
            res = run_daemon(cfg, scenario=sc, clock=clock, duration_s=duration_s, log_path=log_path,
                             base_yaml=base.source_yaml, telemetry=telemetry, cpu=daemon_cpu, progress=progress,
                             startup_wait_s=EMULATOR_STARTUP_WAIT_S, drive_side_alive=lambda: emu.poll() is None)
        finally:
            with _stop_signals(interrupt=False) as noted:  # (stopping the emulator runs to its end)
                early = emu.poll()  # the emulator ended before we stopped it: killed, crashed or idle
                code = stop_child(emu)
    finally:
        claim.release()
    emu_note = emulator_ending(code, early is not None)
    if not cfg.recorder.enabled or not log_path.exists():  # (a sim without its log fails, as before)
        return RunResult(res.exit_code or EXIT_FAILURE, res.summary, None, res.message or "no log written")
    out = finish_log(log_path, truth, summary=res.summary, truth_topic=topic(cfg.rover_id, "sim", "truth"),
                     period_ns=cfg.period_ns, period_s=cfg.period_s, emulator_note=emu_note,
                     stopped_by=noted[0] if noted else "")
    log.log(logging.INFO if out.all_kept else logging.WARNING, "%s", out.line)
    if res.summary is not None:
        res.summary.log_path = str(log_path)
    res.log_path = log_path
    res.message = f"{res.message}; {out.line}" if res.message else out.line
    if out.interrupted:
        res.exit_code = EXIT_INTERRUPTED
    return res


def emulator_ending(code: int | None, early: bool) -> str:
    """How the emulator ended, for the log line ("" when it stopped in order when told to)."""
    if code is None:
        return "emulator did not stop"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        if not early and code == -signal.SIGTERM:
            return ""
        return f"emulator killed by {name}" + ("" if early else " when told to stop")
    if code == 0:
        return "emulator ended before the daemon (exit 0: a stop signal, or no SYNC for its idle timeout)" if early else ""
    return f"emulator exited with code {code}"


@dataclass(frozen=True)
class LogOutcome:
    """What the named log holds after a ``sim`` run: ``merged`` (the truth went in and the log was
    replaced), ``daemon_complete`` (the daemon's recorder finished its file), ``truth_complete``
    (the truth part was read to its end), ``truth_cycle`` (last daemon cycle with truth in the
    log; None: none), ``cycles`` (the daemon's cycles; None: start-up failed), ``truth_kept_at``
    (the truth part left beside the log, or None), ``interrupted`` (a signal cut the merge short)
    and ``line``, the one line that says it all."""

    path: Path
    merged: bool
    daemon_complete: bool
    truth_complete: bool
    truth_cycle: int | None
    cycles: int | None
    truth_kept_at: Path | None
    interrupted: bool
    line: str

    @property
    def all_kept(self) -> bool:
        """The log is complete and holds the whole truth (the normal ending)."""
        return self.merged and self.daemon_complete and self.truth_complete


class _MergeInterrupted(BaseException):
    """SIGTERM/SIGINT during the merge (a BaseException: no reader's ``except Exception`` eats it)."""


@contextlib.contextmanager
def _stop_signals(*, interrupt: bool) -> Iterator[list[str]]:
    """SIGTERM and SIGINT in the block (main thread only; elsewhere nothing changes): their names
    are noted in the list yielded and, with ``interrupt``, raise :class:`_MergeInterrupted` (so
    the merge's temporary file is removed and the named log stays the daemon's)."""
    noted: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield noted
        return

    def _on(signum: int, _frame: Any) -> None:
        noted.append(signal.Signals(signum).name)
        if interrupt:
            raise _MergeInterrupted(noted[-1])

    old = {s: signal.signal(s, _on) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield noted
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def finish_log(log_path: Path, truth_part: Path, *, summary: Any | None, truth_topic: str, period_ns: int,
               period_s: float, emulator_note: str = "", stopped_by: str = "",
               merge: Callable[..., MergeReport] = merge_logs) -> LogOutcome:
    """Merge the truth part into the daemon's log at ``log_path`` (see the module docstring) and
    say what was kept. ``summary``: the daemon's run summary (None: start-up failed, nothing to
    merge onto); ``emulator_note``: how the emulator ended ("" in order); ``stopped_by``: the
    stop signal that came after the run's own (while the emulator was stopped): no merge. SIGTERM
    or SIGINT during the merge abandons it. Never raises for a failed merge: the daemon's log
    stays, the truth part is kept, the line says why."""
    cycles = summary.cycles if summary is not None else None
    rec = (summary.recorder or {}) if summary is not None else {}
    daemon_ok = is_complete(log_path)
    why = f": {emulator_note}" if emulator_note else ""

    def daemon_words(complete: bool, merged: bool) -> str:
        dropped = int(rec.get("dropped", 0) or 0)
        tail = f", {dropped} messages dropped by its recorder" if dropped else ""
        if complete:
            return f"daemon log complete{tail}"
        errors = int(rec.get("write_errors", 0) or 0)
        cause = f"its recorder stopped after {errors} write error(s)" if errors else "the daemon's file was not finished"
        if merged:
            return f"daemon log truncated ({cause}{tail}), its readable part kept"
        return f"daemon log truncated ({cause}{tail}; `rover-hil log recover` makes it readable)"

    def outcome(merged: bool, complete: bool, truth_complete: bool, truth_cycle: int | None, kept: Path | None,
                truth_words: str, interrupted: bool = False) -> LogOutcome:
        line = f"log {log_path}: {daemon_words(complete, merged)}; {truth_words}"
        return LogOutcome(log_path, merged, complete, truth_complete, truth_cycle, cycles, kept, interrupted, line)

    if not truth_part.exists() or truth_part.stat().st_size == 0:
        truth_part.unlink(missing_ok=True)
        return outcome(False, daemon_ok, False, None, None, f"no truth (the emulator wrote none{why})")
    if summary is None:
        return outcome(False, daemon_ok, False, None, truth_part,
                       f"truth not merged (no control cycle ran); truth part kept at {truth_part}")
    if stopped_by:
        return outcome(False, daemon_ok, False, None, truth_part,
                       f"truth not merged (stopped by {stopped_by} before the merge); truth part kept at {truth_part}",
                       True)
    last = [-1]
    relabel = truth_relabel(summary.sync_offset, period_ns, period_s)

    def counting(log_time_ns: int, data: bytes) -> tuple[int, bytes] | None:
        out = relabel(log_time_ns, data)
        if out is not None:
            last[0] = max(last[0], out[0] // period_ns)
        return out

    try:
        with _stop_signals(interrupt=True):
            rep = merge(log_path, [log_path, truth_part], rewrite={truth_topic: counting})
    except _MergeInterrupted as sig:
        return outcome(False, daemon_ok, False, None, truth_part,
                       f"truth not merged (merge interrupted by {sig}); truth part kept at {truth_part}", True)
    except Exception as err:  # noqa: BLE001 - a failed merge (disk full, unreadable part) leaves the log as it is
        return outcome(False, daemon_ok, False, None, truth_part,
                       f"truth not merged (merge failed: {err}); truth part kept at {truth_part}")
    truth_part.unlink(missing_ok=True)
    daemon_src, truth_src = rep.sources
    n = last[0] if last[0] >= 0 else None
    of = f" of {cycles}" if cycles is not None else ""
    emu_dropped = int(truth_src.metadata.get("rover_hil.recorder", {}).get("dropped", 0) or 0)
    dropped = f", {emu_dropped} truth records dropped by the emulator's recorder" if emu_dropped else ""
    truth_whole = truth_src.complete and not emu_dropped
    if truth_src.complete:
        ran = f" (the daemon ran {cycles})" if cycles is not None else ""
        words = (f"truth complete to cycle {n}{ran}{dropped}" if n is not None
                 else f"no truth of a control cycle{dropped}{why}")
        if emulator_note:
            words += f" ({emulator_note})"
    else:
        cause = emulator_note or "the emulator did not finish it"
        words = (f"truth kept up to cycle {n}{of} (truth part truncated: {cause})" if n is not None
                 else f"no truth kept (truth part truncated before its first complete chunk: {cause})")
    return outcome(True, daemon_src.complete, truth_whole, n, None, words)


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
