"""The rover in pybullet: pure physics (no CAN), deterministic, fixed time step.

:class:`RoverSim` loads the one URDF (``configs/urdf/lru.urdf``) into its own pybullet DIRECT
client with a floating base on a flat ground plane and steps it by one control period in
``substeps`` fixed sub-steps. Same inputs give the same outputs, bit for bit, on one machine.

Actuation (what the drives do to the joints, per sub-step):

* wheel drives and arm joints: torque control (pybullet's default velocity motors disabled), the
  torque clamped to the drive's saturation ``*_torque_limit_nm``;
* steering: the drive-side position loop (CSP) as pybullet's implicit position motor with the
  steering torque limit (a PD with torque limit that stays stable at any gain);
* a *held* joint (the drive's quick-stop ramp, or its holding brake whenever it is not operation
  enabled): a velocity motor with the hold's target velocity (the ramp's, or 0 for the brake) and
  force limit (the drive's torque limit during a ramp, the brake's holding torque after it), which
  holds the joint against gravity up to that limit (a brake slips beyond its holding torque);
* arm joint friction: Coulomb ``arm_friction_nm`` as an implicit velocity motor (sticks at rest);
* wheel drive-train friction: Coulomb ``wheel_friction_nm`` the same way (a pushed rover rolls out
  and stops, as a real geared rover does; the controller's model has no such term);
* arm joint viscous damping ``arm_damping_nms_rad`` (the JACO's large intrinsic damping): applied
  *implicitly*, ``tau_d = -(I + dt D A)^-1 D (qd + dt a0)``, with ``A`` the arm block of the
  inverse mass matrix (once per control period) and ``a0`` the arm acceleration of the previous
  sub-step without its damping term. An explicit ``-D qd`` would blow up on the light wrist joints
  (``D dt / I`` up to 8 at 1 ms); this form is implicit Euler when ``a0`` is constant, so it is
  stable and has the right steady state ``qd = (tau - g) / D``.

Terrain friction: pybullet multiplies the two bodies' coefficients. The ground plane carries 1.0
and each wheel's coefficient is set, once per control period, to the terrain friction under the
wheel's centre (:meth:`TerrainSpec.friction_at`), so the product is the patch's value without
seams between patch bodies. (DESIGN.md §8 puts the friction on ground patches instead; the
contact friction is the same product.)

Frames: world W (z up, flat ground at z = 0); base B = ``base_link`` (x forward, y left), whose
origin sits ``base_height_m`` above the ground. Wheels in paper order 1 fl, 2 fr, 3 rl, 4 rr.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from rover_hil.config.scenario import Initial, TerrainSpec
from sim_backend.errors import SimError

WHEEL_KEYS = ("fl", "fr", "rl", "rr")
DEFAULT_WHEEL_JOINTS = tuple(f"wheel_{k}_joint" for k in WHEEL_KEYS)
DEFAULT_STEER_JOINTS = tuple(f"steer_{k}_joint" for k in WHEEL_KEYS)
DEFAULT_ARM_JOINTS = tuple(f"arm_joint_{i}" for i in range(1, 7))
GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class ExternalWrench:
    """A wrench in W on a body: ``body`` ``"tcp"`` or ``"base"``, ``force_n`` (3,) applied at
    the body's frame origin, ``torque_nm`` (3,)."""

    body: str
    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SimParams:
    """Model constants of the emulated drives and joints (not state).

    Attributes:
        arm_damping_nms_rad: viscous damping of each arm joint, Nms/rad.
        arm_friction_nm: Coulomb friction of each arm joint, Nm.
        wheel_friction_nm: Coulomb friction of each wheel drive train (gear + bearing), Nm at the
            wheel; the "unmodeled friction" the paper's controller does not know about (Sec. III-B).
        wheel_torque_limit_nm: wheel drive saturation, Nm (4,).
        arm_torque_limit_nm: arm drive saturation, Nm (6,).
        steer_torque_limit_nm: steering drive torque limit, Nm.
        steer_position_gain: pybullet position-motor gain of the CSP loop (dimensionless).
        steer_velocity_gain: pybullet velocity gain of the CSP loop (dimensionless).
        base_height_m: base origin above flat ground when the wheels touch it, m.
        settle_s: time the rover settles with all brakes on before the first step, s.
        solver_iterations: pybullet constraint-solver iterations per sub-step.
    """

    arm_damping_nms_rad: float = 1.5
    arm_friction_nm: float = 0.05
    wheel_friction_nm: float = 0.2
    wheel_torque_limit_nm: tuple[float, ...] = (30.0, 30.0, 30.0, 30.0)
    arm_torque_limit_nm: tuple[float, ...] = (18.0, 18.0, 18.0, 6.8, 6.8, 6.8)
    steer_torque_limit_nm: float = 30.0
    steer_position_gain: float = 0.3
    steer_velocity_gain: float = 1.0
    base_height_m: float = 0.35
    settle_s: float = 0.2
    solver_iterations: int = 50
    wheel_joints: tuple[str, ...] = DEFAULT_WHEEL_JOINTS
    steer_joints: tuple[str, ...] = DEFAULT_STEER_JOINTS
    arm_joints: tuple[str, ...] = DEFAULT_ARM_JOINTS
    tcp_link: str = "tcp"
    extra: Mapping[str, Any] = field(default_factory=dict)


def _yaw_of_quat(q: Sequence[float]) -> float:
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class RoverSim:
    """The emulated rover. One pybullet DIRECT client per instance.

    :param urdf_path: the rover URDF.
    :param period_s: control period, s (one :meth:`step`).
    :param substeps: fixed physics sub-steps per control period.
    :param terrain: ground friction map (world frame).
    :param initial: initial base pose (W), arm and steering angles.
    :param params: drive and joint constants (:class:`SimParams`).
    """

    def __init__(self, urdf_path: str | Path, *, period_s: float, substeps: int = 4,
                 terrain: TerrainSpec | None = None, initial: Initial | None = None,
                 params: SimParams | None = None) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise SimError(f"period_s must be finite and > 0, got {period_s!r}")
        if not isinstance(substeps, int) or substeps < 1:
            raise SimError(f"substeps must be an int >= 1, got {substeps!r}")
        self.period_s = float(period_s)
        self.substeps = substeps
        self.dt_s = self.period_s / substeps
        self.terrain = terrain or TerrainSpec()
        self.initial = initial or Initial()
        self.params = params or SimParams()
        self._closed = True
        path = Path(urdf_path)
        if not path.is_file():
            raise SimError(f"URDF not found: {path}")
        self._cid = pb.connect(pb.DIRECT)
        self._closed = False
        c = self._cid
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.dt_s, numSubSteps=0,
                                     numSolverIterations=self.params.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        # a slope downhill towards +x: gravity tilted by it in the ground's frame (W stays the
        # ground's frame, so x is along the slope and z normal to it)
        slope = float(self.terrain.slope_rad)
        pb.setGravity(GRAVITY_M_S2 * math.sin(slope), 0.0, -GRAVITY_M_S2 * math.cos(slope), physicsClientId=c)
        plane_shape = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self._plane = pb.createMultiBody(0.0, plane_shape, physicsClientId=c)
        pb.changeDynamics(self._plane, -1, lateralFriction=1.0, restitution=0.0,
                          rollingFriction=0.0, spinningFriction=0.0, physicsClientId=c)
        x0, y0, th0 = self.initial.base_xytheta
        self._robot = pb.loadURDF(
            str(path), [x0, y0, self.params.base_height_m + 0.002],
            pb.getQuaternionFromEuler([0.0, 0.0, th0]),
            flags=pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=c)
        r = self._robot
        self._joint_index: dict[str, int] = {}
        self._link_index: dict[str, int] = {}
        for j in range(pb.getNumJoints(r, physicsClientId=c)):
            info = pb.getJointInfo(r, j, physicsClientId=c)
            self._joint_index[info[1].decode()] = j
            self._link_index[info[12].decode()] = j
        try:
            self._wheels = [self._joint_index[n] for n in self.params.wheel_joints]
            self._steers = [self._joint_index[n] for n in self.params.steer_joints]
            self._arm = [self._joint_index[n] for n in self.params.arm_joints]
            self._tcp = self._link_index[self.params.tcp_link]
        except KeyError as err:
            raise SimError(f"URDF {path} has no joint/link {err}; joints: "
                           f"{sorted(self._joint_index)}") from None
        self._movable = [j for j in range(pb.getNumJoints(r, physicsClientId=c))
                         if pb.getJointInfo(r, j, physicsClientId=c)[2] != pb.JOINT_FIXED]
        # Mass-matrix columns of the arm joints (floating base: 6 base DoF first).
        self._arm_cols = [6 + self._movable.index(j) for j in self._arm]
        for j in [-1, *range(pb.getNumJoints(r, physicsClientId=c))]:
            pb.changeDynamics(r, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              physicsClientId=c)
        for j in self._wheels:
            pb.changeDynamics(r, j, lateralFriction=1.0, rollingFriction=0.0, spinningFriction=0.0,
                              restitution=0.0, physicsClientId=c)
        self.wheel_radius_m = float(pb.getCollisionShapeData(r, self._wheels[0], physicsClientId=c)[0][3][1])
        pb.setJointMotorControlArray(r, self._movable, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * len(self._movable), physicsClientId=c)
        for j, q in zip(self._arm, self.initial.q_arm_rad, strict=True):
            pb.resetJointState(r, j, q, 0.0, physicsClientId=c)
        for j, q in zip(self._steers, self.initial.steering_rad, strict=True):
            pb.resetJointState(r, j, q, 0.0, physicsClientId=c)
        p = self.params
        self._wheel_lim = np.asarray(p.wheel_torque_limit_nm, dtype=float)
        self._arm_lim = np.asarray(p.arm_torque_limit_nm, dtype=float)
        if self._wheel_lim.shape != (4,) or self._arm_lim.shape != (6,):
            raise SimError("wheel_torque_limit_nm needs 4 entries and arm_torque_limit_nm 6")
        self._steer_target = np.asarray(self.initial.steering_rad, dtype=float)
        self._wheel_tau = np.zeros(4)
        self._arm_tau = np.zeros(6)
        self._brake = np.zeros(10, dtype=bool)
        self._ext: dict[str, np.ndarray] = {"tcp": np.zeros(6), "base": np.zeros(6)}
        self._wheel_mu = [1.0] * 4
        self._qd_arm_prev = np.zeros(6)  # arm velocity before the last sub-step, rad/s
        self._tau_prev_total = np.zeros(6)  # arm torque (drive + damping) of the last sub-step, Nm
        self._time_s = 0.0
        # settle with every brake on (deterministic start at rest)
        n_settle = int(round(p.settle_s / self.period_s))
        for _ in range(n_settle):
            self.step(np.zeros(4), np.zeros(6), None, brake=np.ones(10, dtype=bool))
        self._time_s = 0.0

    # --- stepping -----------------------------------------------------------------------
    def step(self, wheel_torque_nm: Sequence[float] | np.ndarray, arm_torque_nm: Sequence[float] | np.ndarray,
             steer_target_rad: Sequence[float] | np.ndarray | None = None,
             ext: Sequence[ExternalWrench] = (), *, brake: Sequence[bool] | np.ndarray | None = None,
             hold_velocity_rad_s: Sequence[float] | np.ndarray | None = None,
             hold_torque_nm: Sequence[float] | np.ndarray | None = None) -> None:
        """Advance one control period.

        :param wheel_torque_nm: wheel drive torques, Nm, (4,), paper order; clamped to the limits.
        :param arm_torque_nm: arm joint torques, Nm, (6,); clamped to the limits.
        :param steer_target_rad: CSP targets of the steering drives, rad, (4,), or None to hold
            the previous target.
        :param ext: external wrenches in W, held constant over the period.
        :param brake: (10,) bools, 4 wheels then 6 arm joints: joint *held* instead of
            torque-controlled (quick-stop ramp, or the holding brake). None: none held.
        :param hold_velocity_rad_s: (10,) target velocity of each held joint [rad/s] (None: 0).
        :param hold_torque_nm: (10,) force limit of each held joint [Nm] (None: the drive's
            torque limit).
        """
        if self._closed:
            raise SimError("RoverSim is closed")
        c, r, p = self._cid, self._robot, self.params
        wt = np.clip(np.nan_to_num(np.asarray(wheel_torque_nm, dtype=float), nan=0.0),
                     -self._wheel_lim, self._wheel_lim)
        at = np.clip(np.nan_to_num(np.asarray(arm_torque_nm, dtype=float), nan=0.0),
                     -self._arm_lim, self._arm_lim)
        if wt.shape != (4,) or at.shape != (6,):
            raise SimError(f"step needs 4 wheel and 6 arm torques, got {wt.shape} and {at.shape}")
        brk = np.zeros(10, dtype=bool) if brake is None else np.asarray(brake, dtype=bool)
        if brk.shape != (10,):
            raise SimError(f"brake needs 10 entries (4 wheels, 6 arm joints), got {brk.shape}")
        hold_v = np.zeros(10) if hold_velocity_rad_s is None else np.asarray(hold_velocity_rad_s, dtype=float)
        hold_f = (np.concatenate([self._wheel_lim, self._arm_lim]) if hold_torque_nm is None
                  else np.asarray(hold_torque_nm, dtype=float))
        if hold_v.shape != (10,) or hold_f.shape != (10,) or not (np.isfinite(hold_v).all() and np.isfinite(hold_f).all()):
            raise SimError("hold_velocity_rad_s and hold_torque_nm need 10 finite entries")
        if steer_target_rad is not None:
            st = np.asarray(steer_target_rad, dtype=float)
            if st.shape != (4,) or not np.all(np.isfinite(st)):
                raise SimError(f"steer_target_rad needs 4 finite angles, got {steer_target_rad!r}")
            self._steer_target = st.copy()
        wt = np.where(brk[:4], 0.0, wt)
        at = np.where(brk[4:], 0.0, at)
        self._wheel_tau, self._arm_tau, self._brake = wt, at, brk
        ext_sum = {"tcp": np.zeros(6), "base": np.zeros(6)}
        for w in ext:
            if w.body not in ext_sum:
                raise SimError(f"external wrench body must be 'tcp' or 'base', got {w.body!r}")
            ext_sum[w.body][:3] += w.force_n
            ext_sum[w.body][3:] += w.torque_nm
        self._ext = ext_sum
        self._update_wheel_friction()
        # implicit arm damping gain for this period
        q_all = [s[0] for s in pb.getJointStates(r, self._movable, physicsClientId=c)]
        mass = np.asarray(pb.calculateMassMatrix(r, q_all, physicsClientId=c))
        a_arm = np.linalg.inv(mass)[np.ix_(self._arm_cols, self._arm_cols)]
        d = np.full(6, p.arm_damping_nms_rad)
        d[brk[4:]] = 0.0
        gain = np.linalg.solve(np.eye(6) + self.dt_s * (d[:, None] * a_arm), np.diag(d))
        joints = self._wheels + self._arm
        motor_force = np.concatenate([np.full(4, p.wheel_friction_nm), np.full(6, p.arm_friction_nm)])
        motor_force = np.where(brk, np.maximum(hold_f, motor_force), motor_force)
        motor_force_l = motor_force.tolist()
        target_v = np.where(brk, hold_v, 0.0).tolist()
        steer_l = self._steer_target.tolist()
        steer_force = [p.steer_torque_limit_nm] * 4
        tcp_f, base_f = ext_sum["tcp"], ext_sum["base"]
        tau_prev_total = self._tau_prev_total
        # motors (brakes, Coulomb friction, CSP loop) persist over the sub-steps
        pb.setJointMotorControlArray(r, joints, pb.VELOCITY_CONTROL, targetVelocities=target_v,
                                     forces=motor_force_l, physicsClientId=c)
        pb.setJointMotorControlArray(r, self._steers, pb.POSITION_CONTROL, targetPositions=steer_l,
                                     forces=steer_force,
                                     positionGains=[p.steer_position_gain] * 4,
                                     velocityGains=[p.steer_velocity_gain] * 4, physicsClientId=c)
        for _ in range(self.substeps):
            qd_arm = np.array([s[1] for s in pb.getJointStates(r, self._arm, physicsClientId=c)])
            acc_prev = (qd_arm - self._qd_arm_prev) / self.dt_s
            a0 = acc_prev + a_arm @ (at - tau_prev_total)
            tau_d = -gain @ (qd_arm + self.dt_s * a0)
            tau_total_arm = at + tau_d
            pb.setJointMotorControlArray(r, joints, pb.TORQUE_CONTROL,
                                         forces=np.concatenate([wt, tau_total_arm]).tolist(),
                                         physicsClientId=c)
            if np.any(tcp_f):
                pos = pb.getLinkState(r, self._tcp, computeForwardKinematics=True, physicsClientId=c)[4]
                pb.applyExternalForce(r, self._tcp, tcp_f[:3].tolist(), pos, pb.WORLD_FRAME, physicsClientId=c)
                if np.any(tcp_f[3:]):
                    pb.applyExternalTorque(r, self._tcp, tcp_f[3:].tolist(), pb.WORLD_FRAME, physicsClientId=c)
            if np.any(base_f):
                pos = pb.getBasePositionAndOrientation(r, physicsClientId=c)[0]
                pb.applyExternalForce(r, -1, base_f[:3].tolist(), pos, pb.WORLD_FRAME, physicsClientId=c)
                if np.any(base_f[3:]):
                    pb.applyExternalTorque(r, -1, base_f[3:].tolist(), pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            self._qd_arm_prev = qd_arm
            tau_prev_total = tau_total_arm
        self._tau_prev_total = tau_prev_total
        self._time_s += self.period_s

    def _update_wheel_friction(self) -> None:
        c, r = self._cid, self._robot
        states = pb.getLinkStates(r, self._wheels, physicsClientId=c)
        for i, (j, s) in enumerate(zip(self._wheels, states, strict=True)):
            mu = float(self.terrain.friction_at(s[4][0], s[4][1]))
            if mu != self._wheel_mu[i]:
                pb.changeDynamics(r, j, lateralFriction=mu, physicsClientId=c)
                self._wheel_mu[i] = mu

    # --- reading --------------------------------------------------------------------------
    @property
    def steer_target_rad(self) -> np.ndarray:
        """The steering targets in force, rad, (4,) (a copy)."""
        return self._steer_target.copy()

    @property
    def time_s(self) -> float:
        """Simulated time since the end of settling, s."""
        return self._time_s

    def joint_names(self) -> tuple[str, ...]:
        """Actuated joints: wheels, steering, arm (URDF names)."""
        return self.params.wheel_joints + self.params.steer_joints + self.params.arm_joints

    def joint_feedback(self) -> dict[str, tuple[float, float, float]]:
        """Per actuated joint: ``(position_rad, velocity_rad_s, applied_torque_nm)``.

        The applied torque of a torque-controlled joint is the (clamped) drive torque; of a
        braked or position-controlled joint it is the motor's torque from the physics.
        """
        c, r = self._cid, self._robot
        out: dict[str, tuple[float, float, float]] = {}
        idx = self._wheels + self._steers + self._arm
        states = pb.getJointStates(r, idx, physicsClientId=c)
        names = self.joint_names()
        cmd = np.concatenate([self._wheel_tau, np.zeros(4), self._arm_tau])
        brk = np.concatenate([self._brake[:4], np.ones(4, dtype=bool), self._brake[4:]])
        for k, (name, s) in enumerate(zip(names, states, strict=True)):
            tau = float(s[3]) if brk[k] else float(cmd[k])
            out[name] = (float(s[0]), float(s[1]), tau)
        return out

    def truth(self) -> dict[str, Any]:
        """Ground truth (DESIGN.md §6 ``sim/truth`` fields except ``cycle``/``t``), world frame W.

        ``base_xytheta`` (3,) m, m, rad; ``tcp_pos`` (3,) m; ``tcp_quat`` (4,) w, x, y, z;
        ``wheel_omega`` (4,) rad/s; ``wheel_torque`` (4,) Nm applied by the drive;
        ``wheel_force`` (4,) N, longitudinal ground force on the wheel along its rolling
        direction; ``wheel_slip`` (4,) m/s, rim speed minus ground speed of the wheel centre;
        ``ext_wrench`` (6,) the sum of the scenario wrenches (N, Nm); ``ext_wrench_tcp`` and
        ``ext_wrench_base`` (6,) each; ``wheel_normal`` (4,) N; ``wheel_friction`` (4,).
        """
        c, r = self._cid, self._robot
        pos, orn = pb.getBasePositionAndOrientation(r, physicsClientId=c)
        tcp = pb.getLinkState(r, self._tcp, computeForwardKinematics=True, physicsClientId=c)
        wl = pb.getLinkStates(r, self._wheels, computeLinkVelocity=1, computeForwardKinematics=True,
                              physicsClientId=c)
        ws = pb.getJointStates(r, self._wheels, physicsClientId=c)
        omega, force, slip, normal = [], [], [], []
        for j, ls, js in zip(self._wheels, wl, ws, strict=True):
            fwd = self._rolling_direction(ls[5])
            v_ground = float(np.dot(ls[6][:2], fwd))
            om = float(js[1])
            omega.append(om)
            slip.append(om * self.wheel_radius_m - v_ground)
            f_long, f_n = 0.0, 0.0
            for cp in pb.getContactPoints(r, self._plane, linkIndexA=j, physicsClientId=c):
                f = cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
                f_long += float(np.dot(f[:2], fwd))
                f_n += float(cp[9])
            force.append(f_long)
            normal.append(f_n)
        ext_t, ext_b = self._ext["tcp"], self._ext["base"]
        tq = tcp[5]
        return {
            "base_xytheta": [float(pos[0]), float(pos[1]), _yaw_of_quat(orn)],
            "base_z": float(pos[2]),
            "tcp_pos": [float(v) for v in tcp[4]],
            "tcp_quat": [float(tq[3]), float(tq[0]), float(tq[1]), float(tq[2])],
            "wheel_omega": omega,
            "wheel_torque": [float(v) for v in self._wheel_tau],
            "wheel_force": force,
            "wheel_slip": slip,
            "wheel_normal": normal,
            "wheel_friction": list(self._wheel_mu),
            "ext_wrench": [float(v) for v in ext_t + ext_b],
            "ext_wrench_tcp": [float(v) for v in ext_t],
            "ext_wrench_base": [float(v) for v in ext_b],
        }

    @staticmethod
    def _rolling_direction(wheel_quat: Sequence[float]) -> np.ndarray:
        rot = np.asarray(pb.getMatrixFromQuaternion(wheel_quat)).reshape(3, 3)
        axle = rot[:, 1]
        fwd = np.array([axle[1], -axle[0]])  # axle x z_W, projected on the ground
        n = float(np.hypot(*fwd))
        return fwd / n if n > 1e-9 else np.array([1.0, 0.0])

    # --- comparison helpers (tests, docs) -------------------------------------------------
    def mass_matrix(self) -> np.ndarray:
        """pybullet's joint-space mass matrix at the current state, (6 + n, 6 + n) for the floating
        base (base linear and angular velocity first, in pybullet's convention), then the movable
        joints in URDF order."""
        c, r = self._cid, self._robot
        q_all = [s[0] for s in pb.getJointStates(r, self._movable, physicsClientId=c)]
        return np.asarray(pb.calculateMassMatrix(r, q_all, physicsClientId=c))

    def movable_joint_names(self) -> list[str]:
        """Names of the movable joints in the column order of :meth:`mass_matrix` (after 6)."""
        inv = {v: k for k, v in self._joint_index.items()}
        return [inv[j] for j in self._movable]

    def tcp_jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        """pybullet's TCP Jacobian at the current state, ``(J_lin, J_ang)`` each (3, 6 + n), in W,
        reference point the TCP origin, columns as :meth:`mass_matrix`."""
        c, r = self._cid, self._robot
        q_all = [s[0] for s in pb.getJointStates(r, self._movable, physicsClientId=c)]
        zeros = [0.0] * len(q_all)
        jl, ja = pb.calculateJacobian(r, self._tcp, [0.0, 0.0, 0.0], q_all, zeros, zeros, physicsClientId=c)
        return np.asarray(jl), np.asarray(ja)

    def reset_joints(self, positions_rad: Mapping[str, float]) -> None:
        """Set joint angles (rad) by URDF name, velocities to zero (tests and comparisons)."""
        for name, q in positions_rad.items():
            if name not in self._joint_index:
                raise SimError(f"no joint {name!r}; joints: {sorted(self._joint_index)}")
            pb.resetJointState(self._robot, self._joint_index[name], float(q), 0.0,
                               physicsClientId=self._cid)

    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base position (3,) m and quaternion (x, y, z, w) in W."""
        pos, orn = pb.getBasePositionAndOrientation(self._robot, physicsClientId=self._cid)
        return np.asarray(pos), np.asarray(orn)

    def close(self) -> None:
        """Disconnect the pybullet client. Idempotent."""
        if not self._closed:
            self._closed = True
            try:
                pb.disconnect(physicsClientId=self._cid)
            except pb.error:  # already gone
                pass

    def __enter__(self) -> RoverSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
