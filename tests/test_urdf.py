"""The one URDF loads in pinocchio (controller) and pybullet (emulator) and agrees between them."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as pb
import pytest

from rover_hil.config.rover import load_config

CFG = load_config("configs/sim.yaml")
URDF = str(CFG.urdf_path)


def test_pinocchio_loads_all_joints():
    m = pin.buildModelFromUrdf(URDF)
    names = list(m.names)[1:]
    expect = {f"{p}_{k}_joint" for p in ("steer", "wheel") for k in ("fl", "fr", "rl", "rr")}
    expect |= {f"arm_joint_{i}" for i in range(1, 7)}
    assert set(names) == expect
    j2 = m.getJointId("arm_joint_2")
    assert m.effortLimit[m.joints[j2].idx_v] == pytest.approx(18.0)
    assert m.existFrame(CFG.controller.tcp_frame)
    for a in CFG.actuators:  # every configured actuator names a URDF joint
        assert a.joint in names


def _pb_client():
    cid = pb.connect(pb.DIRECT)
    pb.setGravity(0, 0, -9.81, physicsClientId=cid)
    return cid


def test_pybullet_loads_and_masses_match():
    cid = _pb_client()
    try:
        body = pb.loadURDF(URDF, [0, 0, 0.35], useFixedBase=False, physicsClientId=cid)
        nj = pb.getNumJoints(body, physicsClientId=cid)
        names = {pb.getJointInfo(body, j, physicsClientId=cid)[1].decode() for j in range(nj)}
        movable = [j for j in range(nj)
                   if pb.getJointInfo(body, j, physicsClientId=cid)[2] != pb.JOINT_FIXED]
        assert len(movable) == 14
        assert "arm_joint_2" in names
        mass_pb = sum(pb.getDynamicsInfo(body, j, physicsClientId=cid)[0] for j in range(-1, nj))
        m = pin.buildModelFromUrdf(URDF)
        mass_pin = sum(inertia.mass for inertia in m.inertias)
        assert mass_pb == pytest.approx(mass_pin, rel=1e-6)
        assert mass_pin > 30.0
    finally:
        pb.disconnect(cid)


def test_pybullet_rests_at_base_height():
    """Spawned at z = 0.35 m on a plane, the rover stays there: wheels touch the ground."""
    cid = _pb_client()
    try:
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        pb.createMultiBody(0, plane, physicsClientId=cid)
        body = pb.loadURDF(URDF, [0, 0, 0.35], useFixedBase=False, physicsClientId=cid)
        nj = pb.getNumJoints(body, physicsClientId=cid)
        for j in range(nj):  # hold all joints where they are
            pb.setJointMotorControl2(body, j, pb.POSITION_CONTROL, targetPosition=0.0, force=200,
                                     physicsClientId=cid)
        pb.setTimeStep(1e-3, physicsClientId=cid)
        for _ in range(500):
            pb.stepSimulation(physicsClientId=cid)
        pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
        assert pos[2] == pytest.approx(0.35, abs=0.01)
        assert np.hypot(pos[0], pos[1]) < 0.01
    finally:
        pb.disconnect(cid)


def test_tcp_pose_agrees_between_pinocchio_and_pybullet():
    """Same joint angles and base pose -> same TCP pose (frames, base height, joint order)."""
    from rover_hil.model import RoverModel, forward_tcp

    model = RoverModel.from_config(CFG)
    cid = _pb_client()
    try:
        body = pb.loadURDF(URDF, [0, 0, 0.35], useFixedBase=True, physicsClientId=cid)
        idx = {pb.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
               for j in range(pb.getNumJoints(body, physicsClientId=cid))}
        tcp_link = next(j for j in range(pb.getNumJoints(body, physicsClientId=cid))
                        if pb.getJointInfo(body, j, physicsClientId=cid)[12].decode() == "tcp")
        rng = np.random.default_rng(2)
        for _ in range(5):
            q = rng.uniform(-1.5, 1.5, 6)
            xyt = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)])
            pb.resetBasePositionAndOrientation(
                body, [xyt[0], xyt[1], model.base_height_m],
                pb.getQuaternionFromEuler([0, 0, xyt[2]]), physicsClientId=cid)
            for i in range(6):
                pb.resetJointState(body, idx[f"arm_joint_{i + 1}"], q[i], physicsClientId=cid)
            st = pb.getLinkState(body, tcp_link, computeForwardKinematics=True,
                                 physicsClientId=cid)
            pos, quat = forward_tcp(model, xyt, q)
            np.testing.assert_allclose(st[4], pos, atol=1e-6)  # link frame origin, world
            qx, qy, qz, qw = st[5]
            assert abs(abs(np.dot([qw, qx, qy, qz], quat)) - 1.0) < 1e-6
    finally:
        pb.disconnect(cid)
