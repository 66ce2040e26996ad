"""Cartesian impedance at the TCP, eq. (12), with the optional feed-forward (13)-(14).

Pure maths: no I/O, no logging. All wrenches are [force (N); moment (Nm)] in W axes at the TCP
(pinocchio's LOCAL_WORLD_ALIGNED convention, matching ``ModelTerms.J``).

Orientation error: ``e_R = log3(R_WT R_WDᵀ)`` (rotation vector, rad, in W axes) of the current TCP
rotation relative to the desired one: a proper rotation error, no Euler-angle subtraction.

Damping (12): factorization design from the task-space inertia Λ = (J M⁻¹ Jᵀ)⁻¹,
``D = ζ (Λ^½ K^½ + K^½ Λ^½)``. The symmetric square root Λ^½ is computed without an
eigendecomposition in the loop by :class:`SpdSqrt` (a Newton step in the eigenbasis of a
reference matrix, refreshed only when Λ has drifted).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

__all__ = ["SpdSqrt", "damping_factorization", "damping_weights", "rotation_error_W", "spd_inverse",
           "task_space_inertia"]


def rotation_error_W(R_WT: np.ndarray, R_WD: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad, W axes, of R_WT relative to R_WD: log3(R_WT R_WDᵀ)."""
    return pin.log3(R_WT @ R_WD.T)


def spd_inverse(A: np.ndarray, out: np.ndarray, tril: tuple[np.ndarray, np.ndarray]) -> bool:
    """Inverse of an SPD matrix by LAPACK Cholesky into ``out``; False if A is not SPD."""
    c, info = lapack.dpotrf(A, lower=0, clean=0)
    if info != 0:
        return False
    inv, info = lapack.dpotri(c, lower=0)
    if info != 0:
        return False
    out[:] = inv
    out[tril] = out.T[tril]
    return True


def task_space_inertia(J: np.ndarray, M_inv: np.ndarray) -> np.ndarray:
    """Λ = (J M⁻¹ Jᵀ)⁻¹, (6, 6), eq. (13) (M_c = Λ). Reference implementation (allocates)."""
    return np.linalg.inv(J @ M_inv @ J.T)


class SpdSqrt:
    """Warm-started symmetric square root of a slowly varying SPD matrix (no eigh per call).

    Keeps a reference eigendecomposition Λ_0 = V diag(μ) Vᵀ. For a new Λ it takes one exact
    Newton step of X² = Λ from X_0 = V diag(√μ) Vᵀ: in the basis V the Sylvester equation
    X_0 E + E X_0 = Λ - X_0² is diagonal, E_ij = R_ij / (√μ_i + √μ_j) with R = VᵀΛV - diag(μ).
    The error is second order in the drift; when the scale-free drift max |R_ij| / √(μ_i μ_j)
    exceeds ``rel_tol`` the reference is refreshed (one eigh; counted in ``refreshes``), so the
    relative error of every eigen-direction stays of order ``rel_tol²``.
    """

    def __init__(self, dim: int, *, rel_tol: float = 1e-3) -> None:
        self.dim = dim
        self.rel_tol = rel_tol
        self.refreshes = 0
        self._V = np.eye(dim)
        self._mu = np.ones(dim)
        self._s = np.ones(dim)
        self._den = np.ones((dim, dim))
        self._ss = np.ones((dim, dim))
        self._have_ref = False
        self._tmp = np.empty((dim, dim))
        self._R = np.empty((dim, dim))
        self.X = np.eye(dim)

    def _refresh(self, A: np.ndarray) -> None:
        w, V = np.linalg.eigh(A)
        w = np.maximum(w, 1e-300)
        self._V[:] = V
        self._mu[:] = w
        self._s[:] = np.sqrt(w)
        self._den[:] = self._s[:, None] + self._s[None, :]
        self._ss[:] = self._s[:, None] * self._s[None, :]
        self._have_ref = True
        self.refreshes += 1

    def __call__(self, A: np.ndarray) -> np.ndarray:
        """Λ^½ of the symmetric positive definite ``A`` (dim, dim); returns an internal buffer."""
        if not self._have_ref:
            self._refresh(A)
        V = self._V
        R = self._R
        np.matmul(V.T, A, out=self._tmp)
        np.matmul(self._tmp, V, out=R)
        R.flat[:: self.dim + 1] -= self._mu
        np.divide(R, self._ss, out=self._tmp)
        drift = max(float(self._tmp.max()), -float(self._tmp.min()))
        if drift > self.rel_tol:
            self._refresh(A)
            np.matmul(V.T, A, out=self._tmp)
            np.matmul(self._tmp, V, out=R)
            R.flat[:: self.dim + 1] -= self._mu
        R /= self._den
        R.flat[:: self.dim + 1] += self._s
        np.matmul(V, R, out=self._tmp)
        np.matmul(self._tmp, V.T, out=self.X)
        return self.X


def damping_factorization(L_sqrt: np.ndarray, k_sqrt: np.ndarray, zeta: float,
                          out: np.ndarray | None = None) -> np.ndarray:
    """D = ζ (Λ^½ K^½ + K^½ Λ^½) for diagonal K = diag(k_sqrt²); (6, 6) Ns/m, Nms/rad blocks."""
    return np.multiply(L_sqrt, damping_weights(k_sqrt, zeta), out=out)


def damping_weights(k_sqrt: np.ndarray, zeta: float) -> np.ndarray:
    """ζ (√k_i + √k_j) (6, 6): with diagonal K, (Λ^½K^½ + K^½Λ^½)_ij = Λ^½_ij (√k_i + √k_j)."""
    return zeta * (k_sqrt[:, None] + k_sqrt[None, :])
