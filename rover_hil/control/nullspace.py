"""Null-space projection (20)-(21) and the null-space joint impedance τ_N,des.

Pure maths (no I/O). Reference implementations (they allocate); the allocator's hot path uses the
same formulas on preallocated buffers.

The paper's (20) reads N = I - Jᵀ (Jᵀ)^{W+}; with (21) it means N = I - Jᵀ (J^{W+})ᵀ, i.e.
N = I - Jᵀ (J W⁻¹ Jᵀ)⁻¹ J W⁻¹. For W = M this is dynamically consistent: J M⁻¹ N τ = 0 for every
τ, so a null-space torque induces no TCP acceleration. N is idempotent and NᵀJᵀ... (N Jᵀ = 0):
torques in the range of Jᵀ are removed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["joint_impedance", "nullspace_projector", "weighted_pinv"]


def weighted_pinv(J: np.ndarray, W_inv: np.ndarray) -> np.ndarray:
    """J^{W+} = W⁻¹ Jᵀ (J W⁻¹ Jᵀ)⁻¹, eq. (21); J (6, n), W_inv (n, n) -> (n, 6)."""
    JWi = J @ W_inv
    return JWi.T @ np.linalg.inv(JWi @ J.T)


def nullspace_projector(J: np.ndarray, W_inv: np.ndarray) -> np.ndarray:
    """N = I - Jᵀ (J^{W+})ᵀ, eq. (20); (n, n)."""
    return np.eye(J.shape[1]) - J.T @ weighted_pinv(J, W_inv).T


def joint_impedance(q_arm: np.ndarray, dq_arm: np.ndarray, q_target: np.ndarray,
                    stiffness_nm_rad: float, damping_nms_rad: float, n_base: int,
                    out: np.ndarray | None = None) -> np.ndarray:
    """τ_N,des (n,) = [0 (base, n_base entries); K (q_target - q) - D dq (arm, Nm)]."""
    n = n_base + q_arm.shape[0]
    tau = np.empty(n) if out is None else out
    tau[:n_base] = 0.0
    np.subtract(q_target, q_arm, out=tau[n_base:])
    tau[n_base:] *= stiffness_nm_rad
    if damping_nms_rad:
        tau[n_base:] -= damping_nms_rad * dq_arm
    return tau
