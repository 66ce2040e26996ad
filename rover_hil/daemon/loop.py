"""The fixed-rate control daemon: its lifecycle and the read -> update -> write cycle.

One :class:`Daemon` owns the drive buses (:mod:`~rover_hil.daemon.drives`: their lifecycle and
the exchange), the model and the controller, and the parts of the cycle, each in its own module:

1. **read** -- exchange on every bus (the RPDOs of cycle ``k-1``, SYNC, master heartbeat; then the
   TPDOs of that SYNC), :mod:`~rover_hil.daemon.feedback` turns the snapshots into arrays and
   safety facts; :mod:`~rover_hil.daemon.estimator` estimates the state (arm from encoders, base
   by slip-aware odometry); :mod:`~rover_hil.daemon.operator` drains the operator's commands.
2. **update** -- model terms (eqs. 1-11, :mod:`rover_hil.model`), the setpoint
   (:mod:`~rover_hil.daemon.setpoints`), the controller (eqs. 12-28, :mod:`rover_hil.control`);
   the supervisor (:mod:`~rover_hil.daemon.safety`) judges the facts; entering ``safe`` changes
   this cycle's command.
3. **write** -- :mod:`~rover_hil.daemon.actuation` maps ``u`` (or the safe law) to node commands
   for the next SYNC; :mod:`~rover_hil.daemon.output` records and publishes.

Clocks: ``realtime`` keeps absolute deadlines (:class:`~rover_hil.daemon.timing.Pacer`: sleep,
then the blocking receive; never a spin); ``fast`` is lock-step: no sleeping, the cycle advances as soon as the
snapshot is complete, and control time is ``cycle * period``.
"""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rover_hil.config.drives import drive_bus_factory
from rover_hil.config.rover import RoverConfig
from rover_hil.control import QpStatus
from rover_hil.daemon.actuation import (
    Actuation,
    ActuatorTable,
    SafeStop,
    WithheldCounter,
)
from rover_hil.daemon.drives import DriveSet
from rover_hil.daemon.feedback import FeedbackReader, Note
from rover_hil.daemon.operator import OperatorLink, WorkspaceCentre, shoulder_in_base
from rover_hil.daemon.output import CycleOutput, RecordSink, StopLog, TelemetrySink
from rover_hil.daemon.realtime import quiet_gc
from rover_hil.daemon.safe_response import SafeResponse
from rover_hil.daemon.safety import Mode, SafetySupervisor, Trigger
from rover_hil.daemon.setpoints import SetpointSource
from rover_hil.daemon.timing import Clock, LoopTiming, Pacer, PeriodMeter
from rover_hil.daemon.update import ControlUpdate
from rover_hil.errors import StartupError
from rover_hil.model import N_BASE, RoverModel

log = logging.getLogger(__name__)

STARTUP_SNAPSHOT_TRIES = 50  # unarmed exchanges to wait for a first complete snapshot


@dataclass(frozen=True, slots=True)
class CycleStatus:
    """What one cycle did (returned by :meth:`Daemon.cycle`)."""

    cycle: int
    mode: Mode
    complete: bool
    qp_status: str
    fired: tuple[tuple[Trigger, str], ...] = ()
    peer_lost: bool = False  # lock-step: the drive side is gone; the run ends


@dataclass(slots=True)
class RunSummary:
    """What a run did: cycles, control and wall time [s], final mode and safety reasons, final
    TCP error [m], loop timing, recorder/telemetry statistics, counters, the log path and the
    number of SYNCs sent before cycle 0 (``sync_offset``)."""

    cycles: int = 0
    duration_s: float = 0.0
    wall_s: float = 0.0
    final_mode: str = Mode.INIT.value
    safety_reasons: list[tuple[str, str]] = field(default_factory=list)
    tcp_error_m: float = float("nan")
    timing: dict[str, Any] = field(default_factory=dict)
    recorder: dict[str, Any] = field(default_factory=dict)
    telemetry: dict[str, int] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    log_path: str | None = None
    sync_offset: int = 0

    def as_dict(self) -> dict[str, Any]:
        """Every field by name (the values themselves, not copies)."""
        return {k: getattr(self, k) for k in self.__slots__}


class Daemon:
    """The control loop and its lifecycle. Construct, then :meth:`start`, :meth:`run`, :meth:`stop`.

    Args:
        cfg: the validated rover config (a scenario's overrides already applied).
        scenario: optional :class:`rover_hil.config.scenario.Scenario` (setpoint trajectory).
        clock: ``"realtime"`` or ``"fast"`` (lock-step).
        bus_factory: builds a ``DriveBus`` per bus name; default: the buses of ``bus_config``
            (lock-step when ``clock`` is ``fast``).
        bus_config: the config whose ``buses`` to open (default ``cfg``; in-process runs give a
            copy on run-unique virtual channels, so the log keeps the user's config).
        recorder: optional ``rover_hil.recorder.writer.Recorder``; telemetry: optional publisher.
        record_raw: record the raw CAN frames of every cycle (``/rover/<id>/raw/can/<bus>``, the
            input of replay); off only where a caller records them itself.
        command_validator: a :class:`rover_hil.telemetry.commands.CommandValidator` for the
            operator's zenoh commands (None: commands are not accepted).
        period_source: ``k -> period_ns`` of cycle k (replay of a real-time log).
        controller_factory: ``qp_controller -> controller`` applied once the QP controller is built
            (e.g. the plain transposed-Jacobian baseline; :class:`~rover_hil.daemon.update.ControlUpdate`).
    """

    def __init__(self, cfg: RoverConfig, *, scenario: Any | None = None, clock: Clock = "realtime",
                 bus_factory: Callable[[str], Any] | None = None, bus_config: RoverConfig | None = None,
                 recorder: RecordSink | None = None, telemetry: TelemetrySink | None = None, record_raw: bool = True,
                 command_validator: Any | None = None, period_source: Callable[[int], int] | None = None,
                 controller_factory: Callable[..., Any] | None = None) -> None:
        if clock not in ("realtime", "fast"):
            raise ValueError(f"clock={clock!r}: choose 'realtime' or 'fast'")
        self.cfg, self.scenario, self.clock, self.telemetry = cfg, scenario, clock, telemetry
        self.model = RoverModel.from_config(cfg)
        self.table = ActuatorTable(cfg)
        self.feedback = FeedbackReader(self.table, cfg.safety)
        self.actuation = Actuation(self.table, cfg, self.model.wheel_radius_m)
        self.supervisor = SafetySupervisor(deadline_miss_limit=cfg.safety.deadline_miss_limit)
        self.withheld = WithheldCounter(self.table, cfg.safety.withheld_cycles_max)
        self.timing = LoopTiming(cfg.period_ns, cfg.loop.timing_window)
        self.setpoints = SetpointSource(scenario, cfg.controller.mode,
                                        feedforward=cfg.controller.impedance.feedforward)
        base0 = np.zeros(3) if scenario is None else np.asarray(scenario.initial.base_xytheta, dtype=float)
        self.update = ControlUpdate(self.model, cfg, self.setpoints, base0, controller_factory)
        self.operator = OperatorLink.from_telemetry(telemetry, cfg.telemetry.commands.enabled, command_validator)
        self.workspace_centre = WorkspaceCentre(shoulder_in_base(self.model), lambda: self.update.estimator.pose)
        self.out = CycleOutput(cfg.rover_id, cfg.period_ns, tuple(cfg.buses), recorder=recorder,
                               telemetry=telemetry, record_raw=record_raw,
                               base_height_m=self.model.base_height_m, urdf_path=cfg.urdf_path)
        self.periods = PeriodMeter(clock, cfg.period_ns, period_source)
        if bus_factory is None:
            bus_factory = drive_bus_factory(bus_config or cfg, feedback=cfg.loop.realtime_feedback,
                                            lockstep=clock == "fast")
        self.drives = DriveSet(tuple(cfg.buses), bus_factory, int(cfg.loop.receive_timeout_ms * 1e6))
        self.safe = SafeResponse(self.table, self.supervisor,
                                 SafeStop(self.table, hold_cycles=round(cfg.safety.safe_hold_s * cfg.rate_hz)),
                                 self.drives, self._note)
        self.cycle_no = 0
        self.sync_offset: int | None = None
        self._hand_over_ns = 0
        self._closed = False
        self._tcp_err = float("nan")

    @property
    def buses(self) -> dict[str, Any]:
        """The drive buses by name (:class:`drivers.master.DriveBus`)."""
        return self.drives.buses

    @property
    def counters(self) -> dict[str, int]:
        """All counters of the run (feedback, operator, withheld and the loop's own), one flat dict."""
        return {**self.feedback.counters, **self.operator.counters, **self.update.counters,
                **self.safe.counters, **self.withheld.counters, "events_logged": self.out.events}

    # ------------------------------------------------------------------ lifecycle
    def start(self, check: Callable[[], None] | None = None) -> None:
        """Lifecycle init -> configured -> enabled: open buses, SDO configuration, enable sequence.

        Raises :class:`StartupError` naming the bus/node when a step fails. No drive stays
        enabled: an enable sequence that fails part-way (say it enabled 13 drives and the 14th
        never answered) is followed by the orderly stop's steps on every bus -- quick stop,
        disable, NMT pre-operational, logged like any stop -- before the buses close, so an
        enabled drive is stopped now, not by its master-heartbeat watchdog later. A failure
        before the enable sequence (no drive side yet, SDO configuration) only closes the buses:
        no controlword was sent, and the caller may retry. ``check()`` runs between the steps
        and may raise (e.g. :class:`StartupInterrupted`); the buses are then closed.
        """
        enabling = False
        try:
            self.drives.open_and_configure()
            if check is not None:
                check()
            self.supervisor.advance(Mode.CONFIGURED)
            self._note(Note("info", "lifecycle", "configured"))
            enabling = True
            self.drives.enable()
            self.supervisor.advance(Mode.ENABLED)
            self._note(Note("info", "lifecycle", "enabled"))
        except Exception as err:
            if enabling:
                self._abandon_startup(err)
            else:  # no controlword was sent yet: no drive can be enabled (a retry may follow)
                self.drives.close()
            if isinstance(err, StartupError):
                raise
            raise StartupError(f"drive start-up failed: {err}") from err

    def _abandon_startup(self, err: Exception) -> None:
        """After a failed start-up: the orderly stop's steps on the buses that opened (best
        effort: a bus that fails a step is logged, the others go on), then close them all."""
        if self.drives.buses:
            self._note(Note("warning", "lifecycle", f"start-up failed ({err}): stopping the drives"))
            stop_log = StopLog(self.out, self.cycle_no, self._note)
            try:
                self.drives.stop_steps(stop_log.step, stop_log.exchanged, stop_log.frames)
            except Exception as stop_err:  # noqa: BLE001 - the buses are closed all the same
                log.warning("orderly stop after the failed start-up: %s", stop_err)
        self.drives.close()

    def run(self, *, duration_s: float | None = None, max_cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None,
            progress: Callable[[int], None] | None = None) -> RunSummary:
        """Lifecycle enabled -> running: the loop, until duration/max_cycles/should_stop. Returns
        the summary."""
        if max_cycles is None and duration_s is not None:
            max_cycles = int(round(duration_s * self.cfg.rate_hz))
        self.out.register()
        sync_base = self.drives.sync_count  # SYNCs of start-up: a drive side counting SYNCs is ahead
        snaps, read, tries = self.drives.first_complete(self.feedback, lambda ns: self._note(*ns),
                                                       STARTUP_SNAPSHOT_TRIES)
        self.sync_offset = sync_base + tries - 1
        self.out.raw(0, snaps)
        self.drives.write(self.actuation.hold(self.update.start(read.feedback).g_u))
        self.supervisor.advance(Mode.RUNNING)
        self._note(Note("info", "lifecycle", "running"))
        fired0 = self.supervisor.evaluate(read.facts)
        if fired0:
            self.safe.enter(0, fired0, read)
        with quiet_gc():
            t_wall0 = time.monotonic()
            self._loop(max_cycles, should_stop, progress)
        return self._summary(time.monotonic() - t_wall0)

    def _loop(self, max_cycles: int | None, should_stop: Callable[[], bool] | None,
              progress: Callable[[int], None] | None) -> None:
        pacer = Pacer(self.cfg.period_ns)
        self.periods.restart(time.monotonic_ns())
        try:
            while not (max_cycles is not None and self.cycle_no >= max_cycles) and not (should_stop and should_stop()):
                if self.clock == "realtime":
                    pacer.wait()
                status = self.cycle()
                if progress is not None:
                    progress(status.cycle)
                if status.peer_lost:
                    log.error("lock-step: the drive side stopped answering; run ended in safe")
                    break
                self.timing.end_cycle(missed_deadline=pacer.end() if self.clock == "realtime" else 0)
                if self.cycle_no % (250 if self.clock == "realtime" else 1000) == 0:
                    gc.collect(0)
        finally:
            self._hand_over()  # the last cycle's record

    # ------------------------------------------------------------------ the cycle
    def cycle(self) -> CycleStatus:
        """One read -> update -> write cycle. Never raises for bus trouble."""
        self.cycle_no += 1
        k, tm = self.cycle_no, self.timing
        t_start = time.monotonic_ns()
        p_ns = self.periods.period(k, t_start)
        dt_s = p_ns / 1e9
        tm.add_period(p_ns)
        t_ctrl = k * self.cfg.period_s
        # 1. read (the previous cycle's record is handed over while the drives answer)
        self._hand_over_ns = 0
        snaps = self.drives.exchange(between=self._hand_over)
        t1 = time.monotonic_ns()
        tm.add_stage("read", t1 - t_start - self._hand_over_ns)
        read = self.feedback.read(snaps, running=self.supervisor.mode is Mode.RUNNING)
        self._note(*read.notes)
        fb = read.feedback
        est = self.update.estimate(fb, dt_s)
        t2 = time.monotonic_ns()
        tm.add_stage("estimate", t2 - t1)
        self._operator_commands()
        # 2. update: model, setpoint, controller (eqs. 1-28), then safety
        step = self.update.control(est, t_ctrl, time.monotonic_ns)
        result, terms = step.result, step.terms
        for stage, ns in step.stages_ns().items():
            tm.add_stage(stage, ns)
        facts = read.facts._replace(qp_failed=result.status is QpStatus.FAILED_SAFE_COMMAND,
                                    consecutive_deadline_misses=tm.consecutive_misses,
                                    estop=self.operator.estop_latched, setpoint_stale=self.operator.expire_setpoint(self.setpoints),
                                    withheld=self.withheld.over_limit())
        fired = self.supervisor.evaluate(facts)
        self.safe.respond(k, fired, read)
        # 3. write (commands for the next SYNC); the record is built once that SYNC is out
        t4 = time.monotonic_ns()
        if self.supervisor.mode is Mode.RUNNING:
            self.drives.write(self.actuation.running(result.u))
            self.withheld.count(self.drives.sent)
        else:
            self.drives.write(self.actuation.safe(terms.g_u, terms.M_bar[N_BASE:, N_BASE:], est.dq_arm_rad_s,
                                                  fb.steer_rad))
        tm.add_stage("write", time.monotonic_ns() - t4)
        self._tcp_err = step.tcp_error_m
        if self.out.active:  # (the record's inputs only when a recorder or telemetry listens)
            self.out.keep(dict(k=k, t_s=t_ctrl, mode=self.supervisor.mode.value, est=est, fb=fb, step=step,
                               period_us=dt_s * 1e6, overruns=tm.overruns, sent=dict(self.drives.sent)), snaps)
        tm.add_stage("cycle", time.monotonic_ns() - t_start)
        return CycleStatus(k, self.supervisor.mode, fb.complete, result.status.value, tuple(fired),
                           peer_lost=bool(facts.peer_lost))

    def _hand_over(self) -> None:
        """The last cycle's record out, once the next SYNC is on the wire (:meth:`CycleOutput.hand_over`)."""
        self._hand_over_ns = self.out.hand_over(self.actuation.sent_as_u)
        if self._hand_over_ns:
            self.timing.add_stage("record", self._hand_over_ns)

    # ------------------------------------------------------------------ the operator
    def _operator_commands(self) -> None:
        upd = self.operator.poll(self.cycle_no, self.workspace_centre)
        self._note(*upd.notes)
        if self.operator.apply(upd, self.setpoints, self.cycle_no * self.cfg.period_s):
            self.fault_reset()

    def fault_reset(self) -> bool:
        """Leave ``safe``: drive fault reset + enable sequence, re-anchor setpoints at the current pose."""
        if self.supervisor.mode is not Mode.SAFE:
            return False
        self.operator.clear_estop()
        try:
            self.drives.enable()  # fault reset of faulted nodes, then the enable sequence
        except Exception as err:  # start-up phase errors: stay safe, say why
            self._note(Note("error", "safety", f"fault reset failed: {err}"))
            return False
        self.safe.leave()
        self.withheld.clear_runs()
        self.feedback.reset_enable_counters()
        self.operator.clear_setpoint()
        self.setpoints.restart(self.update.estimator.pose)
        self._note(Note("info", "safety", "fault reset: running again"))
        return True

    def estop(self) -> None:
        """Latch the E-stop (the next cycle enters ``safe``)."""
        self.operator.estop()

    def _note(self, *notes: Note) -> None:
        for n in notes:
            self.out.event(self.cycle_no, n.level, n.name, n.message)

    # ------------------------------------------------------------------ shutdown
    def _summary(self, wall_s: float) -> RunSummary:
        return RunSummary(cycles=self.cycle_no, duration_s=self.cycle_no * self.cfg.period_s, wall_s=wall_s,
                          final_mode=self.supervisor.mode.value,
                          safety_reasons=[(t.value, w) for t, w in self.supervisor.reasons],
                          tcp_error_m=self._tcp_err, timing=self.timing.summary(), counters=self.counters,
                          sync_offset=self.sync_offset or 0,
                          telemetry=dict(self.telemetry.stats) if self.telemetry is not None else {})

    def stop(self) -> None:
        """Orderly stop (idempotent): quick stop, disable, NMT pre-operational, close the buses
        (:meth:`DriveSet.stop_steps`); every frame of it is logged (:class:`StopLog`)."""
        if self._closed:
            return
        self._closed = True
        self._hand_over()  # the last cycle's record
        if self.drives.buses:
            stop_log = StopLog(self.out, self.cycle_no, self._note)
            self.drives.stop_steps(stop_log.step, stop_log.exchanged, stop_log.frames)
        if self.supervisor.mode is not Mode.SAFE:
            self.supervisor.advance(Mode.STOPPED)
        self._note(Note("info", "lifecycle", "stopped"))
        self.drives.close()

    def __enter__(self) -> Daemon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def default_log_path(scenario: str | None, folder: str | Path = "runs") -> Path:
    """``<folder>/rover-hil-<scenario or run>-<local time YYYYmmdd-HHMMSS>.mcap``: the log of a
    ``sim`` / ``run`` given no ``--log``. ``folder`` (default ``runs``, relative to the cwd; the
    checkout's ``.gitignore`` lists ``/runs/``) is created if missing (an OSError if it cannot be)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    return d / f"rover-hil-{scenario or 'run'}-{stamp}.mcap"
