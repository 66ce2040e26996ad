"""The daemon's parts, each on its own: the drive set over real DriveBus objects and python-can
virtual buses with real drive nodes, the real-time pacer, withheld counting, the arm-hold rule,
the workspace centre, the operator's updates and the deferred cycle record."""

from __future__ import annotations

import contextlib
import json
import math
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from drivers.bus import BusEvent, open_bus
from drivers.cia402 import Cia402State
from drivers.codec import Emcy
from drivers.master import BusSnapshot, NodeFeedback, RawFrame, SentCommand
from rover_hil import __version__
from rover_hil.config.drives import bus_spec, drive_bus_factory
from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.daemon.actuation import (
    Actuation,
    ActuatorTable,
    SafeStop,
    WithheldCounter,
    arm_holdable,
)
from rover_hil.daemon.drives import DriveSet
from rover_hil.daemon.feedback import Feedback, FeedbackRead, FeedbackReader, Note
from rover_hil.daemon.operator import (
    OperatorLink,
    OperatorUpdate,
    WorkspaceCentre,
    shoulder_in_base,
)
from rover_hil.daemon.output import CycleOutput, RecordSink, StopLog, TelemetrySink
from rover_hil.daemon.safe_response import SafeResponse
from rover_hil.daemon.safety import Mode, SafetySupervisor, Trigger
from rover_hil.daemon.session import log_metadata
from rover_hil.daemon.setpoints import SetpointSource
from rover_hil.daemon.timing import Pacer, PeriodMeter
from rover_hil.daemon.update import ControlStep, ControlUpdate
from rover_hil.errors import ControlError
from rover_hil.model import RoverModel
from rover_hil.recorder.memory import MemoryRecorder
from rover_hil.recorder.writer import Recorder
from rover_hil.sim.inproc import virtual_config
from rover_hil.telemetry.link import TelemetryPublisher
from sim_backend.emulator import Emulator

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.fixture(scope="module")
def cfg() -> Any:
    return load_config(CONFIGS / "sim.yaml")


# --------------------------------------------------------------------------- DriveSet
@contextlib.contextmanager
def _drive_set(cfg: Any) -> Iterator[DriveSet]:
    """A real DriveSet on python-can virtual buses against the real emulator (its own thread)."""
    vcfg = virtual_config(cfg)
    emu_buses = {n: open_bus(bus_spec(n, b)) for n, b in vcfg.buses.items()}
    emu = Emulator(cfg, load_scenario("tcp-regulation"), buses=emu_buses)
    stop = threading.Event()
    t = threading.Thread(target=emu.run, kwargs={"stop": stop, "idle_timeout_s": 20.0}, daemon=True)
    t.start()
    drives = DriveSet(tuple(cfg.buses), drive_bus_factory(vcfg, lockstep=True), int(2e6))
    try:
        yield drives
    finally:
        drives.close()
        drives.close()  # idempotent
        stop.set()
        t.join(10)
        emu.close()
        for b in emu_buses.values():
            b.shutdown()


def test_drive_set_brings_up_exchanges_and_stops_against_the_emulator(cfg: Any) -> None:
    """Open + configure + enable, a first complete snapshot, an armed write, the orderly stop
    (every step named, two exchanges each, NMT frames at the end)."""
    with _drive_set(cfg) as drives:
        drives.open_and_configure()
        drives.enable()
        table = ActuatorTable(cfg)
        reader = FeedbackReader(table, cfg.safety)
        notes: list[Any] = []
        snaps, read, tries = drives.first_complete(reader, notes.extend, 10)
        assert read.feedback.complete and 1 <= tries <= 10 and set(snaps) == set(cfg.buses)
        assert all(s.complete for s in snaps.values())
        drives.write(None, armed=False)
        assert set(drives.sent) == set(cfg.buses)
        assert all(sc.value == 0.0 for per in drives.sent.values() for sc in per.values())
        steps: list[str] = []
        exchanged: list[Any] = []
        frames: list[Any] = []
        drives.stop_steps(steps.append, exchanged.append, frames.append)
        assert steps == ["quick_stop", "disable", "pre_operational"]
        assert len(exchanged) == 4 and all(set(e) == set(cfg.buses) for e in exchanged)
        assert frames and all(f for f in frames[0].values())  # NMT pre-operational on every bus


# --------------------------------------------------------------------------- SafeResponse
@pytest.mark.parametrize("arm_fresh", [True, False])
def test_safe_response_quick_stops_by_case_and_the_drives_obey(cfg: Any, arm_fresh: bool) -> None:
    """Fresh, armed arm: wheels + steering quick-stopped at the trip, the arm after its gravity
    hold; stale arm feedback: every drive at once. Judged from the drives' own statuswords."""
    table = ActuatorTable(cfg)
    reader = FeedbackReader(table, cfg.safety)
    actuation = Actuation(table, cfg, 0.1)
    sup = SafetySupervisor(deadline_miss_limit=5)
    for m in (Mode.CONFIGURED, Mode.ENABLED, Mode.RUNNING):
        sup.advance(m)
    notes: list[Any] = []
    with _drive_set(cfg) as drives:
        drives.open_and_configure()
        drives.enable()
        _, read, _ = drives.first_complete(reader, notes.extend, 10)
        for _ in range(4):  # armed: operation enabled seen on two consecutive SYNCs
            drives.write(actuation.hold(np.zeros(10)))
            read = reader.read(drives.exchange(), running=True)
        resp = SafeResponse(table, sup, SafeStop(table, hold_cycles=3), drives, notes.append)
        assert resp.arm_ok(read)
        if not arm_fresh:
            read = FeedbackRead(read.feedback, read.facts._replace(stale_nodes=("arm:3",)), ())
        resp.respond(10, [(Trigger.ESTOP, "test")], read)
        assert sup.mode is Mode.SAFE and resp.counters == {"safe_entries": 1}
        assert any(n.message == "safe: estop: test" for n in notes)
        stops = [n.message for n in notes if n.message.startswith("quick stop")]
        assert len(stops) == 1 and ("arm:[" in stops[0]) is (not arm_fresh)
        states: list[dict[str, str]] = []
        for k in range(11, 40):
            drives.write(actuation.hold(np.zeros(10)))
            read = reader.read(drives.exchange(), running=False)
            resp.respond(k, [], read)
            states.append({a.name: str(getattr(d.state, "value", d.state))
                           for a in table if (d := read.feedback.drives.get(a.name)) is not None})
        stops = [n.message for n in notes if n.message.startswith("quick stop")]
        assert len(stops) == 2 if arm_fresh else len(stops) == 1  # the arm's, after its hold
        assert sup.mode is Mode.SAFE and resp.counters == {"safe_entries": 1}  # latched, entered once
        held = "operation_enabled"  # the arm during its hold (fresh case), quick-stopped otherwise
        assert (states[0]["arm_1"] == held) is arm_fresh
        assert all(st != "operation_enabled" for st in states[-1].values())  # in the end: every drive


# --------------------------------------------------------------------------- Pacer
def test_pacer_keeps_absolute_deadlines_and_flags_an_overrun() -> None:
    period = 20_000_000  # 20 ms: wide enough for a shared machine
    p = Pacer(period, early_ns=0)
    d0 = p.next_deadline_ns
    p.wait()
    assert time.monotonic_ns() >= d0 - 1_000_000  # slept to (about) the deadline, not before
    assert p.end(now_ns=d0 + period // 2) == 0  # within its slot
    assert p.next_deadline_ns == d0 + period  # absolute: no drift from when end() ran
    assert p.end(now_ns=d0 + 3 * period) == 2  # two slots went by: two missed deadlines
    assert p.next_deadline_ns == d0 + 4 * period  # the next slot after now: skipped, no burst
    assert p.end(now_ns=d0 + 5 * period) == 0  # back on the grid at once
    late = p.next_deadline_ns + 20 * period
    assert p.end(now_ns=late) == 20
    assert p.next_deadline_ns == late + period  # hopelessly late: re-anchored, no burst of cycles


# --------------------------------------------------------------------------- withheld, arm hold
def _snapshots(cfg: Any, *, state: Cia402State = Cia402State.OPERATION_ENABLED, **per_node: dict[str, Any]
               ) -> dict[str, BusSnapshot]:
    """Every node of ``cfg`` fresh in ``state`` at position = 0.1 * node [rad], velocity = node
    [rad/s], torque = -node [Nm]; ``per_node["<bus>:<node>"]`` replaces fields of one node."""
    snaps = {}
    for name in cfg.buses:
        nodes = {}
        for a in (a for a in cfg.actuators if a.bus == name):
            nf = NodeFeedback(a.node, 0x0027, state, 0.1 * a.node, float(a.node), -float(a.node), 0, 8,
                              True, 0, 5, False)
            nodes[a.node] = nf._replace(**per_node.get(f"{name}:{a.node}", {}))
        snaps[name] = BusSnapshot(name, 3, nodes, True, (), (), 0)
    return snaps


def test_feedback_reader_maps_nodes_to_arrays_and_states_the_facts(cfg: Any) -> None:
    """Snapshots -> arrays in actuator order (arm by joint, wheels then arm in the torques),
    and the facts the supervisor judges: stale, fault, overspeed, EMCY, not enabled."""
    table = ActuatorTable(cfg)
    reader = FeedbackReader(table, cfg.safety)
    r = reader.read(_snapshots(cfg), running=True)
    arm = [a for a in table if a.role == "arm"]
    wheels = [a for a in table if a.role == "wheel"]
    assert np.allclose(r.feedback.q_arm_rad, [0.1 * a.node for a in sorted(arm, key=lambda a: a.index)])
    assert np.allclose(r.feedback.wheel_omega_rad_s, [float(a.node) for a in sorted(wheels, key=lambda a: a.index)])
    assert np.allclose(r.feedback.torque_nm[4:], [-float(a.node) for a in sorted(arm, key=lambda a: a.index)])
    assert r.feedback.complete and r.feedback.finite and r.facts.stale_nodes == () and r.notes == ()
    w = wheels[0]
    a0 = arm[0]
    emcy = BusEvent("emcy", a0.bus, 0, node_id=a0.node, emcy=Emcy(0x8130, 0x11, b"\0" * 5))
    snaps = _snapshots(cfg, **{f"{a0.bus}:{a0.node}": {"fresh": False, "age_cycles": cfg.safety.stale_cycles,
                                                       "position_rad": 9.0},
                               f"{w.bus}:{w.node}": {"velocity_rad_s": cfg.safety.max_wheel_speed_rad_s + 1.0},
                               f"{arm[1].bus}:{arm[1].node}": {"state": Cia402State.FAULT}})
    snaps[a0.bus] = snaps[a0.bus]._replace(complete=False, events=(emcy,))
    r2 = reader.read(snaps, running=True)
    assert not r2.feedback.complete
    assert r2.feedback.q_arm_rad[a0.index] == pytest.approx(0.1 * a0.node)  # not fresh: the last good value
    assert r2.facts.stale_nodes == (a0.tag,) and r2.facts.fault_nodes == (arm[1].tag,)
    assert len(r2.facts.overspeed) == 1 and r2.facts.overspeed[0].startswith(w.name)
    assert r2.facts.emcy == (f"{a0.bus}:{a0.node} code 0x8130",) and r2.notes[0].level == "error"
    assert reader.counters["incomplete_snapshots"] == 1 and reader.counters["stale_node_cycles"] == 1
    bad = _snapshots(cfg, **{f"{a0.bus}:{a0.node}": {"position_rad": float("nan")}})
    r3 = reader.read(bad, running=True)
    assert r3.facts.non_finite_state and not r3.feedback.finite
    off = [reader.read(_snapshots(cfg, state=Cia402State.SWITCH_ON_DISABLED), running=True).facts.not_enabled
           for _ in range(cfg.safety.stale_cycles)]
    assert all(not x for x in off[:-1]) and len(off[-1]) == len(list(table))  # after stale_cycles cycles, each


def test_actuation_maps_u_to_node_commands_and_reads_the_wire_back_in_u(cfg: Any) -> None:
    """Wheel force [N] -> wheel torque F * r [Nm], arm torques as they are, steering at the static
    set; what the wire carried, read back, is u again (and a withheld drive is named)."""
    table = ActuatorTable(cfg)
    act = Actuation(table, cfg, 0.2)
    u = np.arange(1.0, 11.0)
    cmds = act.running(u)
    sent: dict[str, dict[int, SentCommand]] = {name: {} for name in cfg.buses}
    for a in table:
        c = cmds[a.bus][a.node]
        if a.role == "wheel":
            assert c.torque_nm == pytest.approx(u[a.index] * 0.2) and c.position_rad is None
        elif a.role == "arm":
            assert c.torque_nm == u[4 + a.index]
        else:
            assert c.position_rad == cfg.controller.steering_rad[a.index]
        value = c.torque_nm if c.position_rad is None else c.position_rad
        sent[a.bus][a.node] = SentCommand(0x000F, 0, value, "not_armed" if a.name == "arm_3" else None)
    back, withheld = act.sent_as_u(sent)
    assert np.allclose(back, u) and withheld == {"arm_3": "not_armed"}
    g_u = np.array([5.0, 5.0, 5.0, 5.0, 1.0, 1e3, -1e3, 0.0, 0.5, 0.0])
    hold = act.hold(g_u)
    lim = np.asarray(cfg.controller.limits.arm_torque_nm)
    for a in table:
        c = hold[a.bus][a.node]
        if a.role == "wheel":
            assert c.torque_nm == 0.0  # the base is not pushed before the first controlled cycle
        elif a.role == "arm":
            assert c.torque_nm == pytest.approx(np.clip(g_u[4 + a.index], -lim[a.index], lim[a.index]))


def test_the_safe_law_damps_the_arm_with_its_own_inertia(cfg: Any) -> None:
    """tau = g - M_arm dq / T_stop: at rest it is the gravity hold; moving, the damping opposes
    the motion with the arm's inertia (the velocity decays with time constant T_stop)."""
    table = ActuatorTable(cfg)
    act = Actuation(table, cfg, 0.2)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    M = A @ A.T * 0.05 + np.eye(6) * 0.1
    g_u = np.zeros(10)
    g_u[4:] = [0.0, 2.0, -1.0, 0.0, 0.3, 0.0]
    steer = np.array([0.1, -0.1, 0.2, -0.2])
    dq = np.array([0.2, -0.1, 0.05, 0.3, 0.0, -0.2])
    cmds = act.safe(g_u, M, dq, steer)
    tau = np.zeros(6)
    for a in table:
        c = cmds[a.bus][a.node]
        if a.role == "arm":
            tau[a.index] = c.torque_nm
        elif a.role == "wheel":
            assert c.torque_nm == 0.0
        else:
            assert c.position_rad == steer[a.index]  # held where it is, not driven to the set
    expected = g_u[4:] - M @ dq / cfg.safety.safe_arm_stop_time_s
    lim = np.asarray(cfg.controller.limits.arm_torque_nm)
    assert np.allclose(tau, np.clip(expected, -lim, lim))
    assert float((tau - g_u[4:]) @ dq) < 0.0  # the damping power is negative: it brakes
    still = act.safe(g_u, M, np.zeros(6), steer)
    assert all(still[a.bus][a.node].torque_nm == pytest.approx(g_u[4 + a.index]) for a in table if a.role == "arm")


def test_period_meter_is_simulated_time_in_lockstep_and_measured_in_real_time() -> None:
    fast = PeriodMeter("fast", 4_000_000)
    assert [fast.period(k, t) for k, t in ((1, 0), (2, 9_999_999), (3, 10_000_000))] == [4_000_000] * 3
    rt = PeriodMeter("realtime", 4_000_000)
    assert rt.period(1, 123) == 4_000_000  # never started: one nominal period, not the clock's epoch
    rt.restart(1_000_000)
    assert [rt.period(k, t) for k, t in ((1, 5_000_000), (2, 9_500_000))] == [4_000_000, 4_500_000]
    logged = PeriodMeter("fast", 4_000_000, lambda k: 3_000_000 + k)
    assert logged.period(7, 0) == 3_000_007


def _feedback(cfg: Any, q: np.ndarray, steer: np.ndarray | None = None) -> Feedback:
    steer = np.asarray(cfg.controller.steering_rad, dtype=float) if steer is None else steer
    return Feedback(q, np.zeros(6), steer, np.zeros(4), np.zeros(10), {}, True, True)


def test_control_update_anchors_at_the_first_estimate_and_holds_there_against_gravity(cfg: Any) -> None:
    """At the anchor and at rest the impedance wrench is zero, the null-space target is the
    arm's own pose, so the command is the gravity compensation g_u (eqs. 12-28 at equilibrium)."""
    model = RoverModel.from_config(cfg)
    sp = SetpointSource(None, cfg.controller.mode)
    cu = ControlUpdate(model, cfg, sp, np.array([1.0, 2.0, 0.3]))
    fb = _feedback(cfg, np.array([0.1, -0.5, 1.0, 0.0, 0.6, 0.0]))
    with pytest.raises(ControlError, match="before start"):
        cu.control(cu.estimate(fb, 0.0), 0.0, time.monotonic_ns)
    terms = cu.start(fb)
    assert np.allclose(sp.anchor_pos, terms.tcp_pos_W) and np.allclose(sp.anchor_base, [1.0, 2.0, 0.3])
    g_u = terms.g_u.copy()
    step = cu.control(cu.estimate(fb, cfg.period_s), cfg.period_s, time.monotonic_ns)
    assert step.result.status.value == "ok" and step.tcp_error_m < 1e-12
    assert np.allclose(step.result.F_imp, 0.0, atol=1e-9)
    assert np.allclose(step.result.u, g_u, atol=1e-9) and np.abs(g_u).max() > 0.5
    st = step.stages_ns()
    assert st["model"] + st["impedance"] + st["allocation"] == st["compute"] == step.compute_ns > 0
    assert cu.counters == {"qp_fallbacks": 0, "steering_off": 0}
    cu.estimate(_feedback(cfg, fb.q_arm_rad, fb.steer_rad + 0.06), cfg.period_s)  # steering off the set
    assert cu.counters["steering_off"] == 1


def _sent(table: ActuatorTable, withheld: dict[str, str]) -> dict[str, dict[int, SentCommand]]:
    out: dict[str, dict[int, SentCommand]] = {}
    for a in table:
        out.setdefault(a.bus, {})[a.node] = SentCommand(0x000F, 0, 0.0, withheld.get(a.name))
    return out


def test_withheld_counter_counts_runs_and_trips_at_the_limit(cfg: Any) -> None:
    table = ActuatorTable(cfg)
    w = WithheldCounter(table, limit=3)
    for _ in range(2):
        w.count(_sent(table, {"arm_2": "not_armed"}))
    assert w.over_limit() == ()
    w.count(_sent(table, {"arm_2": "not_armed", "wheel_fl": "controlword"}))
    assert w.over_limit() == ("arm_2 (3 cycles)",)
    assert w.counters == {"withheld.arm_2.not_armed": 3, "withheld.wheel_fl.controlword": 1}
    w.count(_sent(table, {}))  # a good cycle ends every run
    assert w.over_limit() == () and w.counters["withheld.arm_2.not_armed"] == 3
    w.count(_sent(table, {"arm_2": "x"}))
    w.clear_runs()
    assert w.over_limit() == ()


def test_arm_is_holdable_only_when_every_arm_drive_is_fresh_enabled_and_fed(cfg: Any) -> None:
    table = ActuatorTable(cfg)
    ok = SimpleNamespace(fresh=True, state="operation_enabled")
    drives = {a.name: ok for a in table}
    assert arm_holdable(table, drives, set(), _sent(table, {}))
    assert not arm_holdable(table, {**drives, "arm_3": SimpleNamespace(fresh=False, state="operation_enabled")},
                            set(), _sent(table, {}))
    assert not arm_holdable(table, {**drives, "arm_3": SimpleNamespace(fresh=True, state="fault")}, set(),
                            _sent(table, {}))
    assert not arm_holdable(table, {k: v for k, v in drives.items() if k != "arm_1"}, set(), _sent(table, {}))
    assert not arm_holdable(table, drives, {"arm:4"}, _sent(table, {}))
    assert not arm_holdable(table, drives, set(), _sent(table, {"arm_6": "not_armed"}))
    # the wheels do not matter for the arm
    assert arm_holdable(table, {**drives, "wheel_fl": SimpleNamespace(fresh=False, state="fault")},
                        {"wheels:1"}, _sent(table, {"wheel_fl": "not_armed"}))


# --------------------------------------------------------------------------- workspace, operator
def test_workspace_centre_is_the_shoulder_in_w_at_the_base_pose(cfg: Any) -> None:
    model = RoverModel.from_config(cfg)
    p_B = shoulder_in_base(model)
    assert p_B.shape == (3,) and p_B[2] > model.base_height_m * 0.5
    pose = np.array([1.0, -2.0, math.pi / 2])
    c = WorkspaceCentre(p_B, lambda: pose)()
    # rotated a quarter turn: B's x is W's y
    assert c == pytest.approx((1.0 - p_B[1], -2.0 + p_B[0], p_B[2]), abs=1e-12)


def test_operator_update_sets_setpoint_and_hold_and_asks_for_a_fault_reset() -> None:
    link = OperatorLink(None, None)
    sp = SetpointSource(None, "whole_body")
    sp.anchor(np.array([0.5, 0.0, 0.6]), np.eye(3), np.zeros(3))
    cmd = SimpleNamespace(kind="tcp", pos_m=(0.6, 0.0, 0.6), quat_wxyz=(1.0, 0.0, 0.0, 0.0))
    assert link.apply(OperatorUpdate(setpoint=cmd), sp, 0.0) is False
    assert sp.command is cmd
    assert link.apply(OperatorUpdate(hold=True), sp, 1.0) is False
    assert sp.hold is not None and np.allclose(sp.hold[0], [0.6, 0.0, 0.6])
    assert link.apply(OperatorUpdate(fault_reset=True), sp, 2.0) is True
    assert link.expire_setpoint(sp) is False  # no TTL from this link: never expires


# --------------------------------------------------------------------------- deferred record
def test_cycle_output_keeps_then_hands_over_one_record(cfg: Any) -> None:
    rec = MemoryRecorder()
    out = CycleOutput(cfg.rover_id, cfg.period_ns, tuple(cfg.buses), recorder=rec, telemetry=None,
                      record_raw=False, base_height_m=0.35)
    assert out.hand_over(lambda sent: (np.zeros(10), {})) == 0  # nothing kept
    calls: list[Any] = []

    def sent_as_u(sent: Any) -> tuple[np.ndarray, dict[str, str]]:
        calls.append(sent)
        return np.arange(10.0), {"arm_1": "not_armed"}

    est = SimpleNamespace(q_arm_rad=np.zeros(6), dq_arm_rad_s=np.zeros(6), wheel_omega_rad_s=np.zeros(4),
                          base_xytheta=np.zeros(3))
    fb = SimpleNamespace(steer_rad=np.zeros(4), drives={})
    terms = SimpleNamespace(tcp_pos_W=np.array([0.5, 0.0, 0.6]), R_WT=np.eye(3))
    result = SimpleNamespace(F_imp=np.zeros(6), F=np.zeros(6), tau_N=np.zeros(7), u=np.zeros(10),
                             u_min=-np.ones(10), u_max=np.ones(10), J_u=0.0, J_R=0.0, J_N=0.0,
                             status=SimpleNamespace(value="ok"), iterations=3, solve_us=5.0,
                             tau_R=np.zeros(7), tau_N_des=np.zeros(7))
    step = ControlStep(terms, None, result, np.array([0.5, 0.0, 0.6]), np.eye(3), None,  # type: ignore[arg-type]
                       model_ns=20_000, compute_ns=100_000)
    out.keep(dict(k=7, t_s=0.028, mode="running", est=est, fb=fb, step=step, period_us=4000.0, overruns=0,
                  sent={"arm": {}}), {})
    assert rec.messages == []  # kept, not yet written
    assert out.hand_over(sent_as_u) > 0 and calls == [{"arm": {}}]
    (topic, t_ns, m), = rec.messages
    assert topic.endswith("/tlm/cycle") and t_ns == out.t0_unix_ns + 7 * cfg.period_ns == out.log_time_ns(7)
    d = m.to_dict()
    assert d["cycle"] == 7 and d["u_sent"] == list(np.arange(10.0)) and d["withheld"] == {"arm_1": "not_armed"}
    assert d["compute_us"] == 100.0 and d["tcp_des_pos"] == [0.5, 0.0, 0.6]
    assert out.hand_over(sent_as_u) == 0  # handed over once


def test_stop_log_numbers_the_stops_frames_on_from_the_last_cycle(cfg: Any) -> None:
    rec = MemoryRecorder()
    out = CycleOutput(cfg.rover_id, cfg.period_ns, tuple(cfg.buses), recorder=rec, telemetry=None,
                      record_raw=True, base_height_m=0.35)
    notes: list[Note] = []
    stop = StopLog(out, 41, notes.append)
    bus = next(iter(cfg.buses))
    sync = RawFrame(0, "tx", 0x080, 0, b"")
    for step in ("quick_stop", "disable"):
        stop.step(step)
        for _ in range(2):
            stop.exchanged({bus: SimpleNamespace(frames=(sync,))})
    stop.step("pre_operational")
    stop.frames({bus: [RawFrame(0, "tx", 0x000, 2, bytes([0x80, 0]))]})
    assert [n.message for n in notes] == ["orderly stop: quick stop", "orderly stop: disable",
                                          "orderly stop: NMT pre-operational"]
    cycles = [(m.cycle, (t_ns - out.t0_unix_ns) // cfg.period_ns, m.frames[0].id) for _, t_ns, m in rec.messages]
    assert cycles == [(42, 42, 0x080), (43, 43, 0x080), (44, 44, 0x080), (45, 45, 0x080), (46, 46, 0x000)]


def test_setpoint_is_built_again_exactly_when_what_it_is_made_of_changes() -> None:
    """The reused setpoint is never stale: same inputs, same object; a moving trajectory, an
    operator command, a hold or a new anchor each give the setpoint they define."""
    sc = load_scenario("tcp-regulation")  # ramp 0.5 s .. 1.5 s, then held
    sp = SetpointSource(sc, "whole_body")
    sp.anchor(np.array([0.5, 0.0, 0.6]), np.eye(3), np.zeros(3))
    a, b = sp.at(0.1), sp.at(0.2)
    assert a is b and np.allclose(a.pos_W, [0.5, 0.0, 0.6])  # before the ramp: the anchor
    ramp = [sp.at(t) for t in (0.8, 0.9, 1.0)]
    assert len({id(x) for x in ramp}) == 3 and ramp[0].pos_W[0] < ramp[1].pos_W[0] < ramp[2].pos_W[0]
    end = sp.at(2.0)
    assert sp.at(3.0) is end and end.pos_W[0] == pytest.approx(0.62)
    cmd = SimpleNamespace(kind="tcp", pos_m=(0.4, 0.1, 0.5), quat_wxyz=(1.0, 0.0, 0.0, 0.0))
    sp.command = cmd
    c = sp.at(3.0)
    assert c is not end and np.allclose(c.pos_W, [0.4, 0.1, 0.5]) and sp.at(3.1) is c
    sp.set_hold(3.1, True)
    h = sp.at(4.0)
    assert np.allclose(h.pos_W, [0.4, 0.1, 0.5]) and sp.at(5.0) is h
    sp.set_hold(5.0, False)
    sp.command = None
    assert sp.at(5.0).pos_W[0] == pytest.approx(0.62)
    sp.anchor(np.array([0.0, 0.0, 1.0]), np.eye(3), np.zeros(3))
    assert np.allclose(sp.at(5.0).pos_W, [0.12, 0.0, 1.0])


def test_setpoints_restart_forgets_the_operator_and_holds_the_base_where_it_is() -> None:
    sp = SetpointSource(None, "platform")
    sp.anchor(np.array([0.5, 0.0, 0.6]), np.eye(3), np.zeros(3))
    sp.command = SimpleNamespace(kind="platform", xytheta=(3.0, 0.0, 0.0))
    assert np.allclose(sp.platform(0.0), [3.0, 0.0, 0.0])
    sp.restart(np.array([1.0, 0.5, 0.2]))
    assert sp.command is None and np.allclose(sp.platform(0.0), [1.0, 0.5, 0.2])
    assert np.allclose(sp.tcp(0.0)[0], [0.5, 0.0, 0.6])  # the TCP anchor stays


def test_log_metadata_names_code_and_resolved_config(cfg: Any) -> None:
    """A log's metadata names the code (version, git revision of this checkout) and the config
    that ran: the resolved config (an override included) and its hash, beside the source text."""
    over = cfg.with_overrides({"controller.nullspace.stiffness_nm_rad": 7.0})
    meta = log_metadata(over, None, "fast", cfg.source_yaml)
    info = meta["rover_hil"]
    assert info["version"] == __version__
    head = subprocess.run(["git", "-C", str(CONFIGS.parent), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=False).stdout.strip()
    if head:
        assert info["git_revision"].split("+")[0] == head
    assert info["config_hash"] == over.config_hash != cfg.config_hash
    resolved = json.loads(meta["config"]["resolved_json"])
    assert resolved["controller"]["nullspace"]["stiffness_nm_rad"] == 7.0
    assert meta["config"]["yaml"] == cfg.source_yaml


def test_the_recorders_and_the_link_are_what_the_daemon_takes(tmp_path: Path) -> None:
    """The real recorder, the in-memory one and the zenoh publisher class fill the daemon's sink
    protocols (what CycleOutput calls), so a sink can be swapped without touching the daemon."""
    rec = Recorder(tmp_path / "x.mcap", metadata={})
    try:
        assert isinstance(rec, RecordSink) and isinstance(MemoryRecorder(), RecordSink)
    finally:
        rec.close()
    assert not isinstance(object(), RecordSink)
    for name in ("publish", "publish_cycle", "subscribe_commands", "subscribe_estop", "stats"):
        assert hasattr(TelemetryPublisher, name), name
    assert not isinstance(MemoryRecorder(), TelemetrySink)


def test_record_quaternion_is_pinocchios_to_the_bit() -> None:
    """The cycle record's quaternions (w, x, y, z) are Eigen's, bit for bit, on both branches of
    its algorithm (trace > 0 and each largest-diagonal case), and unit norm."""
    import pinocchio as pin

    from rover_hil.daemon.output import _quat_wxyz

    rng = np.random.default_rng(7)
    rots = [pin.exp3(rng.normal(size=3) * s) for s in (1e-3, 0.5, 2.0, 3.1) for _ in range(2000)]
    rots += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    branches = set()
    for R in rots:
        q = pin.Quaternion(R)
        got = _quat_wxyz(R)
        assert got.tobytes() == np.array([q.w, q.x, q.y, q.z]).tobytes()
        tr = float(np.trace(R))
        branches.add("trace" if tr > 0 else int(np.argmax(np.diag(R))))
        assert abs(float(got @ got) - 1.0) < 1e-12
    assert branches == {"trace", 0, 1, 2}
