"""The plain baseline: transposed-Jacobian impedance, clipped at the limits, no QP.

What a controller without the paper's allocation would do (the comparison of issue 7):

- whole body: the same impedance wrench (12) and null-space task as
  :class:`rover_hil.control.WholeBodyController`, mapped to generalised forces
  τ = Jᵀ F_imp + N τ_N,des and to actuators by the minimum-norm inverse of B (n, 10)
  (wheel forces split evenly, arm torques one to one), gravity compensation added, then every
  entry clipped to [u_min, u_max] independently;
- platform: the same planar impedance (26) as :class:`rover_hil.control.PlatformController`,
  split over the wheels by the minimum-norm inverse of B̃ (3, 4) (for parallel wheels: an equal
  share of Fx per wheel), clipped.

Both return the same :class:`rover_hil.control.ControlResult` with the same diagnostics
(J_u, J_R, J_N weighted by the configured Q_u, Q_R, Q_N), so a log of the baseline reads like a
log of the QP controller. Pure maths, no I/O.
"""

from __future__ import annotations

import time

import numpy as np

from rover_hil.config.rover import N_ARM, N_U, N_WHEELS
from rover_hil.control import (
    ControlResult,
    PlatformController,
    PlatformSetpoint,
    QpStatus,
    RoverEstimate,
    TcpSetpoint,
    WholeBodyController,
)
from rover_hil.control.allocator import input_weights
from rover_hil.control.platform import planar_impedance_b
from rover_hil.errors import ControlError
from rover_hil.model import ModelTerms

__all__ = ["BASELINE_SOLVER", "PlainPlatformController", "PlainWholeBodyController",
           "clipped_allocation", "make_plain_controller"]

#: ``ControlResult.solver`` of the baseline (recorded as such in no field, but visible in tests).
BASELINE_SOLVER = "plain-clip"


def clipped_allocation(B: np.ndarray, tau: np.ndarray, g_u: np.ndarray, u_min: np.ndarray,
                       u_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain allocation: u = clip(B⁺ τ + g_u, u_min, u_max).

    Args:
        B: (n, m) input matrix (generalised force per actuator unit: N or Nm per N or Nm).
        tau: (n,) desired task generalised force (N / Nm), gravity not included.
        g_u: (m,) gravity compensation in actuator space (N / Nm).
        u_min: (m,) lower bounds on the total command (N / Nm).
        u_max: (m,) upper bounds on the total command (N / Nm).

    Returns:
        (u, x): u (m,) the total, clipped command; x = u - g_u (m,) its task part.
    """
    x = np.linalg.pinv(B) @ np.asarray(tau, dtype=float)
    u = np.clip(np.nan_to_num(x + g_u, nan=0.0, posinf=0.0, neginf=0.0), u_min, u_max)
    return u, u - g_u


class PlainWholeBodyController(WholeBodyController):
    """Whole-body impedance (12) + null-space task, τ-to-u by B⁺, clipped; no QP.

    Same constructor as :class:`WholeBodyController`; ``step`` has the same signature and
    returns a :class:`ControlResult` (status always ``ok`` unless the task-space inertia is
    singular, then the bounded safe command).
    """

    def step(self, terms: ModelTerms, setpoint: TcpSetpoint, est: RoverEstimate) -> ControlResult:
        """One cycle of the plain law (same signature as the QP controllers)."""
        q_arm, dq_arm, wheel_rim_speed_m_s = est.q_arm_rad, est.dq_arm_rad_s, est.wheel_rim_speed_m_s
        t0 = time.perf_counter_ns()
        n = terms.n
        b = self._buffers(n)
        ok_imp = self.impedance(terms, setpoint, b)
        t1 = time.perf_counter_ns()
        F_imp = self._F_imp.copy()
        if not ok_imp or not np.isfinite(F_imp).all():
            return self._safe(terms, b, t0, t1, "singular task-space inertia or non-finite wrench")
        J = terms.J
        T: np.ndarray
        if self._dynamic:
            T = b.Lam @ b.JMinv  # (J^{M+})ᵀ = Λ J M⁻¹, (6, n)
        else:
            T = np.linalg.solve(J @ J.T, J)
        N = np.eye(n) - J.T @ T
        tau_des = np.zeros(n)
        tau_des[n - N_ARM:] = self._kn * (self.q_target - q_arm)
        if self._dn:
            tau_des[n - N_ARM:] -= self._dn * dq_arm
        Ntau = N @ tau_des
        u, x = clipped_allocation(terms.B, J.T @ F_imp + Ntau, terms.g_u, self.u_min, self.u_max)
        tau = terms.B @ x
        F = T @ tau
        tau_R = J.T @ F
        tau_N = tau - tau_R
        qu = input_weights(self.alloc, wheel_rim_speed_m_s)
        dF = F_imp - F
        dN = Ntau - tau_N
        q_n = b.q_n
        active = (u <= self._act_lo) | (u >= self._act_hi)
        t2 = time.perf_counter_ns()
        return ControlResult(
            u=u, u_min=self.u_min, u_max=self.u_max, F_imp=F_imp, F=F, tau_R=tau_R, tau_N=tau_N,
            tau_N_des=tau_des, J_u=0.5 * float(x @ (qu * x)), J_R=0.5 * float(dF @ (self.q_r * dF)),
            J_N=0.5 * float(dN @ (q_n * dN)), status=QpStatus.OK, iterations=0, solve_us=0.0,
            active=active,
            stage_us={"impedance": (t1 - t0) * 1e-3, "allocation": (t2 - t1) * 1e-3, "qp": 0.0},
            solver=BASELINE_SOLVER)


class PlainPlatformController(PlatformController):
    """Platform-only impedance (26) split by B̃⁺ (equal share for parallel wheels), clipped.

    Same constructor, ``step`` signature and result as :class:`PlatformController`; the arm
    holds its pose the same way.
    """

    def step(self, terms: ModelTerms, setpoint: PlatformSetpoint, est: RoverEstimate) -> ControlResult:
        """One cycle of the plain platform law (same signature as the QP controllers)."""
        t0 = time.perf_counter_ns()
        F_t = np.nan_to_num(planar_impedance_b(est.base_xytheta, est.twist_base_b, setpoint, self.k, self.d))
        arm = self.arm_hold(terms, est.q_arm_rad, est.dq_arm_rad_s)
        t1 = time.perf_counter_ns()
        B_t = terms.B_bar[:3, :N_WHEELS]
        u = np.zeros(N_U)
        u[:N_WHEELS], _ = clipped_allocation(B_t, F_t, np.zeros(N_WHEELS),
                                             self.u_min[:N_WHEELS], self.u_max[:N_WHEELS])
        u[N_WHEELS:] = np.clip(np.nan_to_num(arm), self.u_min[N_WHEELS:], self.u_max[N_WHEELS:])
        f = u[:N_WHEELS]
        F3 = B_t @ f
        s = F3 - F_t
        qu = input_weights(self.alloc, est.wheel_rim_speed_m_s)[:N_WHEELS]
        tau = terms.B @ np.concatenate([f, np.zeros(N_ARM)])
        tol = 1e-6 * (1.0 + np.abs(self.u_max - self.u_min))
        pad = np.array([0, 1, 5])
        F_imp6 = np.zeros(6)
        F_imp6[pad] = F_t
        F6 = np.zeros(6)
        F6[pad] = F3
        t2 = time.perf_counter_ns()
        return ControlResult(
            u=u, u_min=self.u_min.copy(), u_max=self.u_max.copy(), F_imp=F_imp6, F=F6,
            tau_R=tau, tau_N=np.zeros(terms.n), tau_N_des=np.zeros(terms.n),
            J_u=0.5 * float(f @ (qu * f)), J_R=0.5 * float(s @ (self.q_r * s)), J_N=0.0,
            status=QpStatus.OK, iterations=0, solve_us=0.0,
            active=(u <= self.u_min + tol) | (u >= self.u_max - tol),
            stage_us={"impedance": (t1 - t0) * 1e-3, "allocation": (t2 - t1) * 1e-3},
            solver=BASELINE_SOLVER)


def make_plain_controller(qp_controller: WholeBodyController | PlatformController
                          ) -> PlainWholeBodyController | PlainPlatformController:
    """The plain counterpart of a built QP controller (same model, config, arm target/hold)."""
    if isinstance(qp_controller, WholeBodyController):
        c = PlainWholeBodyController(qp_controller.model, qp_controller.ctrl,
                                     q_arm_nullspace_target=qp_controller.q_target)
        c.set_limits(qp_controller.u_min, qp_controller.u_max)
        return c
    if isinstance(qp_controller, PlatformController):
        p = PlainPlatformController(qp_controller.model, qp_controller.ctrl,
                                    q_arm_hold=qp_controller.q_hold)
        p.set_limits(qp_controller.u_min, qp_controller.u_max)
        return p

    raise ControlError(f"no plain counterpart of {type(qp_controller).__name__}; valid: "
                       "['WholeBodyController', 'PlatformController']")
