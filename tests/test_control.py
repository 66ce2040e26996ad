"""rover_hil.control: impedance law (12)-(14), damping design, null-space projector (20)-(21)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg as sla
from ctrlkit import est
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.config.rover import load_config
from rover_hil.control import (
    ControlError,
    PlatformController,
    TcpSetpoint,
    WholeBodyController,
    make_controller,
)
from rover_hil.control.impedance import (
    DampingDesign,
    SpdSqrt,
    damping_factorization,
    rotation_error_W,
    task_space_inertia,
)
from rover_hil.control.nullspace import joint_impedance, nullspace_projector, weighted_pinv
from rover_hil.model import RoverModel, forward_tcp, update_model

CFG = load_config("configs/sim.yaml")
MODEL = RoverModel.from_config(CFG)
Q0 = np.array([0.0, -0.2, 1.4, 0.0, -0.6, 0.0])
Z3, Z4, Z6 = np.zeros(3), np.zeros(4), np.zeros(6)

arm = st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6).map(np.array)
vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).map(np.array)


def terms_at(q_arm=Q0, dq_arm=Z6, twist=Z3, steering=Z4, state=None):
    state = MODEL.create_state() if state is None else state
    return update_model(MODEL, state, base_xytheta=Z3, twist_base_b=twist, q_arm=q_arm,
                        dq_arm=dq_arm, steering_rad=steering)


def random_spd(rng, n=6, cond=1e4):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    w = np.logspace(0, np.log10(cond), n) * rng.uniform(0.5, 2.0)
    return (Q * w) @ Q.T


# --- rotation error ------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(w=vec3, axis=vec3)
def test_rotation_error_is_the_rotation_vector(w, axis):
    R_d = pin.exp3(axis)
    e = np.clip(w, -1, 1) * 2.5  # |e| < pi
    if np.linalg.norm(e) >= np.pi - 1e-3:
        return
    R = pin.exp3(e) @ R_d  # rotate R_d by e about W axes
    np.testing.assert_allclose(rotation_error_W(R, R_d), e, atol=1e-9)


# --- damping -------------------------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(lam=st.floats(1e-3, 1e3), k=st.floats(1e-2, 1e4), zeta=st.floats(0.0, 2.0))
def test_damping_1d_equals_2_zeta_sqrt_lambda_k(lam, k, zeta):
    D = DampingDesign(np.array([k]), zeta)(np.array([[lam]]))
    assert D[0, 0] == pytest.approx(2 * zeta * np.sqrt(lam * k), rel=1e-9)
    Df = damping_factorization(SpdSqrt(1)(np.array([[lam]])), np.sqrt(np.array([k])), zeta)
    assert Df[0, 0] == pytest.approx(2 * zeta * np.sqrt(lam * k), rel=1e-9)


def test_spd_sqrt_warm_started_sequence_is_exact_and_rarely_refreshes():
    rng = np.random.default_rng(3)
    A0 = random_spd(rng, cond=1e5)
    Z = rng.standard_normal((6, 6))
    sq = SpdSqrt(6)
    for i in range(400):  # a slowly varying congruence keeps A SPD (like Λ along a trajectory)
        L = np.eye(6) + 0.05 * np.sin(0.002 * i) * Z
        A = L @ A0 @ L.T
        X = sq(A)
        np.testing.assert_allclose(X, X.T, atol=1e-10 * np.abs(X).max())
        # documented bound: |X² - A|_max <= dim * rel_tol² * λ_max(A)
        np.testing.assert_allclose(X @ X, A, rtol=0, atol=6 * 1e-4 * np.linalg.eigvalsh(A)[-1])
        assert np.all(np.linalg.eigvalsh(X) > 0)
    assert sq.refreshes < 100  # the eigendecomposition is the exception, not the rule


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_spd_sqrt_cold_and_jumps(seed):
    rng = np.random.default_rng(seed)
    sq = SpdSqrt(6)
    for _ in range(3):  # unrelated matrices: every call must still be exact
        A = random_spd(rng, cond=10 ** rng.uniform(0, 6))
        X = sq(A)
        np.testing.assert_allclose(X @ X, A, rtol=0, atol=1e-8 * np.abs(A).max())


@settings(max_examples=30, deadline=None)
@given(q=arm)
def test_damping_from_task_space_inertia_is_spd(q):
    t = terms_at(q_arm=q)
    if np.linalg.matrix_rank(t.J, tol=1e-6) < 6:
        return
    Lam = task_space_inertia(t.J, t.M_inv)
    k = np.array([450.0] * 3 + [12.5] * 3)
    D = DampingDesign(k, 0.5)(Lam).copy()
    np.testing.assert_allclose(D, D.T, atol=1e-9 * np.abs(D).max())
    assert np.all(np.linalg.eigvalsh(D) > 0)
    # reference: double diagonalisation via the generalised eigenproblem K q = w Λ q
    w, Qi = sla.eigh(np.diag(k), Lam)  # Qiᵀ Λ Qi = I, Qiᵀ K Qi = diag(w)
    Q = np.linalg.inv(Qi)  # Λ = QᵀQ, K = Qᵀ diag(w) Q
    # to the warm-started square root's documented accuracy (SpdSqrt: ‖X² - A‖ <= 1e-4 λ_max(A));
    # hypothesis found a near-singular pose (q2 = 6e-5 rad, |D| 2e6) where 1e-5 was too tight
    np.testing.assert_allclose(D, 2 * 0.5 * Q.T @ np.diag(np.sqrt(w)) @ Q, rtol=1e-4,
                               atol=1e-4 * np.abs(D).max())


# --- null space ----------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(q=arm, tau=st.lists(st.floats(-10, 10), min_size=7, max_size=7).map(np.array),
       F=st.lists(st.floats(-10, 10), min_size=6, max_size=6).map(np.array))
def test_nullspace_projector_properties(q, tau, F):
    t = terms_at(q_arm=q)
    if np.linalg.cond(t.J) > 1e3:
        return
    for W_inv, dyn in ((t.M_inv, True), (np.eye(7), False)):
        N = nullspace_projector(t.J, W_inv)
        np.testing.assert_allclose(N @ N, N, atol=1e-6 * max(1.0, np.abs(N).max()))  # idempotent
        np.testing.assert_allclose(N @ (t.J.T @ F), 0.0, atol=1e-7 * (1 + np.abs(F).max()))
        Jp = weighted_pinv(t.J, W_inv)
        np.testing.assert_allclose(t.J @ Jp, np.eye(6), atol=1e-6)
        if dyn:  # dynamically consistent: no TCP acceleration from N tau (to rounding, which grows
            # with the conditioning of J and M: near-singular arm poses give cond(M) ~ 1e5)
            acc = t.J @ t.M_inv @ (N @ tau)
            rel = max(1e-8, 1e-14 * np.linalg.cond(t.J) * np.linalg.cond(t.M))
            assert np.abs(acc).max() <= rel * (1 + np.abs(t.J @ t.M_inv @ tau).max())


def test_joint_impedance():
    tau = joint_impedance(np.zeros(6), np.ones(6), np.full(6, 0.1), 20.0, 2.0, 1)
    np.testing.assert_allclose(tau, [0.0] + [20 * 0.1 - 2.0] * 6)


# --- impedance wrench inside the controller --------------------------------------------------
def _ctrl(cfg=CFG, **kw):
    return WholeBodyController(MODEL, cfg.controller, q_arm_nullspace_target=Q0, **kw)


def test_impedance_spring_translation_and_rotation():
    t = terms_at()
    p, quat = forward_tcp(MODEL, Z3, Q0)
    c = _ctrl()
    r = c.step(t, TcpSetpoint.from_quat(p + [0.02, -0.01, 0.0], quat), est(q_arm=Q0, dq_arm=Z6, wheel_rim_speed_m_s=Z4))
    np.testing.assert_allclose(r.F_imp, [9.0, -4.5, 0, 0, 0, 0], atol=1e-9)
    # desired orientation rotated +0.1 rad about world z: restoring moment +1.25 Nm about z
    R_d = pin.exp3(np.array([0, 0, 0.1])) @ t.R_WT
    qd = pin.Quaternion(R_d)
    r = c.step(t, TcpSetpoint.from_quat(p, [qd.w, qd.x, qd.y, qd.z]), est(q_arm=Q0, dq_arm=Z6, wheel_rim_speed_m_s=Z4))
    np.testing.assert_allclose(r.F_imp, [0, 0, 0, 0, 0, 1.25], atol=1e-9)


def test_impedance_damping_opposes_tcp_velocity():
    dq = np.array([0.0, 0.2, -0.1, 0.0, 0.1, 0.0])
    t = terms_at(dq_arm=dq, twist=np.array([0.1, 0, 0]))
    p = t.tcp_pos_W.copy()
    quat = pin.Quaternion(t.R_WT)
    c = _ctrl()
    r = c.step(t, TcpSetpoint.from_quat(p, [quat.w, quat.x, quat.y, quat.z]), est(q_arm=Q0, dq_arm=dq, wheel_rim_speed_m_s=Z4))
    xd = t.tcp_twist_W
    assert r.F_imp @ xd < 0  # dissipative
    np.testing.assert_allclose(r.F_imp, -c.last_D @ xd, atol=1e-9)
    Lam = task_space_inertia(t.J, t.M_inv)
    ref = DampingDesign(np.array([450.0] * 3 + [12.5] * 3), 0.5)(Lam)
    np.testing.assert_allclose(c.last_D, ref, rtol=1e-6, atol=1e-9)


def test_feedforward_adds_task_inertia_times_acceleration():
    cfg_ff = CFG.with_overrides({"controller.impedance.feedforward": True})
    t = terms_at()
    p, quat = forward_tcp(MODEL, Z3, Q0)
    acc = np.array([0.5, 0.0, -0.2, 0.0, 0.1, 0.0])
    r0 = _ctrl().step(t, TcpSetpoint.from_quat(p, quat), est(q_arm=Q0, dq_arm=Z6, wheel_rim_speed_m_s=Z4))
    r1 = _ctrl(cfg_ff).step(t, TcpSetpoint.from_quat(p, quat, acc_W=acc), est(q_arm=Q0, dq_arm=Z6, wheel_rim_speed_m_s=Z4))
    Lam = task_space_inertia(t.J, t.M_inv)
    np.testing.assert_allclose(r1.F_imp - r0.F_imp, Lam @ acc, rtol=1e-8, atol=1e-9)


def test_make_controller_by_mode_and_misuse():
    assert isinstance(make_controller(MODEL, CFG.controller, q_arm0=Q0), WholeBodyController)
    plat = CFG.with_overrides({"controller.mode": "platform"})
    assert isinstance(make_controller(MODEL, plat.controller, q_arm0=Q0), PlatformController)
    with pytest.raises(ControlError, match="6 entries"):
        WholeBodyController(MODEL, CFG.controller, q_arm_nullspace_target=np.zeros(5))
    with pytest.raises(ControlError, match="valid"):
        _ctrl(formulation="bogus")
    with pytest.raises(ControlError, match="quat_wxyz"):
        TcpSetpoint.from_quat(np.zeros(3), np.zeros(4))
