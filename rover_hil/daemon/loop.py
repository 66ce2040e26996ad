"""The fixed-rate control daemon: its lifecycle and the read -> update -> write cycle.

One :class:`Daemon` owns the drive buses (``drivers.master.DriveBus``), the model and the
controller, and the parts of the cycle, each in its own module:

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

Clocks: ``realtime`` keeps absolute deadlines on ``time.monotonic_ns`` (sleep, then the blocking
receive; never a spin); ``fast`` is lock-step: no sleeping, the cycle advances as soon as the
snapshot is complete, and control time is ``cycle * period``.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from drivers.master import enable_buses, exchange_all
from rover_hil.config.drives import drive_bus_factory
from rover_hil.config.rover import RoverConfig
from rover_hil.control import PlatformSetpoint, QpStatus, make_controller
from rover_hil.daemon.actuation import Actuation, ActuatorTable, NodeCommands, SafeStop
from rover_hil.daemon.estimator import OdometryEstimator, RoverEstimate
from rover_hil.daemon.feedback import FeedbackRead, FeedbackReader, Note
from rover_hil.daemon.operator import OperatorLink
from rover_hil.daemon.output import CycleOutput, cycle_record
from rover_hil.daemon.safety import Mode, SafetySupervisor, Trigger
from rover_hil.daemon.setpoints import SetpointSource
from rover_hil.daemon.timing import LoopTiming
from rover_hil.errors import StartupError
from rover_hil.model import N_BASE, RoverModel, update_model

log = logging.getLogger(__name__)

Clock = Literal["realtime", "fast"]
PATIENT_WINDOW_NS = 250_000_000  # wall clock: window of start-up / shutdown exchanges
STARTUP_SNAPSHOT_TRIES = 50  # unarmed exchanges to wait for a first complete snapshot
STEER_TOLERANCE_RAD = 0.05  # measured steering this far from the static set is counted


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
        return {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]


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
        period_source: ``k -> period_ns`` of cycle k (replay of a real-time log).
        controller_factory: ``qp_controller -> controller`` applied once the QP controller is built
            (e.g. the plain transposed-Jacobian baseline).
    """

    def __init__(self, cfg: RoverConfig, *, scenario: Any | None = None, clock: Clock = "realtime",
                 bus_factory: Callable[[str], Any] | None = None, bus_config: RoverConfig | None = None,
                 recorder: Any | None = None,
                 telemetry: Any | None = None, record_raw: bool = True,
                 command_validator: Any | None = None,
                 period_source: Callable[[int], int] | None = None,
                 controller_factory: Callable[..., Any] | None = None) -> None:
        if clock not in ("realtime", "fast"):
            raise ValueError(f"clock={clock!r}: choose 'realtime' or 'fast'")
        self.cfg = cfg
        self.scenario = scenario
        self.clock: Clock = clock
        self.telemetry = telemetry
        self.model = RoverModel.from_config(cfg)
        self.mstate = self.model.create_state()
        self.table = ActuatorTable(cfg)
        self.feedback = FeedbackReader(self.table, cfg.safety)
        self.actuation = Actuation(self.table, cfg, self.model.wheel_radius_m)
        self.supervisor = SafetySupervisor(deadline_miss_limit=cfg.safety.deadline_miss_limit)
        self.safe_stop = SafeStop(self.table, hold_cycles=round(cfg.safety.safe_hold_s * cfg.rate_hz))
        self._withheld_run: dict[str, int] = {}  # running: consecutive cycles per actuator
        self.timing = LoopTiming(cfg.period_ns, cfg.loop.timing_window)
        self.setpoints = SetpointSource(scenario, cfg.controller.mode)
        commands = telemetry is not None and cfg.telemetry.commands.enabled
        self.operator = OperatorLink(telemetry.subscribe_commands() if commands else None, command_validator,
                                     estop_latch=telemetry.subscribe_estop() if commands else None)
        self.out = CycleOutput(cfg.rover_id, cfg.period_ns, tuple(cfg.buses), recorder=recorder,
                               telemetry=telemetry, record_raw=record_raw,
                               base_height_m=self.model.base_height_m)
        self.period_source = period_source
        self._controller_factory = controller_factory
        if bus_factory is None:
            bus_factory = drive_bus_factory(bus_config or cfg, feedback=cfg.loop.realtime_feedback,
                                            lockstep=clock == "fast")
        self._bus_factory = bus_factory
        self.buses: dict[str, Any] = {}
        self.sent: dict[str, Any] = {}  # bus -> node -> SentCommand of the last write
        self.controller: Any = None
        self.estimator: OdometryEstimator | None = None
        self.cycle_no = 0
        self.sync_offset: int | None = None
        self._last_cycle_ns = 0
        self._pending_out: dict[str, Any] | None = None  # what the last cycle's record is built from
        self._hand_over_ns = 0
        self._closed = False
        self._tcp_err = float("nan")
        self._counters: dict[str, int] = {"qp_fallbacks": 0, "steering_off": 0, "safe_entries": 0}
        self._steer_static = np.asarray(cfg.controller.steering_rad, dtype=float)
        self._shoulder_B = _shoulder_in_base(self.model)

    @property
    def counters(self) -> dict[str, int]:
        """All counters of the run (feedback, operator and the loop's own), one flat dict."""
        return {**self.feedback.counters, **self.operator.counters, **self._counters,
                "events_logged": self.out.events}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """init -> configured -> enabled: open buses, SDO configuration, enable sequence.

        Raises :class:`StartupError` naming the bus/node when a step fails (no drive stays enabled).
        """
        try:
            for name in self.cfg.buses:
                self.buses[name] = self._bus_factory(name)
            # All buses at once: a bus left without master heartbeats while another one is set up
            # would trip its drives' watchdogs (0x1016).
            self._on_all_buses("configure")
            self.supervisor.advance(Mode.CONFIGURED)
            self._note(Note("info", "lifecycle", "configured"))
            self._enable_all()
            self.supervisor.advance(Mode.ENABLED)
            self._note(Note("info", "lifecycle", "enabled"))
        except Exception as err:
            self._shutdown_buses()
            if isinstance(err, StartupError):
                raise
            raise StartupError(f"drive start-up failed: {err}") from err

    def _enable_all(self) -> None:
        """The enable sequence on all buses in lock-step (the same SYNC count on every bus)."""
        try:
            enable_buses(list(self.buses.values()))
        except Exception as err:
            raise StartupError(f"enable failed: {err}") from err

    def _on_all_buses(self, method: str) -> None:
        """Run a start-up step (``configure``) on every bus concurrently; re-raise the first error."""
        if len(self.buses) == 1:
            getattr(next(iter(self.buses.values())), method)()
            return
        with ThreadPoolExecutor(max_workers=len(self.buses), thread_name_prefix=f"rover_hil-{method}") as pool:
            futures = {name: pool.submit(getattr(bus, method)) for name, bus in self.buses.items()}
        for name, fut in futures.items():
            err = fut.exception()
            if err is not None:
                raise StartupError(f"bus {name}: {method} failed: {err}") from err
            log.info("bus %s: %s done", name, method)

    def run(self, *, duration_s: float | None = None, max_cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None,
            progress: Callable[[int], None] | None = None) -> RunSummary:
        """enabled -> running: the loop, until duration/max_cycles/should_stop. Returns the summary."""
        period_ns = self.cfg.period_ns
        if max_cycles is None and duration_s is not None:
            max_cycles = int(round(duration_s * self.cfg.rate_hz))
        self.out.register()
        # SYNCs already sent (start-up): a drive side counting SYNCs is this far ahead of cycle 0.
        sync_base = int(getattr(next(iter(self.buses.values())), "cycle", 0))
        snaps, read = self._first_snapshot()
        self.sync_offset = sync_base + read[1] - 1
        self.out.raw(0, snaps)
        fb = read[0].feedback
        base0 = np.zeros(3)
        if self.scenario is not None:
            base0 = np.asarray(self.scenario.initial.base_xytheta, dtype=float)
        self.estimator = OdometryEstimator(self.model.wheel_positions_m, self.model.wheel_radius_m, base0)
        est = self.estimator.update(q_arm_rad=fb.q_arm_rad, dq_arm_rad_s=fb.dq_arm_rad_s,
                                    steer_rad=self._steer_static, wheel_omega_rad_s=fb.wheel_omega_rad_s,
                                    dt_s=0.0)
        self._init_control(est)
        self.supervisor.advance(Mode.RUNNING)
        self._note(Note("info", "lifecycle", "running"))
        fired0 = self.supervisor.evaluate(read[0].facts)
        if fired0:
            self._enter_safe(fired0, read[0])
        gc.collect()
        gc.freeze()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        t_wall0 = time.monotonic()
        next_deadline = time.monotonic_ns() + period_ns
        self._last_cycle_ns = time.monotonic_ns()
        try:
            while True:
                if max_cycles is not None and self.cycle_no >= max_cycles:
                    break
                if should_stop is not None and should_stop():
                    break
                if self.clock == "realtime":
                    self._sleep_until(next_deadline)
                status = self.cycle()
                if progress is not None:
                    progress(status.cycle)
                if status.peer_lost:
                    log.error("lock-step: the drive side stopped answering; run ended in safe")
                    break
                if self.clock == "realtime":
                    now = time.monotonic_ns()
                    missed = now > next_deadline + period_ns  # the cycle overran into the next slot
                    self.timing.end_cycle(missed_deadline=missed)
                    next_deadline += period_ns
                    if now > next_deadline + 10 * period_ns:  # hopelessly late: re-anchor, no burst
                        next_deadline = now + period_ns
                    if self.cycle_no % 250 == 0:
                        gc.collect(0)  # in the slack, outside the measured stages
                else:
                    self.timing.end_cycle(missed_deadline=False)
                    if self.cycle_no % 1000 == 0:
                        gc.collect(0)
        finally:
            self._hand_over()  # the last cycle's record
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
        return self._summary(time.monotonic() - t_wall0)

    def _first_snapshot(self) -> tuple[Mapping[str, Any], tuple[FeedbackRead, int]]:
        """Unarmed exchanges until one snapshot is complete (never build the controller on a
        partial first state). Returns the snapshots and (their reading, exchanges used)."""
        for tries in range(1, STARTUP_SNAPSHOT_TRIES + 1):
            self._write(None, armed=False)
            snaps = self._exchange(patient=True)
            read = self.feedback.read(snaps, running=False)
            self._notes(read.notes)
            if read.feedback.complete:
                return snaps, (read, tries)
        raise StartupError(f"no complete feedback snapshot in {STARTUP_SNAPSHOT_TRIES} cycles after enable "
                           f"(stale: {', '.join(read.facts.stale_nodes) or 'none'})")

    def _init_control(self, est: RoverEstimate) -> None:
        terms = self._model_terms(est)
        self.setpoints.anchor(terms.tcp_pos_W, terms.R_WT, est.base_xytheta)
        target = self.cfg.controller.nullspace.target_rad
        q0 = np.asarray(target, dtype=float) if target is not None else est.q_arm_rad.copy()
        self.controller = make_controller(self.model, self.cfg.controller, q_arm0=q0)
        if self._controller_factory is not None:  # e.g. the plain baseline of `rover-hil experiments`
            self.controller = self._controller_factory(self.controller)
        self._write(self.actuation.hold(terms.g_u))

    def _sleep_until(self, deadline_ns: int) -> None:
        """Sleep to ~200 us before the deadline; the blocking receive does the rest (no spinning)."""
        remaining = deadline_ns - time.monotonic_ns() - 200_000
        if remaining > 0:
            time.sleep(remaining / 1e9)

    def _model_terms(self, est: RoverEstimate) -> Any:
        """Eqs. (1)-(11) at the estimate (views into the model state, valid for this cycle)."""
        return update_model(self.model, self.mstate, base_xytheta=est.base_xytheta,
                            twist_base_b=est.twist_base_b, q_arm=est.q_arm_rad,
                            dq_arm=est.dq_arm_rad_s, steering_rad=est.steer_rad)

    # ------------------------------------------------------------------ the cycle
    def _write(self, commands: NodeCommands | None, *, armed: bool = True) -> None:
        """The write step: encode every bus's RPDOs for the next exchange (None: torque 0,
        unarmed) and keep what each frame carries."""
        for name, bus in self.buses.items():
            self.sent[name] = bus.write({} if commands is None else commands.get(name, {}), armed=armed)

    def _exchange(self, *, patient: bool = False) -> dict[str, Any]:
        """Send what the last write encoded + SYNC + heartbeat on all buses, then collect all
        snapshots. ``patient``: a start-up or shutdown exchange (on the wall clock it waits for
        this SYNC's answers; in lock-step every exchange does). While the drives answer, the
        previous cycle's record goes to the recorder and telemetry (:meth:`_hand_over`)."""
        now = time.monotonic_ns()
        window = PATIENT_WINDOW_NS if patient else int(self.cfg.loop.receive_timeout_ms * 1e6)
        snaps = exchange_all(list(self.buses.values()), wait=patient, deadline_ns=now + window,
                             between=self._hand_over)
        return dict(zip(self.buses, snaps, strict=True))

    def _hand_over(self) -> None:
        """The last cycle's record to the recorder and telemetry, built from what that cycle kept
        (its model terms are views, valid until the next model update): done once the next SYNC
        is on the wire, so building and encoding overlap the drives' answer."""
        p, self._pending_out = self._pending_out, None
        if p is None:
            return
        t0 = time.monotonic_ns()
        u_sent, withheld = self.actuation.sent_as_u(p.pop("sent"))
        snaps, est = p.pop("snaps"), p["est"]
        self.out.cycle(cycle_record(**p, u_sent=u_sent, withheld=withheld), snaps, est)
        self._hand_over_ns = time.monotonic_ns() - t0
        self.timing.add_stage("record", self._hand_over_ns)

    def cycle(self) -> CycleStatus:
        """One read -> update -> write cycle. Never raises for bus trouble."""
        self.cycle_no += 1
        k = self.cycle_no
        tm = self.timing
        t_start = time.monotonic_ns()
        if self.period_source is not None:
            p_ns = int(self.period_source(k))
        elif self.clock == "realtime":
            p_ns = t_start - self._last_cycle_ns
        else:
            p_ns = self.cfg.period_ns
        dt_s = p_ns / 1e9
        tm.add_period(p_ns)
        self._last_cycle_ns = t_start
        t_ctrl = k * self.cfg.period_s
        # 1. read
        self._hand_over_ns = 0
        snaps = self._exchange()
        t1 = time.monotonic_ns()
        tm.add_stage("read", t1 - t_start - self._hand_over_ns)
        read = self.feedback.read(snaps, running=self.supervisor.mode is Mode.RUNNING)
        self._notes(read.notes)
        fb = read.feedback
        # static steering (paper Sec. II-A): model and odometry use the commanded set; the measured
        # angles are only checked against it
        est = self.estimator.update(q_arm_rad=fb.q_arm_rad, dq_arm_rad_s=fb.dq_arm_rad_s,  # type: ignore[union-attr]
                                    steer_rad=self._steer_static, wheel_omega_rad_s=fb.wheel_omega_rad_s,
                                    dt_s=dt_s)
        if np.max(np.abs(fb.steer_rad - self._steer_static)) > STEER_TOLERANCE_RAD:
            self._counters["steering_off"] += 1
        t2 = time.monotonic_ns()
        tm.add_stage("estimate", t2 - t1)
        self._operator_commands()
        # 2. update: model, setpoint, controller, safety
        terms = self._model_terms(est)
        t3 = time.monotonic_ns()
        tm.add_stage("model", t3 - t2)
        setpoint = self.setpoints.at(t_ctrl)
        result = self.controller.step(terms, setpoint, est)
        t4 = time.monotonic_ns()
        imp_ns = int(result.stage_us.get("impedance", 0.0) * 1000)
        tm.add_stage("impedance", imp_ns)
        tm.add_stage("allocation", max(0, (t4 - t3) - imp_ns))
        tm.add_stage("compute", t4 - t2)
        facts = read.facts
        if result.status is not QpStatus.OK and result.status is not QpStatus.FAILED_SAFE_COMMAND:
            self._counters["qp_fallbacks"] += 1
        facts = facts._replace(qp_failed=result.status is QpStatus.FAILED_SAFE_COMMAND,
                               consecutive_deadline_misses=tm.consecutive_misses,
                               estop=self.operator.estop_latched, setpoint_stale=self._setpoint_expired(),
                               withheld=self._withheld_over_limit())
        fired = self.supervisor.evaluate(facts)
        if fired and self.supervisor.mode is not Mode.SAFE:
            self._enter_safe(fired, read)
        elif self.supervisor.mode is Mode.SAFE:
            self.supervisor.trip(fired)  # later reasons are kept too
            self._quick_stop(self.safe_stop.step(k, self._arm_ok(read)), self.safe_stop.reason)
        # 3. write (commands for the next SYNC), record
        if self.supervisor.mode is Mode.RUNNING:
            self._write(self.actuation.running(result.u))
            self._count_withheld()
        else:
            self._write(self.actuation.safe(terms.g_u, terms.M_bar[N_BASE:, N_BASE:], est.dq_arm_rad_s,
                                            fb.steer_rad))
        t5 = time.monotonic_ns()
        tm.add_stage("write", t5 - t4)
        if isinstance(setpoint, PlatformSetpoint):
            tcp_des_pos, tcp_des_R = self.setpoints.anchor_pos, self.setpoints.anchor_R
            base_des = setpoint.xytheta
        else:
            tcp_des_pos, tcp_des_R, base_des = setpoint.pos_W, setpoint.R_WD, None
        self._tcp_err = float(np.linalg.norm(terms.tcp_pos_W - tcp_des_pos))
        if self.out.active:  # built and handed over once the next SYNC is out (_hand_over)
            self._pending_out = dict(k=k, t_s=t_ctrl, mode=self.supervisor.mode.value, est=est, fb=fb,
                                     terms=terms, result=result, tcp_des_pos=np.array(tcp_des_pos),
                                     tcp_des_R=np.array(tcp_des_R), base_des=base_des,
                                     compute_us=(t4 - t2) / 1000.0, period_us=dt_s * 1e6,
                                     overruns=tm.overruns, sent=dict(self.sent), snaps=snaps)
        t6 = time.monotonic_ns()
        tm.add_stage("cycle", t6 - t_start)
        return CycleStatus(k, self.supervisor.mode, fb.complete, result.status.value, tuple(fired),
                           peer_lost=bool(facts.peer_lost))

    # ------------------------------------------------------------------ safety and the operator
    def _enter_safe(self, fired: list[tuple[Trigger, str]], read: FeedbackRead) -> None:
        """Trip the supervisor; on the transition start the safe stop and say why (once)."""
        if self.supervisor.trip(fired):
            self._counters["safe_entries"] += 1
            for trig, why in fired:
                self._note(Note("error", "safety", f"safe: {trig.value}: {why}"))
            log.warning("entered safe: %s", "; ".join(f"{t.value}: {w}" for t, w in fired))
            nodes = self.safe_stop.enter(self.cycle_no, self._arm_ok(read))
            self._quick_stop(nodes, self.safe_stop.reason or "wheels and steering: quick stop; arm: gravity hold")

    def _quick_stop(self, nodes: dict[str, list[int]], why: str) -> None:
        if not nodes:
            return
        for bus, ids in nodes.items():
            self.buses[bus].quick_stop(ids)
        self._note(Note("warning", "safety", f"quick stop {', '.join(f'{b}:{ids}' for b, ids in nodes.items())}: {why}"))

    def _arm_ok(self, read: FeedbackRead) -> bool:
        """Every arm drive has fresh feedback, is operation enabled, is not stale, and its last
        command reached it: the arm can be held by torque."""
        stale = set(read.facts.stale_nodes) | set(read.facts.fault_nodes)
        for a in self.table:
            if a.role != "arm":
                continue
            d = read.feedback.drives.get(a.name)
            sent = self.sent.get(a.bus, {}).get(a.node)
            if d is None or not d.fresh or d.state != "operation_enabled" or a.tag in stale \
                    or sent is None or sent.withheld is not None:
                return False
        return True

    def _count_withheld(self) -> None:
        """Running: every drive that did not get the controller's command is counted per
        actuator and reason; ``safety.withheld_cycles_max`` in a row trips the next cycle."""
        for a in self.table:
            s = self.sent.get(a.bus, {}).get(a.node)
            if s is None or s.withheld is None:
                self._withheld_run.pop(a.name, None)
                continue
            key = f"withheld.{a.name}.{s.withheld}"
            self._counters[key] = self._counters.get(key, 0) + 1
            self._withheld_run[a.name] = self._withheld_run.get(a.name, 0) + 1

    def _withheld_over_limit(self) -> tuple[str, ...]:
        lim = self.cfg.safety.withheld_cycles_max
        return tuple(f"{n} ({c} cycles)" for n, c in self._withheld_run.items() if c >= lim)

    def _operator_commands(self) -> None:
        upd = self.operator.poll(self.cycle_no, self._workspace_center_W)
        self._notes(upd.notes)
        if upd.setpoint is not None:
            self.setpoints.command = upd.setpoint
        if upd.hold is not None:
            self.setpoints.set_hold(self.cycle_no * self.cfg.period_s, upd.hold)
        if upd.fault_reset:
            self.fault_reset()

    def _setpoint_expired(self) -> bool:
        if self.setpoints.command is None or not self.operator.setpoint_expired():
            return False
        self.setpoints.command = None
        return True

    def _workspace_center_W(self) -> tuple[float, float, float]:
        """The arm's shoulder (joint 2) in W at the current base estimate: the workspace centre."""
        x, y, th = (float(v) for v in self.estimator.pose)  # type: ignore[union-attr]
        p = self._shoulder_B
        c, s_ = math.cos(th), math.sin(th)
        return (x + c * p[0] - s_ * p[1], y + s_ * p[0] + c * p[1], float(p[2]))

    def fault_reset(self) -> bool:
        """Leave ``safe``: drive fault reset + enable sequence, re-anchor setpoints at the current pose."""
        if self.supervisor.mode is not Mode.SAFE:
            return False
        self.operator.clear_estop()
        try:
            self._enable_all()  # fault reset of faulted nodes, then the enable sequence
        except Exception as err:  # start-up phase errors: stay safe, say why
            self._note(Note("error", "safety", f"fault reset failed: {err}"))
            return False
        self.supervisor.fault_reset()
        self.supervisor.advance(Mode.RUNNING)
        self.safe_stop.leave()
        self._withheld_run.clear()
        self.feedback.reset_enable_counters()
        self.setpoints.command = None
        self.operator.clear_setpoint()
        if self.estimator is not None:
            self.setpoints.anchor_base = self.estimator.pose
        self._note(Note("info", "safety", "fault reset: running again"))
        return True

    def estop(self) -> None:
        """Latch the E-stop (the next cycle enters ``safe``)."""
        self.operator.estop()

    def _note(self, n: Note) -> None:
        self.out.event(self.cycle_no, n.level, n.name, n.message)

    def _notes(self, notes: Any) -> None:
        for n in notes:
            self._note(n)

    # ------------------------------------------------------------------ shutdown
    def _summary(self, wall_s: float) -> RunSummary:
        s = RunSummary(cycles=self.cycle_no, duration_s=self.cycle_no * self.cfg.period_s, wall_s=wall_s,
                       final_mode=self.supervisor.mode.value,
                       safety_reasons=[(t.value, w) for t, w in self.supervisor.reasons],
                       tcp_error_m=self._tcp_err, timing=self.timing.summary(), counters=self.counters,
                       sync_offset=self.sync_offset or 0)
        if self.telemetry is not None:
            s.telemetry = dict(self.telemetry.stats)
        return s

    def stop(self) -> None:
        """Orderly stop (idempotent): quick stop, disable, NMT pre-operational, close the buses.

        Controlword changes travel in RPDOs, so each step is followed by two SYNC exchanges (the
        drives apply RPDOs at SYNC); the master heartbeat keeps flowing until NMT pre-operational.
        Every frame of it is logged (raw CAN of the cycles after the last control cycle) with a
        lifecycle event per step, so a log alone shows that the drives ended safe.
        """
        if self._closed:
            return
        self._closed = True
        k = self.cycle_no
        self._hand_over()  # the last cycle's record
        if self.buses:
            for step in ("quick_stop", "disable"):
                for name, bus in self.buses.items():
                    try:
                        getattr(bus, step)()
                    except Exception as err:  # shutdown must go on for the other buses
                        log.warning("bus %s: %s failed: %s", name, step, err)
                self._note(Note("info", "lifecycle", f"orderly stop: {step.replace('_', ' ')}"))
                for _ in range(2):
                    try:
                        self._write(None, armed=False)
                        k += 1
                        self.out.raw(k, self._exchange(patient=True))
                    except Exception as err:
                        log.warning("exchange during %s failed: %s", step, err)
                        break
            frames = {}
            for name, bus in self.buses.items():
                try:
                    frames[name] = bus.pre_operational()
                except Exception as err:
                    log.warning("bus %s: pre_operational failed: %s", name, err)
            self.out.raw_frames(k + 1, frames)
            self._note(Note("info", "lifecycle", "orderly stop: NMT pre-operational"))
        if self.supervisor.mode is not Mode.SAFE:
            self.supervisor.advance(Mode.STOPPED)
        self._note(Note("info", "lifecycle", "stopped"))
        self._shutdown_buses()

    def _shutdown_buses(self) -> None:
        for bus in self.buses.values():
            try:
                bus.close()
            except Exception as err:
                log.warning("bus close failed: %s", err)

    def __enter__(self) -> Daemon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _shoulder_in_base(model: Any) -> np.ndarray:
    """Position of arm joint 2 (the shoulder) in the base frame at the neutral arm pose, m."""
    pm = model.pin_model
    d = pm.createData()
    q = model.configuration(np.zeros(3), np.zeros(6))
    pin.forwardKinematics(pm, d, q)
    jid = pm.getJointId("arm_joint_2")
    if jid >= pm.njoints:
        return np.array([0.0, 0.0, float(model.base_height_m)])
    return np.asarray(d.oMi[jid].translation, dtype=float).copy()


def emulator_cycle_to_daemon(emu_cycle: int, sync_offset: int) -> int:
    """Daemon cycle of the emulator's truth record ``emu_cycle`` (negative: before cycle 0).

    The emulator steps once per SYNC set and labels the state after SYNC ``j`` (0-based) as
    cycle ``j + 1``; the daemon reads that state in its exchange ``j = sync_offset + k``.
    """
    return emu_cycle - 1 - sync_offset


def default_log_path(scenario: str | None) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(f"rover-hil-{scenario or 'run'}-{stamp}.mcap")
