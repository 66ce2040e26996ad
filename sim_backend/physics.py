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

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from rover_hil import lapack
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


def _solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` for a symmetric positive definite ``a`` (Cholesky, LAPACK dposv)."""
    _c, x, info = lapack.dposv(a, b)
    return x if info == 0 else np.linalg.solve(a, b)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` (LU, LAPACK dgesv: numpy's solve without its per-call overhead)."""
    _lu, _piv, x, info = lapack.dgesv(a, b)
    return x if info == 0 else np.linalg.solve(a, b)


def _finite(name: str, values: Sequence[float] | np.ndarray, n: int) -> list[float]:
    """``values`` as a list of ``n`` finite floats, or SimError naming ``name``."""
    out = [float(v) for v in values]
    if len(out) != n or not all(map(math.isfinite, out)):
        raise SimError(f"{name} needs {n} finite entries, got {list(values)!r}")
    return out


def _clamped(name: str, values: Sequence[float] | np.ndarray, limit: Sequence[float]) -> list[float]:
    """Drive torques as floats within ``±limit`` (NaN: 0, as a drive ignores a broken value)."""
    out = [float(v) for v in values]
    if len(out) != len(limit):
        raise SimError(f"{name} needs {len(limit)} entries, got {len(out)}")
    for i, (v, lim) in enumerate(zip(out, limit, strict=True)):
        out[i] = 0.0 if v != v else (lim if v > lim else (-lim if v < -lim else v))
    return out


def _rolling_direction(wheel_quat: Sequence[float]) -> tuple[float, float]:
    """Unit rolling direction of a wheel on the ground (x, y in W): its axle (body y) crossed
    with z_W, projected on the ground; (1, 0) if the axle points straight up."""
    x, y, z, w = wheel_quat
    ax, ay = 2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z)  # rotation matrix column 1
    fx, fy = ay, -ax
    n = math.hypot(fx, fy)
    return (fx / n, fy / n) if n > 1e-9 else (1.0, 0.0)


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
        # The movable joints' states after the last step (pybullet's getJointStates of
        # _movable; None: read them anew), and where the actuated joints are in that list
        self._states: tuple | None = None
        self._arm_in_states = [self._movable.index(j) for j in self._arm]
        self._wheels_in_states = [self._movable.index(j) for j in self._wheels]
        self._actuated_in_states = [self._movable.index(j)
                                    for j in self._wheels + self._steers + self._arm]
        self._tcp_and_wheels = [self._tcp, *self._wheels]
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
        self._wheel_lim_l = self._wheel_lim.tolist()
        self._arm_lim_l = self._arm_lim.tolist()
        self._lim_l = self._wheel_lim_l + self._arm_lim_l
        self._friction_l = [p.wheel_friction_nm] * 4 + [p.arm_friction_nm] * 6
        n_cols = 6 + len(self._movable)
        self._n_cols = n_cols
        self._arm_unit = np.zeros((n_cols, 6))
        self._arm_unit[self._arm_cols, range(6)] = 1.0
        self._eye6 = np.eye(6)
        # arm damping per brake pattern of the arm joints: (d, diag(d)), never written
        self._damping: dict[tuple[bool, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._steer_forces = [p.steer_torque_limit_nm] * 4
        self._steer_kp = [p.steer_position_gain] * 4
        self._steer_kd = [p.steer_velocity_gain] * 4
        self._steer_target = [float(v) for v in self.initial.steering_rad]  # rad (4,)
        self._wheel_tau = [0.0] * 4  # Nm, as applied in the last step (braked: 0)
        self._arm_tau = [0.0] * 6
        self._brake = [False] * 10
        # the wrench sum of a step without wrenches (never written: a step with any makes its own)
        self._no_ext: dict[str, np.ndarray] = {"tcp": np.zeros(6), "base": np.zeros(6)}
        self._ext: dict[str, np.ndarray] = self._no_ext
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
        wt = _clamped("wheel_torque_nm", wheel_torque_nm, self._wheel_lim_l)
        at = _clamped("arm_torque_nm", arm_torque_nm, self._arm_lim_l)
        if brake is None:
            brk = [False] * 10
        else:
            brk = [bool(b) for b in brake]
            if len(brk) != 10:
                raise SimError(f"brake needs 10 entries (4 wheels, 6 arm joints), got {len(brk)}")
        hold_v = [0.0] * 10 if hold_velocity_rad_s is None else _finite("hold_velocity_rad_s", hold_velocity_rad_s, 10)
        hold_f = self._lim_l if hold_torque_nm is None else _finite("hold_torque_nm", hold_torque_nm, 10)
        if steer_target_rad is not None:
            self._steer_target = _finite("steer_target_rad", steer_target_rad, 4)
        for i in range(4):
            if brk[i]:
                wt[i] = 0.0
        for i in range(6):
            if brk[4 + i]:
                at[i] = 0.0
        self._wheel_tau, self._arm_tau, self._brake = wt, at, brk
        if ext:
            ext_sum = {"tcp": np.zeros(6), "base": np.zeros(6)}
            for w in ext:
                if w.body not in ext_sum:
                    raise SimError(f"external wrench body must be 'tcp' or 'base', got {w.body!r}")
                ext_sum[w.body][:3] += w.force_n
                ext_sum[w.body][3:] += w.torque_nm
            tcp_f, base_f = ext_sum["tcp"], ext_sum["base"]
            tcp_force = tcp_f[:3].tolist() if tcp_f[:3].any() else None
            tcp_torque = tcp_f[3:].tolist() if tcp_f[3:].any() else None
            base_force = base_f[:3].tolist() if base_f[:3].any() else None
            base_torque = base_f[3:].tolist() if base_f[3:].any() else None
        else:  # (the sum of no wrench: zeros, nothing applied)
            ext_sum = self._no_ext
            tcp_force = tcp_torque = base_force = base_torque = None
        self._ext = ext_sum
        self._update_wheel_friction()
        # implicit arm damping gain for this period: A = arm block of M^-1 (solve, no inverse)
        states = self._joint_states()
        q_all = [s[0] for s in states]
        n = self._n_cols
        mass = np.fromiter(itertools.chain.from_iterable(
            pb.calculateMassMatrix(r, q_all, physicsClientId=c)), float, n * n).reshape(n, n)
        a_arm = _solve_spd(mass, self._arm_unit)[self._arm_cols]
        brk_arm = tuple(brk[4:])
        damping = self._damping.get(brk_arm)
        if damping is None:
            d = np.array([0.0 if brk_arm[i] else p.arm_damping_nms_rad for i in range(6)])
            damping = self._damping[brk_arm] = (d, np.diag(d))
        d, d_diag = damping
        gain = _solve(self._eye6 + self.dt_s * (d[:, None] * a_arm), d_diag)
        joints = self._wheels + self._arm
        fric = self._friction_l
        motor_force_l = [max(hold_f[i], fric[i]) if brk[i] else fric[i] for i in range(10)]
        target_v = [hold_v[i] if brk[i] else 0.0 for i in range(10)]
        at_v = np.asarray(at)
        tau_prev_total = self._tau_prev_total
        dt = self.dt_s
        # motors (brakes, Coulomb friction, CSP loop) persist over the sub-steps
        pb.setJointMotorControlArray(r, joints, pb.VELOCITY_CONTROL, targetVelocities=target_v,
                                     forces=motor_force_l, physicsClientId=c)
        pb.setJointMotorControlArray(r, self._steers, pb.POSITION_CONTROL,
                                     targetPositions=self._steer_target,
                                     forces=self._steer_forces,
                                     positionGains=self._steer_kp,
                                     velocityGains=self._steer_kd, physicsClientId=c)
        self._states = None  # (the state changes from here on)
        for sub in range(self.substeps):
            if sub == 0:  # the arm's velocities now: those of the joint states read above
                qd_arm = np.array([states[k][1] for k in self._arm_in_states])
            else:
                qd_arm = np.array([s[1] for s in pb.getJointStates(r, self._arm, physicsClientId=c)])
            a0 = (qd_arm - self._qd_arm_prev) / dt + a_arm @ (at_v - tau_prev_total)
            tau_total_arm = at_v - gain @ (qd_arm + dt * a0)
            pb.setJointMotorControlArray(r, joints, pb.TORQUE_CONTROL,
                                         forces=wt + tau_total_arm.tolist(), physicsClientId=c)
            if tcp_force is not None:
                pos = pb.getLinkState(r, self._tcp, computeForwardKinematics=True, physicsClientId=c)[4]
                pb.applyExternalForce(r, self._tcp, tcp_force, pos, pb.WORLD_FRAME, physicsClientId=c)
            if tcp_torque is not None:
                pb.applyExternalTorque(r, self._tcp, tcp_torque, pb.WORLD_FRAME, physicsClientId=c)
            if base_force is not None:
                pos = pb.getBasePositionAndOrientation(r, physicsClientId=c)[0]
                pb.applyExternalForce(r, -1, base_force, pos, pb.WORLD_FRAME, physicsClientId=c)
            if base_torque is not None:
                pb.applyExternalTorque(r, -1, base_torque, pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            self._qd_arm_prev = qd_arm
            tau_prev_total = tau_total_arm
        self._tau_prev_total = tau_prev_total
        self._time_s += self.period_s
        # the joint states the period ends with: the next step's, the feedback's, the truth's
        self._states = pb.getJointStates(r, self._movable, physicsClientId=c)

    def _joint_states(self) -> tuple:
        """The movable joints' states from pybullet now (those read after the last step,
        or read now)."""
        states = self._states
        if states is None:
            states = self._states = pb.getJointStates(self._robot, self._movable,
                                                      physicsClientId=self._cid)
        return states

    def _update_wheel_friction(self) -> None:
        c, r = self._cid, self._robot
        if not self.terrain.patches:  # the same friction everywhere: no wheel positions needed
            mu = float(self.terrain.default_friction)
            for i, j in enumerate(self._wheels):
                if mu != self._wheel_mu[i]:
                    pb.changeDynamics(r, j, lateralFriction=mu, physicsClientId=c)
                    self._wheel_mu[i] = mu
            return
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
        return np.array(self._steer_target)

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
        return dict(zip(self.joint_names(), self.joint_feedback_list(), strict=True))

    def joint_feedback_list(self) -> list[tuple[float, float, float]]:
        """:meth:`joint_feedback` as a list in :meth:`joint_names` order."""
        all_states = self._joint_states()
        states = [all_states[k] for k in self._actuated_in_states]
        wt, at, brk = self._wheel_tau, self._arm_tau, self._brake
        cmd = wt + [0.0] * 4 + at
        held = brk[:4] + [True] * 4 + brk[4:]
        return [(s[0], s[1], s[3] if h else tau) for s, tau, h in zip(states, cmd, held, strict=True)]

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
        # the TCP and the wheels in one query (one forward kinematics; the TCP's velocity unused)
        tcp, *wl = pb.getLinkStates(r, self._tcp_and_wheels, computeLinkVelocity=1,
                                    computeForwardKinematics=True, physicsClientId=c)
        all_states = self._joint_states()
        contacts = pb.getContactPoints(r, self._plane, physicsClientId=c)
        omega, force, slip, normal = [], [], [], []
        radius = self.wheel_radius_m
        for j, ls, k in zip(self._wheels, wl, self._wheels_in_states, strict=True):
            fx, fy = _rolling_direction(ls[5])
            v_ground = ls[6][0] * fx + ls[6][1] * fy
            om = all_states[k][1]
            omega.append(om)
            slip.append(om * radius - v_ground)
            f_long, f_n = 0.0, 0.0
            for cp in contacts:  # (the wheel's, in pybullet's order: linkIndexA=j's answer)
                if cp[3] != j:
                    continue
                f1, d1, f2, d2 = cp[10], cp[11], cp[12], cp[13]
                f_long += (f1 * d1[0] + f2 * d2[0]) * fx + (f1 * d1[1] + f2 * d2[1]) * fy
                f_n += cp[9]
            force.append(f_long)
            normal.append(f_n)
        ext_t, ext_b = self._ext["tcp"].tolist(), self._ext["base"].tolist()
        tq = tcp[5]
        return {
            "base_xytheta": [pos[0], pos[1], _yaw_of_quat(orn)],
            "base_z": pos[2],
            "tcp_pos": list(tcp[4]),
            "tcp_quat": [tq[3], tq[0], tq[1], tq[2]],
            "wheel_omega": omega,
            "wheel_torque": list(self._wheel_tau),
            "wheel_force": force,
            "wheel_slip": slip,
            "wheel_normal": normal,
            "wheel_friction": list(self._wheel_mu),
            "ext_wrench": [a + b for a, b in zip(ext_t, ext_b, strict=True)],
            "ext_wrench_tcp": ext_t,
            "ext_wrench_base": ext_b,
        }

    # --- comparison helpers (tests, docs) -------------------------------------------------
    def mass_matrix(self) -> np.ndarray:
        """The pybullet joint-space mass matrix at the current state, (6 + n, 6 + n) for the
        floating base (base linear and angular velocity first, in pybullet's convention), then the
        movable joints in URDF order."""
        c, r = self._cid, self._robot
        q_all = [s[0] for s in pb.getJointStates(r, self._movable, physicsClientId=c)]
        return np.asarray(pb.calculateMassMatrix(r, q_all, physicsClientId=c))

    def movable_joint_names(self) -> list[str]:
        """Names of the movable joints in the column order of :meth:`mass_matrix` (after 6)."""
        inv = {v: k for k, v in self._joint_index.items()}
        return [inv[j] for j in self._movable]

    def tcp_jacobian(self) -> tuple[np.ndarray, np.ndarray]:
        """The pybullet TCP Jacobian at the current state, ``(J_lin, J_ang)`` each (3, 6 + n), in W,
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
            self._states = None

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
