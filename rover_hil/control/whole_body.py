"""Whole-body impedance controller: (12) at the TCP, then the allocator (15)-(25) every cycle.

Pure maths on preallocated buffers (no I/O, no logging). Construct once per run; ``step`` is called
every control cycle with fresh :class:`rover_hil.model.ModelTerms`.
"""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np
import pinocchio as pin

from rover_hil.config.rover import N_ARM, N_U, ControllerConfig
from rover_hil.control.allocator import SolverChain, input_weights, q_n_weights, solve_literal
from rover_hil.control.impedance import DampingDesign, spd_inverse
from rover_hil.control.types import (
    ControlResult,
    QpStatus,
    RoverEstimate,
    TcpSetpoint,
    gravity_hold_command,
    limits_vectors,
)
from rover_hil.errors import ControlError
from rover_hil.model import ModelTerms, RoverModel

__all__ = ["WholeBodyController", "wrench_error_weights"]


def wrench_error_weights(q_r: tuple[float, ...] | np.ndarray, k: np.ndarray) -> np.ndarray:
    """Stiffness-consistent diag(Q_R) (6,) for (17): ``q_r`` on the stiffness-normalised wrench error.

    The controller uses ``allocation.q_r`` as given; this helper computes the weights a config
    should set (scenario ``torque-limit`` sets [1, 1, 1, 36, 36, 36] = this of q_r = 1 at the
    paper's stiffness).

    J_R = ½ (F_imp - F)ᵀ diag(q_r ⊙ k_ref / k) (F_imp - F) with k (6,) the impedance stiffness
    (N/m ×3, Nm/rad ×3) and k_ref = k[0] (translational, N/m), so J_R is ``q_r`` times k_ref times
    the potential energy ½ δFᵀK⁻¹δF (J) that the wrench error δF would store in the impedance
    spring: a unit-consistent measure in which 1 N and 1 Nm of error are compared by the pose
    error they stand for. The translational entries are ``q_r`` unchanged (1/N²); with the
    paper's 450 N/m and 12.5 Nm/rad the rotational entries are 36 ``q_r`` (1/(Nm)²), so 1 Nm of
    moment error weighs like 6 N of force error. Entries with k = 0 keep ``q_r``.

    Why: with the raw Q_R = I, a moment error costs the same as a force error of the same number,
    i.e. 36× less per pose error. When a joint bound is active (paper Fig. 8, joint 2 at 5 Nm),
    the QP then gives up almost only the TCP moment: the TCP orientation loses its stiffness and
    damping, the wrist rotates by > 1 rad under the push, the null-space joint springs (W = M:
    projected onto the base direction) drive the platform, and the run diverges
    (``tests/test_torque_limit.py``).
    """
    q = np.asarray(q_r, dtype=float).reshape(6)
    k = np.asarray(k, dtype=float).reshape(6)
    scale = np.ones(6)
    pos = k > 0.0
    scale[pos] = k[0] / k[pos] if k[0] > 0.0 else 1.0
    return q * scale


class _Buffers:
    """Preallocated work arrays for one reduced dimension n."""

    def __init__(self, n: int) -> None:
        self.JMinv = np.zeros((6, n))
        self.Linv = np.zeros((6, 6))
        self.Lam = np.zeros((6, 6))
        self.Lam_flat = self.Lam.reshape(-1)
        self.T = np.zeros((6, n))  # (J^{W+})ᵀ
        self.N = np.zeros((n, n))
        self.JtT = np.zeros((n, n))
        self.H = np.zeros((6 + n, N_U))
        self.y = np.zeros(6 + n)
        self.P = np.zeros((N_U, N_U))
        self.p = np.zeros(N_U)
        self.tau_des = np.zeros(n)
        self.Ntau = np.zeros(n)
        self.eye = np.eye(n)
        self.w_n = np.zeros(n)
        self.w_rn = np.zeros(6 + n)
        self.w_rn_col = np.zeros((6 + n, 1))
        self.nw_rn = np.zeros(6 + n)
        self.P_diag = self.P.reshape(-1)[:: N_U + 1]  # writable view of diag(P)
        self.tau_des_arm = self.tau_des[n - N_ARM:]
        self.q_n = np.zeros(n)


class WholeBodyController:
    """Cartesian impedance at the TCP (12) + QP allocation (15)-(25) over wheels and arm.

    Args:
        model: the constant rover model.
        ctrl: ``cfg.controller`` (impedance gains, null-space task, allocation weights, limits).
        q_arm_nullspace_target: (6,) rad, target of the null-space joint impedance (used when
            ``ctrl.nullspace.target_rad`` is None; normally the initial arm pose).
        formulation: ``"condensed"`` (fast, default) or ``"literal"`` (the paper's (22)-(25)
            with F and τ_N as variables, solved by piqp; for debugging, slow).
    """

    def __init__(self, model: RoverModel, ctrl: ControllerConfig, *,
                 q_arm_nullspace_target: np.ndarray,
                 formulation: Literal["condensed", "literal"] = "condensed") -> None:
        if formulation not in ("condensed", "literal"):
            raise ControlError(f"formulation '{formulation}' invalid; valid: ['condensed', 'literal']")
        target = ctrl.nullspace.target_rad
        q0 = np.asarray(q_arm_nullspace_target if target is None else target, dtype=float)
        if q0.shape != (N_ARM,):
            raise ControlError(f"q_arm_nullspace_target needs {N_ARM} entries, got {q0.shape}")
        self.model = model
        self.ctrl = ctrl
        self.formulation = formulation
        self.q_target = q0.copy()
        imp = ctrl.impedance
        self.k = np.array([imp.stiffness_trans_n_m] * 3 + [imp.stiffness_rot_nm_rad] * 3)
        self.k_sqrt = np.sqrt(self.k)
        self.zeta = imp.damping_ratio
        self.feedforward = imp.feedforward
        self._dynamic = ctrl.nullspace.weighting == "dynamic"
        self._kn = ctrl.nullspace.stiffness_nm_rad
        self._dn = ctrl.nullspace.damping_nms_rad
        alloc = ctrl.allocation
        self.alloc = alloc
        self.q_r = np.asarray(alloc.q_r, dtype=float)
        self.w_r = np.sqrt(self.q_r)
        self._apply_limits(*limits_vectors(ctrl.limits))
        self._joint_range = alloc.joint_range
        self._h = alloc.joint_range_horizon_s
        self.chain = SolverChain(alloc.solver, alloc.fallback,
                                 daqp={"soft_rows": True} if alloc.joint_range else {})
        self._q_lim = model.arm_joint_limits_rad
        self.damping = DampingDesign(self.k, self.zeta)
        self._buf: dict[int, _Buffers] = {}
        self._eye6 = np.eye(6)
        self._qu = input_weights(alloc, np.zeros(4))  # arm entries fixed, wheels per cycle
        self._qu_w = self._qu[:4]
        self._power = alloc.q_u == "power"
        self._eps = alloc.power_eps
        self._D = np.zeros((6, 6))
        self._e = np.zeros(12)  # [pose error (6); velocity error (6)]
        self._F_imp = np.zeros(6)
        self._lb = np.zeros(N_U)
        self._t_qp = 0
        self._ub = np.zeros(N_U)
        self._tau = np.zeros(N_U)
        self._ff_data = model.pin_model.createData() if self.feedforward else None
        self.last_D = self.damping.D

    # ---------------------------------------------------------------------------------------
    def set_limits(self, u_min: np.ndarray, u_max: np.ndarray) -> None:
        """Replace the bounds (10,) on the total command (e.g. a scenario's limit override)."""
        u_min = np.asarray(u_min, dtype=float).reshape(N_U)
        u_max = np.asarray(u_max, dtype=float).reshape(N_U)
        if np.any(u_min > u_max):
            raise ControlError("u_min must be <= u_max element-wise")
        self._apply_limits(u_min, u_max)

    def _apply_limits(self, u_min: np.ndarray, u_max: np.ndarray) -> None:
        self.u_min, self.u_max = u_min.copy(), u_max.copy()
        self.u_min.setflags(write=False)
        self.u_max.setflags(write=False)
        tol = 1e-6 * (1.0 + np.abs(u_max - u_min))
        self._act_lo = self.u_min + tol  # "active" when within tol of a bound
        self._act_hi = self.u_max - tol

    def _buffers(self, n: int) -> _Buffers:
        b = self._buf.get(n)
        if b is None:
            b = _Buffers(n)
            b.q_n[:] = q_n_weights(self.alloc.q_n, n)
            b.w_n[:] = np.sqrt(b.q_n)
            b.w_rn[:6] = self.w_r
            b.w_rn[6:] = b.w_n
            b.w_rn_col[:, 0] = b.w_rn
            b.nw_rn[:] = -b.w_rn
            self._buf[n] = b
        return b

    # ---------------------------------------------------------------------------------------
    def impedance(self, terms: ModelTerms, setpoint: TcpSetpoint, b: _Buffers) -> bool:
        """F_imp (12) into ``self._F_imp``; fills Λ, J M⁻¹ in ``b``. False if J is singular."""
        np.dot(terms.J, terms.M_inv, out=b.JMinv)
        np.dot(b.JMinv, terms.J.T, out=b.Linv)
        if not spd_inverse(b.Linv, b.Lam, self._eye6) or not math.isfinite(
                float(np.dot(b.Lam_flat, b.Lam_flat))):
            return False
        D = self.damping(b.Lam)  # 2ζ (Λ # K), double diagonalisation
        e = self._e
        np.subtract(terms.tcp_pos_W, setpoint.pos_W, out=e[:3])
        e[3:6] = pin.log3(terms.R_WT @ setpoint.R_WD.T)
        np.subtract(terms.tcp_twist_W, setpoint.vel_W, out=e[6:])
        F = self._F_imp
        np.dot(D, e[6:], out=F)
        F += self.k * e[:6]
        np.negative(F, out=F)
        if self.feedforward:
            F += self._feedforward(terms, setpoint, b)
        return True

    def _feedforward(self, terms: ModelTerms, sp: TcpSetpoint, b: _Buffers) -> np.ndarray:
        """M_c ẍ_des + C_c ẋ_des, (13)-(14), with J^{M+} = M⁻¹JᵀΛ.

        (14) is implemented as C_c = (J^{M+})ᵀ C J^{M+} - Λ J̇ J^{M+} (the standard task-space
        Coriolis matrix; the paper's second term is dimensionally a typo).
        """
        pm = self.model.pin_model
        d = self._ff_data
        C_bar = pin.computeCoriolisMatrix(pm, d, terms.q, terms.zdot)
        C = terms.S.T @ C_bar @ terms.S
        pin.computeJointJacobiansTimeVariation(pm, d, terms.q, terms.zdot)
        Jdot = pin.getFrameJacobianTimeVariation(pm, d, self.model.tcp_frame_id,
                                                 pin.LOCAL_WORLD_ALIGNED) @ terms.S
        b.T[:] = b.Lam @ b.JMinv
        vq = b.T.T @ sp.vel_W  # J^{M+} ẋ_des
        return b.Lam @ sp.acc_W + b.T @ (C @ vq) - b.Lam @ (Jdot @ vq)

    # ---------------------------------------------------------------------------------------
    def step(self, terms: ModelTerms, setpoint: TcpSetpoint, est: RoverEstimate) -> ControlResult:
        """One cycle: impedance wrench, projector, QP, diagnostics. Never returns NaN or an
        out-of-bounds command; failures are reported in ``status``.

        ``terms``: eqs. (1)-(11) at ``est`` (:func:`rover_hil.model.update_model`); ``est``: the
        arm state (null-space impedance) and the wheel rim speeds (power-optimal Q_u)."""
        q_arm, dq_arm, wheel_rim_speed_m_s = est.q_arm_rad, est.dq_arm_rad_s, est.wheel_rim_speed_m_s
        t0 = time.perf_counter_ns()
        n = terms.n
        b = self._buffers(n)
        ok_imp = self.impedance(terms, setpoint, b)
        t1 = time.perf_counter_ns()
        if not ok_imp or not math.isfinite(float(np.dot(self._F_imp, self._F_imp))):
            return self._safe(terms, b, t0, t1, "singular task-space inertia or non-finite wrench")
        # --- projector (20)-(21) and the maps G_R, G_N --------------------------------------
        if self._dynamic:
            np.dot(b.Lam, b.JMinv, out=b.T)  # (J^{M+})ᵀ = Λ J M⁻¹
        else:
            b.T[:] = np.linalg.solve(terms.J @ terms.J.T, terms.J)  # (J^{I+})ᵀ = (JJᵀ)⁻¹J
        np.dot(terms.J.T, b.T, out=b.JtT)
        np.subtract(b.eye, b.JtT, out=b.N)
        H = b.H
        np.dot(b.T, terms.B, out=H[:6])  # G_R
        np.dot(b.N, terms.B, out=H[6:])  # G_N
        # τ_N,des: joint impedance on the arm, base entries 0 (nullspace.joint_impedance inline)
        arm_des = b.tau_des_arm
        np.subtract(self.q_target, q_arm, out=arm_des)
        arm_des *= self._kn
        if self._dn:
            arm_des -= self._dn * dq_arm
        np.dot(b.N, b.tau_des, out=b.Ntau)
        qu = self._qu  # diag(Q_u), allocator.input_weights inline
        if self._power:
            np.multiply(wheel_rim_speed_m_s, wheel_rim_speed_m_s, out=self._qu_w)
            self._qu_w += self._eps
        np.subtract(self.u_min, terms.g_u, out=self._lb)
        np.subtract(self.u_max, terms.g_u, out=self._ub)
        if self.formulation == "literal":
            x = self._solve_literal(terms, b, qu)
            status, iters, solve_us, solver = QpStatus.OK, 0, 0.0, "piqp-literal"
            if x is None:
                return self._safe(terms, b, t0, t1, "literal QP failed")
        else:
            H = b.H
            H *= b.w_rn_col  # rows scaled by √Q_R, √Q_N
            np.multiply(b.nw_rn[:6], self._F_imp, out=b.y[:6])  # y = -[√Q_R F_imp; √Q_N Nτ]
            np.multiply(b.nw_rn[6:], b.Ntau, out=b.y[6:])
            np.dot(H.T, H, out=b.P)
            b.P_diag += qu
            np.dot(b.y, H, out=b.p)  # p = -Hᵀ[...]
            if self._joint_range:
                A, bl, bu = self._joint_range_rows(terms, q_arm, dq_arm)
                x, status, iters, solve_us, solver = self.chain.solve(
                    b.P, b.p, self._lb, self._ub, A, bl, bu)
            else:
                x, status, iters, solve_us, solver = self.chain.solve(b.P, b.p, self._lb,
                                                                      self._ub)
            if x is None:
                return self._safe(terms, b, t0, t1, solver, iters, solve_us)
        self._t_qp = time.perf_counter_ns()
        return self._result(terms, b, x, qu, status, iters, solve_us, solver, t0, t1)

    def _joint_range_rows(self, terms: ModelTerms, q_arm: np.ndarray,
                          dq_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Optional joint-range constraint: the arm pose predicted ``h`` ahead stays in range.

        With gravity compensated (B g_u = g), M v̇ = B u - C v, so
        q(t+h) ≈ q + h q̇ + ½h² [M⁻¹(B u - C v)]_arm, linear in the task part u (6 rows).
        Rows are soft in daqp (relaxed rather than infeasible).
        """
        nb = terms.n - N_ARM
        h2 = 0.5 * self._h * self._h
        A = h2 * (terms.M_inv @ terms.B)[nb:]
        pred = q_arm + self._h * dq_arm - h2 * (terms.M_inv @ terms.Cv)[nb:]
        bl = self._q_lim[:, 0] - pred
        bu = self._q_lim[:, 1] - pred
        return A, np.minimum(bl, bu), bu

    def _solve_literal(self, terms: ModelTerms, b: _Buffers, qu: np.ndarray) -> np.ndarray | None:
        try:
            u, _F, _tn = solve_literal(q_u=qu, q_r=self.q_r, q_n=b.q_n, N=b.N, B=terms.B,
                                       J=terms.J, F_imp=self._F_imp, N_tau_des=b.Ntau,
                                       lb=self._lb, ub=self._ub)
        except ControlError:
            return None
        return np.clip(u, self._lb, self._ub) if np.isfinite(u).all() else None

    def _result(self, terms: ModelTerms, b: _Buffers, x: np.ndarray, qu: np.ndarray,
                status: QpStatus, iters: int, solve_us: float, solver: str,
                t0: int, t1: int) -> ControlResult:
        u = x + terms.g_u
        np.minimum(u, self.u_max, out=u)
        np.maximum(u, self.u_min, out=u)
        tau = np.dot(terms.B, x)  # task part of the generalised force, Bu = JᵀF + τ_N
        F = np.dot(b.T, tau)  # (23): F = (J^{W+})ᵀ B u
        tau_R = np.dot(terms.J.T, F)
        tau_N = tau - tau_R  # (24)
        if self.formulation == "condensed":
            # H is row-scaled here: H x + y = [√Q_R (F - F_imp); √Q_N (τ_N - N τ_des)]
            r = np.dot(b.H, x)
            r += b.y
            J_R = 0.5 * float(np.dot(r[:6], r[:6]))
            J_N = 0.5 * float(np.dot(r[6:], r[6:]))
        else:
            dF = self._F_imp - F
            dN = b.Ntau - tau_N
            J_R = 0.5 * float(dF @ (self.q_r * dF))
            J_N = 0.5 * float(dN @ (b.q_n * dN))
        active = (u <= self._act_lo) | (u >= self._act_hi)
        t2 = time.perf_counter_ns()
        return ControlResult(
            u=u, u_min=self.u_min, u_max=self.u_max, F_imp=self._F_imp.copy(), F=F,
            tau_R=tau_R, tau_N=tau_N, tau_N_des=b.tau_des.copy(),
            J_u=0.5 * float(np.dot(qu, x * x)), J_R=J_R, J_N=J_N, status=status, iterations=iters,
            solve_us=solve_us, active=active,
            stage_us={"impedance": (t1 - t0) * 1e-3, "allocation": (t2 - t1) * 1e-3,
                      "qp": (self._t_qp - t1) * 1e-3},
            solver=solver)

    def _safe(self, terms: ModelTerms, b: _Buffers, t0: int, t1: int, detail: str,
              iters: int = 0, solve_us: float = 0.0) -> ControlResult:
        u = gravity_hold_command(self.model, terms, (self.u_min, self.u_max))
        n = terms.n
        t2 = time.perf_counter_ns()
        return ControlResult(
            u=u, u_min=self.u_min, u_max=self.u_max,
            F_imp=np.nan_to_num(self._F_imp.copy()), F=np.zeros(6), tau_R=np.zeros(n),
            tau_N=np.zeros(n), tau_N_des=np.nan_to_num(b.tau_des.copy()), J_u=0.0, J_R=0.0,
            J_N=0.0, status=QpStatus.FAILED_SAFE_COMMAND, iterations=iters, solve_us=solve_us,
            active=(u <= self._act_lo) | (u >= self._act_hi),
            stage_us={"impedance": (t1 - t0) * 1e-3, "allocation": (t2 - t1) * 1e-3},
            solver="", detail=detail)

