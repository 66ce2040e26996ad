"""Paper Fig. 8 (joint 2 limited to 5 Nm, Q_N = 0.1): a pure-maths closed loop that catches the
divergence once the bound becomes active.

The plant is the controller's own reduced model (pinocchio, n = 7: base x + 6 arm joints) with
the emulator's unmodelled terms (arm viscous damping 1.5 Nms/rad, wheel Coulomb friction 0.2 Nm
per wheel), integrated semi-implicitly at 1 ms under the real WholeBodyController (daqp) at
250 Hz. A user pushes the TCP along +x and then pulls it (half-sines, as the scenario
``torque-limit``). It reproduces the daemon/pybullet figures (15 N: |u_2| max 4.82 Nm, TCP
deviation 33 mm; 18 N with Q_R = I: diverges).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ctrlkit import est

from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.control import TcpSetpoint, WholeBodyController
from rover_hil.control.whole_body import wrench_error_weights
from rover_hil.model import RoverModel, forward_tcp, update_model

CFG = load_config("configs/sim.yaml")
MODEL = RoverModel.from_config(CFG)
Q_ARM0 = np.array([0.0, -0.35, 1.9, 0.0, 1.0, 0.0])  # the scenario's initial arm pose, rad
ARM_DAMPING_NMS_RAD = 1.5  # sim_backend.physics.SimParams defaults
WHEEL_FRICTION_NM = 0.2


def _controller(q_r: tuple[float, ...]) -> WholeBodyController:
    c = CFG.controller
    c = c.model_copy(update={
        "limits": c.limits.model_copy(update={"arm_torque_nm": (18.0, 5.0, 18.0, 6.8, 6.8, 6.8)}),
        "allocation": c.allocation.model_copy(update={"q_n": (0.1,) * 7, "q_r": tuple(q_r)}),
    })
    return WholeBodyController(MODEL, c, q_arm_nullspace_target=Q_ARM0)


def _closed_loop(q_r: tuple[float, ...], push_n: float, pull_n: float,
                 duration_s: float = 8.0) -> dict[str, np.ndarray]:
    """Run the loop; returns t (k,) s, base_x (k,) m, tcp_err (k,) m, u (k, 10)."""
    wb = _controller(q_r)
    st = MODEL.create_state()
    p0, quat0 = forward_tcp(MODEL, np.zeros(3), Q_ARM0)
    sp = TcpSetpoint.from_quat(p0, quat0)
    x, vb, q, dq = 0.0, 0.0, Q_ARM0.copy(), np.zeros(6)
    h, sub = 0.001, 4
    fc = 4 * WHEEL_FRICTION_NM / MODEL.wheel_radius_m  # N on the base
    damp = np.diag([0.0] + [ARM_DAMPING_NMS_RAD] * 6)
    out: dict[str, list] = {"t": [], "base_x": [], "tcp_err": [], "u": []}

    def terms():
        return update_model(MODEL, st, base_xytheta=np.array([x, 0.0, 0.0]),
                            twist_base_b=np.array([vb, 0.0, 0.0]), q_arm=q, dq_arm=dq,
                            steering_rad=np.zeros(4))

    for k in range(int(duration_s * 250)):
        t = k * h * sub
        tm = terms()
        r = wb.step(tm, sp, est(q_arm=q, dq_arm=dq, wheel_rim_speed_m_s=np.full(4, vb)))
        out["t"].append(t)
        out["base_x"].append(x)
        out["tcp_err"].append(float(np.linalg.norm(tm.tcp_pos_W - p0)))
        out["u"].append(r.u.copy())
        for s in range(sub):
            ts = t + s * h
            fx = 0.0
            if 1.0 <= ts < 4.0:
                fx = push_n * math.sin(math.pi * (ts - 1.0) / 3.0)
            elif 4.0 <= ts < 6.0:
                fx = -pull_n * math.sin(math.pi * (ts - 4.0) / 2.0)
            if s:
                tm = terms()
            v = np.concatenate([[vb], dq])
            rhs = tm.B @ r.u - tm.Cv - tm.g + tm.J[0] * fx
            rhs[0] -= fc * math.tanh(vb / 0.005)
            v = np.linalg.solve(tm.M + h * damp, tm.M @ v + h * rhs)  # implicit arm damping
            vb, dq = float(v[0]), v[1:]
            x += h * vb
            q = q + h * dq
        if not math.isfinite(x) or abs(x) > 3.0:
            break
    return {key: np.asarray(val) for key, val in out.items()}


def _bound_active_s(res: dict[str, np.ndarray], t0: float, t1: float) -> float:
    t = res["t"]
    sel = (t >= t0) & (t < t1)
    return float(np.sum(np.abs(res["u"][sel, 5]) >= 5.0 - 1e-6)) * 0.004


def test_scenario_uses_the_stiffness_consistent_wrench_weights():
    sc = load_scenario("torque-limit")
    cfg = CFG.with_overrides(dict(sc.config_overrides))
    k = np.array([cfg.controller.impedance.stiffness_trans_n_m] * 3
                 + [cfg.controller.impedance.stiffness_rot_nm_rad] * 3)
    np.testing.assert_allclose(cfg.controller.allocation.q_r, wrench_error_weights((1.0,) * 6, k))
    assert cfg.controller.limits.arm_torque_nm[1] == 5.0


def test_wrench_error_weights_compare_errors_by_spring_energy():
    k = np.array([450.0] * 3 + [12.5] * 3)
    w = wrench_error_weights((1.0,) * 6, k)
    np.testing.assert_allclose(w, [1, 1, 1, 36, 36, 36])
    dF = np.array([3.0, -1.0, 2.0, 0.5, -0.2, 0.1])
    # J_R = k_ref · ½ δFᵀ K⁻¹ δF (spring energy of the error, J)
    assert 0.5 * dF @ (w * dF) == pytest.approx(450.0 * 0.5 * dF @ (dF / k))


def test_bound_active_in_the_push_converges_with_stiffness_consistent_q_r():
    k = np.array([450.0] * 3 + [12.5] * 3)
    res = _closed_loop(tuple(wrench_error_weights((1.0,) * 6, k)), push_n=18.0, pull_n=18.0)
    assert res["t"][-1] > 7.9  # ran to the end
    assert _bound_active_s(res, 1.0, 4.0) > 0.5  # the joint-2 bound is really active
    assert np.abs(res["base_x"]).max() < 0.15  # the platform is not driven away
    assert res["tcp_err"].max() < 0.15  # yields under the push (the bound cannot hold it) ...
    assert res["tcp_err"][-1] < 0.005  # ... and converges after the interaction


def test_raw_unit_q_r_diverges_once_the_bound_is_active():
    """The mechanism: with Q_R = I a moment error is 36x cheaper per pose error than a force
    error, so the bound is met by dropping the TCP moment; the orientation goes limp, the wrist
    turns > 1 rad, the null-space joint springs (W = M: the base direction) drive the platform."""
    res = _closed_loop((1.0,) * 6, push_n=18.0, pull_n=18.0)
    assert res["tcp_err"].max() > 0.5 or abs(res["base_x"]).max() > 0.5
