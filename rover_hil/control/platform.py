"""Platform-only impedance and wheel-force distribution, the paper's (26)-(28).

    f* = argmin ½ fᵀ Q̃_u f + ½ sᵀ Q̃_R s   s.t.  B̃ f - F̃_imp = s,  f_min ≤ f ≤ f_max

f ∈ R⁴ wheel forces (N), s ∈ R³ slack, B̃ (3, 4) the base rows of B̄ (force along each rolling
direction to base-frame (Fx, Fy, Mz)), F̃_imp the planar impedance wrench in the base frame.
Condensed: s is eliminated, P = Q̃_u + B̃ᵀQ̃_RB̃, p = -B̃ᵀQ̃_R F̃_imp (4 variables, box bounds);
:func:`solve_platform_literal` keeps s as a variable with the equality (27) (tests show equality).

The arm is held meanwhile: gravity compensation + the null-space joint impedance gains towards
``q_arm_hold`` (clipped to the arm bounds).
"""

from __future__ import annotations

import time

import numpy as np
import piqp

from rover_hil.config.rover import N_ARM, N_U, N_WHEELS, ControllerConfig
from rover_hil.control.allocator import SolverChain, input_weights
from rover_hil.control.types import (
    ControlResult,
    PlatformSetpoint,
    QpStatus,
    RoverEstimate,
    limits_vectors,
)
from rover_hil.errors import ControlError
from rover_hil.model import ModelTerms, RoverModel

__all__ = ["PlatformController", "planar_impedance_b", "solve_platform_literal"]


def planar_impedance_b(base_xytheta: np.ndarray, twist_base_b: np.ndarray,
                       setpoint: PlatformSetpoint, k: np.ndarray, d: np.ndarray) -> np.ndarray:
    """F̃_imp (3,) = -K x̃_b - D (ξ̇_b - ξ̇_des,b): (Fx N, Fy N, Mz Nm) in the base frame.

    The pose error x̃ = ξ - ξ_des (θ wrapped to (-π, π]) and the desired world velocity are
    rotated into the base frame by R(θ)ᵀ.
    """
    c, s = np.cos(base_xytheta[2]), np.sin(base_xytheta[2])
    ex = base_xytheta[0] - setpoint.xytheta[0]
    ey = base_xytheta[1] - setpoint.xytheta[1]
    eth = (base_xytheta[2] - setpoint.xytheta[2] + np.pi) % (2 * np.pi) - np.pi
    vx, vy = setpoint.vel[0], setpoint.vel[1]
    e = np.array([c * ex + s * ey, -s * ex + c * ey, eth])
    de = np.array([twist_base_b[0] - (c * vx + s * vy), twist_base_b[1] - (-s * vx + c * vy),
                   twist_base_b[2] - setpoint.vel[2]])
    return -k * e - d * de


def solve_platform_literal(q_u: np.ndarray, q_r: np.ndarray, B_t: np.ndarray, F_imp: np.ndarray,
                           f_min: np.ndarray, f_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(26)-(28) verbatim with y = (f (4), s (3)); piqp. Returns (f, s)."""
    P = np.diag(np.concatenate([q_u, q_r]))
    A = np.hstack([B_t, -np.eye(3)])
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-11
    solver.settings.eps_rel = 1e-11
    solver.setup(np.asfortranarray(P), np.zeros(7), np.asfortranarray(A), np.asarray(F_imp, float),
                 None, None, None, np.concatenate([f_min, np.full(3, -np.inf)]),
                 np.concatenate([f_max, np.full(3, np.inf)]))
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        raise ControlError(f"literal platform QP not solved by piqp: {status}")
    y = np.array(solver.result.x)
    return y[:4], y[4:]


class PlatformController:
    """Platform-only impedance (26)-(28); the arm holds ``q_arm_hold``.

    Args:
        model: the rover model. ctrl: ``cfg.controller`` (``platform`` gains, ``allocation``
        q_u / power_eps / q_r_platform / solver, ``limits``, ``nullspace`` gains for the arm hold).
        q_arm_hold: (6,) rad.
    """

    def __init__(self, model: RoverModel, ctrl: ControllerConfig, *, q_arm_hold: np.ndarray) -> None:
        q0 = np.asarray(q_arm_hold, dtype=float)
        if q0.shape != (N_ARM,):
            raise ControlError(f"q_arm_hold needs {N_ARM} entries, got {q0.shape}")
        self.model = model
        self.ctrl = ctrl
        self.q_hold = q0.copy()
        self.k = np.asarray(ctrl.platform.stiffness, dtype=float)
        self.d = np.asarray(ctrl.platform.damping, dtype=float)
        self.alloc = ctrl.allocation
        self.q_r = np.asarray(ctrl.allocation.q_r_platform, dtype=float)
        self.u_min, self.u_max = limits_vectors(ctrl.limits)
        self.chain = SolverChain(ctrl.allocation.solver, ctrl.allocation.fallback)
        self._qu = np.zeros(N_U)
        self._P = np.zeros((N_WHEELS, N_WHEELS))

    def set_limits(self, u_min: np.ndarray, u_max: np.ndarray) -> None:
        """Replace the bounds (10,) on the total command."""
        u_min = np.asarray(u_min, dtype=float).reshape(N_U)
        u_max = np.asarray(u_max, dtype=float).reshape(N_U)
        if np.any(u_min > u_max):
            raise ControlError("u_min must be <= u_max element-wise")
        self.u_min, self.u_max = u_min.copy(), u_max.copy()

    def arm_hold(self, terms: ModelTerms, q_arm: np.ndarray, dq_arm: np.ndarray) -> np.ndarray:
        """Arm torques (6,) Nm that hold the pose in platform mode: gravity compensation plus the
        null-space joint impedance (stiffness, optional damping) to ``q_hold``; not yet bounded."""
        ns = self.ctrl.nullspace
        arm = terms.g_u[N_WHEELS:] + ns.stiffness_nm_rad * (self.q_hold - q_arm)
        if ns.damping_nms_rad:
            arm = arm - ns.damping_nms_rad * dq_arm
        return arm

    def step(self, terms: ModelTerms, setpoint: PlatformSetpoint, est: RoverEstimate) -> ControlResult:
        """One cycle of (26)-(28) plus the arm hold. Never NaN, never out of bounds."""
        t0 = time.perf_counter_ns()
        F_t = planar_impedance_b(est.base_xytheta, est.twist_base_b, setpoint, self.k, self.d)
        arm = self.arm_hold(terms, est.q_arm_rad, est.dq_arm_rad_s)
        t1 = time.perf_counter_ns()
        B_t = terms.B_bar[:3, :N_WHEELS]
        qu = input_weights(self.alloc, est.wheel_rim_speed_m_s, out=self._qu)[:N_WHEELS]
        P = self._P
        np.matmul(B_t.T * self.q_r, B_t, out=P)
        P.flat[:: N_WHEELS + 1] += qu
        p = -(B_t.T @ (self.q_r * F_t))
        lb = self.u_min[:N_WHEELS]
        ub = self.u_max[:N_WHEELS]
        x, status, iters, solve_us, solver = self.chain.solve(P, p, lb, ub)
        detail = ""
        u = np.zeros(N_U)
        if x is None or not np.isfinite(F_t).all():
            status = QpStatus.FAILED_SAFE_COMMAND
            detail = solver if x is None else "non-finite platform wrench"
            x = np.zeros(N_WHEELS)
        u[:N_WHEELS] = x
        u[N_WHEELS:] = np.nan_to_num(arm, nan=0.0, posinf=0.0, neginf=0.0)
        np.clip(u, self.u_min, self.u_max, out=u)
        f = u[:N_WHEELS]
        F3 = B_t @ f
        s = F3 - F_t
        n = terms.n
        tau = terms.B @ np.concatenate([f, np.zeros(N_ARM)])
        tol = 1e-6 * (1.0 + np.abs(self.u_max - self.u_min))
        t2 = time.perf_counter_ns()
        pad = np.array([0, 1, 5])
        F_imp6 = np.zeros(6)
        F_imp6[pad] = np.nan_to_num(F_t)
        F6 = np.zeros(6)
        F6[pad] = F3
        return ControlResult(
            u=u, u_min=self.u_min.copy(), u_max=self.u_max.copy(), F_imp=F_imp6, F=F6,
            tau_R=tau, tau_N=np.zeros(n), tau_N_des=np.zeros(n),
            J_u=0.5 * float(f @ (qu * f)), J_R=0.5 * float(np.nan_to_num(s) @ (self.q_r * np.nan_to_num(s))),
            J_N=0.0, status=status, iterations=iters, solve_us=solve_us,
            active=(u <= self.u_min + tol) | (u >= self.u_max - tol),
            stage_us={"impedance": (t1 - t0) * 1e-3, "allocation": (t2 - t1) * 1e-3},
            solver=solver if x is not None else "", detail=detail)
