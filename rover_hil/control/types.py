"""Value types of ``rover_hil.control``: setpoints, the per-cycle result and its status."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rover_hil.config.rover import N_U, N_WHEELS, LimitsConfig
from rover_hil.errors import ControlError

__all__ = ["ControlResult", "PlatformSetpoint", "QpStatus", "RoverEstimate", "TcpSetpoint",
           "gravity_hold_command", "limits_vectors"]


@dataclass(frozen=True, slots=True)
class RoverEstimate:
    """The estimated state of one cycle, the controllers' input beside the model terms.

    Attributes (arrays; the estimator hands out fresh copies):
        q_arm_rad, dq_arm_rad_s: (6,) arm joint angles [rad] and velocities [rad/s].
        steer_rad: (4,) steering angles the model uses [rad].
        wheel_omega_rad_s: (4,) wheel angular velocities [rad/s].
        wheel_rim_speed_m_s: (4,) wheel rim speeds ω r [m/s].
        base_xytheta: (3,) base pose in W: x [m], y [m], θ [rad].
        twist_base_b: (3,) base twist in the base frame: vx, vy [m/s], ω [rad/s].
    """

    q_arm_rad: np.ndarray
    dq_arm_rad_s: np.ndarray
    steer_rad: np.ndarray
    wheel_omega_rad_s: np.ndarray
    wheel_rim_speed_m_s: np.ndarray
    base_xytheta: np.ndarray
    twist_base_b: np.ndarray

    @classmethod
    def at(cls, q_arm_rad: object, dq_arm_rad_s: object = None, *, wheel_rim_speed_m_s: object = None,
           base_xytheta: object = None, twist_base_b: object = None, steer_rad: object = None,
           wheel_radius_m: float = 1.0) -> RoverEstimate:
        """An estimate from the arm state (others default to zero / rest): tests and benches."""
        def arr(x: object, n: int) -> np.ndarray:
            return np.zeros(n) if x is None else np.array(x, dtype=float).reshape(n)
        rim = arr(wheel_rim_speed_m_s, 4)
        return cls(arr(q_arm_rad, 6), arr(dq_arm_rad_s, 6), arr(steer_rad, 4), rim / wheel_radius_m, rim,
                   arr(base_xytheta, 3), arr(twist_base_b, 3))


_EYE3 = np.eye(3)
_ZERO6 = np.zeros(6)
_ZERO6.setflags(write=False)


def _vec(x: object, n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ControlError(f"{name} needs {n} entries, got shape {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class TcpSetpoint:
    """Desired TCP pose and motion, all in W.

    pos_W (3,) m; R_WD (3, 3) the desired TCP orientation (a rotation matrix); vel_W (6,)
    [v m/s; ω rad/s]; acc_W (6,) [a m/s²; α rad/s²] (used only with feed-forward). From a
    quaternion: :meth:`from_quat`.
    """

    pos_W: np.ndarray
    R_WD: np.ndarray
    vel_W: np.ndarray = field(default_factory=lambda: _ZERO6)
    acc_W: np.ndarray = field(default_factory=lambda: _ZERO6)

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_W", _vec(self.pos_W, 3, "pos_W"))
        R = np.array(self.R_WD, dtype=float)
        if R.shape != (3, 3) or not np.isfinite(R).all() or float(np.abs(R @ R.T - _EYE3).max()) > 1e-6:
            raise ControlError(f"R_WD must be a finite 3x3 rotation matrix (R Rᵀ = I), got {R!r}")
        R.setflags(write=False)
        object.__setattr__(self, "R_WD", R)
        if self.vel_W is not _ZERO6:
            object.__setattr__(self, "vel_W", _vec(self.vel_W, 6, "vel_W"))
        if self.acc_W is not _ZERO6:
            object.__setattr__(self, "acc_W", _vec(self.acc_W, 6, "acc_W"))

    @classmethod
    def from_quat(cls, pos_W: object, quat_wxyz: object, **motion: object) -> TcpSetpoint:
        """A setpoint from a unit quaternion (w, x, y, z) of R_WD (normalised here)."""
        q = _vec(quat_wxyz, 4, "quat_wxyz")
        nq = float(np.linalg.norm(q))
        if not np.isfinite(nq) or nq < 1e-9:
            raise ControlError(f"quat_wxyz must be a non-zero finite quaternion, got {q}")
        R = pin.Quaternion(float(q[0]), float(q[1]), float(q[2]), float(q[3])).normalized().toRotationMatrix()
        return cls(pos_W, R, **motion)  # type: ignore[arg-type]

    def rotation(self) -> np.ndarray:
        """R_WD (3, 3), the desired TCP orientation."""
        return self.R_WD

    @property
    def quat_wxyz(self) -> np.ndarray:
        """R_WD as a unit quaternion (w, x, y, z)."""
        q = pin.Quaternion(self.R_WD)
        return np.array([q.w, q.x, q.y, q.z])


@dataclass(frozen=True)
class PlatformSetpoint:
    """Desired base pose xytheta (3,) (x m, y m, θ rad) and velocity vel (3,) (m/s, m/s, rad/s), W."""

    xytheta: np.ndarray
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "xytheta", _vec(self.xytheta, 3, "xytheta"))
        object.__setattr__(self, "vel", _vec(self.vel, 3, "vel"))


class QpStatus(str, enum.Enum):
    """Outcome of one allocation cycle."""

    OK = "ok"  # primary solver solved
    OK_FALLBACK = "ok_fallback"  # primary failed, the fallback solved in the same cycle
    FAILED_SAFE_COMMAND = "failed_safe_command"  # both failed: bounded safe command returned


@dataclass(frozen=True)
class ControlResult:
    """One control cycle.

    u (10,): TOTAL command [f_fl, f_fr, f_rl, f_rr (N), τ_1..τ_6 (Nm)], gravity compensation
    included; always finite and within [u_min, u_max].
    F_imp, F (6,): commanded and achieved TCP wrench [N; Nm], W axes (platform mode: planar
    (Fx, Fy, Mz) in the base frame, padded as [Fx, Fy, 0, 0, 0, Mz]).
    tau_R, tau_N, tau_N_des (n,): range-space torque Jᵀ F, null-space torque N B u and the
    desired null-space torque (generalised forces in v coordinates).
    J_u, J_R, J_N: cost terms (16)-(18) at the solution (J_u of the task part, i.e. without
    gravity compensation). active (10,): bounds active (within 1e-6 relative).
    stage_us: wall time of "impedance" and "allocation" in µs ("allocation" includes the
    diagnostics; whole-body results add "qp": projector, QP assembly and solve only).
    """

    u: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    F_imp: np.ndarray
    F: np.ndarray
    tau_R: np.ndarray
    tau_N: np.ndarray
    tau_N_des: np.ndarray
    J_u: float
    J_R: float
    J_N: float
    status: QpStatus
    iterations: int
    solve_us: float
    active: np.ndarray
    stage_us: dict[str, float]
    solver: str = ""
    detail: str = ""


def limits_vectors(limits: LimitsConfig | tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(u_min, u_max) (10,) from a :class:`LimitsConfig` (symmetric bounds) or a pair."""
    if isinstance(limits, LimitsConfig):
        u_max = np.concatenate([np.full(N_WHEELS, limits.wheel_force_n), limits.arm_torque_nm])
        return -u_max, u_max
    u_min = np.asarray(limits[0], dtype=float).reshape(N_U)
    u_max = np.asarray(limits[1], dtype=float).reshape(N_U)
    return u_min, u_max


def gravity_hold_command(model: object, terms: object,
                         limits: LimitsConfig | tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The bounded safe command (10,): wheels 0 N, arm = gravity compensation, clipped to bounds.

    Non-finite gravity terms are replaced by 0, so the result is always finite and in bounds.
    """
    del model
    u_min, u_max = limits_vectors(limits)
    u = np.nan_to_num(np.asarray(terms.g_u, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)  # type: ignore[attr-defined]
    u = u.copy()
    u[:N_WHEELS] = 0.0
    return np.clip(u, u_min, u_max)
