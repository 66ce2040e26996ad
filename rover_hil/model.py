"""Rover model for the controller: eqs. (1)-(11) of the paper from the one URDF.

The controller's model is built once from ``configs/urdf/lru.urdf``:

* a planar root joint for the base (``pin.JointModelPlanar``: q = (x, y, cos θ, sin θ), generalised
  velocity = base twist *in the base frame* (vx_b, vy_b, ω)), followed by the six arm joints, so
  z = (ξ, η) with n̄ = 9;
* the four steering and four wheel joints are locked (``pin.buildReducedModel``) at
  ``controller.steering_rad`` and 0, so their masses are lumped into the base;
* the root joint placement is lifted by the base height above ground (0.35 m, derived from the
  URDF: wheel-axle depth below ``base_link`` + wheel radius), so TCP heights are above-ground heights.

Everything that depends only on the description is kept in :class:`RoverModel` (constant); the
per-cycle numbers live in :class:`ModelState` (pinocchio ``Data`` plus preallocated buffers), exactly
pinocchio's model/data split. :func:`update_model` fills the state and returns a :class:`ModelTerms`
whose arrays are *views into the state's buffers*: they stay valid until the next
:func:`update_model` on the same state (copy them if you need to keep them).

Frames and units: W is the world frame (z up, gravity -z), B the base frame (``base_link``: x forward,
y left, z up), T the TCP frame. Lengths m, angles rad, forces N, torques Nm, time s.

Rolling constraint (2), per wheel i at contact (a_i, b_i) (base frame) with steering φ_i:
lateral contact velocity zero, ``-sin φ_i (vx_b - ω b_i) + cos φ_i (vy_b + ω a_i) = 0``. With the
base twist in the base frame A does not depend on θ. A is reduced to r = rank(A) independent rows
and S = blockdiag(S_base, I_6) with S_base an orthonormal basis of null(A_base) (sign fixed: its
largest-magnitude entry is positive; for parallel wheels at φ = 0, S_base = e_x exactly).

Steering is static during impedance tasks (paper Sec. II-A), hence Ṡ = 0 and (7) reduces to
C = Sᵀ C̄ S, so ``Cv = Sᵀ (C̄ ż)`` with ż = S v. The lumped inertia of the steering/wheel links is
taken at ``controller.steering_rad``; A, S and B̄ use the steering angles passed to
:func:`update_model`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from rover_hil import lapack
from rover_hil.config.rover import N_ARM, N_U, N_WHEELS, WHEEL_KEYS, RoverConfig
from rover_hil.config.urdf import ARM_JOINTS, load_urdf_model, model_joint, wheel_radius_from_urdf
from rover_hil.errors import ModelError

__all__ = [
    "ModelState",
    "ModelTerms",
    "RoverModel",
    "constraint_matrix",
    "feasible_base_twist",
    "rolling_basis",
    "forward_tcp",
    "input_matrix_bar",
    "null_space_basis",
    "update_model",
]

N_BASE = 3  # planar base DoF (x, y, θ)
N_BAR = N_BASE + N_ARM  # 9
_RANK_TOL = 1e-2  # relative: steering within ~1 % of a common ICR counts as consistent
STEERING_TOL_RAD = 1e-3  # A, S, B̄ are rebuilt when a steering angle moves more than this


# --------------------------------------------------------------------------------------------
# pure kinematics of the wheels (no pinocchio)
# --------------------------------------------------------------------------------------------
def constraint_matrix(wheel_positions_m: np.ndarray, steering_rad: np.ndarray) -> np.ndarray:
    """Full rolling-constraint Jacobian of the base, eq. (2) restricted to ξ̇.

    Args:
        wheel_positions_m: (4, 2) contact points (a_i, b_i) in the base frame, m.
        steering_rad: (4,) steering angles φ_i, rad.

    Returns:
        (4, 3) matrix A_base with A_base @ [vx_b, vy_b, ω] = lateral contact velocities (m/s).
    """
    a = wheel_positions_m[:, 0]
    b = wheel_positions_m[:, 1]
    s = np.sin(steering_rad)
    c = np.cos(steering_rad)
    return np.column_stack((-s, c, s * b + c * a))


def input_matrix_bar(wheel_positions_m: np.ndarray, steering_rad: np.ndarray) -> np.ndarray:
    """B̄ of eq. (3): (9, 10) map from u = [f_1..f_4 (N), τ_1..τ_6 (Nm)] to generalised forces.

    Wheel force f_i acts along the rolling direction e_i = (cos φ_i, sin φ_i) at contact
    (a_i, b_i): base-frame force e_i f_i and yaw moment (a_i sin φ_i - b_i cos φ_i) f_i. The arm
    torques map 1:1 to η. Rows: [Fx_b, Fy_b, Mz, τ_η(6)], dual to ż = [vx_b, vy_b, ω, η̇].
    """
    a = wheel_positions_m[:, 0]
    b = wheel_positions_m[:, 1]
    s = np.sin(steering_rad)
    c = np.cos(steering_rad)
    out = np.zeros((N_BAR, N_U))
    out[0, :N_WHEELS] = c
    out[1, :N_WHEELS] = s
    out[2, :N_WHEELS] = a * s - b * c
    out[N_BASE:, N_WHEELS:] = np.eye(N_ARM)
    return out


def null_space_basis(a_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent constraint rows and an orthonormal null-space basis of A_base.

    Args:
        a_base: (k, 3) constraint Jacobian of the base.

    Returns:
        (A_red (r, 3), S_base (3, 3 - r)), r = numerical rank of a_base: singular values below
        1e-2 of the largest count as zero, so measured steering angles that miss a common
        instantaneous centre of rotation by sensor noise still give the one feasible direction
        (the least-squares one). Rows of A_red are a subset of the rows of ``a_base`` (chosen by
        column-pivoted QR); S_base has orthonormal columns, tiny entries (< 1e-12) are zeroed
        and each column's largest-magnitude entry is positive.
    """
    _, sv, vt = np.linalg.svd(a_base)
    tol = _RANK_TOL * max(1.0, float(sv[0]) if sv.size else 1.0)
    r = int(np.sum(sv > tol))
    if r:
        rows = np.sort(lapack.pivoted_qr_order(a_base.T)[:r])
        a_red = a_base[rows].copy()
    else:
        a_red = np.zeros((0, a_base.shape[1]))
    s_base = vt[r:].T.copy()
    s_base[np.abs(s_base) < 1e-12] = 0.0
    for j in range(s_base.shape[1]):
        k = int(np.argmax(np.abs(s_base[:, j])))
        if s_base[k, j] < 0.0:
            s_base[:, j] *= -1.0
    return a_red, s_base


# --------------------------------------------------------------------------------------------
# constant model
# --------------------------------------------------------------------------------------------
class RoverModel:
    """The controller's constant rover model (build once, share freely; never mutated).

    Attributes:
        pin_model: reduced pinocchio model (planar root + 6 arm joints), nq = 10, nv = 9.
        n_bar: 9, generalised velocities ż = [vx_b, vy_b, ω, η̇(6)].
        n: reduced dimension at ``controller.steering_rad`` (7 for parallel wheels).
        m: 10 actuators, u = [f_fl, f_fr, f_rl, f_rr (N), τ_1..τ_6 (Nm)].
        wheel_radius_m: wheel radius, m.
        wheel_positions_m: (4, 2) contact points (a_i, b_i) in the base frame, m (fl, fr, rl, rr).
        base_height_m: base_link origin height above flat ground, m.
        tcp_frame_id: pinocchio frame id of the TCP.
        steering_rad: (4,) the steering angles the lumped inertia was built at.
    """

    n_bar: int = N_BAR
    m: int = N_U

    def __init__(self, urdf_path: str | Path, *, tcp_frame: str = "tcp",
                 steering_rad: np.ndarray | tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)) -> None:
        urdf_path = Path(urdf_path)
        if not urdf_path.exists():
            raise ModelError(f"URDF not found: {urdf_path}")
        steer = np.asarray(steering_rad, dtype=float).reshape(-1)
        if steer.shape != (N_WHEELS,):
            raise ModelError(f"steering_rad needs {N_WHEELS} entries (fl, fr, rl, rr), got {steer.shape}")
        full = load_urdf_model(urdf_path)  # (the loader check-config's preflight uses)
        names = list(full.names)
        for j in ARM_JOINTS:
            if j not in names:
                raise ModelError(f"URDF has no joint '{j}'; joints: {names[1:]}")
        q_full = pin.neutral(full)
        lock: list[int] = []
        for i, key in enumerate(WHEEL_KEYS):
            for prefix in ("steer", "wheel"):
                jn = model_joint(prefix, key)
                if jn not in names:
                    raise ModelError(f"URDF has no joint '{jn}'; joints: {names[1:]}")
                jid = full.getJointId(jn)
                lock.append(jid)
                if prefix == "steer":
                    q_full[full.joints[jid].idx_q] = steer[i]
        # wheel geometry from the URDF (full model, neutral pose = steering 0)
        data_full = full.createData()
        pin.forwardKinematics(full, data_full, pin.neutral(full))
        base_id = full.getJointId("root_joint")
        radius = wheel_radius_from_urdf(urdf_path)
        pos = np.zeros((N_WHEELS, 2))
        axle_depth = []
        for i, key in enumerate(WHEEL_KEYS):
            X_BW = data_full.oMi[base_id].actInv(data_full.oMi[full.getJointId(model_joint("wheel", key))])
            pos[i] = X_BW.translation[:2]
            axle_depth.append(-X_BW.translation[2])
        self.wheel_radius_m: float = radius
        self.wheel_positions_m: np.ndarray = pos
        self.wheel_positions_m.setflags(write=False)
        self.base_height_m: float = float(np.mean(axle_depth)) + radius

        red = pin.buildReducedModel(full, lock, q_full)
        red.jointPlacements[1] = pin.SE3(np.eye(3), np.array([0.0, 0.0, self.base_height_m]))
        if not red.existFrame(tcp_frame):
            raise ModelError(f"URDF has no frame '{tcp_frame}' (controller.tcp_frame)")
        self.pin_model = red
        self.tcp_frame_id: int = red.getFrameId(tcp_frame)
        self.steering_rad: np.ndarray = steer.copy()
        self.steering_rad.setflags(write=False)
        self.arm_joint_limits_rad = np.column_stack(
            (red.lowerPositionLimit[4:], red.upperPositionLimit[4:]))
        self.arm_effort_limits_nm = np.asarray(red.effortLimit[3:], dtype=float).copy()
        _, s_base = null_space_basis(constraint_matrix(pos, steer))
        self.n: int = N_ARM + s_base.shape[1]
        self.urdf_path = urdf_path
        # lower-triangle indices for symmetrising pinocchio's CRBA output; pinocchio >= 4 already
        # fills the whole matrix, older versions only the upper triangle (checked once here)
        self._tril = np.tril_indices(N_BAR, -1)
        d = red.createData()
        pin.crba(red, d, pin.randomConfiguration(red, -np.ones(red.nq), np.ones(red.nq)))
        self._crba_symmetric = bool(np.array_equal(d.M, d.M.T))

    @classmethod
    def from_config(cls, cfg: RoverConfig) -> RoverModel:
        """Build from a validated :class:`RoverConfig` (URDF path, TCP frame, steering)."""
        return cls(cfg.urdf_path, tcp_frame=cfg.controller.tcp_frame,
                   steering_rad=cfg.controller.steering_rad)

    def create_state(self) -> ModelState:
        """A fresh pinocchio Data plus preallocated buffers (one per control loop)."""
        return ModelState(self)

    def configuration(self, base_xytheta: np.ndarray, q_arm: np.ndarray,
                      out: np.ndarray | None = None) -> np.ndarray:
        """The pinocchio configuration (10,) = [x, y, cos θ, sin θ, q_arm] from (x, y, θ) and
        q_arm."""
        q = np.empty(N_BAR + 1) if out is None else out
        th = float(base_xytheta[2])
        q[:2] = base_xytheta[:2]
        q[2] = math.cos(th)
        q[3] = math.sin(th)
        q[4:] = q_arm
        return q


# --------------------------------------------------------------------------------------------
# per-cycle state and terms
# --------------------------------------------------------------------------------------------
class ModelTerms:
    """Reduced dynamics (5)-(11) at one state. Arrays are views into :class:`ModelState` buffers.

    Attributes (n = reduced dimension, 7 for parallel wheels):
        n: int.
        S: (9, n) ż = S v, eq. (4).
        A: (r, 9) independent rolling constraints, eq. (2).
        M_bar: (9, 9) symmetric M̄(z).
        M: (n, n) SᵀM̄S, eq. (6); M_inv: (n, n) its inverse.
        Cv: (n,) Sᵀ C̄(z, ż) ż (Ṡ = 0), eq. (7) times v, Nm / N.
        g: (n,) Sᵀ ḡ, eq. (8).
        B_bar: (9, 10), eq. (3); B: (n, 10) SᵀB̄, eq. (9).
        J_bar: (6, 9) TCP Jacobian, LOCAL_WORLD_ALIGNED ([v; ω] in W axes at the TCP);
        J: (6, n) J̄ S, eq. (10).
        v: (n,) reduced velocity (least squares of the measured ż onto range S).
        tcp_pos_W (alias ``pos``): (3,) TCP position in W, m.
        R_WT (alias ``R``): (3, 3) TCP orientation.
        tcp_twist_W (alias ``tcp_twist``): (6,) [v (m/s); ω (rad/s)] in W axes = J v.
        g_u: (10,) gravity compensation in actuator space [0, 0, 0, 0, ḡ_arm] (Nm).
        steering_rad: (4,) the steering angles used.
    """

    __slots__ = ("n", "S", "A", "M_bar", "M", "M_inv", "Cv", "g", "B_bar", "B", "J_bar", "J",
                 "v", "tcp_pos_W", "R_WT", "tcp_twist_W", "g_u", "steering_rad", "q", "zdot")

    def __init__(self, n: int) -> None:
        self.n = n
        self.S = np.zeros((N_BAR, n))
        self.A = np.zeros((N_BAR - n, N_BAR))
        self.M_bar = np.zeros((N_BAR, N_BAR))
        self.M = np.zeros((n, n))
        self.M_inv = np.zeros((n, n))
        self.Cv = np.zeros(n)
        self.g = np.zeros(n)
        self.B_bar = np.zeros((N_BAR, N_U))
        self.B = np.zeros((n, N_U))
        self.J_bar = np.zeros((6, N_BAR))
        self.J = np.zeros((6, n))
        self.v = np.zeros(n)
        self.tcp_pos_W = np.zeros(3)
        self.R_WT = np.eye(3)
        self.tcp_twist_W = np.zeros(6)
        self.g_u = np.zeros(N_U)
        self.steering_rad = np.full(N_WHEELS, np.nan)
        self.q = np.zeros(N_BAR + 1)
        self.zdot = np.zeros(N_BAR)

    # contract aliases
    @property
    def pos(self) -> np.ndarray:
        """The TCP position (3,) in W [m] (alias of ``tcp_pos_W``)."""
        return self.tcp_pos_W

    @property
    def R(self) -> np.ndarray:  # noqa: N802 - contract name
        """The TCP orientation R_WT (3, 3) (alias of ``R_WT``)."""
        return self.R_WT

    @property
    def tcp_twist(self) -> np.ndarray:
        """The TCP twist (6,) [v [m/s]; ω [rad/s]] in W axes (alias of ``tcp_twist_W``)."""
        return self.tcp_twist_W


class ModelState:
    """pinocchio ``Data`` plus preallocated buffers for :func:`update_model` (the "Data")."""

    def __init__(self, model: RoverModel) -> None:
        self.data = model.pin_model.createData()
        self._terms: dict[int, ModelTerms] = {}
        self._tmp_9n: dict[int, np.ndarray] = {}
        self._eye_n: dict[int, np.ndarray] = {}
        self._last: ModelTerms | None = None

    def terms_for(self, n: int) -> ModelTerms:
        """The :class:`ModelTerms` buffers of reduced dimension ``n`` (allocated on first use)."""
        t = self._terms.get(n)
        if t is None:
            t = ModelTerms(n)
            self._terms[n] = t
            self._tmp_9n[n] = np.zeros((n, N_BAR))
            self._eye_n[n] = np.eye(n)
        return t


def _set_steering(model: RoverModel, t: ModelTerms, steering_rad: np.ndarray) -> None:
    """Rebuild A, S, B̄, B for a new steering set (only when it changed)."""
    a_full = constraint_matrix(model.wheel_positions_m, steering_rad)
    a_red, s_base = null_space_basis(a_full)
    t.A.fill(0.0)
    t.A[:, :N_BASE] = a_red
    t.S.fill(0.0)
    t.S[:N_BASE, : s_base.shape[1]] = s_base
    t.S[N_BASE:, s_base.shape[1]:] = np.eye(N_ARM)
    t.B_bar[:] = input_matrix_bar(model.wheel_positions_m, steering_rad)
    np.dot(t.S.T, t.B_bar, out=t.B)
    t.steering_rad[:] = steering_rad


def update_model(model: RoverModel, state: ModelState, *, base_xytheta: np.ndarray,
                 twist_base_b: np.ndarray, q_arm: np.ndarray, dq_arm: np.ndarray,
                 steering_rad: np.ndarray) -> ModelTerms:
    """Evaluate eqs. (1)-(11) at the given state.

    Args:
        model: the rover model (reduced pinocchio model, wheel geometry, TCP frame).
        state: the loop's :class:`ModelState` (pinocchio data and the buffers of the result).
        base_xytheta: (3,) base pose (x m, y m, θ rad) in W.
        twist_base_b: (3,) base twist [vx_b, vy_b (m/s), ω (rad/s)] in the base frame.
        q_arm: (6,) arm joint angles (rad).
        dq_arm: (6,) arm joint velocities (rad/s).
        steering_rad: (4,) steering angles (fl, fr, rl, rr), rad. A, S, B̄ and B are rebuilt only
            when they moved by more than ``STEERING_TOL_RAD`` (Euclidean norm) since the last
            rebuild; ``ModelTerms.steering_rad`` holds the angles they were built from.

    Returns:
        :class:`ModelTerms` (views into ``state``; valid until the next call on ``state``).
    """
    steering_rad = np.asarray(steering_rad, dtype=float)
    last = state._last
    if last is not None:
        ds = steering_rad - last.steering_rad
    if last is not None and float(np.dot(ds, ds)) <= STEERING_TOL_RAD * STEERING_TOL_RAD:
        t = last  # steering (static during impedance tasks) unchanged within tolerance
    else:
        a_base = constraint_matrix(model.wheel_positions_m, steering_rad)
        _, s_base = null_space_basis(a_base)
        t = state.terms_for(N_ARM + s_base.shape[1])
        _set_steering(model, t, steering_rad)
        state._last = t
    pm = model.pin_model
    d = state.data
    q = model.configuration(base_xytheta, q_arm, out=t.q)
    # reduced velocity: S has orthonormal base columns and identity arm block -> v = Sᵀ ż
    zd = t.zdot
    zd[:N_BASE] = twist_base_b
    zd[N_BASE:] = dq_arm
    np.dot(t.S.T, zd, out=t.v)
    np.dot(t.S, t.v, out=zd)  # ż = S v, the feasible part of the measured velocity
    pin.computeJointJacobians(pm, d, q)  # forward kinematics + joint Jacobians
    pin.crba(pm, d, q)
    pin.nonLinearEffects(pm, d, q, zd)
    pin.computeGeneralizedGravity(pm, d, q)
    X = pin.updateFramePlacement(pm, d, model.tcp_frame_id)
    t.J_bar[:] = pin.getFrameJacobian(pm, d, model.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED)
    mb = t.M_bar
    mb[:] = d.M
    if not model._crba_symmetric:
        mb[model._tril] = mb.T[model._tril]
    tmp = state._tmp_9n[t.n]
    np.dot(t.S.T, mb, out=tmp)
    np.dot(tmp, t.S, out=t.M)
    # M⁻¹ by LAPACK Cholesky (M is SPD): one potrf + one potrs against I. Not SPD (only with
    # non-finite input) -> M_inv is NaN, which the controller turns into its safe command.
    c, info = lapack.dpotrf(t.M, lower=0, clean=0)
    if info == 0:
        minv, info = lapack.dpotrs(c, state._eye_n[t.n], lower=0)
    if info == 0:
        t.M_inv[:] = minv
    else:
        t.M_inv.fill(np.nan)
    g_bar = d.g
    np.dot(t.S.T, g_bar, out=t.g)
    np.dot(t.S.T, d.nle, out=t.Cv)
    t.Cv -= t.g
    np.dot(t.J_bar, t.S, out=t.J)
    np.dot(t.J, t.v, out=t.tcp_twist_W)
    t.tcp_pos_W[:] = X.translation
    t.R_WT[:] = X.rotation
    t.g_u[N_WHEELS:] = d.g[N_BASE:]
    return t


def forward_tcp(model: RoverModel, base_xytheta: np.ndarray,
                q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose in W for a base pose (x, y, θ) and arm angles: (pos (3,) m, quat_wxyz (4,))."""
    pm = model.pin_model
    d = pm.createData()
    q = model.configuration(np.asarray(base_xytheta, float), np.asarray(q_arm, float))
    pin.forwardKinematics(pm, d, q)
    X = pin.updateFramePlacement(pm, d, model.tcp_frame_id)
    quat = pin.Quaternion(X.rotation)
    return X.translation.copy(), np.array([quat.w, quat.x, quat.y, quat.z])


def rolling_basis(wheel_positions_m: np.ndarray, steering_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The odometry's linear map: rim speeds from the feasible base twist.

    Args:
        wheel_positions_m: (4, 2) wheel contact points (a_i, b_i) in the base frame, m.
        steering_rad: (4,) steering angles, rad.

    Returns:
        ``(G, S_base)``: S_base (3, n_xi) the feasible base twists (eq. 4, base block), and
        G (4, n_xi) with rim speed of wheel i = G[i] α for the twist S_base α (row i is e_iᵀ of the
        wheel's contact velocity: column i of the base block of B̄, eq. 3). n_xi = 0 if the
        steering set admits no motion.
    """
    _, s_base = null_space_basis(constraint_matrix(wheel_positions_m, steering_rad))
    b_base = input_matrix_bar(wheel_positions_m, steering_rad)[:N_BASE, :N_WHEELS]
    return b_base.T @ s_base, s_base


def feasible_base_twist(model: RoverModel, steering_rad: np.ndarray,
                        v_wheel_rim_m_s: np.ndarray) -> np.ndarray:
    """Least-squares odometry: the feasible base twist [vx_b, vy_b, ω] best explaining rim speeds.

    Args:
        model: the rover model (its wheel contact points).
        steering_rad: (4,) steering angles, rad.
        v_wheel_rim_m_s: (4,) wheel rim speeds ω_i r (m/s), positive = rolling along e_i.

    Returns:
        (3,) twist in the base frame (m/s, m/s, rad/s), restricted to null(A) (zero if the
        steering set admits no motion).
    """
    G, s_base = rolling_basis(model.wheel_positions_m, np.asarray(steering_rad, dtype=float))
    if s_base.shape[1] == 0:
        return np.zeros(3)
    alpha, *_ = np.linalg.lstsq(G, np.asarray(v_wheel_rim_m_s, dtype=float), rcond=None)
    return s_base @ alpha

