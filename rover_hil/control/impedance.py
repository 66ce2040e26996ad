"""Cartesian impedance at the TCP, eq. (12), with the optional feed-forward (13)-(14).

Pure maths: no I/O, no logging. All wrenches are [force (N); moment (Nm)] in W axes at the TCP
(pinocchio's LOCAL_WORLD_ALIGNED convention, matching ``ModelTerms.J``).

Orientation error: ``e_R = log3(R_WT R_WDᵀ)`` (rotation vector, rad, in W axes) of the current TCP
rotation relative to the desired one: a proper rotation error, no Euler-angle subtraction.

Damping (12): designed from the task-space inertia Λ = (J M⁻¹ Jᵀ)⁻¹ by double diagonalisation,
``D = 2ζ (Λ # K)`` (:class:`DampingDesign`); the symmetric square root it needs is computed
without an eigendecomposition in the loop by :class:`SpdSqrt` (a Newton step in the eigenbasis of
a reference matrix, refreshed only when the matrix has drifted). The factorization design
``ζ (Λ^½ K^½ + K^½ Λ^½)`` is kept as :func:`damping_factorization` for reference only.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from rover_hil import lapack

__all__ = ["DampingDesign", "SpdSqrt", "damping_factorization", "damping_weights", "rotation_error_W", "spd_inverse",
           "task_space_inertia"]


def rotation_error_W(R_WT: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad, W axes, of R_WT relative to R_WD: log3(R_WT R_WDᵀ)."""
    return pin.log3(R_WT @ R_WD.T)


def spd_inverse(A: np.ndarray, out: np.ndarray, eye: np.ndarray) -> bool:
    """Inverse of an SPD matrix by LAPACK Cholesky (potrf + potrs against ``eye``) into ``out``;
    False if A is not SPD. The result is symmetric to rounding."""
    c, info = lapack.dpotrf(A, lower=0, clean=0)
    if info != 0:
        return False
    inv, info = lapack.dpotrs(c, eye, lower=0)
    if info != 0:
        return False
    out[:] = inv
    return True


def task_space_inertia(J: np.ndarray, M_inv: np.ndarray) -> np.ndarray:
    """Λ = (J M⁻¹ Jᵀ)⁻¹, (6, 6), eq. (13) (M_c = Λ). Reference implementation (allocates)."""
    return np.linalg.inv(J @ M_inv @ J.T)


class SpdSqrt:
    """Warm-started symmetric square root of a slowly varying SPD matrix (no eigh per call).

    Keeps a reference eigendecomposition Λ_0 = V diag(μ) Vᵀ. For a new Λ it takes one exact
    Newton step of X² = Λ from X_0 = V diag(√μ) Vᵀ: in the basis V the Sylvester equation
    X_0 E + E X_0 = Λ - X_0² is diagonal, E_ij = R_ij / (√μ_i + √μ_j) with R = VᵀΛV - diag(μ).
    The residual after the step is exactly X² - Λ = (V E Vᵀ)², so keeping ‖E‖_F ≤ rel_tol·√μ_max
    bounds ‖X² - Λ‖₂ by rel_tol²·λ_max (1e-4 relative for the default 1e-2); when the drift from the
    reference exceeds that, the reference is refreshed (one eigh, counted in ``refreshes``).
    """

    def __init__(self, dim: int, *, rel_tol: float = 1e-2) -> None:
        self.dim = dim
        self.rel_tol = rel_tol
        self.refreshes = 0
        self._V = np.eye(dim)
        self._mu = np.ones(dim)
        self._s = np.ones(dim)
        self._den = np.ones((dim, dim))
        self._s_max = 1.0
        self._have_ref = False
        self._tmp = np.empty((dim, dim))
        self._R = np.empty((dim, dim))
        self._R_flat = self._R.reshape(-1)
        self._e2_max = 0.0
        self.X = np.eye(dim)

    def _refresh(self, A: np.ndarray) -> None:
        w, V, info = lapack.dsyevd(A, compute_v=1, lower=0)
        if info != 0 or not math.isfinite(float(np.dot(w, w))):
            w, V = np.ones(self.dim), np.eye(self.dim)  # non-finite input: X is garbage anyway
        w = np.maximum(w, 1e-300)
        self._V[:] = V
        self._mu[:] = w
        self._s[:] = np.sqrt(w)
        self._den[:] = self._s[:, None] + self._s[None, :]
        self._s_max = float(self._s.max())
        self._e2_max = (self.rel_tol * self._s_max) ** 2
        self._have_ref = True
        self.refreshes += 1

    def __call__(self, A: np.ndarray) -> np.ndarray:
        """Λ^½ of the symmetric positive definite ``A`` (dim, dim); returns an internal buffer."""
        if not self._have_ref or not self._newton_step(A):
            self._refresh(A)
            self._newton_step(A)
        return self.X

    def _newton_step(self, A: np.ndarray) -> bool:
        """X = V (diag(√μ) + E) Vᵀ; False (X untouched) if ‖E‖_F > rel_tol · √μ_max."""
        V = self._V
        R = self._R
        np.dot(V.T, A, out=self._tmp)
        np.dot(self._tmp, V, out=R)
        R.flat[:: self.dim + 1] -= self._mu
        R /= self._den  # R is now the Newton correction E (in the basis V)
        e2 = float(np.dot(self._R_flat, self._R_flat))  # ‖E‖_F² ≥ max|E_ij|²
        if not e2 <= self._e2_max:  # also catches NaN
            return False
        R.flat[:: self.dim + 1] += self._s
        np.dot(V, R, out=self._tmp)
        np.dot(self._tmp, V.T, out=self.X)
        return True


def damping_factorization(L_sqrt: np.ndarray, k_sqrt: np.ndarray, zeta: float,
                          out: np.ndarray | None = None) -> np.ndarray:
    """D = ζ (Λ^½ K^½ + K^½ Λ^½) for diagonal K = diag(k_sqrt²); (6, 6) Ns/m, Nms/rad blocks."""
    return np.multiply(L_sqrt, damping_weights(k_sqrt, zeta), out=out)


class DampingDesign:
    """Double-diagonalisation damping D = 2ζ Qᵀ K₀^½ Q (Λ = QᵀQ, K = QᵀK₀Q), i.e. D = 2ζ (Λ # K).

    Λ # K is the matrix geometric mean; for diagonal K it is K^½ (K^-½ Λ K^-½)^½ K^½, so one
    warm-started SPD square root (:class:`SpdSqrt`, no eigh per cycle) of the scaled Λ suffices.
    D is symmetric positive definite for every SPD Λ and positive K, and equals 2ζ√(λk) in 1-D.
    (The factorization design ζ(Λ^½K^½ + K^½Λ^½) is *not* positive definite for every Λ when K is
    anisotropic, e.g. 450 N/m vs 12.5 Nm/rad, so it is not used in the loop.)

    Args: k (dim,) diagonal stiffness; zeta damping ratio.
    """

    def __init__(self, k: np.ndarray, zeta: float, *, rel_tol: float = 1e-2) -> None:
        k_sqrt = np.sqrt(np.asarray(k, dtype=float))
        self.dim = k_sqrt.shape[0]
        self._inv_kk = 1.0 / (k_sqrt[:, None] * k_sqrt[None, :])
        self._kk2z = 2.0 * zeta * (k_sqrt[:, None] * k_sqrt[None, :])
        self._C = np.zeros((self.dim, self.dim))
        self.sqrt = SpdSqrt(self.dim, rel_tol=rel_tol)
        self.D = np.zeros((self.dim, self.dim))

    def __call__(self, Lam: np.ndarray) -> np.ndarray:
        """D (dim, dim) for the task-space inertia Λ; returns an internal buffer."""
        np.multiply(Lam, self._inv_kk, out=self._C)
        return np.multiply(self.sqrt(self._C), self._kk2z, out=self.D)


def damping_weights(k_sqrt: np.ndarray, zeta: float) -> np.ndarray:
    """ζ (√k_i + √k_j) (6, 6): with diagonal K, (Λ^½K^½ + K^½Λ^½)_ij = Λ^½_ij (√k_i + √k_j)."""
    return zeta * (k_sqrt[:, None] + k_sqrt[None, :])
