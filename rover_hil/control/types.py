"""Value types of ``rover_hil.control``: setpoints, the per-cycle result and its status."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from rover_hil.config.rover import N_U, N_WHEELS, LimitsConfig

__all__ = ["ControlResult", "PlatformSetpoint", "QpStatus", "TcpSetpoint", "gravity_hold_command",
           "limits_vectors"]


def _vec(x: object, n: int, name: str) -> np.ndarray:
    from rover_hil.errors import ControlError

    a = np.array(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ControlError(f"{name} needs {n} entries, got shape {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class TcpSetpoint:
    """Desired TCP pose and motion, all in W.

    pos_W (3,) m; quat_wxyz (4,) unit quaternion (w, x, y, z) of R_WD; vel_W (6,) [v m/s; ω rad/s];
    acc_W (6,) [a m/s²; α rad/s²] (used only with feed-forward).
    """

    pos_W: np.ndarray
    quat_wxyz: np.ndarray
    vel_W: np.ndarray = field(default_factory=lambda: np.zeros(6))
    acc_W: np.ndarray = field(default_factory=lambda: np.zeros(6))

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_W", _vec(self.pos_W, 3, "pos_W"))
        q = _vec(self.quat_wxyz, 4, "quat_wxyz")
        nq = float(np.linalg.norm(q))
        if not np.isfinite(nq) or nq < 1e-9:
            from rover_hil.errors import ControlError

            raise ControlError(f"quat_wxyz must be a non-zero finite quaternion, got {q}")
        q = q / nq
        q.setflags(write=False)
        object.__setattr__(self, "quat_wxyz", q)
        R = self._rotation(q)
        R.setflags(write=False)
        object.__setattr__(self, "R_WD", R)
        object.__setattr__(self, "vel_W", _vec(self.vel_W, 6, "vel_W"))
        object.__setattr__(self, "acc_W", _vec(self.acc_W, 6, "acc_W"))

    R_WD: np.ndarray = field(init=False, repr=False, compare=False)

    def rotation(self) -> np.ndarray:
        """R_WD (3, 3), the desired TCP orientation (computed once at construction)."""
        return self.R_WD

    @staticmethod
    def _rotation(quat_wxyz: np.ndarray) -> np.ndarray:
        w, x, y, z = quat_wxyz
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])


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
    u = np.nan_to_num(np.asarray(terms.g_u, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)  # type: ignore[attr-defined]
    u = u.copy()
    u[:N_WHEELS] = 0.0
    return np.clip(u, u_min, u_max)
