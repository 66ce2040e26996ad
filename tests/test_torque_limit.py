"""Paper Fig. 8 (joint 2 limited to 5 Nm, Q_N = 0.1): why the paper's Q_R = I diverges here.

The plant of the closed loops is the controller's own reduced model (pinocchio, n = 7: base x +
6 arm joints) with the emulator's unmodelled terms (arm viscous damping 1.5 Nms/rad, wheel Coulomb
friction 0.2 Nm per wheel), integrated semi-implicitly at 1 ms under the real WholeBodyController
(daqp) at 250 Hz. A user pushes the TCP along +x and then pulls it (half-sines, as the scenario
``torque-limit``).

The mechanism, isolated here (docs/experiments.md, Findings):

1. With W = M and parallel wheels the one null-space direction is almost a pure base force (its
   joint-2 entry is 0.001 Nm per N), so an active joint-2 bound cannot be taken by the null space:
   the bound fixes J_2ᵀF and the QP returns F = P F_imp + c, the projection of F_imp onto that
   hyperplane in the Q_R metric (δF ∥ Q_R⁻¹ J_2).
2. The commanded stiffness is then K_eff = -∂F/∂x̃ = P K. It is symmetric (a spring with a
   potential: passive) iff Q_R⁻¹ J_2 ∥ K J_2, i.e. Q_R ∝ K⁻¹ (``wrench_error_weights``). With
   the raw Q_R = I it is not: a circulatory field whose symmetric part is indefinite, and the
   wrench error feeds energy in through the TCP moment (ωᵀ(M − M_imp) > 0) until the run diverges.
3. It is the metric, not the size of Q_R against Q_N and Q_u: 36·I diverges like I, and
   diag(1, 1, 1, 36, 36, 36)/36 converges like diag(1, 1, 1, 36, 36, 36); Q_R = I converges when
   the rotational stiffness is made numerically equal to the translational one (Q_R = I is then
   ∝ K⁻¹), and without the bound.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from ctrlkit import est

from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.control import TcpSetpoint, WholeBodyController
from rover_hil.control.whole_body import wrench_error_weights
from rover_hil.model import ModelTerms, RoverModel, forward_tcp, update_model

CFG = load_config("configs/sim.yaml")
MODEL = RoverModel.from_config(CFG)
Q_ARM0 = np.array([0.0, -0.35, 1.9, 0.0, 1.0, 0.0])  # the scenario's initial arm pose, rad
ARM_DAMPING_NMS_RAD = 1.5  # sim_backend.physics.SimParams defaults
WHEEL_FRICTION_NM = 0.2
K_PAPER = np.array([450.0] * 3 + [12.5] * 3)  # the paper's stiffness, N/m ×3, Nm/rad ×3
Q_R_RAW = (1.0,) * 6  # the paper's Q_R = I on [N; Nm]
Q_R_SPRING = tuple(wrench_error_weights((1.0,) * 6, K_PAPER))  # [1, 1, 1, 36, 36, 36]
PERIOD_S = 0.004


def _controller(q_r: tuple[float, ...], *, weighting: str = "dynamic", limit_2_nm: float = 5.0,
                k_rot: float | None = None) -> WholeBodyController:
    """The torque-limit controller: joint 2 bounded to ``limit_2_nm``, Q_N = 0.1 I, ``q_r``;
    ``weighting`` the null-space W ('dynamic': M, 'identity': I); ``k_rot`` replaces the
    rotational stiffness (Nm/rad)."""
    c = CFG.controller
    upd: dict[str, Any] = {
        "limits": c.limits.model_copy(update={"arm_torque_nm": (18.0, limit_2_nm, 18.0, 6.8, 6.8, 6.8)}),
        "allocation": c.allocation.model_copy(update={"q_n": (0.1,) * 7, "q_r": tuple(q_r)}),
        "nullspace": c.nullspace.model_copy(update={"weighting": weighting}),
    }
    if k_rot is not None:
        upd["impedance"] = c.impedance.model_copy(update={"stiffness_rot_nm_rad": k_rot})
    return WholeBodyController(MODEL, c.model_copy(update=upd), q_arm_nullspace_target=Q_ARM0)


def _setpoint() -> TcpSetpoint:
    p0, quat0 = forward_tcp(MODEL, np.zeros(3), Q_ARM0)
    return TcpSetpoint.from_quat(p0, quat0)


def _closed_loop(wb: WholeBodyController, push_n: float, pull_n: float,
                 duration_s: float = 8.0) -> dict[str, np.ndarray]:
    """Run the loop. Returns per control cycle (k samples): t (k,) s, base_x (k,) m, tcp_err (k,) m,
    u (k, 10), q_arm (k, 6) rad, dq_arm (k, 6) rad/s, base_v (k,) m/s, and the power of the wrench
    error ẋᵀ(F − F_imp) split into p_trans (k,) W (force · TCP velocity) and p_rot (k,) W
    (moment · TCP angular velocity)."""
    st = MODEL.create_state()
    sp = _setpoint()
    x, vb, q, dq = 0.0, 0.0, Q_ARM0.copy(), np.zeros(6)
    h, sub = 0.001, 4
    fc = 4 * WHEEL_FRICTION_NM / MODEL.wheel_radius_m  # N on the base
    damp = np.diag([0.0] + [ARM_DAMPING_NMS_RAD] * 6)
    out: dict[str, list] = {k: [] for k in ("t", "base_x", "tcp_err", "u", "q_arm", "dq_arm",
                                            "base_v", "p_trans", "p_rot")}

    def terms() -> ModelTerms:
        return update_model(MODEL, st, base_xytheta=np.array([x, 0.0, 0.0]),
                            twist_base_b=np.array([vb, 0.0, 0.0]), q_arm=q, dq_arm=dq,
                            steering_rad=np.zeros(4))

    for k in range(int(duration_s * 250)):
        t = k * h * sub
        tm = terms()
        r = wb.step(tm, sp, est(q_arm=q, dq_arm=dq, wheel_rim_speed_m_s=np.full(4, vb)))
        dF = r.F - r.F_imp
        tw = tm.tcp_twist_W
        for key, val in (("t", t), ("base_x", x), ("tcp_err", float(np.linalg.norm(tm.tcp_pos_W - sp.pos_W))),
                         ("u", r.u.copy()), ("q_arm", q.copy()), ("dq_arm", dq.copy()), ("base_v", vb),
                         ("p_trans", float(tw[:3] @ dF[:3])), ("p_rot", float(tw[3:] @ dF[3:]))):
            out[key].append(val)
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


def _bound_active(res: dict[str, np.ndarray]) -> np.ndarray:
    return np.abs(res["u"][:, 5]) >= 5.0 - 1e-6


def _bound_active_s(res: dict[str, np.ndarray], t0: float, t1: float) -> float:
    t = res["t"]
    sel = (t >= t0) & (t < t1)
    return float(np.sum(_bound_active(res)[sel])) * PERIOD_S


def _diverged(res: dict[str, np.ndarray]) -> bool:
    return bool(res["tcp_err"].max() > 0.5 or np.abs(res["base_x"]).max() > 0.5)


def _wrench_error_energy_j(res: dict[str, np.ndarray], t0: float, t1: float) -> tuple[float, float]:
    """(∫ ẋ_transᵀ δf dt, ∫ ωᵀ δm dt) over [t0, t1) s, J: the energy the wrench error fed in."""
    sel = (res["t"] >= t0) & (res["t"] < t1)
    return float(res["p_trans"][sel].sum() * PERIOD_S), float(res["p_rot"][sel].sum() * PERIOD_S)


@pytest.fixture(scope="module")
def spring_run() -> dict[str, np.ndarray]:
    """18 N push and pull with the stiffness-consistent Q_R (converges)."""
    return _closed_loop(_controller(Q_R_SPRING), push_n=18.0, pull_n=18.0)


@pytest.fixture(scope="module")
def raw_run() -> dict[str, np.ndarray]:
    """18 N push and pull with the paper's Q_R = I (diverges)."""
    return _closed_loop(_controller(Q_R_RAW), push_n=18.0, pull_n=18.0)


# ------------------------------------------------------------------------------ the weights
def test_scenario_uses_the_stiffness_consistent_wrench_weights() -> None:
    sc = load_scenario("torque-limit")
    cfg = CFG.with_overrides(dict(sc.config_overrides))
    k = np.array([cfg.controller.impedance.stiffness_trans_n_m] * 3
                 + [cfg.controller.impedance.stiffness_rot_nm_rad] * 3)
    np.testing.assert_allclose(cfg.controller.allocation.q_r, wrench_error_weights((1.0,) * 6, k))
    assert cfg.controller.limits.arm_torque_nm[1] == 5.0
    paper = CFG.with_overrides(dict(load_scenario("torque-limit-paper-weights").config_overrides))
    assert paper.controller.allocation.q_r == Q_R_RAW  # the paper's weights, ...
    assert paper.controller.allocation.q_n == (0.1,) * 7
    assert paper.controller.limits == cfg.controller.limits  # ... all else as torque-limit
    assert load_scenario("torque-limit-paper-weights").wrenches == sc.wrenches


def test_wrench_error_weights_compare_errors_by_spring_energy() -> None:
    w = wrench_error_weights((1.0,) * 6, K_PAPER)
    np.testing.assert_allclose(w, [1, 1, 1, 36, 36, 36])
    dF = np.array([3.0, -1.0, 2.0, 0.5, -0.2, 0.1])
    # J_R = k_ref · ½ δFᵀ K⁻¹ δF (spring energy of the error, J)
    assert 0.5 * dF @ (w * dF) == pytest.approx(450.0 * 0.5 * dF @ (dF / K_PAPER))


# ------------------------------------------------------------------------------ the mechanism
def _terms_at(st: Any, q_arm: np.ndarray, dq_arm: np.ndarray, base_x: float, base_v: float) -> ModelTerms:
    return update_model(MODEL, st, base_xytheta=np.array([base_x, 0.0, 0.0]),
                        twist_base_b=np.array([base_v, 0.0, 0.0]), q_arm=q_arm, dq_arm=dq_arm,
                        steering_rad=np.zeros(4))


def _commanded_stiffness(wb: WholeBodyController, tm: ModelTerms, q_arm: np.ndarray,
                         dq_arm: np.ndarray, base_v: float) -> tuple[np.ndarray, bool]:
    """K_eff = -∂F/∂x̃ (6, 6) [N/m, N/rad; Nm/m, Nm/rad] of the QP's wrench F (the one the
    actuators make, (23)) at the state ``tm`` (setpoint: the initial TCP pose), by central
    differences of the pose error x̃ (1e-5 m / rad, made by moving the setpoint; the twist term
    of (12) is held); and whether joint 2 was at its bound in all 13 solves."""
    sp0 = _setpoint()
    e = est(q_arm=q_arm, dq_arm=dq_arm, wheel_rim_speed_m_s=np.full(4, base_v))

    def wrench(dx: np.ndarray) -> tuple[np.ndarray, bool]:
        """F (6,) with the pose error x̃ + dx, and whether joint 2 is at its bound."""
        sp = TcpSetpoint(pos_W=sp0.pos_W - dx[:3], R_WD=pin.exp3(-dx[3:]) @ sp0.R_WD)
        r = wb.step(tm, sp, e)
        return r.F.copy(), bool(r.active[5])

    h = 1e-5
    K = np.zeros((6, 6))
    _, act = wrench(np.zeros(6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        (fp, ap), (fm, am) = wrench(d), wrench(-d)
        act = act and ap and am
        K[:, i] = -(fp - fm) / (2 * h)
    return K, act


def _skew_ratio(K: np.ndarray) -> float:
    """‖K − Kᵀ‖ / ‖K + Kᵀ‖: 0 for a spring with a potential."""
    return float(np.linalg.norm(K - K.T) / np.linalg.norm(K + K.T))


def test_with_w_m_the_null_space_has_no_joint_2_room() -> None:
    """The one null-space direction of (20) with W = M: ≈ a pure base force (34 kg base, 3.5 kg
    arm). With W = I it has large arm entries (joint 2 and 3, as the paper's Fig. 8 shows)."""
    st = MODEL.create_state()
    tm = _terms_at(st, Q_ARM0, np.zeros(6), 0.0, 0.0)
    for W_inv, joint2_per_base_max, joint2_per_base_min in ((tm.M_inv, 0.01, 0.0),
                                                            (np.eye(tm.n), np.inf, 1.0)):
        T = np.linalg.solve(tm.J @ W_inv @ tm.J.T, tm.J @ W_inv)  # (J^{W+})ᵀ
        N = np.eye(tm.n) - tm.J.T @ T
        w, V = np.linalg.eig(N)
        d = np.real(V[:, int(np.argmax(np.abs(w)))])
        assert np.sum(np.abs(w) > 1e-9) == 1  # one null-space direction: n - 6 = 1
        ratio = abs(d[2]) / abs(d[0])  # joint-2 torque per base force, Nm/N
        assert joint2_per_base_min <= ratio <= joint2_per_base_max


def test_active_bound_with_raw_q_r_commands_a_non_conservative_spring(
        spring_run: dict[str, np.ndarray]) -> None:
    """At the recorded states of the push where joint 2 sits at its bound: with Q_R = I the
    wrench the QP makes has a non-symmetric stiffness with an indefinite symmetric part (no
    potential: the loop is not passive); with Q_R ∝ K⁻¹ it is symmetric and positive
    semi-definite (a spring: passive). Before the bound is met both are K itself."""
    res = spring_run
    t = res["t"]
    act = np.nonzero(_bound_active(res) & (t < 4.0))[0]
    assert act.size > 100
    picks = act[:: max(1, act.size // 8)][:8]
    free = int(np.nonzero(t >= 1.2)[0][0])  # pushed, bound not yet met
    assert not _bound_active(res)[free]
    raw, spring = _controller(Q_R_RAW), _controller(Q_R_SPRING)
    st = MODEL.create_state()
    for k in [free, *picks]:
        q, dq, vb = res["q_arm"][k], res["dq_arm"][k], float(res["base_v"][k])
        tm = _terms_at(st, q, dq, float(res["base_x"][k]), vb)
        K_raw, act_raw = _commanded_stiffness(raw, tm, q, dq, vb)
        K_spr, act_spr = _commanded_stiffness(spring, tm, q, dq, vb)
        if k == free:
            assert not act_raw and not act_spr
            for K in (K_raw, K_spr):  # the bound inactive: F = F_imp, K_eff = K, block by block
                ref = np.diag(K_PAPER)
                np.testing.assert_allclose(K[:3, :3], ref[:3, :3], atol=0.05 * ref[0, 0])
                np.testing.assert_allclose(K[3:, 3:], ref[3:, 3:], atol=0.05 * ref[3, 3])
                np.testing.assert_allclose(K[:3, 3:], 0.0, atol=0.05 * ref[3, 3])  # (N/rad)
                np.testing.assert_allclose(K[3:, :3], 0.0, atol=0.05 * ref[3, 3])  # (Nm/m)
            continue
        assert act_raw and act_spr  # the bound is active for both at these states
        assert _skew_ratio(K_raw) > 0.05  # circulatory: no potential
        assert np.linalg.eigvalsh(0.5 * (K_raw + K_raw.T)).min() < -1.0  # indefinite, N/m-Nm/rad
        # symmetric up to the power-optimal Q_u (v² on the wheel forces also weighs the base
        # row of F): the constrained spring P K
        assert _skew_ratio(K_spr) < 0.01 and _skew_ratio(K_raw) > 10 * _skew_ratio(K_spr)
        assert np.linalg.eigvalsh(0.5 * (K_spr + K_spr.T)).min() > -1e-3 * 450


def test_the_bound_takes_the_wrench_along_q_r_inverse_j2() -> None:
    """With W = M the null space takes none of the bound: the wrench error is the KKT direction
    Q_R⁻¹ J_2 of the joint-2 row, so with Q_R = I it is mostly TCP moment (per pose error:
    δM/12.5 Nm/rad ≫ δf/450 N/m) and with Q_R ∝ K⁻¹ mostly force."""
    st = MODEL.create_state()
    tm = _terms_at(st, Q_ARM0, np.zeros(6), 0.0, 0.0)
    sp0 = _setpoint()
    sp = TcpSetpoint(pos_W=sp0.pos_W - np.array([0.06, 0.0, 0.0]), R_WD=sp0.R_WD)  # x̃ = +6 cm
    e = est(q_arm=Q_ARM0, dq_arm=np.zeros(6), wheel_rim_speed_m_s=np.zeros(4))
    J2 = tm.J[:, 2]
    shares = {}
    for q_r in (Q_R_RAW, Q_R_SPRING):
        r = _controller(q_r).step(tm, sp, e)
        assert np.nonzero(r.active)[0].tolist() == [5] and abs(r.u[5]) == pytest.approx(5.0)
        dF = r.F - r.F_imp
        d = J2 / np.asarray(q_r)
        assert abs(dF @ d) / (np.linalg.norm(dF) * np.linalg.norm(d)) > 0.99
        pose = dF / K_PAPER  # the pose error the wrench error stands for, [m; rad]
        shares[q_r] = np.linalg.norm(pose[3:]) / np.linalg.norm(pose[:3])  # rad per m
    # K⁻¹ Q_R⁻¹ J_2: with Q_R = I 100 rad per m (mostly orientation), with Q_R ∝ K⁻¹ the
    # geometry of J_2 alone, 2.8 rad per m: 36 = 450/12.5 times less
    assert shares[Q_R_RAW] > 30.0
    assert shares[Q_R_SPRING] < 5.0
    assert shares[Q_R_RAW] / shares[Q_R_SPRING] == pytest.approx(36.0, rel=0.1)
    r_id = _controller(Q_R_RAW, weighting="identity").step(tm, sp, e)
    r_m = _controller(Q_R_RAW).step(tm, sp, e)
    # with W = I the null space does take part of the bound: a smaller wrench error
    assert np.linalg.norm(r_id.F - r_id.F_imp) < 0.5 * np.linalg.norm(r_m.F - r_m.F_imp)


def test_raw_q_r_feeds_energy_in_through_the_tcp_moment_and_diverges(
        raw_run: dict[str, np.ndarray], spring_run: dict[str, np.ndarray]) -> None:
    assert _bound_active_s(raw_run, 1.0, 4.0) > 0.5
    assert _diverged(raw_run)
    e_tr, e_rot = _wrench_error_energy_j(raw_run, 1.0, 4.0)
    assert e_rot > 10.0 and abs(e_tr) < 0.2 * e_rot  # the push: energy in through the moment
    s_tr, s_rot = _wrench_error_energy_j(spring_run, 1.0, 4.0)
    assert abs(s_rot) < 1.0 and abs(s_tr) < 2.0


def test_bound_active_in_the_push_converges_with_stiffness_consistent_q_r(
        spring_run: dict[str, np.ndarray]) -> None:
    res = spring_run
    assert res["t"][-1] > 7.9  # ran to the end
    assert _bound_active_s(res, 1.0, 4.0) > 0.5  # the joint-2 bound is really active
    assert np.abs(res["base_x"]).max() < 0.15  # the platform is not driven away
    assert res["tcp_err"].max() < 0.15  # yields under the push (the bound cannot hold it) ...
    assert res["tcp_err"][-1] < 0.005  # ... and converges after the interaction


@pytest.mark.parametrize(("case", "kwargs", "diverges"), [
    ("36 I: same metric as I, task 36x heavier than Q_N", {"q_r": (36.0,) * 6}, True),
    ("diag(1,1,1,36,36,36)/36: same metric, task lighter",
     {"q_r": tuple(np.array(Q_R_SPRING) / 36.0)}, False),
    ("Q_R = I with K_rot = 450 Nm/rad: I is then ∝ K⁻¹", {"q_r": Q_R_RAW, "k_rot": 450.0}, False),
    ("Q_R = I without the bound (18 Nm)", {"q_r": Q_R_RAW, "limit_2_nm": 18.0}, False),
])
def test_it_is_the_metric_of_q_r_against_k_not_its_scale(case: str, kwargs: dict,
                                                          diverges: bool) -> None:
    res = _closed_loop(_controller(**kwargs), push_n=18.0, pull_n=18.0)
    assert _diverged(res) == diverges, case
    if not diverges:
        assert res["tcp_err"][-1] < 0.005, case
