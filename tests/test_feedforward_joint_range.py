"""The optional parts of the control law on the scenarios that use them: the feed-forward terms
(13)-(14) of (12) (scenario ``tcp-tracking``) and the joint-range rows of (25) (scenario
``joint-range``).

* (13)-(14): the controller's feed-forward wrench equals Λ ẍ_des + C_c ẋ_des computed
  independently (Λ by its definition, J̇ by central differences of the model's Jacobian along the
  motion, C v from pinocchio's RNEA instead of its Coriolis matrix), and on the scenario's
  trajectory a closed loop tracks with a much smaller error with them than without. The plant is
  the controller's own reduced model (pinocchio), integrated at 1 ms under the real
  WholeBodyController (daqp) at 250 Hz: with a perfect model the feed-forward terms are what
  makes the impedance follow a moving setpoint.
* Joint-range rows: the daemon and the pybullet emulator in one process (lock-step) on
  ``joint-range``: without the rows the elbow runs into its URDF stop, with them it stays inside.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from ctrlkit import est

from rover_hil.config.rover import default_config_path, load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.control import TcpSetpoint, WholeBodyController
from rover_hil.experiments.run import LOCKSTEP_OVERRIDES
from rover_hil.model import ModelTerms, RoverModel, forward_tcp, update_model
from rover_hil.recorder.memory import MemoryRecorder, as_dict
from rover_hil.sim.inproc import run_inprocess

BASE = load_config(default_config_path("sim.yaml"))
TRACKING = load_scenario("tcp-tracking")
JOINT_RANGE = load_scenario("joint-range")
CFG = TRACKING.apply(BASE)
MODEL = RoverModel.from_config(CFG)
Q0 = np.asarray(TRACKING.initial.q_arm_rad, dtype=float)
#: tcp-tracking's trajectory: x_des(t) = A (1 - cos(2π (t - T0) / PERIOD)) / 2 from T0 (W x, m)
A_M, T0_S, PERIOD_S = 0.1, 0.5, 2.0


def _controller(feedforward: bool) -> WholeBodyController:
    c = CFG.controller
    c = c.model_copy(update={"impedance": c.impedance.model_copy(update={"feedforward": feedforward})})
    return WholeBodyController(MODEL, c, q_arm_nullspace_target=Q0)


def _terms(st: Any, x: float, vb: float, q: np.ndarray, dq: np.ndarray) -> ModelTerms:
    return update_model(MODEL, st, base_xytheta=np.array([x, 0.0, 0.0]),
                        twist_base_b=np.array([vb, 0.0, 0.0]), q_arm=q, dq_arm=dq,
                        steering_rad=np.zeros(4))


# ------------------------------------------------------------------------- (13)-(14)
def test_feedforward_wrench_equals_eqs_13_14_computed_independently() -> None:
    q_arm = np.array([0.2, -0.5, 1.7, 0.3, 0.9, -0.2])
    xd_des = np.array([0.15, -0.05, 0.1, 0.3, -0.2, 0.25])  # [m/s; rad/s], W
    xdd_des = np.array([0.4, 0.2, -0.3, 1.0, 0.5, -0.7])  # [m/s²; rad/s²], W
    st = MODEL.create_state()
    t0 = _terms(st, 0.0, 0.0, q_arm, np.zeros(6))
    Lam = np.linalg.inv(t0.J @ t0.M_inv @ t0.J.T)
    v = t0.M_inv @ t0.J.T @ Lam @ xd_des  # J^{M+} ẋ_des: the TCP moves exactly with ẋ_des
    st = MODEL.create_state()
    tm = _terms(st, 0.0, float(v[0]), q_arm, v[1:])
    assert np.allclose(tm.J @ v, xd_des, atol=1e-9)
    sp = TcpSetpoint(pos_W=tm.tcp_pos_W, R_WD=tm.R_WT, vel_W=xd_des, acc_W=xdd_des)
    e = est(q_arm=q_arm, dq_arm=v[1:], wheel_rim_speed_m_s=np.full(4, float(v[0])))
    ff = _controller(True).step(tm, sp, e).F_imp - _controller(False).step(tm, sp, e).F_imp

    # (13): M_c = (J^{M+})ᵀ M J^{M+} = Λ
    Jp = tm.M_inv @ tm.J.T @ Lam
    assert np.allclose(Jp.T @ tm.M @ Jp, Lam, rtol=1e-9, atol=1e-9)
    # J̇ v by central differences of the model's Jacobian along ż = S v (S constant: steering static)
    pm, data, fid = MODEL.pin_model, MODEL.pin_model.createData(), MODEL.tcp_frame_id
    h = 1e-6

    def jac(dt: float) -> np.ndarray:
        qq = pin.integrate(pm, tm.q, tm.zdot * dt)
        return pin.computeFrameJacobian(pm, data, qq, fid, pin.LOCAL_WORLD_ALIGNED) @ tm.S

    Jdot_v = (jac(h) - jac(-h)) / (2 * h) @ v
    # (14) as the standard task-space Coriolis term: C_c ẋ_des = Λ (J M⁻¹ C v - J̇ v), with
    # C v = Sᵀ C̄ ż from RNEA (ModelTerms.Cv), not from pinocchio's Coriolis matrix
    want = Lam @ xdd_des + Lam @ (tm.J @ tm.M_inv @ tm.Cv - Jdot_v)
    assert np.abs(ff - want).max() <= 1e-8 * np.abs(want).max(), (ff, want)  # measured 6e-11
    cc = want - Lam @ xdd_des
    assert np.linalg.norm(cc) > 0.5  # the velocity term is not negligible at this state
    assert np.linalg.norm(Lam @ Jdot_v) > 0.5  # and J̇ matters in it
    # without a desired velocity and acceleration (what the daemon's setpoints carry) the
    # feed-forward adds exactly nothing
    sp0 = TcpSetpoint(pos_W=tm.tcp_pos_W, R_WD=tm.R_WT)
    assert np.array_equal(_controller(True).step(tm, sp0, e).F_imp, _controller(False).step(tm, sp0, e).F_imp)


def _x_des(t: float) -> tuple[float, float, float]:
    """tcp-tracking's x_des(t) [m], its velocity [m/s] and acceleration [m/s²], its first period
    only (0 before and after it: 1 - cos returns to 0)."""
    if t < T0_S or t > T0_S + PERIOD_S:
        return 0.0, 0.0, 0.0
    w, s = 2.0 * math.pi / PERIOD_S, t - T0_S
    return A_M * (1 - math.cos(w * s)) / 2, A_M * w * math.sin(w * s) / 2, A_M * w * w * math.cos(w * s) / 2


def test_scenario_waypoints_sample_the_documented_trajectory() -> None:
    wps = TRACKING.setpoint.waypoints
    knots = [w for w in wps if T0_S <= w.t_s <= T0_S + 2 * PERIOD_S]
    assert len(knots) == 41 and TRACKING.config_overrides["controller.impedance.feedforward"] is True
    for w in knots:
        s = w.t_s - T0_S
        assert w.pos_m is not None
        assert w.pos_m[0] == pytest.approx(A_M * (1 - math.cos(2 * math.pi * s / PERIOD_S)) / 2, abs=5e-7)
        assert w.pos_m[1:] == (0.0, 0.0)


def _tracking_loop(feedforward: bool, duration_s: float = T0_S + PERIOD_S + 0.5) -> np.ndarray:
    """Closed loop on one period of tcp-tracking; returns the TCP error |p - p_des| [m] per cycle."""
    wb = _controller(feedforward)
    st = MODEL.create_state()
    p0, quat0 = forward_tcp(MODEL, np.zeros(3), Q0)
    R0 = TcpSetpoint.from_quat(p0, quat0).R_WD
    x, vb, q, dq = 0.0, 0.0, Q0.copy(), np.zeros(6)
    h, sub = 0.001, 4
    err = []
    for k in range(int(round(duration_s * 250))):
        p, v, a = _x_des(k * h * sub)
        sp = TcpSetpoint(pos_W=p0 + np.array([p, 0.0, 0.0]), R_WD=R0, vel_W=np.array([v, 0, 0, 0, 0, 0]),
                         acc_W=np.array([a, 0, 0, 0, 0, 0]))
        tm = _terms(st, x, vb, q, dq)
        r = wb.step(tm, sp, est(q_arm=q, dq_arm=dq, wheel_rim_speed_m_s=np.full(4, vb)))
        assert r.status.value.startswith("ok"), r.detail
        err.append(float(np.linalg.norm(tm.tcp_pos_W - sp.pos_W)))
        for s in range(sub):
            if s:
                tm = _terms(st, x, vb, q, dq)
            vel = np.concatenate([[vb], dq]) + h * np.linalg.solve(tm.M, tm.B @ r.u - tm.Cv - tm.g)
            vb, dq = float(vel[0]), vel[1:]
            x += h * vb
            q = q + h * dq
    return np.asarray(err)


def test_feedforward_tracks_the_scenarios_trajectory_better() -> None:
    e_ff, e_no = _tracking_loop(True), _tracking_loop(False)
    # measured: max 0.05 mm with, 2.5 mm without (the same trajectory, the same gains)
    assert e_no.max() > 1e-3
    assert e_ff.max() < 0.1 * e_no.max()
    assert np.sqrt(np.mean(e_ff ** 2)) < 0.1 * np.sqrt(np.mean(e_no ** 2))


# ------------------------------------------------------------------------- joint-range rows
def _daemon_run(joint_range: bool, duration_s: float) -> list[dict]:
    """joint-range through the daemon and pybullet (lock-step); its cycle records."""
    cfg = JOINT_RANGE.apply(BASE).with_overrides(
        {**LOCKSTEP_OVERRIDES, "controller.allocation.joint_range": joint_range})
    rec = MemoryRecorder()
    run = run_inprocess(cfg, JOINT_RANGE, duration_s=duration_s, recorder=rec, watchdog="off")
    assert run.summary.final_mode == "running", run.summary.safety_reasons
    return [as_dict(m) for t, _lt, m in rec.messages if t.endswith("/tlm/cycle")]


def test_joint_range_rows_keep_the_elbow_inside_its_range() -> None:
    assert JOINT_RANGE.config_overrides["controller.allocation.joint_range"] is True
    lo, hi = MODEL.arm_joint_limits_rad[2]  # arm joint 3 (the elbow), rad
    with_rows = _daemon_run(True, 3.0)
    without = _daemon_run(False, 3.0)
    q3_with = np.array([c["q_arm"][2] for c in with_rows])
    q3_without = np.array([c["q_arm"][2] for c in without])
    # without the rows the elbow folds into its stop; with them it stays clear of it
    assert q3_without.max() >= hi - 2e-3
    assert q3_with.max() <= hi - 0.05
    assert q3_with.min() >= lo and q3_without.min() >= lo
    # the task is still done: the TCP follows the setpoint down (z error at the end < 2 cm)
    for recs in (with_rows, without):
        dz = recs[-1]["tcp_pos"][2] - recs[-1]["tcp_des_pos"][2]
        assert abs(dz) < 0.02
        assert recs[-1]["tcp_des_pos"][2] < recs[0]["tcp_des_pos"][2] - 0.3


# ------------------------------------------------------------------------- through the daemon
def test_setpoint_source_feeds_the_trajectorys_velocity_and_acceleration() -> None:
    """With ``impedance.feedforward`` the daemon's setpoint carries ẋ_des and ẍ_des of the
    scenario's trajectory: equal to central differences of the pose it gives (translation, and
    the rotation R_WD = exp(r) R_anchor of a rotating waypoint set); without it, zero."""
    from rover_hil.config.scenario import Scenario
    from rover_hil.daemon.setpoints import SetpointSource

    data = TRACKING.model_dump()
    data["setpoint"]["waypoints"] = [{"t_s": 0.0, "pos_m": [0.0, 0.0, 0.0], "rot_rad": [0.0, 0.0, 0.0]},
                                     {"t_s": 1.0, "pos_m": [0.05, -0.02, 0.01], "rot_rad": [0.3, -0.2, 0.5]},
                                     {"t_s": 2.0, "pos_m": [0.05, 0.0, 0.0], "rot_rad": [0.6, 0.1, 0.2]}]
    sc = Scenario.model_validate(data)
    src, plain = SetpointSource(sc, "whole_body", feedforward=True), SetpointSource(sc, "whole_body")
    R0 = pin.rpy.rpyToMatrix(0.1, -0.4, 0.7)
    for s in (src, plain):
        s.anchor(np.array([0.5, 0.0, 0.6]), R0, np.zeros(3))
    h = 1e-6
    for t in (0.3, 0.77, 1.4):  # inside segments (a knot's step is not fed forward)
        sp, lo, hi = src.at(t), src.at(t - h), src.at(t + h)
        v_fd = (hi.pos_W - lo.pos_W) / (2 * h)
        w_fd = pin.log3(hi.R_WD @ lo.R_WD.T) / (2 * h)  # world angular velocity
        assert np.allclose(sp.vel_W[:3], v_fd, atol=1e-7), t
        assert np.allclose(sp.vel_W[3:], w_fd, atol=1e-6), t
        assert float(np.linalg.norm(sp.vel_W[3:])) > 0.1
        hh = 1e-3
        a_fd = (src.at(t + hh).vel_W - src.at(t - hh).vel_W) / (2 * hh)
        assert np.allclose(sp.acc_W, a_fd, atol=1e-5), t
        assert not plain.at(t).vel_W.any() and not plain.at(t).acc_W.any()
    assert not src.at(2.5).vel_W.any()  # after the last knot the pose is held


def _tracking_daemon(feedforward: bool, duration_s: float = 2.0) -> np.ndarray:
    """tcp-tracking through the daemon and pybullet (lock-step): |tcp_pos - tcp_des_pos| [m] per
    cycle from 0.75 s on (the trajectory under way)."""
    cfg = TRACKING.apply(BASE).with_overrides(
        {**LOCKSTEP_OVERRIDES, "controller.impedance.feedforward": feedforward})
    rec = MemoryRecorder()
    run = run_inprocess(cfg, TRACKING, duration_s=duration_s, recorder=rec, watchdog="off")
    assert run.summary.final_mode == "running", run.summary.safety_reasons
    cyc = [as_dict(m) for t, _lt, m in rec.messages if t.endswith("/tlm/cycle")]
    return np.array([np.linalg.norm(np.subtract(c["tcp_pos"], c["tcp_des_pos"])) for c in cyc if c["t"] >= 0.75])


def test_the_daemon_tracks_better_with_the_feedforward() -> None:
    """``impedance.feedforward: true`` (tcp-tracking's) changes what the daemon commands: the
    trajectory's ẋ_des, ẍ_des reach (12)-(14), and the emulated arm follows the moving setpoint
    more closely than with the same gains and no feed-forward (which damps ẋ, lagging behind)."""
    e_ff, e_no = _tracking_daemon(True), _tracking_daemon(False)
    # measured (2 s): RMS 4.4 mm with, 10.3 mm without; max 5.9 and 14.0 mm (the emulated arm's
    # friction and gearing are not in the model, so the feed-forward cannot cancel all the lag)
    assert e_no.max() > 5e-3  # the lag of a pure regulator on a 0.16 m/s trajectory
    assert np.sqrt(np.mean(e_ff ** 2)) < 0.6 * np.sqrt(np.mean(e_no ** 2)), (e_ff.max(), e_no.max())
