"""State estimation from drive feedback (pure maths, no I/O).

Arm joints come straight from the encoders. The base pose is wheel odometry under the static
steering assumption of the paper (Sec. II-A): with the steering fixed, the platform has
``n_xi = 3 - rank(A)`` feasible directions (one for an instantaneous centre of rotation common to
all wheels), spanned by the columns of ``S_base``. Each wheel's rim speed ``v_i = omega_i * r``
measures the feasible base velocity ``v`` through ``v_i = a_i^T S_base v`` with
``a_i = (cos phi_i, sin phi_i, a_i sin phi_i - b_i cos phi_i)`` (the rolling direction applied to
the contact point, base frame).

Slip-aware choice: a wheel that spins (slips while driving) *over*-reads the ground speed. For one
feasible direction we take the per-wheel estimate of smallest magnitude, i.e. the wheel that slips
least. (A wheel that locks while braking under-reads; with torque-controlled wheels on a rover
that is the rarer case. Documented in docs/daemon.md.) With several feasible directions the
estimate is the least-squares solution over all wheels.
"""

from __future__ import annotations

import math

import numpy as np

from rover_hil.control.types import RoverEstimate
from rover_hil.model import rolling_basis


class OdometryEstimator:
    """Integrates the base pose from wheel speeds; holds the only changing state (the pose)."""

    def __init__(self, wheel_positions_m: np.ndarray, wheel_radius_m: float,
                 base_xytheta0: np.ndarray | None = None) -> None:
        self._p = np.asarray(wheel_positions_m, dtype=float).reshape(4, 2)
        self._r = float(wheel_radius_m)
        self._pose = np.zeros(3) if base_xytheta0 is None else np.array(base_xytheta0, dtype=float)
        self._rows_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    @property
    def pose(self) -> np.ndarray:
        """The base pose (x [m], y [m], θ [rad]) in W, a copy."""
        return self._pose.copy()

    def reset(self, base_xytheta: np.ndarray) -> None:
        """Set the base pose (x [m], y [m], θ [rad]) in W; odometry integrates on from it."""
        self._pose = np.array(base_xytheta, dtype=float)

    def _basis(self, steering_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G = rolling rows @ S_base (4, n_xi), S_base (3, n_xi)) for a steering set; cached
        while it is static (the paper's assumption: it changes only between tasks)."""
        key = np.asarray(steering_rad, dtype=float).tobytes()
        if self._rows_cache is None or self._rows_cache[0] != key:
            G, S_base = rolling_basis(self._p, np.frombuffer(key, dtype=float))
            self._rows_cache = (key, G, S_base)
        return self._rows_cache[1], self._rows_cache[2]

    def update(self, *, q_arm_rad: np.ndarray, dq_arm_rad_s: np.ndarray, steer_rad: np.ndarray,
               wheel_omega_rad_s: np.ndarray, dt_s: float) -> RoverEstimate:
        """One estimation step. ``dt_s`` is the measured period (s)."""
        omega = np.array(wheel_omega_rad_s, dtype=float)
        rim = omega * self._r
        G, S_base = self._basis(steer_rad)
        n_xi = S_base.shape[1]
        if n_xi == 1:  # one feasible direction (parallel wheels): plain floats, same arithmetic
            rim_l = rim.tolist()
            per_wheel = [v / g for v, g in zip(rim_l, G[:, 0].tolist(), strict=True)
                         if abs(g) > 0.1 and math.isfinite(v)]  # a non-finite reading is ignored
            v1 = min(per_wheel, key=abs) if per_wheel else 0.0
            tw = [0.0 + sb * v1 for sb in S_base[:, 0].tolist()]  # (0.0 +: the sign of zero as BLAS)
            if not all(math.isfinite(x) for x in tw):
                tw = [0.0, 0.0, 0.0]
            twist = np.array(tw)
        else:
            finite = np.isfinite(rim)  # a non-finite reading is ignored, never integrated
            if n_xi == 0 or not np.any(finite):
                v = np.zeros(n_xi)
            else:
                v = np.linalg.lstsq(G[finite], rim[finite], rcond=None)[0]
            twist = S_base @ v if n_xi else np.zeros(3)
            if not np.all(np.isfinite(twist)):
                twist = np.zeros(3)
            tw = twist.tolist()
        x, y, th = self._pose.tolist()
        mid = th + 0.5 * tw[2] * dt_s  # midpoint rule for the heading
        c, s = math.cos(mid), math.sin(mid)
        self._pose = np.array([x + dt_s * (c * tw[0] - s * tw[1]), y + dt_s * (s * tw[0] + c * tw[1]),
                               th + dt_s * tw[2]])
        return RoverEstimate(
            q_arm_rad=np.array(q_arm_rad, dtype=float), dq_arm_rad_s=np.array(dq_arm_rad_s, dtype=float),
            steer_rad=np.array(steer_rad, dtype=float), wheel_omega_rad_s=omega,
            wheel_rim_speed_m_s=rim, base_xytheta=self._pose.copy(), twist_base_b=twist)
