"""The rover's full TF tree for Foxglove: every URDF link's pose from the joint states (pure, no I/O).

:func:`tree_model` builds the constant part once from the URDF (pinocchio, planar root joint as
:func:`rover_hil.config.urdf.load_urdf_model` loads it, lifted by the base height above ground
as the controller's model is, so ``world`` is the ground frame W); :func:`frame_transforms` then
gives, for one configuration (:func:`joint_positions`), the pose of every link in its URDF parent
link (``X_PC``: the child frame C in the parent frame P, as ``robot_state_publisher`` publishes
them), ``world -> base_link`` first. The result is plain numbers; the record and its JSON are
built elsewhere (:class:`rover_hil.telemetry.records.FrameTransformsRecord`).

Cost: one pinocchio ``forwardKinematics`` and one ``SE3ToXYZQUAT`` per movable joint (the
relative placements ``data.liMi``; a link on a fixed joint is a constant), about 20 us for the
LRU's 16 links (docs/telemetry.md has the measurement).

Frames and units: W/``world`` z up; link frames are the URDF's; lengths m, angles rad,
quaternions (x, y, z, w) as Foxglove writes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from rover_hil.config.rover import N_ARM, N_WHEELS, WHEEL_KEYS
from rover_hil.config.urdf import ARM_JOINTS, load_urdf_model, model_joint
from rover_hil.errors import ModelError

__all__ = ["JOINT_NAMES", "WORLD_FRAME", "TreeModel", "frame_transforms", "joint_positions", "joints_of",
           "tree_model"]

#: The frame the base moves in (the ground frame W).
WORLD_FRAME = "world"

#: The 14 joints of the joint states, URDF names: 6 arm, 4 steering, 4 wheels (fl, fr, rl, rr).
JOINT_NAMES: tuple[str, ...] = (*ARM_JOINTS, *(model_joint("steer", k) for k in WHEEL_KEYS),
                                *(model_joint("wheel", k) for k in WHEEL_KEYS))


@dataclass(frozen=True)
class TreeModel:
    """The constant part of the tree (built once by :func:`tree_model`).

    Attributes:
        model: the pinocchio model of the whole URDF (planar root, every joint movable).
        parents: parent frame name of each transform (``world`` for the root link).
        children: child frame (link) name of each transform, URDF link names.
        joint: per transform, the pinocchio joint whose relative placement it is
            (``data.liMi[joint]``: the child link hangs on a movable joint right under the parent
            link's), or 0 for a constant transform (a link on a fixed joint).
        const: per transform, its ``(x, y, z, qx, qy, qz, qw)`` where ``joint`` is 0, else None.
        q0: the neutral configuration (copied by :func:`joint_positions`).
        q_index: the first configuration index of each of :data:`JOINT_NAMES` in ``q``.
        continuous: whether each of :data:`JOINT_NAMES` is continuous (``q`` holds cos, sin).
    """

    model: Any
    parents: tuple[str, ...]
    children: tuple[str, ...]
    joint: tuple[int, ...]
    const: tuple[np.ndarray | None, ...]
    q0: np.ndarray
    q_index: tuple[int, ...]
    continuous: tuple[bool, ...]

    def create_data(self) -> Any:
        """A pinocchio ``Data`` for :func:`frame_transforms` (one per thread that calls it)."""
        return self.model.createData()


def tree_model(urdf_path: str | Path, base_height_m: float) -> TreeModel:
    """The tree of the URDF at ``urdf_path``, its root link under ``world`` at ``base_height_m``
    [m] above the ground.

    Raises :class:`rover_hil.errors.ConfigError` for an unreadable URDF, :class:`ModelError`
    when a joint of :data:`JOINT_NAMES` is missing or a link is not at its joint's frame (a URDF
    that pinocchio parsed always has them at it, links on fixed joints aside).
    """
    model = load_urdf_model(urdf_path)
    model.jointPlacements[1] = pin.SE3(np.eye(3), np.array([0.0, 0.0, float(base_height_m)]))
    names = list(model.names)
    q_index, continuous = [], []
    for jn in JOINT_NAMES:
        if jn not in names:
            raise ModelError(f"URDF {urdf_path} has no joint {jn!r}; joints: {', '.join(names[1:])}")
        j = model.joints[model.getJointId(jn)]
        q_index.append(int(j.idx_q))
        continuous.append(int(j.nq) == 2)
    frames = model.frames
    parents: list[str] = []
    children: list[str] = []
    joints: list[int] = []
    consts: list[np.ndarray | None] = []
    for f in frames:
        if f.type != pin.FrameType.BODY:
            continue
        pid = frames[f.parentFrame].parentFrame  # the parent link (via this link's joint frame)
        while pid > 0 and frames[pid].type != pin.FrameType.BODY:
            pid = frames[pid].parentFrame
        parent = frames[pid] if pid > 0 else None
        X_jp = parent.placement if parent is not None else pin.SE3.Identity()  # parent link in its joint
        if f.parentJoint != (parent.parentJoint if parent is not None else 0):
            if not (f.placement.isIdentity() and X_jp.isIdentity()):
                raise ModelError(f"URDF {urdf_path}: link {f.name!r} is not at its joint's frame")
            joints.append(int(f.parentJoint))
            consts.append(None)
        else:  # on a fixed joint: constant in its parent link
            joints.append(0)
            consts.append(np.asarray(pin.SE3ToXYZQUAT(X_jp.actInv(f.placement)), dtype=float))
        parents.append(WORLD_FRAME if parent is None else parent.name)
        children.append(f.name)
    return TreeModel(model, tuple(parents), tuple(children), tuple(joints), tuple(consts),
                     np.asarray(pin.neutral(model), dtype=float), tuple(q_index), tuple(continuous))


def joints_of(q_arm_rad: Any, steer_rad: Any, wheel_rad: Any) -> np.ndarray:
    """The 14 joint positions [rad] in :data:`JOINT_NAMES` order from the arm's (6), the steering
    (4) and the wheel angles (4)."""
    out = np.empty(len(JOINT_NAMES))
    out[:N_ARM] = q_arm_rad
    out[N_ARM:N_ARM + N_WHEELS] = steer_rad
    out[N_ARM + N_WHEELS:] = wheel_rad
    return out


def joint_positions(tree: TreeModel, base_xytheta: Any, joints_rad: Any) -> np.ndarray:
    """The pinocchio configuration of the planar base pose ``(x [m], y [m], theta [rad])`` in W
    and the 14 joint positions [rad] (an array in :data:`JOINT_NAMES` order, :func:`joints_of`)."""
    q = tree.q0.copy()
    x, y, th = base_xytheta
    q[0:4] = (x, y, math.cos(th), math.sin(th))
    for i, cont, v in zip(tree.q_index, tree.continuous, joints_rad.tolist(), strict=True):
        if cont:
            q[i], q[i + 1] = math.cos(v), math.sin(v)
        else:
            q[i] = v
    return q


def frame_transforms(tree: TreeModel, data: Any, q: np.ndarray) -> np.ndarray:
    """Every transform of the tree at configuration ``q`` (:func:`joint_positions`), by pinocchio
    forward kinematics: ``(n, 7)`` rows ``(x, y, z [m], qx, qy, qz, qw)``, the pose of each child
    frame in its parent frame, in :attr:`TreeModel.children` order. ``data`` is the caller's
    (:meth:`TreeModel.create_data`)."""
    pin.forwardKinematics(tree.model, data, q)
    liMi, xyzquat = data.liMi, pin.SE3ToXYZQUAT
    return np.array([xyzquat(liMi[j]) if j else c for j, c in zip(tree.joint, tree.const, strict=True)])
