"""The QP allocator (15)-(25): condensed (fast) and literal (paper) formulations.

Condensed form. With the constraints (23)-(24) substituted, the achieved wrench and null-space
torque are linear in u: F = (J^{W+})ᵀ B u =: G_R u and τ_N = N B u =: G_N u (J has full row rank,
so Jᵀ is injective and (23) fixes F). The QP in u ∈ R¹⁰ alone is

    min ½ uᵀ P u + pᵀ u,  P = Q_u + G_RᵀQ_RG_R + G_NᵀQ_NG_N,
                          p = -(G_RᵀQ_R F_imp + G_NᵀQ_N N τ_N,des)
    s.t. u_min - g_u ≤ u ≤ u_max - g_u                                        (25)

where u is the task part and u + g_u the total actuator command (g_u = arm gravity compensation).
P is assembled as HᵀH + diag(Q_u) from the stacked, row-scaled H = [√Q_R G_R; √Q_N G_N].

Literal form (:func:`solve_literal`): variables (u, F, τ_N), cost (15)-(18) and the equalities
(23)-(24) as written in the paper; slow (piqp, set up per call), for tests and debugging. Both give
the same u (tests check 1e-6).

Q_u: ``force`` -> I on the wheels; ``power`` -> diag(v_w²) + ε on the wheels (v_w rim speed, m/s).
Departure from the paper: a small ``allocation.arm_reg`` on the arm torques (the paper has 0)
keeps P positive definite so the solution is unique and daqp applies.
"""

from __future__ import annotations

import numpy as np
import piqp

from rover_hil.config.rover import N_ARM, N_U, N_WHEELS, AllocationConfig
from rover_hil.control.qp import QpSolver, SolverStatus, make_solver
from rover_hil.control.types import QpStatus
from rover_hil.errors import ControlError

__all__ = ["SolverChain", "input_weights", "solve_literal"]

_BOUND_TOL = 1e-6  # N or Nm: solver tolerance allowed before clipping


def input_weights(alloc: AllocationConfig, wheel_rim_speed_m_s: np.ndarray,
                  out: np.ndarray | None = None) -> np.ndarray:
    """diag(Q_u) (10,): wheels 1 (force) or v_w² + ε (power, (m/s)²); arm ``arm_reg``."""
    qu = np.empty(N_U) if out is None else out
    if alloc.q_u == "power":
        np.multiply(wheel_rim_speed_m_s, wheel_rim_speed_m_s, out=qu[:N_WHEELS])
        qu[:N_WHEELS] += alloc.power_eps
    else:
        qu[:N_WHEELS] = 1.0
    qu[N_WHEELS:] = alloc.arm_reg
    return qu


class SolverChain:
    """Primary solver, same-cycle fallback, bounds check. Keeps both solvers warm."""

    def __init__(self, primary: str, fallback: str, **solver_kwargs: object) -> None:
        self.primary: QpSolver = make_solver(primary, **solver_kwargs.get(primary, {}))  # type: ignore[arg-type]
        self.fallback: QpSolver | None = (
            None if fallback in ("none", primary)
            else make_solver(fallback, **solver_kwargs.get(fallback, {})))  # type: ignore[arg-type]

    @staticmethod
    def _checked(x: np.ndarray, status: SolverStatus, lb: np.ndarray,
                 ub: np.ndarray) -> np.ndarray | None:
        """The solution x clipped to [lb, ub] if solved, finite and within _BOUND_TOL (N / Nm)
        of the box; else None."""
        if status is not SolverStatus.SOLVED:
            return None
        xc = np.minimum(x, ub)
        np.maximum(xc, lb, out=xc)
        d = xc - x
        viol2 = float(np.dot(d, d))
        return xc if viol2 <= _BOUND_TOL * _BOUND_TOL else None  # NaN compares False

    def solve(self, P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
              A: np.ndarray | None = None, bl: np.ndarray | None = None,
              bu: np.ndarray | None = None) -> tuple[np.ndarray | None, QpStatus, int, float, str]:
        """(x clipped to [lb, ub] or None, status, iterations, solve_us, solver name / detail)."""
        r = self.primary.solve(P, q, lb, ub, A, bl, bu)
        x = self._checked(r.x, r.status, lb, ub)
        if x is not None:
            return x, QpStatus.OK, r.iterations, r.solve_us, self.primary.name
        detail = f"{self.primary.name}: {r.status.value}"
        us, it = r.solve_us, r.iterations
        if self.fallback is not None:
            r2 = self.fallback.solve(P, q, lb, ub, A, bl, bu)
            us += r2.solve_us
            it += r2.iterations
            x = self._checked(r2.x, r2.status, lb, ub)
            if x is not None:
                return x, QpStatus.OK_FALLBACK, it, us, f"{self.fallback.name} ({detail})"
            detail += f"; {self.fallback.name}: {r2.status.value}"
        return None, QpStatus.FAILED_SAFE_COMMAND, it, us, detail


def solve_literal(*, q_u: np.ndarray, q_r: np.ndarray, q_n: np.ndarray, N: np.ndarray,
                  B: np.ndarray, J: np.ndarray, F_imp: np.ndarray, N_tau_des: np.ndarray,
                  lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's (22)-(25) verbatim: variables y = (u (10), F (6), τ_N (n)).

    min ½uᵀQ_u u + ½(F_imp - F)ᵀQ_R(F_imp - F) + ½(Nτ_des - τ_N)ᵀQ_N(Nτ_des - τ_N)
    s.t. (I - N) B u = Jᵀ F (23),  N B u = τ_N (24),  lb ≤ u ≤ ub (25).

    Args: diagonal weights q_u (10,), q_r (6,), q_n (n,); N (n, n); B (n, 10); J (6, n);
    F_imp (6,); N_tau_des (n,) = N τ_N,des; lb, ub (10,) bounds on the task part of u.

    Returns: (u (10,), F (6,), τ_N (n,)). Raises ControlError if piqp does not solve it.
    """
    n = B.shape[0]
    nv = N_U + 6 + n
    P = np.zeros((nv, nv))
    P[:N_U, :N_U] = np.diag(q_u)
    P[N_U:N_U + 6, N_U:N_U + 6] = np.diag(q_r)
    P[N_U + 6:, N_U + 6:] = np.diag(q_n)
    c = np.concatenate([np.zeros(N_U), -q_r * F_imp, -q_n * N_tau_des])
    I_n = np.eye(n)
    A = np.zeros((2 * n, nv))
    A[:n, :N_U] = (I_n - N) @ B
    A[:n, N_U:N_U + 6] = -J.T
    A[n:, :N_U] = N @ B
    A[n:, N_U + 6:] = -I_n
    # (23) has rank 6 < n (its rows are dependent); keep a row basis so the KKT system is regular
    _, s, vt = np.linalg.svd(A)
    r = int(np.sum(s > 1e-10 * s[0]))
    A_eq = np.diag(s[:r]) @ vt[:r]  # same row space as A, r independent rows, rhs 0
    b_eq = np.zeros(r)
    x_l = np.concatenate([lb, np.full(6 + n, -np.inf)])
    x_u = np.concatenate([ub, np.full(6 + n, np.inf)])
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-13
    solver.settings.eps_rel = 1e-13
    solver.settings.eps_duality_gap_abs = 1e-13
    solver.settings.eps_duality_gap_rel = 1e-13
    solver.settings.max_iter = 500
    solver.setup(np.asfortranarray(P), c, np.asfortranarray(A_eq), b_eq, None, None, None, x_l, x_u)
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        raise ControlError(f"literal QP not solved by piqp: {status}")
    y = np.array(solver.result.x)
    return y[:N_U], y[N_U:N_U + 6], y[N_U + 6:]


def q_n_weights(q_n: tuple[float, ...], n: int) -> np.ndarray:
    """diag(Q_N) (n,) from the config's 7 entries (base direction(s) share entry 0)."""
    n_base = n - N_ARM
    return np.concatenate([np.full(n_base, q_n[0]), np.asarray(q_n[1:], dtype=float)])
