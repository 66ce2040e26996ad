"""The pybullet rover (sim_backend.physics): model agreement with pinocchio, standstill, slip,
determinism, drive behaviour (saturation, brake, implicit damping, CSP steering)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rover_hil.config.scenario import Initial, TerrainPatch, TerrainSpec
from sim_backend.physics import ExternalWrench, RoverSim, SimParams

URDF = Path(__file__).resolve().parents[1] / "configs" / "urdf" / "lru.urdf"
PERIOD_S = 0.004
ARM_BRAKED = np.array([False] * 4 + [True] * 6)


def make(terrain: TerrainSpec | None = None, **kw: object) -> RoverSim:
    return RoverSim(URDF, period_s=PERIOD_S, substeps=4, terrain=terrain, **kw)  # type: ignore[arg-type]


def rear_patch(mu: float) -> TerrainSpec:
    return TerrainSpec(default_friction=1.0,
                       patches=(TerrainPatch(x_m=(-10.0, 0.0), y_m=(-10.0, 10.0), friction=mu),))


def _pin_q(model: pin.Model, sim: RoverSim, joint_q: dict[str, float]) -> np.ndarray:
    pos, quat = sim.base_pose()
    q = pin.neutral(model)
    q[:3] = pos
    q[3:7] = quat  # pinocchio free-flyer quaternion is (x, y, z, w), like pybullet
    for name, v in joint_q.items():
        j = model.joints[model.getJointId(name)]
        if j.nq == 2:  # continuous joint: (cos, sin)
            q[j.idx_q:j.idx_q + 2] = (np.cos(v), np.sin(v))
        else:
            q[j.idx_q] = v
    return q


@pytest.mark.parametrize("seed", [0, 1])
def test_mass_matrix_and_tcp_jacobian_match_pinocchio(seed: int) -> None:
    rng = np.random.default_rng(seed)
    with make() as sim:
        names = sim.movable_joint_names()
        joint_q = {n: float(rng.uniform(-1.0, 1.0)) for n in names}
        sim.reset_joints(joint_q)
        m_pb = sim.mass_matrix()
        jl_pb, ja_pb = sim.tcp_jacobian()
        model = pin.buildModelFromUrdf(str(URDF), pin.JointModelFreeFlyer())
        data = model.createData()
        q = _pin_q(model, sim, joint_q)
        m_pin = pin.crba(model, data, q)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        j_pin = pin.computeFrameJacobian(model, data, q, model.getFrameId("tcp"),
                                         pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        cols = [model.joints[model.getJointId(n)].idx_v for n in names]
        # joint-joint block and joint columns do not depend on the base velocity convention
        np.testing.assert_allclose(m_pb[6:, 6:], m_pin[np.ix_(cols, cols)], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(jl_pb[:, 6:], j_pin[:3, cols], atol=1e-5)
        np.testing.assert_allclose(ja_pb[:, 6:], j_pin[3:, cols], atol=1e-5)
        total = pin.computeTotalMass(model)
        assert sorted(np.diag(m_pb)[:6])[-3:] == pytest.approx([total] * 3, rel=1e-6)


def test_standstill_without_torque() -> None:
    with make() as sim:
        x0 = np.array(sim.truth()["base_xytheta"])
        for _ in range(500):  # 2 s, wheels free (not braked), arm on its brakes
            sim.step(np.zeros(4), np.zeros(6), None, brake=ARM_BRAKED)
        t = sim.truth()
        assert np.abs(np.array(t["base_xytheta"]) - x0).max() < 1e-3
        assert np.abs(t["wheel_slip"]).max() < 1e-3
        assert t["base_z"] == pytest.approx(0.35, abs=2e-3)
        assert sum(t["wheel_normal"]) == pytest.approx(
            9.81 * pin.computeTotalMass(pin.buildModelFromUrdf(str(URDF), pin.JointModelFreeFlyer())), rel=0.02)


@pytest.mark.parametrize(("mu", "slips"), [(0.3, True), (1.0, False)])
def test_rear_wheel_slip_depends_on_patch_friction(mu: float, slips: bool) -> None:
    with make(rear_patch(mu)) as sim:
        peak = 0.0
        for _ in range(100):  # 0.4 s of 8 Nm (80 N at the rim) on both rear wheels
            sim.step(np.array([0.0, 0.0, 8.0, 8.0]), np.zeros(6), None, brake=ARM_BRAKED)
            t = sim.truth()
            peak = max(peak, abs(t["wheel_slip"][2]), abs(t["wheel_slip"][3]))
        assert t["wheel_friction"] == [1.0, 1.0, mu, mu]
        if slips:
            assert peak > 1.0
            # Coulomb: the longitudinal force is capped at mu * normal force
            for i in (2, 3):
                assert abs(t["wheel_force"][i]) == pytest.approx(mu * t["wheel_normal"][i], rel=0.05)
        else:
            assert peak < 0.02
            assert t["wheel_force"][2] > 60.0  # the ground pushes the rover forward
        assert abs(t["wheel_slip"][0]) < 0.02  # front wheels roll


def test_deterministic_bit_for_bit() -> None:
    def run() -> list[dict]:
        out = []
        with make(rear_patch(0.3)) as sim:
            for k in range(60):
                ext = [ExternalWrench("tcp", (10.0, 0.0, 5.0))] if 10 < k < 40 else []
                sim.step(np.full(4, 6.0), np.full(6, 0.02 * (k % 7 - 3)), None, ext,
                         brake=None if k > 3 else np.ones(10, dtype=bool))
                out.append({**sim.joint_feedback(), **sim.truth()})
        return out
    assert run() == run()


def test_saturation_brake_and_implicit_damping() -> None:
    p = SimParams()
    with make(params=p) as sim:
        brake = np.array([True] * 9 + [False])  # everything braked except arm joint 6
        tau = np.zeros(6)
        tau[5] = 0.5
        q_before = sim.joint_feedback()
        for _ in range(100):
            sim.step(np.zeros(4), tau, None, brake=brake)
        fb = sim.joint_feedback()
        # viscous + Coulomb steady state of the light wrist joint (explicit damping would diverge)
        assert fb["arm_joint_6"][1] == pytest.approx((0.5 - p.arm_friction_nm) / p.arm_damping_nms_rad, rel=1e-3)
        for j in ("arm_joint_2", "arm_joint_3", "arm_joint_5"):  # brakes hold against gravity
            assert fb[j][0] == pytest.approx(q_before[j][0], abs=1e-3)
        sim.step(np.full(4, 1e3), np.full(6, -1e3), None, brake=np.zeros(10, dtype=bool))
        fb = sim.joint_feedback()
        assert fb["wheel_fl_joint"][2] == p.wheel_torque_limit_nm[0]
        assert fb["arm_joint_2"][2] == -p.arm_torque_limit_nm[1]


def test_csp_steering_reaches_target_and_wrench_moves_base() -> None:
    with make(initial=Initial(steering_rad=(0.0, 0.0, 0.0, 0.0))) as sim:
        target = np.array([0.3, -0.3, 0.2, 0.0])
        for _ in range(125):
            sim.step(np.zeros(4), np.zeros(6), target, brake=ARM_BRAKED)
        fb = sim.joint_feedback()
        got = [fb[f"steer_{k}_joint"][0] for k in ("fl", "fr", "rl", "rr")]
        np.testing.assert_allclose(got, target, atol=0.01)
    with make() as sim:
        steer0 = np.zeros(4)
        for _ in range(100):
            sim.step(np.zeros(4), np.zeros(6), steer0, [ExternalWrench("base", (40.0, 0.0, 0.0))],
                     brake=ARM_BRAKED)
        t = sim.truth()
        assert t["ext_wrench_base"][0] == 40.0 and t["ext_wrench"][0] == 40.0
        assert t["base_xytheta"][0] > 0.05
