"""The fixed-rate control daemon: read -> estimate -> control -> allocate -> write, once per cycle.

One :class:`Daemon` owns the drive buses (``drivers.master.DriveBus``), the model and the
controller, the safety supervisor, and hands every cycle's record to the recorder (MCAP) and the
telemetry publisher (zenoh). The maths lives in ``rover_hil.model`` / ``rover_hil.control`` /
``rover_hil.estimator``; this module only moves values between them and the wire.

Cycle ``k`` (both clocks):

1. **read**: on every bus, the RPDOs computed in cycle ``k-1`` go out, then SYNC and the master
   heartbeat; then the TPDOs of that SYNC are collected (until all arrived or the deadline).
   All buses send first and collect second, so the drives of all buses sample on the same cycle.
2. **estimate**: arm from encoders, wheel speeds, base pose by slip-aware odometry.
3. **model**: M, C v, g, B, J (pinocchio) for the estimated state.
4. **control / allocate**: impedance wrench (12) and the QP (15)-(28).
5. **safety**: the triggers of DESIGN.md section 7; entering ``safe`` changes this cycle's command.
6. **write**: the commands for the next SYNC; record and publish.

Clocks: ``realtime`` keeps absolute deadlines on ``time.monotonic_ns`` (sleep, then the blocking
receive; never a spin); ``fast`` is lock-step: no sleeping, the cycle advances as soon as the
snapshot is complete, and control time is ``cycle * period``.
"""

from __future__ import annotations

import dataclasses
import gc
import json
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

from drivers.master import NodeCommand
from rover_hil.config.rover import RoverConfig
from rover_hil.control import PlatformSetpoint, TcpSetpoint, make_controller
from rover_hil.daemon.estimator import OdometryEstimator, RoverEstimate
from rover_hil.daemon.safety import CycleFacts, Mode, SafetySupervisor, Trigger
from rover_hil.daemon.timing import LoopTiming
from rover_hil.errors import StartupError
from rover_hil.model import RoverModel, update_model

log = logging.getLogger(__name__)

Clock = Literal["realtime", "fast"]
FAST_RECEIVE_TIMEOUT_NS = 250_000_000  # lock-step: wait at most this long for a complete snapshot ...
FAST_TIMEOUT_SHARE = 0.25  # ... and never more than this share of the drives' master-heartbeat time
SAFE_ARM_DAMPING_NMS_RAD = 2.0
STARTUP_SNAPSHOT_TRIES = 50  # unarmed exchanges to wait for a first complete snapshot
NOTABLE_BUS_EVENTS = frozenset({"error_passive", "send_failed", "error_frame"})  # logged; others counted
STEER_TOLERANCE_RAD = 0.05  # measured steering this far from the static set is counted


@dataclass(frozen=True, slots=True)
class CycleStatus:
    """What one cycle did (returned by :meth:`Daemon.cycle`)."""

    cycle: int
    mode: Mode
    complete: bool
    qp_status: str
    fired: tuple[tuple[Trigger, str], ...] = ()


@dataclass(slots=True)
class RunSummary:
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


@dataclass(frozen=True, slots=True)
class _Act:
    """Where one actuator sits: bus and node, and its role index."""

    name: str
    bus: str
    node: int
    role: str  # "wheel" | "steer" | "arm"
    index: int


class SetpointSource:
    """Produces the controller's setpoint each cycle: a scenario trajectory, operator commands, or hold.

    Pure apart from the time it is asked at. The TCP trajectory of a scenario is a displacement from
    the TCP pose of the first cycle (anchor); a platform trajectory is absolute.
    """

    def __init__(self, scenario: Any | None, mode: str) -> None:
        self.scenario = scenario
        self.mode = mode
        self.anchor_pos: np.ndarray | None = None
        self.anchor_R: np.ndarray | None = None
        self.anchor_base: np.ndarray | None = None
        self.command: Any | None = None  # latest accepted SetpointCommand
        self.hold: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # frozen (pos, R, base)

    def set_hold(self, t_s: float, on: bool) -> None:
        """Operator mode ``hold`` freezes the setpoint where it is now; ``track`` follows again."""
        if not on:
            self.hold = None
            return
        if self.hold is None:
            pos, R = self.tcp(t_s) if self.anchor_pos is not None else (np.zeros(3), np.eye(3))
            base = self.platform(t_s) if (self.anchor_base is not None or self.scenario is not None) else np.zeros(3)
            self.hold = (pos.copy(), R.copy(), np.asarray(base, dtype=float).copy())

    def anchor(self, tcp_pos: np.ndarray, tcp_R: np.ndarray, base_xytheta: np.ndarray) -> None:
        self.anchor_pos = tcp_pos.copy()
        self.anchor_R = tcp_R.copy()
        self.anchor_base = base_xytheta.copy()

    def tcp(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Desired TCP position (3,) and rotation (3, 3), world frame."""
        if self.anchor_pos is None or self.anchor_R is None:
            raise RuntimeError("SetpointSource.tcp() before anchor()")
        if self.hold is not None:
            return self.hold[0].copy(), self.hold[1].copy()
        if self.command is not None and getattr(self.command, "kind", "") == "tcp":
            q = self.command.quat_wxyz
            R = pin.Quaternion(q[0], q[1], q[2], q[3]).normalized().toRotationMatrix()
            return np.asarray(self.command.pos_m, dtype=float), R
        if self.scenario is not None and self.scenario.setpoint.kind == "tcp":
            dp, drot = self.scenario.setpoint_offset(t_s)
            return self.anchor_pos + dp, pin.exp3(np.asarray(drot, dtype=float)) @ self.anchor_R
        return self.anchor_pos.copy(), self.anchor_R.copy()

    def platform(self, t_s: float) -> np.ndarray:
        """Desired base pose (x, y, theta), world frame."""
        if self.hold is not None:
            return self.hold[2].copy()
        if self.command is not None and getattr(self.command, "kind", "") == "platform":
            return np.asarray(self.command.xytheta, dtype=float)
        if self.scenario is not None and self.scenario.setpoint.kind == "platform":
            return np.asarray(self.scenario.platform_setpoint(t_s), dtype=float)
        if self.anchor_base is None:
            raise RuntimeError("SetpointSource.platform() before anchor()")
        return self.anchor_base.copy()


def _fl(a: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in a]


class Daemon:
    """The control loop and its lifecycle. Construct, then :meth:`start`, :meth:`run`, :meth:`stop`.

    Args:
        cfg: the validated rover config (a scenario's overrides already applied).
        scenario: optional :class:`rover_hil.scenario.Scenario` (setpoint trajectory).
        clock: ``"realtime"`` or ``"fast"`` (lock-step).
        bus_factory: builds a ``DriveBus`` per bus name (tests pass virtual buses); default opens
            the buses of the config.
        recorder: optional ``rover_hil.recorder.Recorder``; telemetry: optional publisher.
        period_source: ``k -> period_ns`` of cycle k (replay of a real-time log).
        controller_factory: ``qp_controller -> controller`` applied once the QP controller is built
            (e.g. the plain transposed-Jacobian baseline).
        fast_receive_timeout_s: lock-step receive window (default: a quarter of the drives'
            master-heartbeat time, at most 0.25 s).
    """

    def __init__(self, cfg: RoverConfig, *, scenario: Any | None = None, clock: Clock = "realtime",
                 bus_factory: Callable[[str], Any] | None = None, recorder: Any | None = None,
                 telemetry: Any | None = None, record_raw: bool = True,
                 command_validator: Any | None = None,
                 period_source: Callable[[int], int] | None = None,
                 controller_factory: Callable[..., Any] | None = None,
                 fast_receive_timeout_s: float | None = None) -> None:
        if clock not in ("realtime", "fast"):
            raise ValueError(f"clock={clock!r}: choose 'realtime' or 'fast'")
        self.cfg = cfg
        self.scenario = scenario
        self.clock: Clock = clock
        self.recorder = recorder
        self.telemetry = telemetry
        self.record_raw = record_raw
        self.model = RoverModel.from_config(cfg)
        self.mstate = self.model.create_state()
        self.supervisor = SafetySupervisor(deadline_miss_limit=cfg.safety.deadline_miss_limit)
        self.timing = LoopTiming(cfg.period_ns, cfg.loop.timing_window)
        self.setpoints = SetpointSource(scenario, cfg.controller.mode)
        self.validator = command_validator
        self.period_source = period_source  # replay: the recorded period of cycle k (ns)
        self._controller_factory = controller_factory  # (model, ctrl_cfg, q_arm0) -> controller
        self.inbox = None
        if telemetry is not None and cfg.telemetry.commands.enabled:
            self.inbox = telemetry.subscribe_commands()
        if bus_factory is None:
            from rover_hil.config.drives import drive_bus_factory

            bus_factory = drive_bus_factory(
                cfg, feedback=cfg.loop.realtime_feedback if clock == "realtime" else "same_sync")
        self._bus_factory = bus_factory
        self.buses: dict[str, Any] = {}
        self._acts = self._actuator_table()
        self._commands: dict[str, dict[int, Any]] = {}
        self.controller: Any = None
        self.estimator: OdometryEstimator | None = None
        self.cycle_no = 0
        self.sync_offset: int | None = None
        self._t0_ns = 0
        self._last_cycle_ns = 0
        self._last_good: dict[str, np.ndarray] = {}
        self._estop = False
        self._fault_reset_requested = False
        self._setpoint_expiry_mono_ns = 0
        self._not_enabled: dict[str, int] = {}  # cycles a running drive was not operation enabled
        self._closed = False
        self._tcp_err = float("nan")
        self.counters: dict[str, int] = {
            "incomplete_snapshots": 0, "stale_node_cycles": 0, "events": 0, "qp_fallbacks": 0,
            "steering_off": 0, "commands_accepted": 0, "commands_rejected": 0, "dropped_frames": 0, "safe_entries": 0,
        }
        self._topics_registered = False
        self._steer_static = np.asarray(cfg.controller.steering_rad, dtype=float)
        self._shoulder_B = _shoulder_in_base(self.model)
        self._fast_timeout_ns = (int(fast_receive_timeout_s * 1e9) if fast_receive_timeout_s is not None else
                                 int(min(FAST_RECEIVE_TIMEOUT_NS, FAST_TIMEOUT_SHARE * cfg.safety.master_heartbeat_ms * 1e6)))

    # ------------------------------------------------------------------ set-up
    def _actuator_table(self) -> list[_Act]:
        out: list[_Act] = []
        for role, acts in (("wheel", self.cfg.wheels()), ("steer", self.cfg.steers()), ("arm", self.cfg.arm())):
            for i, a in enumerate(acts):
                out.append(_Act(a.name, a.bus, a.node, role, i))
        return out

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
            self._event("info", "lifecycle", "configured")
            self._enable_all()
            self.supervisor.advance(Mode.ENABLED)
            self._event("info", "lifecycle", "enabled")
        except Exception as err:
            self._shutdown_buses()
            if isinstance(err, StartupError):
                raise
            raise StartupError(f"drive start-up failed: {err}") from err

    def _enable_all(self) -> None:
        """The enable sequence on all buses in lock-step (the same SYNC count on every bus)."""
        from drivers.master import enable_buses

        try:
            enable_buses(list(self.buses.values()))
        except Exception as err:
            raise StartupError(f"enable failed: {err}") from err

    def _on_all_buses(self, method: str) -> None:
        """Run a start-up step (``configure``/``enable``) on every bus concurrently; re-raise the first error."""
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

    # ------------------------------------------------------------------ the cycle
    def _exchange(self, armed: bool, *, patient: bool = False) -> dict[str, Any]:
        """Send RPDOs + SYNC + heartbeat on all buses, then collect all snapshots.

        ``patient``: wait as long as in lock-step (start-up and shutdown exchanges, not the loop).
        """
        now = time.monotonic_ns()
        if self.clock == "fast" or patient:
            deadline = now + self._fast_timeout_ns
        else:
            deadline = now + int(self.cfg.loop.receive_timeout_ms * 1e6)
        for name, bus in self.buses.items():
            bus.begin_exchange(self._commands.get(name, {}), armed=armed)
        return {name: bus.finish_exchange(deadline_ns=deadline) for name, bus in self.buses.items()}

    def _feedback(self, snaps: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], CycleFacts, bool]:
        """Arrays of the feedback (last good value for nodes that missed this SYNC) and the facts."""
        q_arm = self._last_good.get("q_arm", np.zeros(6)).copy()
        dq_arm = self._last_good.get("dq_arm", np.zeros(6)).copy()
        steer = self._last_good.get("steer", np.zeros(4)).copy()
        wheel = self._last_good.get("wheel", np.zeros(4)).copy()
        tau = self._last_good.get("tau", np.zeros(10)).copy()
        stale, faults, emcy, bus_off, overspeed, not_enabled = [], [], [], [], [], []
        complete = True
        states: dict[str, str] = {}
        for a in self._acts:
            snap = snaps[a.bus]
            nf = snap.nodes.get(a.node)
            tag = f"{a.bus}:{a.node}"
            if nf is None:
                stale.append(tag)
                continue
            states[a.name] = f"{getattr(nf.state, 'value', nf.state)}{'' if nf.fresh else '*'}"
            if nf.fresh:
                if a.role == "arm":
                    q_arm[a.index] = nf.position_rad
                    dq_arm[a.index] = nf.velocity_rad_s
                    tau[4 + a.index] = nf.torque_nm
                elif a.role == "steer":
                    steer[a.index] = nf.position_rad
                else:
                    wheel[a.index] = nf.velocity_rad_s
                    tau[a.index] = nf.torque_nm
            else:
                complete = False
                self.counters["stale_node_cycles"] += 1
            if nf.stale or nf.age_cycles >= self.cfg.safety.stale_cycles:
                stale.append(tag)
            if _is_fault(nf.state):
                faults.append(tag)
            elif self.supervisor.mode is Mode.RUNNING and nf.fresh:
                # a drive that left "operation enabled" without a fault (or reports no CiA 402 state)
                oe = str(getattr(nf.state, "value", nf.state)) == "operation_enabled"
                n_off = 0 if oe else self._not_enabled.get(tag, 0) + 1
                self._not_enabled[tag] = n_off
                if n_off >= self.cfg.safety.stale_cycles:
                    not_enabled.append(f"{tag} {getattr(nf.state, 'value', nf.state)}")
            if a.role == "wheel" and abs(nf.velocity_rad_s) > self.cfg.safety.max_wheel_speed_rad_s:
                overspeed.append(f"{a.name} {nf.velocity_rad_s:.1f} rad/s")
        for bus_name, snap in snaps.items():
            complete = complete and bool(snap.complete)
            self.counters["dropped_frames"] += int(getattr(snap, "dropped_frames", 0))
            for ev in snap.events:
                kind = getattr(ev, "kind", "")
                self.counters["events"] += 1
                key = f"ev_{kind}"
                self.counters[key] = self.counters.get(key, 0) + 1
                if kind == "emcy":
                    code = ev.emcy.error_code if ev.emcy is not None else 0
                    if code == 0:  # "error reset / no error" EMCY after a fault reset
                        continue
                    emcy.append(f"{bus_name}:{ev.node_id} code 0x{code:04X}")
                    self._event("error", "bus", f"{bus_name}: EMCY node {ev.node_id} code 0x{code:04X} {ev.detail}")
                elif kind == "bus_off":
                    bus_off.append(bus_name)
                    self._event("error", "bus", f"{bus_name}: bus off {ev.detail}")
                elif kind in NOTABLE_BUS_EVENTS:
                    self._event("warning", "bus", f"{bus_name}: {kind} {ev.detail}".strip())
        fb = {"q_arm": q_arm, "dq_arm": dq_arm, "steer": steer, "wheel": wheel, "tau": tau,
              "states": states}  # type: ignore[dict-item]
        finite = all(np.all(np.isfinite(v)) for k, v in fb.items() if k != "states")
        if finite:
            self._last_good.update({k: v for k, v in fb.items() if k != "states"})
        facts = CycleFacts(stale_nodes=tuple(stale), fault_nodes=tuple(faults), emcy=tuple(emcy),
                           bus_off=tuple(bus_off), non_finite_state=not finite,
                           overspeed=tuple(overspeed), not_enabled=tuple(not_enabled))
        if not complete:
            self.counters["incomplete_snapshots"] += 1
        return fb, facts, complete

    def _init_control(self, est: RoverEstimate) -> None:
        terms = update_model(self.model, self.mstate, base_xytheta=est.base_xytheta,
                             twist_base_b=est.twist_base_b, q_arm=est.q_arm_rad,
                             dq_arm=est.dq_arm_rad_s, steering_rad=est.steer_rad)
        self.setpoints.anchor(terms.tcp_pos_W, terms.R_WT, est.base_xytheta)
        target = self.cfg.controller.nullspace.target_rad
        q0 = np.asarray(target, dtype=float) if target is not None else est.q_arm_rad.copy()
        self.controller = make_controller(self.model, self.cfg.controller, q_arm0=q0)
        if self._controller_factory is not None:  # e.g. the plain baseline of `rover-hil experiments`
            self.controller = self._controller_factory(self.controller)
        self._hold_commands(terms)

    def run(self, *, duration_s: float | None = None, max_cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None,
            progress: Callable[[int], None] | None = None) -> RunSummary:
        """enabled -> running: the loop, until duration/max_cycles/should_stop. Returns the summary."""
        period_ns = self.cfg.period_ns
        if max_cycles is None and duration_s is not None:
            max_cycles = int(round(duration_s * self.cfg.rate_hz))
        self._register_topics()
        # SYNCs already sent (start-up): a drive side counting SYNCs is this far ahead of cycle 0.
        sync_base = int(getattr(next(iter(self.buses.values())), "cycle", 0))
        # First exchange unarmed: read the initial state, build the controller around it.
        snaps = self._exchange(armed=False, patient=True)
        fb, facts, complete = self._feedback(snaps)
        tries = 1
        while not complete:  # never build the controller on a partial first state
            if tries >= STARTUP_SNAPSHOT_TRIES:
                raise StartupError(f"no complete feedback snapshot in {tries} cycles after enable "
                                   f"(stale: {', '.join(facts.stale_nodes) or 'none'})")
            snaps = self._exchange(armed=False, patient=True)
            fb, facts, complete = self._feedback(snaps)
            tries += 1
        self.sync_offset = sync_base + tries - 1
        self._record_raw(0, snaps)
        base0 = np.zeros(3)
        if self.scenario is not None:
            base0 = np.asarray(self.scenario.initial.base_xytheta, dtype=float)
        self.estimator = OdometryEstimator(self.model.wheel_positions_m, self.model.wheel_radius_m, base0)
        est = self.estimator.update(q_arm_rad=fb["q_arm"], dq_arm_rad_s=fb["dq_arm"], steer_rad=self._steer_static,
                                    wheel_omega_rad_s=fb["wheel"], dt_s=0.0)
        self._init_control(est)
        self.supervisor.advance(Mode.RUNNING)
        self._event("info", "lifecycle", "running")
        fired0 = self.supervisor.evaluate(facts)
        if fired0:
            self._enter_safe(fired0)
        gc.collect()
        gc.freeze()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        t_wall0 = time.monotonic()
        self._t0_ns = time.monotonic_ns()
        next_deadline = self._t0_ns + period_ns
        self._last_cycle_ns = self._t0_ns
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
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
        return self._summary(time.monotonic() - t_wall0)

    def _sleep_until(self, deadline_ns: int) -> None:
        """Sleep to ~200 us before the deadline; the blocking receive does the rest (no spinning)."""
        remaining = deadline_ns - time.monotonic_ns() - 200_000
        if remaining > 0:
            time.sleep(remaining / 1e9)

    def cycle(self) -> CycleStatus:
        """One read -> estimate -> control -> allocate -> write cycle. Never raises for bus trouble."""
        self.cycle_no += 1
        k = self.cycle_no
        tm = self.timing
        t_start = time.monotonic_ns()
        if self.period_source is not None:
            p_ns = int(self.period_source(k))
            dt_s = p_ns / 1e9
            tm.add_period(p_ns)
        elif self.clock == "realtime":
            dt_s = (t_start - self._last_cycle_ns) / 1e9
            tm.add_period(t_start - self._last_cycle_ns)
        else:
            dt_s = self.cfg.period_s
            tm.add_period(self.cfg.period_ns)
        self._last_cycle_ns = t_start
        t_ctrl = k * self.cfg.period_s
        # 1. read
        snaps = self._exchange(armed=True)
        t1 = time.monotonic_ns()
        tm.add_stage("read", t1 - t_start)
        # 2. estimate
        fb, facts, complete = self._feedback(snaps)
        # static steering (paper Sec. II-A): model and odometry use the commanded set; the measured
        # angles are only checked against it
        est = self.estimator.update(q_arm_rad=fb["q_arm"], dq_arm_rad_s=fb["dq_arm"],  # type: ignore[union-attr]
                                    steer_rad=self._steer_static, wheel_omega_rad_s=fb["wheel"], dt_s=dt_s)
        if np.max(np.abs(fb["steer"] - self._steer_static)) > STEER_TOLERANCE_RAD:
            self.counters["steering_off"] += 1
        t2 = time.monotonic_ns()
        tm.add_stage("estimate", t2 - t1)
        # commands from the operator (validated; never move anything when rejected)
        self._handle_commands()
        # 3. model
        terms = update_model(self.model, self.mstate, base_xytheta=est.base_xytheta,
                             twist_base_b=est.twist_base_b, q_arm=est.q_arm_rad,
                             dq_arm=est.dq_arm_rad_s, steering_rad=est.steer_rad)
        t3 = time.monotonic_ns()
        tm.add_stage("model", t3 - t2)
        # 4. control + allocate
        if self.cfg.controller.mode == "platform":
            sp_base = self.setpoints.platform(t_ctrl)
            result = self.controller.step(terms, PlatformSetpoint(xytheta=sp_base),
                                          base_xytheta=est.base_xytheta, twist_base_b=est.twist_base_b,
                                          q_arm=est.q_arm_rad, dq_arm=est.dq_arm_rad_s,
                                          wheel_rim_speed_m_s=est.wheel_rim_speed_m_s)
            tcp_des_pos, tcp_des_R = self.setpoints.anchor_pos, self.setpoints.anchor_R
        else:
            tcp_des_pos, tcp_des_R = self.setpoints.tcp(t_ctrl)
            q = pin.Quaternion(tcp_des_R)
            result = self.controller.step(terms, TcpSetpoint(pos_W=tcp_des_pos, quat_wxyz=np.array([q.w, q.x, q.y, q.z])),
                                          q_arm=est.q_arm_rad, dq_arm=est.dq_arm_rad_s,
                                          wheel_rim_speed_m_s=est.wheel_rim_speed_m_s)
            sp_base = None
        t4 = time.monotonic_ns()
        su = getattr(result, "stage_us", {}) or {}
        imp_ns = int(su.get("impedance", 0.0) * 1000)
        tm.add_stage("impedance", imp_ns)
        tm.add_stage("allocation", max(0, (t4 - t3) - imp_ns))
        tm.add_stage("compute", t4 - t2)
        qp_status = str(getattr(result.status, "value", result.status))
        if qp_status.startswith("failed"):
            facts = _replace(facts, qp_failed=True)
        elif qp_status != "ok":
            self.counters["qp_fallbacks"] += 1
        # 5. safety
        facts = _replace(facts, consecutive_deadline_misses=tm.consecutive_misses, estop=self._estop,
                         setpoint_stale=self._setpoint_stale())
        fired = self.supervisor.evaluate(facts)
        if fired:
            self._enter_safe(fired)
        # 6. write (commands for the next SYNC)
        if self.supervisor.mode is Mode.RUNNING:
            self._set_commands(result.u)
        else:
            self._safe_commands(est, terms, fb["steer"])
        t5 = time.monotonic_ns()
        tm.add_stage("write", t5 - t4)
        tcp_pos = terms.tcp_pos_W
        self._tcp_err = float(np.linalg.norm(tcp_pos - tcp_des_pos)) if tcp_des_pos is not None else float("nan")
        self._record(k, t_ctrl, est, terms, result, fb, snaps, tcp_des_pos, tcp_des_R, sp_base,
                     (t4 - t2) / 1000.0, dt_s * 1e6)
        t6 = time.monotonic_ns()
        tm.add_stage("record", t6 - t5)
        tm.add_stage("cycle", t6 - t_start)
        return CycleStatus(k, self.supervisor.mode, complete, qp_status, tuple(fired))

    # ------------------------------------------------------------------ commands to drives
    def _node_command(self, **kw: Any) -> NodeCommand:
        return NodeCommand(**kw)

    def _set_commands(self, u: np.ndarray) -> None:
        r = self.model.wheel_radius_m
        steer_target = self.cfg.controller.steering_rad
        cmds: dict[str, dict[int, Any]] = {name: {} for name in self.buses}
        for a in self._acts:
            if a.role == "wheel":
                cmds[a.bus][a.node] = self._node_command(torque_nm=float(u[a.index]) * r)
            elif a.role == "arm":
                cmds[a.bus][a.node] = self._node_command(torque_nm=float(u[4 + a.index]))
            else:
                cmds[a.bus][a.node] = self._node_command(position_rad=float(steer_target[a.index]))
        self._commands = cmds

    def _hold_commands(self, terms: Any) -> None:
        """Before the first controlled cycle: zero wheel torque, arm gravity hold, steering as set."""
        lim = np.asarray(self.cfg.controller.limits.arm_torque_nm)
        u = np.zeros(10)
        u[4:] = np.clip(np.asarray(terms.g_u)[4:], -lim, lim)
        self._set_commands(u)

    def _safe_commands(self, est: RoverEstimate, terms: Any, steer_rad: np.ndarray) -> None:
        """``safe``: wheels zero torque (quick-stopped), arm gravity compensation + joint damping."""
        g = np.asarray(terms.g_u)[4:]
        lim = np.asarray(self.cfg.controller.limits.arm_torque_nm)
        tau = np.clip(g - SAFE_ARM_DAMPING_NMS_RAD * est.dq_arm_rad_s, -lim, lim)
        cmds: dict[str, dict[int, Any]] = {name: {} for name in self.buses}
        for a in self._acts:
            if a.role == "wheel":
                cmds[a.bus][a.node] = self._node_command(torque_nm=0.0)
            elif a.role == "arm":
                cmds[a.bus][a.node] = self._node_command(torque_nm=float(tau[a.index]))
            else:
                cmds[a.bus][a.node] = self._node_command(position_rad=float(steer_rad[a.index]))
        self._commands = cmds

    def _enter_safe(self, fired: list[tuple[Trigger, str]]) -> None:
        """Trip the supervisor; on the transition quick-stop the wheels and say why (once)."""
        if self.supervisor.trip(fired):
            self.counters["safe_entries"] += 1
            for name, bus in self.buses.items():
                if self._bus_has_wheels(name):
                    bus.quick_stop()  # wheels and steering of this bus; the arm bus keeps gravity hold
            for trig, why in fired:
                self._event("error", "safety", f"safe: {trig.value}: {why}")
            log.warning("entered safe: %s", "; ".join(f"{t.value}: {w}" for t, w in fired))

    def _bus_has_wheels(self, bus_name: str) -> bool:
        return any(a.bus == bus_name and a.role == "wheel" for a in self._acts)

    # ------------------------------------------------------------------ operator commands
    def _handle_commands(self) -> None:
        if self.inbox is None or self.validator is None:
            return
        now = time.time_ns()
        items = self.inbox.drain()
        if items and self.estimator is not None:
            self.validator.workspace_center_m = self._workspace_center_W()
        for key, payload, _att, _recv in items:
            res = self.validator.validate(key, bytes(payload), now)
            kind = type(res).__name__
            if kind == "Rejected":
                self.counters["commands_rejected"] += 1
                self._event("warning", "command", f"rejected {key}: {res.reason.value}: {res.detail}")
                continue
            self.counters["commands_accepted"] += 1
            if kind == "EstopCommand":
                self._estop = True
            elif kind == "FaultResetCommand":
                self._fault_reset_requested = True
            elif kind == "SetpointCommand":
                self.setpoints.command = res
                # the TTL runs on the monotonic clock from here: a wall-clock jump cannot stretch it
                remaining_ns = max(0, res.expires_ns - now)
                self._setpoint_expiry_mono_ns = time.monotonic_ns() + remaining_ns
            elif kind == "ModeCommand":
                self.setpoints.set_hold(self.cycle_no * self.cfg.period_s, res.mode == "hold")
                self._event("info", "command", f"mode {res.mode}")
        if self._fault_reset_requested:
            self._fault_reset_requested = False
            self.fault_reset()

    def _workspace_center_W(self) -> tuple[float, float, float]:
        """The arm's shoulder (joint 2) in W at the current base estimate: the workspace centre."""
        x, y, th = (float(v) for v in self.estimator.pose)  # type: ignore[union-attr]
        p = self._shoulder_B
        c, s_ = math.cos(th), math.sin(th)
        return (x + c * p[0] - s_ * p[1], y + s_ * p[0] + c * p[1], float(p[2]))

    def _setpoint_stale(self) -> bool:
        """True once (then the setpoint is dropped) when the operator's setpoint outlived its TTL.

        The TTL left at receipt is counted on ``time.monotonic_ns``, never on the wall clock.
        """
        if self.setpoints.command is None:
            return False
        if time.monotonic_ns() >= self._setpoint_expiry_mono_ns:
            self.setpoints.command = None
            return True
        return False
    def fault_reset(self) -> bool:
        """Leave ``safe``: drive fault reset + enable sequence, re-anchor setpoints at the current pose."""
        if self.supervisor.mode is not Mode.SAFE:
            return False
        self._estop = False
        try:
            self._enable_all()  # fault reset of faulted nodes, then the enable sequence
        except Exception as err:  # start-up phase errors: stay safe, say why
            self._event("error", "safety", f"fault reset failed: {err}")
            return False
        self.supervisor.fault_reset()
        self.supervisor.advance(Mode.RUNNING)
        self._not_enabled.clear()
        self.setpoints.command = None
        if self.estimator is not None:
            est_pose = self.estimator.pose
            self.setpoints.anchor_base = est_pose
        self._event("info", "safety", "fault reset: running again")
        return True

    def estop(self) -> None:
        """Latch the E-stop (the next cycle enters ``safe``)."""
        self._estop = True

    # ------------------------------------------------------------------ recording
    def _register_topics(self) -> None:
        if self._topics_registered or self.recorder is None:
            self._topics_registered = True
            return
        from rover_hil.telemetry import schemas

        rid = self.cfg.rover_id
        self.recorder.register(schemas.topic(rid, "tlm", "cycle"), "rover_hil.Cycle", schemas.CYCLE_SCHEMA)
        self.recorder.register(schemas.topic(rid, "tlm", "transforms"), "foxglove.FrameTransforms",
                               schemas.FRAME_TRANSFORMS_SCHEMA)
        self.recorder.register(schemas.topic(rid, "tlm", "joint_states"), "rover_hil.JointState",
                               schemas.JOINT_STATE_SCHEMA)
        for name in self.cfg.buses:
            self.recorder.register(schemas.topic(rid, "raw", "can", name), "rover_hil.RawCan", schemas.RAW_CAN_SCHEMA)
        for ev in ("lifecycle", "safety", "bus", "command"):
            self.recorder.register(schemas.topic(rid, "evt", ev), "foxglove.Log", schemas.LOG_SCHEMA)
        self._topics_registered = True

    def _event(self, level: str, name: str, message: str) -> None:
        from rover_hil.telemetry import schemas

        t_ns = self.cycle_no * self.cfg.period_ns
        rec = schemas.log_record(t_ns, level, message, name=f"rover_hil.{name}")
        rec["cycle"] = self.cycle_no
        if self.recorder is not None:
            self._register_topics()
            self.recorder.record(schemas.topic(self.cfg.rover_id, "evt", name), t_ns, rec)
        if self.telemetry is not None:
            self.telemetry.publish(f"evt/{name}", rec)
        log.log(logging.INFO if level == "info" else logging.WARNING, "[%s] %s", name, message)

    def _record(self, k: int, t_s: float, est: RoverEstimate, terms: Any, result: Any, fb: dict,
                snaps: Mapping[str, Any], tcp_des_pos: Any, tcp_des_R: Any, sp_base: Any,
                compute_us: float, period_us: float) -> None:
        if self.recorder is None and self.telemetry is None:
            return
        from rover_hil.telemetry import schemas

        t_ns = k * self.cfg.period_ns
        tcp_pos = terms.tcp_pos_W
        qt = pin.Quaternion(terms.R_WT)
        if tcp_des_R is not None:
            qd = pin.Quaternion(np.asarray(tcp_des_R))
            des_quat = [qd.w, qd.x, qd.y, qd.z]
        else:
            des_quat = [1.0, 0.0, 0.0, 0.0]
        rec = {
            "cycle": k, "t": round(t_s, 6), "mode": self.supervisor.mode.value,
            "q_arm": _fl(est.q_arm_rad), "dq_arm": _fl(est.dq_arm_rad_s), "steer": _fl(fb["steer"]),
            "wheel_vel": _fl(est.wheel_omega_rad_s), "base_xytheta": _fl(est.base_xytheta),
            "tcp_pos": _fl(tcp_pos), "tcp_quat": _fl([qt.w, qt.x, qt.y, qt.z]),
            "tcp_des_pos": _fl(tcp_des_pos if tcp_des_pos is not None else tcp_pos),
            "tcp_des_quat": _fl(des_quat),
            "F_imp": _fl(result.F_imp), "F": _fl(result.F), "tau_N": _fl(result.tau_N),
            "tau_R": _fl(result.tau_R), "tau_N_des": _fl(result.tau_N_des),
            "u": _fl(result.u), "u_min": _fl(result.u_min), "u_max": _fl(result.u_max),
            "J_u": float(result.J_u), "J_R": float(result.J_R), "J_N": float(result.J_N),
            "qp_status": str(getattr(result.status, "value", result.status)),
            "qp_iter": int(result.iterations), "qp_us": round(float(result.solve_us), 2),
            "compute_us": round(compute_us, 2), "period_us": round(period_us, 2),
            "overruns": self.timing.overruns, "drives": fb.get("states", {}),
        }
        if sp_base is not None:
            rec["base_des_xytheta"] = _fl(sp_base)
        data = json.dumps(rec, separators=(",", ":")).encode()  # serialised once for log and network
        if self.recorder is not None:
            rid = self.cfg.rover_id
            self.recorder.record(schemas.topic(rid, "tlm", "cycle"), t_ns, data)
            self._record_raw(k, snaps)
            if k % 10 == 0:
                self._record_transforms(t_ns, est)
        if self.telemetry is not None:
            self.telemetry.publish_cycle(k, data)

    def _record_raw(self, k: int, snaps: Mapping[str, Any]) -> None:
        """Raw frames of cycle ``k`` per bus, wire order (the input of replay regression)."""
        if self.recorder is None or not self.record_raw:
            return
        from rover_hil.telemetry import schemas

        t_ns = k * self.cfg.period_ns
        for name, snap in snaps.items():
            frames = [{"t_ns": f.t_ns, "dir": f.dir, "id": f.id, "dlc": f.dlc, "data": bytes(f.data).hex()}
                      for f in snap.frames]
            self.recorder.record(schemas.topic(self.cfg.rover_id, "raw", "can", name), t_ns,
                                 {"cycle": k, "frames": frames})

    def _record_transforms(self, t_ns: int, est: RoverEstimate) -> None:
        from rover_hil.telemetry import schemas

        sec, nsec = divmod(t_ns, 1_000_000_000)
        x, y, th = (float(v) for v in est.base_xytheta)
        q = pin.Quaternion(pin.rpy.rpyToMatrix(0.0, 0.0, th))
        tf = {"transforms": [{
            "timestamp": {"sec": sec, "nsec": nsec}, "parent_frame_id": "world", "child_frame_id": "base_link",
            "translation": {"x": x, "y": y, "z": float(self.model.base_height_m)},
            "rotation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w}}]}
        self.recorder.record(schemas.topic(self.cfg.rover_id, "tlm", "transforms"), t_ns, tf)
        names = [f"arm_joint_{i + 1}" for i in range(6)]
        js = {"timestamp": {"sec": sec, "nsec": nsec}, "name": names,
              "position": _fl(est.q_arm_rad), "velocity": _fl(est.dq_arm_rad_s)}
        self.recorder.record(schemas.topic(self.cfg.rover_id, "tlm", "joint_states"), t_ns, js)

    # ------------------------------------------------------------------ shutdown
    def _summary(self, wall_s: float) -> RunSummary:
        s = RunSummary(cycles=self.cycle_no, duration_s=self.cycle_no * self.cfg.period_s, wall_s=wall_s,
                       final_mode=self.supervisor.mode.value,
                       safety_reasons=[(t.value, w) for t, w in self.supervisor.reasons],
                       tcp_error_m=self._tcp_err, timing=self.timing.summary(), counters=dict(self.counters),
                       sync_offset=self.sync_offset or 0)
        if self.telemetry is not None:
            s.telemetry = dict(self.telemetry.stats)
        return s

    def stop(self) -> None:
        """Orderly stop (idempotent): quick-stop, disable, NMT pre-operational, close buses.

        Controlword changes travel in RPDOs, so each step is followed by two SYNC exchanges (the
        drives apply RPDOs at SYNC); the master heartbeat keeps flowing until NMT pre-operational.
        """
        if self._closed:
            return
        self._closed = True
        for step in ("quick_stop", "disable"):
            for name, bus in self.buses.items():
                try:
                    getattr(bus, step)()
                except Exception as err:  # shutdown must go on for the other buses
                    log.warning("bus %s: %s failed: %s", name, step, err)
            for _ in range(2):
                try:
                    self._exchange(armed=False, patient=True)
                except Exception as err:
                    log.warning("exchange during %s failed: %s", step, err)
                    break
        for name, bus in self.buses.items():
            try:
                bus.pre_operational()
            except Exception as err:
                log.warning("bus %s: pre_operational failed: %s", name, err)
        if self.supervisor.mode is not Mode.SAFE:
            self.supervisor.advance(Mode.STOPPED)
        self._event("info", "lifecycle", "stopped")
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


def _is_fault(state: Any) -> bool:
    """CiA 402 ``fault`` or ``fault_reaction_active``."""
    return "fault" in str(getattr(state, "value", state)).lower()


def _replace(facts: CycleFacts, **kw: Any) -> CycleFacts:
    return dataclasses.replace(facts, **kw)


def default_log_path(scenario: str | None) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(f"rover-hil-{scenario or 'run'}-{stamp}.mcap")

