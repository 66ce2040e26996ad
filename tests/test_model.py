"""rover_hil.model: Jacobians against finite differences, constraints, reduced dynamics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.config.rover import load_config
from rover_hil.errors import ModelError
from rover_hil.model import (
    RoverModel,
    constraint_matrix,
    feasible_base_twist,
    forward_tcp,
    input_matrix_bar,
    null_space_basis,
    update_model,
)

CFG = load_config("configs/sim.yaml")
MODEL = RoverModel.from_config(CFG)
Q_ARM0 = np.array([0.0, 0.3, 0.5, 0.0, 0.4, 0.0])

angles = st.floats(-1.5, 1.5)
arm = st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6).map(np.array)
vel = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(np.array)


def _icr_steering(c: np.ndarray) -> np.ndarray:
    """Steering angles whose rolling directions are all perpendicular to (p_i - c)."""
    p = MODEL.wheel_positions_m
    d = p - c
    phi = np.arctan2(d[:, 0], -d[:, 1])
    return (phi + np.pi / 2) % np.pi - np.pi / 2  # into [-pi/2, pi/2)


Z3, Z4, Z6 = np.zeros(3), np.zeros(4), np.zeros(6)


def _update(state, steering=Z4, q_arm=Q_ARM0, dq_arm=Z6, xyt=Z3, twist=Z3):
    return update_model(MODEL, state, base_xytheta=xyt, twist_base_b=twist, q_arm=q_arm,
                        dq_arm=dq_arm, steering_rad=steering)


def test_geometry_from_urdf():
    assert MODEL.n_bar == 9 and MODEL.m == 10 and MODEL.n == 7
    assert MODEL.pin_model.nq == 10 and MODEL.pin_model.nv == 9
    assert MODEL.wheel_radius_m == pytest.approx(0.10)
    assert MODEL.base_height_m == pytest.approx(0.35)
    np.testing.assert_allclose(MODEL.wheel_positions_m,
                               [[0.35, 0.30], [0.35, -0.30], [-0.35, 0.30], [-0.35, -0.30]])
    assert MODEL.arm_effort_limits_nm[1] == pytest.approx(18.0)


def test_bad_frame_and_steering_raise():
    with pytest.raises(ModelError, match="tcp_frame"):
        RoverModel(CFG.urdf_path, tcp_frame="nope")
    with pytest.raises(ModelError, match="4 entries"):
        RoverModel(CFG.urdf_path, steering_rad=(0.0, 0.0))


def test_parallel_wheels_s_is_ex_exactly():
    a_red, s_base = null_space_basis(constraint_matrix(MODEL.wheel_positions_m, np.zeros(4)))
    assert a_red.shape == (2, 3)
    np.testing.assert_array_equal(s_base[:, 0], [1.0, 0.0, 0.0])
    phi = 0.4
    _, s_base = null_space_basis(constraint_matrix(MODEL.wheel_positions_m, np.full(4, phi)))
    np.testing.assert_allclose(s_base[:, 0], [np.cos(phi), np.sin(phi), 0.0], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(-5, 5), cy=st.floats(-5, 5))
def test_icr_steering_constraints(cx, cy):
    c = np.array([cx, cy])
    if np.min(np.linalg.norm(MODEL.wheel_positions_m - c, axis=1)) < 0.05:
        return  # ICR on a wheel: that wheel's direction is undefined
    steer = _icr_steering(c)
    state = MODEL.create_state()
    t = _update(state, steering=steer)
    assert t.n == 7
    assert t.A.shape == (2, 9) and np.linalg.matrix_rank(t.A) == 2
    np.testing.assert_allclose(t.A @ t.S, 0.0, atol=1e-10)
    assert np.linalg.matrix_rank(t.S) == 7
    np.testing.assert_allclose(t.S.T @ t.S, np.eye(7), atol=1e-10)
    # the base direction is the rotation about c: twist ∝ (c_y, -c_x, 1)
    sb = t.S[:3, 0]
    expect = np.array([cy, -cx, 1.0])
    expect /= np.linalg.norm(expect)
    assert abs(abs(sb @ expect) - 1.0) < 1e-9


def test_generic_steering_locks_the_base():
    steer = np.array([0.3, -0.2, 0.9, 0.1])
    t = _update(MODEL.create_state(), steering=steer)
    assert t.n == 6 and t.A.shape == (3, 9)
    np.testing.assert_allclose(t.A @ t.S, 0.0, atol=1e-10)
    np.testing.assert_allclose(t.S[:3], 0.0)


@settings(max_examples=40, deadline=None)
@given(q=arm, dq=vel, th=st.floats(-3, 3), phi=angles)
def test_inertia_spd_and_reduction(q, dq, th, phi):
    state = MODEL.create_state()
    t = _update(state, steering=np.full(4, phi), q_arm=q, dq_arm=dq, xyt=np.array([0.1, -0.2, th]),
                twist=np.array([0.3, 0.0, 0.0]))
    np.testing.assert_array_equal(t.M, t.M.T)
    assert np.all(np.linalg.eigvalsh(t.M) > 0)
    np.testing.assert_allclose(t.M, t.S.T @ t.M_bar @ t.S, atol=1e-12)
    np.testing.assert_allclose(t.M_inv @ t.M, np.eye(t.n), atol=1e-8)
    np.testing.assert_allclose(t.B, t.S.T @ t.B_bar, atol=1e-14)
    np.testing.assert_allclose(t.J, t.J_bar @ t.S, atol=1e-14)
    np.testing.assert_allclose(t.tcp_twist_W, t.J @ t.v, atol=1e-12)
    # C̄ż + ḡ must match pinocchio's RNEA with zero acceleration
    zd = t.S @ t.v
    tau0 = pin.rnea(MODEL.pin_model, MODEL.pin_model.createData(), t.q, zd, np.zeros(9))
    np.testing.assert_allclose(t.Cv + t.g, t.S.T @ tau0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(q=arm, th=st.floats(-3, 3))
def test_tcp_jacobian_matches_finite_differences(q, th):
    state = MODEL.create_state()
    xyt = np.array([0.4, -0.3, th])
    t = _update(state, q_arm=q, xyt=xyt)
    pm = MODEL.pin_model
    d = pm.createData()
    h = 1e-6
    for k in range(9):
        dz = np.zeros(9)
        dz[k] = h
        qp = pin.integrate(pm, t.q, dz)
        qm = pin.integrate(pm, t.q, -dz)
        pin.framesForwardKinematics(pm, d, qp)
        Xp = d.oMf[MODEL.tcp_frame_id].copy()
        pin.framesForwardKinematics(pm, d, qm)
        Xm = d.oMf[MODEL.tcp_frame_id].copy()
        dp = (Xp.translation - Xm.translation) / (2 * h)
        w = pin.log3(Xp.rotation @ Xm.rotation.T) / (2 * h)  # world-frame angular rate
        np.testing.assert_allclose(t.J_bar[:3, k], dp, atol=1e-6)
        np.testing.assert_allclose(t.J_bar[3:, k], w, atol=1e-6)


def test_tcp_pose_matches_forward_tcp_and_height():
    t = _update(MODEL.create_state(), q_arm=np.zeros(6), xyt=np.array([1.0, 2.0, 0.5]))
    pos, quat = forward_tcp(MODEL, np.array([1.0, 2.0, 0.5]), np.zeros(6))
    np.testing.assert_allclose(t.tcp_pos_W, pos, atol=1e-12)
    # arm straight up: mount 0.10 above base centre + link offsets + tcp offset
    assert pos[2] == pytest.approx(0.35 + 0.10 + 0.15 + 0.41 + 0.21 + 0.10 + 0.10 + 0.16)
    R = pin.Quaternion(quat[0], quat[1], quat[2], quat[3]).toRotationMatrix()
    np.testing.assert_allclose(R, t.R_WT, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(phi=st.lists(angles, min_size=4, max_size=4).map(np.array),
       u=st.lists(st.floats(-100, 100), min_size=10, max_size=10).map(np.array),
       tw=st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array))
def test_b_bar_virtual_work(phi, u, tw):
    """ż · B̄u equals the power of the wheel forces at the contact points plus arm power."""
    bb = input_matrix_bar(MODEL.wheel_positions_m, phi)
    zd = np.concatenate([tw, np.linspace(-0.5, 0.5, 6)])
    a, b = MODEL.wheel_positions_m.T
    v_contact = np.column_stack((tw[0] - tw[2] * b, tw[1] + tw[2] * a))
    e = np.column_stack((np.cos(phi), np.sin(phi)))
    power = np.sum(u[:4] * np.sum(e * v_contact, axis=1)) + u[4:] @ zd[3:]
    assert zd @ bb @ u == pytest.approx(power, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(-5, 5), cy=st.floats(-5, 5), w=st.floats(-1, 1))
def test_feasible_base_twist_roundtrip(cx, cy, w):
    c = np.array([cx, cy])
    if np.min(np.linalg.norm(MODEL.wheel_positions_m - c, axis=1)) < 0.05:
        return
    steer = _icr_steering(c)
    _, s_base = null_space_basis(constraint_matrix(MODEL.wheel_positions_m, steer))
    twist = s_base[:, 0] * w
    bb = input_matrix_bar(MODEL.wheel_positions_m, steer)[:3, :4]
    rim = bb.T @ twist
    np.testing.assert_allclose(feasible_base_twist(MODEL, steer, rim), twist, atol=1e-10)


def test_terms_are_reused_views():
    state = MODEL.create_state()
    t1 = _update(state)
    t2 = _update(state, q_arm=np.zeros(6))
    assert t1 is t2  # same buffers: no allocation per cycle
    t3 = _update(state, steering=np.full(4, 0.2))
    assert t3.n == 7
    np.testing.assert_allclose(t3.S[:3, 0], [np.cos(0.2), np.sin(0.2), 0.0], atol=1e-12)


def test_noisy_steering_keeps_one_feasible_direction_and_the_cache():
    rng = np.random.default_rng(0)
    state = MODEL.create_state()
    t = _update(state, steering=np.zeros(4))
    S0 = t.S.copy()
    for _ in range(20):  # encoder noise well below the rebuild tolerance: nothing is rebuilt
        t = _update(state, steering=rng.normal(0.0, 1e-4, 4))
        np.testing.assert_array_equal(t.S, S0)
        np.testing.assert_array_equal(t.steering_rad, np.zeros(4))
    noisy = np.array([0.004, -0.003, 0.002, 0.0])  # beyond the tolerance, no exact common ICR
    t = _update(state, steering=noisy)
    np.testing.assert_array_equal(t.steering_rad, noisy)
    assert t.n == 7  # still one feasible base direction (the least-squares one) ...
    assert abs(t.S[0, 0]) > 0.999  # ... close to e_x
    assert np.abs(t.A @ t.S).max() < 1e-2
