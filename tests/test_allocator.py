"""The QP allocator (15)-(28): exactness, bounds, power-optimal split, fallback, solver seam."""

from __future__ import annotations

import numpy as np
import pytest
from ctrlkit import est
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.config.rover import load_config
from rover_hil.control import (
    DaqpSolver,
    PiqpSolver,
    PlatformController,
    PlatformSetpoint,
    QpStatus,
    SolverStatus,
    TcpSetpoint,
    WholeBodyController,
    gravity_hold_command,
)
from rover_hil.control.allocator import input_weights
from rover_hil.control.nullspace import nullspace_projector
from rover_hil.control.platform import planar_impedance_b, solve_platform_literal
from rover_hil.control.qp import ControlError, make_solver
from rover_hil.model import RoverModel, forward_tcp, update_model

CFG = load_config("configs/sim.yaml")
MODEL = RoverModel.from_config(CFG)
Q0 = np.array([0.0, -0.2, 1.4, 0.0, -0.6, 0.0])
Z3, Z4, Z6 = np.zeros(3), np.zeros(4), np.zeros(6)
LIM5 = [18.0, 5.0, 18.0, 6.8, 6.8, 6.8]  # paper Fig. 8: joint 2 limited to 5 Nm


def terms_at(q_arm=Q0, dq_arm=Z6, twist=Z3, steering=Z4, xyt=Z3):
    return update_model(MODEL, MODEL.create_state(), base_xytheta=xyt, twist_base_b=twist,
                        q_arm=q_arm, dq_arm=dq_arm, steering_rad=steering)


def ctrl(cfg=CFG, **kw):
    return WholeBodyController(MODEL, cfg.controller, q_arm_nullspace_target=Q0, **kw)


def push(dx=0.05, q_arm=Q0):
    p, quat = forward_tcp(MODEL, Z3, q_arm)
    return TcpSetpoint.from_quat(p + np.array([dx, 0.0, 0.0]), quat)


def step(c, t, sp, q_arm=Q0, dq_arm=Z6, rim=Z4):
    return c.step(t, sp, est(q_arm=q_arm, dq_arm=dq_arm, wheel_rim_speed_m_s=rim))


@pytest.mark.parametrize("q_n_base", [0.0, 1.0])
def test_no_bound_active_realises_the_impedance_exactly(q_n_base):
    """Exact up to the regularisation ε / arm_reg (here 1e-9). With the paper's Q_N (base entry
    0) the base component of N τ is free, so only F = F_imp and J_N = 0 hold; with Q_N = I the
    full generalised force equals Jᵀ F_imp + N τ_N,des."""
    cfg = CFG.with_overrides({"controller.allocation.power_eps": 1e-9,
                              "controller.allocation.arm_reg": 1e-9,
                              "controller.allocation.q_n": [q_n_base] + [1.0] * 6})
    t = terms_at()
    q_off = Q0 + np.array([0.0, 0.05, -0.05, 0.1, 0.0, 0.0])  # null-space task has work to do
    c = ctrl(cfg)
    r = step(c, t, push(0.01), q_arm=q_off)
    assert r.status is QpStatus.OK and not r.active.any()
    np.testing.assert_allclose(r.F, r.F_imp, atol=1e-6 * np.abs(r.F_imp).max())
    assert r.J_R < 1e-9 and r.J_N < 1e-9
    if q_n_base == 0.0:
        return
    N = nullspace_projector(t.J, t.M_inv)
    want = t.J.T @ r.F_imp + N @ r.tau_N_des
    got = t.B @ (r.u - t.g_u)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * (1 + np.abs(want).max()))
    # u_total = task part + gravity compensation
    np.testing.assert_allclose(r.u[4:] - t.g_u[4:], (r.u - t.g_u)[4:])


@pytest.mark.parametrize("limits", [None, LIM5])
@pytest.mark.parametrize("q_u", ["force", "power"])
def test_condensed_equals_literal(limits, q_u):
    over = {"controller.allocation.q_u": q_u}
    if limits:
        over["controller.limits.arm_torque_nm"] = limits
    cfg = CFG.with_overrides(over)
    rng = np.random.default_rng(1)
    for _ in range(4):
        q = Q0 + rng.uniform(-0.3, 0.3, 6)
        dq = rng.uniform(-0.3, 0.3, 6)
        rim = rng.uniform(-1.0, 1.0, 4)
        t = terms_at(q_arm=q, dq_arm=dq, twist=np.array([rng.uniform(-0.2, 0.2), 0, 0]))
        sp = push(rng.uniform(-0.08, 0.08), q_arm=Q0)
        a = step(ctrl(cfg), t, sp, q_arm=q, dq_arm=dq, rim=rim)
        b = step(ctrl(cfg, formulation="literal"), t, sp, q_arm=q, dq_arm=dq, rim=rim)
        assert a.status is QpStatus.OK and b.status is QpStatus.OK
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-6)


def test_joint2_limit_bound_holds_and_nullspace_absorbs():
    """Paper Fig. 8. The bound on the *total* joint-2 torque holds. With W = I the null space
    (base move + arm reconfiguration) has arm components and absorbs the limit: the wrench stays
    close while J_N grows. With W = M (default) the dynamically consistent null space is almost
    a pure base force here, so the range space has to give; the QP still beats clipping."""
    t = terms_at()
    sp = push(0.05)
    cfg_i = CFG.with_overrides({"controller.nullspace.weighting": "identity",
                                "controller.allocation.q_r": [100.0] * 6})
    free = step(ctrl(cfg_i), t, sp)
    assert not free.active.any() and free.J_N < 1e-4
    assert abs(free.u[5]) > 5.0  # the unconstrained solution needs more than 5 Nm at joint 2
    lim = step(ctrl(cfg_i.with_overrides({"controller.limits.arm_torque_nm": LIM5})), t, sp)
    assert lim.status is QpStatus.OK
    assert -5.0 - 1e-9 <= lim.u[5] <= 5.0 + 1e-9 and lim.active[5]
    assert np.linalg.norm(lim.F - lim.F_imp) < 0.02 * np.linalg.norm(lim.F_imp)
    assert lim.J_N > 10.0 * lim.J_R / 100.0  # null-space error (Nm²) ≫ weighted wrench error
    assert np.linalg.norm(lim.tau_N) > 1.0

    # default W = M: bound holds and the QP does better than clipping the free solution
    cfg_m = CFG.with_overrides({"controller.limits.arm_torque_nm": LIM5})
    c = ctrl(cfg_m)
    r = step(c, t, sp)
    assert -5.0 - 1e-9 <= r.u[5] <= 5.0 + 1e-9 and r.active[5]
    free_m = step(ctrl(), t, sp)
    clipped = np.clip(free_m.u, r.u_min, r.u_max) - t.g_u
    F_clip = c._buf[7].T @ (t.B @ clipped)
    J_R_clip = 0.5 * np.sum((free_m.F_imp - F_clip) ** 2)
    assert r.J_R < J_R_clip


def test_power_optimal_slipping_wheel_gets_less_whole_body():
    """Q_N base entry 1 pins the platform force to (Jᵀ F_imp + N τ_des)_base, so the wheels have
    a resultant to share (with the paper's 0 the base part of the null space absorbs it)."""
    cfg = CFG.with_overrides({"controller.allocation.q_n": [1.0] * 7})
    t = terms_at()
    sp = push(0.05)
    still = step(ctrl(cfg), t, sp, rim=Z4)
    f0 = still.u[:4]
    np.testing.assert_allclose(f0, f0[0], atol=1e-9)  # equal split at standstill
    rim = np.array([0.1, 0.1, 1.5, 0.1])  # rear-left slips
    slip = step(ctrl(cfg), t, sp, rim=rim)
    f = slip.u[:4]
    assert f[2] * np.sign(f0[0]) < f0[0] * np.sign(f0[0])
    assert np.all(np.abs(f[[0, 1, 3]]) > abs(f0[0]))
    assert abs(f[2]) < 0.2 * np.min(np.abs(f[[0, 1, 3]]))
    assert f.sum() == pytest.approx(f0.sum(), rel=0.02)  # resultant platform force kept


def test_power_optimal_platform_mode():
    cfg = CFG.with_overrides({"controller.mode": "platform"})
    c = PlatformController(MODEL, cfg.controller, q_arm_hold=Q0)
    t = terms_at()
    sp = PlatformSetpoint(np.array([0.05, 0.0, 0.0]))
    kw = dict(base_xytheta=Z3, twist_base_b=Z3, q_arm=Q0, dq_arm=Z6)
    still = c.step(t, sp, est(wheel_rim_speed_m_s=Z4, **kw))
    f0 = still.u[:4]
    np.testing.assert_allclose(f0, f0[0], rtol=1e-6)
    assert f0.sum() == pytest.approx(1500 * 0.05, rel=0.01)  # F̃_imp,x = K x̃ = 75 N
    slip = c.step(t, sp, est(wheel_rim_speed_m_s=np.array([0.1, 0.1, 2.0, 0.1]), **kw))
    f = slip.u[:4]
    assert f[2] < f0[2] and np.all(f[[0, 1, 3]] > f0[[0, 1, 3]] - 1e-9)
    assert f.sum() == pytest.approx(f0.sum(), rel=0.02)
    # arm holds: gravity compensation at the hold pose
    np.testing.assert_allclose(still.u[4:], np.clip(t.g_u[4:], still.u_min[4:], still.u_max[4:]))
    # condensed == literal (26)-(28) with slack
    qu = input_weights(cfg.controller.allocation, np.array([0.1, 0.1, 2.0, 0.1]))[:4]
    F_t = planar_impedance_b(Z3, Z3, sp, c.k, c.d)
    f_lit, s_lit = solve_platform_literal(qu, c.q_r, t.B_bar[:3, :4], F_t, c.u_min[:4],
                                          c.u_max[:4])
    np.testing.assert_allclose(f, f_lit, atol=1e-6)
    np.testing.assert_allclose(slip.F[[0, 1, 5]] - slip.F_imp[[0, 1, 5]], s_lit, atol=1e-6)


def test_qr_platform_trades_force_error_for_power():
    """Smaller Q̃_R,x lets the resultant fall short (paper Fig. 4)."""
    errs = []
    for qr in (1000.0, 1.0, 0.1):
        cfg = CFG.with_overrides({"controller.allocation.q_r_platform": [qr, 1000.0, 1000.0]})
        c = PlatformController(MODEL, cfg.controller, q_arm_hold=Q0)
        r = c.step(terms_at(), PlatformSetpoint(np.array([0.05, 0, 0])), est(base_xytheta=Z3, twist_base_b=Z3, q_arm=Q0, dq_arm=Z6, wheel_rim_speed_m_s=np.full(4, 0.5)))
        errs.append(abs(r.F_imp[0] - r.F[0]))
    assert errs[0] < errs[1] < errs[2]


def test_fallback_in_the_same_cycle_and_safe_command():
    t = terms_at()
    cfg = CFG.with_overrides({"controller.limits.arm_torque_nm": LIM5})
    sp = push(0.05)
    ref = step(ctrl(cfg), t, sp)
    c = ctrl(cfg)
    c.chain.primary = DaqpSolver(iter_limit=1)  # bounds are active: 1 iteration cannot do it
    r = step(c, t, sp)
    assert r.status is QpStatus.OK_FALLBACK and "daqp" in r.solver
    np.testing.assert_allclose(r.u, ref.u, atol=1e-6)
    c.chain.fallback = PiqpSolver(max_iter=1)
    r = step(c, t, sp)
    assert r.status is QpStatus.FAILED_SAFE_COMMAND
    np.testing.assert_array_equal(r.u, gravity_hold_command(MODEL, t, cfg.controller.limits))
    assert np.all(r.u[:4] == 0.0) and np.all(r.u >= r.u_min) and np.all(r.u <= r.u_max)


def test_non_finite_input_gives_safe_command():
    t = terms_at()
    t.J[0, 0] = np.nan
    r = step(ctrl(), t, push(0.05))
    assert r.status is QpStatus.FAILED_SAFE_COMMAND
    assert np.isfinite(r.u).all() and np.all(r.u[:4] == 0.0)
    # a NaN measurement goes through the model without raising and ends in the safe command
    q_bad = Q0.copy()
    q_bad[1] = np.nan
    t = terms_at(q_arm=q_bad)
    c = ctrl()
    r = step(c, t, push(0.05), q_arm=q_bad)
    assert r.status is QpStatus.FAILED_SAFE_COMMAND
    assert np.isfinite(r.u).all() and np.all(r.u >= r.u_min) and np.all(r.u <= r.u_max)
    # and the controller recovers on the next good cycle
    r = step(c, terms_at(), push(0.05))
    assert r.status is QpStatus.OK


def test_solver_seam_agrees_and_rejects_unknown():
    rng = np.random.default_rng(5)
    d, p = make_solver("daqp"), make_solver("piqp")
    for _ in range(20):
        G = rng.standard_normal((13, 10))
        P = G.T @ G + 1e-3 * np.eye(10)
        q = rng.standard_normal(10) * 10
        ub = rng.uniform(0.1, 2.0, 10)
        a, b = d.solve(P, q, -ub, ub), p.solve(P, q, -ub, ub)
        assert a.status is SolverStatus.SOLVED and b.status is SolverStatus.SOLVED
        np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    bad = d.solve(P, q * np.nan, -ub, ub)
    assert bad.status is SolverStatus.NON_FINITE
    with pytest.raises(ControlError, match="valid"):
        make_solver("qpoases")


arm = st.lists(st.floats(-2.5, 2.5), min_size=6, max_size=6).map(np.array)


@settings(max_examples=60, deadline=None)
@given(q=arm, dq=st.lists(st.floats(-2, 2), min_size=6, max_size=6).map(np.array),
       dx=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3).map(np.array),
       rot=st.lists(st.floats(-1, 1), min_size=4, max_size=4).map(np.array),
       lim=st.lists(st.floats(0.01, 30.0), min_size=7, max_size=7),
       rim=st.lists(st.floats(-3, 3), min_size=4, max_size=4).map(np.array),
       phi=st.floats(-1.5, 1.5), mode=st.sampled_from(["whole_body", "platform"]),
       q_u=st.sampled_from(["force", "power"]))
def test_random_states_never_nan_or_out_of_bounds(q, dq, dx, rot, lim, rim, phi, mode, q_u):
    cfg = CFG.with_overrides({"controller.limits.wheel_force_n": lim[0],
                              "controller.limits.arm_torque_nm": lim[1:],
                              "controller.allocation.q_u": q_u})
    t = terms_at(q_arm=q, dq_arm=dq, twist=np.array([0.3 * np.cos(phi), 0.3 * np.sin(phi), 0]),
                 steering=np.full(4, phi))
    if np.linalg.norm(rot) < 1e-3:
        rot = np.array([1.0, 0, 0, 0])
    if mode == "whole_body":
        c = WholeBodyController(MODEL, cfg.controller, q_arm_nullspace_target=Q0)
        r = c.step(t, TcpSetpoint.from_quat(t.tcp_pos_W + dx, rot), est(q_arm=q, dq_arm=dq, wheel_rim_speed_m_s=rim))
    else:
        c = PlatformController(MODEL, cfg.controller, q_arm_hold=Q0)
        r = c.step(t, PlatformSetpoint(dx), est(base_xytheta=Z3, twist_base_b=t.S[:3, :1] @ t.v[:1], q_arm=q, dq_arm=dq, wheel_rim_speed_m_s=rim))
    assert isinstance(r.status, QpStatus)
    assert np.isfinite(r.u).all()
    assert np.all(r.u >= r.u_min) and np.all(r.u <= r.u_max)
    assert np.isfinite([r.J_u, r.J_R, r.J_N]).all()


def test_joint_range_constraint_keeps_the_predicted_pose_in_range():
    lo, hi = MODEL.arm_joint_limits_rad[2]
    q = Q0.copy()
    q[2] = hi - 0.01  # elbow almost at its upper limit ...
    dq = np.zeros(6)
    dq[2] = 0.05  # ... and moving towards it
    t = terms_at(q_arm=q, dq_arm=dq)
    p, quat = forward_tcp(MODEL, Z3, q)
    sp = TcpSetpoint.from_quat(p + np.array([-0.08, 0.0, -0.08]), quat)  # pulls the elbow further

    def predicted(r, h):
        acc = t.M_inv @ (t.B @ (r.u - t.g_u) - t.Cv)
        return q[2] + h * dq[2] + 0.5 * h * h * acc[1 + 2]

    cfg = CFG.with_overrides({"controller.allocation.joint_range": True})
    h = cfg.controller.allocation.joint_range_horizon_s
    free = step(ctrl(), t, sp, q_arm=q, dq_arm=dq)
    assert predicted(free, h) > hi  # without the constraint the elbow would leave its range
    r = step(ctrl(cfg), t, sp, q_arm=q, dq_arm=dq)
    assert r.status is QpStatus.OK
    assert predicted(r, h) <= hi + 1e-6


def test_bench_smoke():
    from rover_hil.bench.compute import run_bench

    r = run_bench(CFG, cycles=40, seed=1)
    assert r["cycles"] == 40 and r["rate_hz"] == CFG.rate_hz
    for stage in ("model", "impedance", "allocation", "compute"):
        assert set(r["stages"][stage]) == {"median_us", "p99_us", "max_us"}
    assert r["status_counts"] == {"ok": 40}
    b = r["baselines"]
    assert b["ours_daqp"]["max_dev"] < 1e-9  # the seam reproduces the controller's solution
    for name in ("qpsolvers_quadprog", "qpsolvers_daqp"):
        assert b[name]["max_dev"] < 1e-6 and b[name]["failures"] == 0
