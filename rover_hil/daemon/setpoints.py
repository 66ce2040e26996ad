"""Setpoints: what the controller is asked for each cycle (scenario trajectory, operator, hold).

:class:`SetpointSource` is pure apart from the control time it is asked at. A scenario's TCP
trajectory is a displacement from the TCP pose of the first cycle (the *anchor*); a platform
trajectory is absolute. Rotations are matrices end to end (``R_WD``, W axes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from rover_hil.control.types import PlatformSetpoint, TcpSetpoint
from rover_hil.errors import ControlError

_RATE_STEP_S = 1e-4  # [s] central-difference step of the trajectory's angular acceleration


class SetpointSource:
    """The controller's setpoint at control time ``t_s``.

    Args:
        scenario: optional :class:`rover_hil.config.scenario.Scenario` (its setpoint trajectory).
        mode: the controller mode, ``whole_body`` (TCP setpoints) or ``platform`` (base pose).

    Precedence: operator ``hold`` > the operator's latest setpoint > the scenario's trajectory >
    the anchor (hold where the first cycle found the rover).
    """

    def __init__(self, scenario: Any | None, mode: str, *, feedforward: bool = False) -> None:
        self.scenario = scenario
        self.mode = mode
        self.feedforward = feedforward  # the scenario's TCP trajectory carries vel_W / acc_W
        self.anchor_pos: np.ndarray | None = None
        self.anchor_R: np.ndarray | None = None
        self.anchor_base: np.ndarray | None = None
        self.command: Any | None = None  # latest accepted operator SetpointCommand
        self.hold: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # frozen (pos, R, base)
        self._last_tcp: tuple[tuple[Any, ...], TcpSetpoint, tuple[float, ...] | None] | None = None

    def anchor(self, tcp_pos_W: np.ndarray, R_WT: np.ndarray, base_xytheta: np.ndarray) -> None:
        """Set the anchor: TCP position (3,) m and rotation (3, 3) in W, base pose (3,)."""
        self.anchor_pos = np.array(tcp_pos_W, dtype=float)
        self.anchor_R = np.array(R_WT, dtype=float)
        self.anchor_base = np.array(base_xytheta, dtype=float)

    def restart(self, base_xytheta: np.ndarray) -> None:
        """After a fault reset: forget the operator's setpoint; a platform hold is where the base
        is now (x [m], y [m], θ [rad] in W). The TCP anchor stays (the scenario's reference)."""
        self.command = None
        self.anchor_base = np.array(base_xytheta, dtype=float)

    def set_hold(self, t_s: float, on: bool) -> None:
        """Operator mode ``hold`` freezes the setpoint where it is now; ``track`` follows again."""
        if not on:
            self.hold = None
            return
        if self.hold is None:
            pos, R = self.tcp(t_s) if self.anchor_pos is not None else (np.zeros(3), np.eye(3))
            base = self.platform(t_s) if (self.anchor_base is not None or self.scenario is not None) else np.zeros(3)
            self.hold = (pos.copy(), R.copy(), np.asarray(base, dtype=float).copy())

    def tcp(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Desired TCP position (3,) [m] and rotation R_WD (3, 3), world frame W."""
        return self._tcp(t_s, None)

    def _tcp(self, t_s: float, offset: tuple[np.ndarray, np.ndarray] | None
             ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`tcp`, with the scenario's offset at ``t_s`` already computed (or None)."""
        if self.anchor_pos is None or self.anchor_R is None:
            raise ControlError("SetpointSource.tcp() before anchor()")
        if self.hold is not None:
            return self.hold[0].copy(), self.hold[1].copy()
        if self.command is not None and getattr(self.command, "kind", "") == "tcp":
            q = self.command.quat_wxyz
            R = pin.Quaternion(q[0], q[1], q[2], q[3]).normalized().toRotationMatrix()
            return np.asarray(self.command.pos_m, dtype=float), R
        if self.scenario is not None and self.scenario.setpoint.kind == "tcp":
            dp, drot = self.scenario.setpoint_offset(t_s) if offset is None else offset
            return self.anchor_pos + dp, pin.exp3(np.asarray(drot, dtype=float)) @ self.anchor_R
        return self.anchor_pos.copy(), self.anchor_R.copy()

    def platform(self, t_s: float) -> np.ndarray:
        """Desired base pose (x m, y m, θ rad), world frame W."""
        if self.hold is not None:
            return self.hold[2].copy()
        if self.command is not None and getattr(self.command, "kind", "") == "platform":
            return np.asarray(self.command.xytheta, dtype=float)
        if self.scenario is not None and self.scenario.setpoint.kind == "platform":
            return np.asarray(self.scenario.platform_setpoint(t_s), dtype=float)
        if self.anchor_base is None:
            raise ControlError("SetpointSource.platform() before anchor()")
        return self.anchor_base.copy()

    def desired_pose(self, setpoint: TcpSetpoint | PlatformSetpoint
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """What the cycle record shows as desired: (TCP position [m] (3,) in W, TCP orientation
        R_WD (3, 3), desired base (x, y, θ) or None). In platform mode the arm holds its anchor."""
        if isinstance(setpoint, PlatformSetpoint):
            if self.anchor_pos is None or self.anchor_R is None:
                raise ControlError("SetpointSource.desired_pose() before anchor()")
            return np.array(self.anchor_pos), np.array(self.anchor_R), setpoint.xytheta
        return np.array(setpoint.pos_W), np.array(setpoint.R_WD), None

    def at(self, t_s: float) -> TcpSetpoint | PlatformSetpoint:
        """The setpoint of the controller's mode at control time ``t_s`` [s].

        A TCP setpoint is built again only when what it is made of changed (anchor, hold,
        operator command, the scenario's offset at ``t_s``); otherwise the last one (immutable,
        equal) is returned: holding a pose costs no validation per cycle."""
        if self.mode == "platform":
            return PlatformSetpoint(xytheta=self.platform(t_s))
        offset_arrays = None
        offset = None
        rate: tuple[np.ndarray, np.ndarray] | None = None
        if (self.hold is None and getattr(self.command, "kind", "") != "tcp"
                and self.scenario is not None and self.scenario.setpoint.kind == "tcp"):
            offset_arrays = self.scenario.setpoint_offset(t_s)
            dp, drot = offset_arrays
            offset = (*np.asarray(dp, dtype=float).tolist(), *np.asarray(drot, dtype=float).tolist())
            if self.feedforward:  # (a hold that turns into a ramp at a knot: same pose, new rate)
                rate = self.scenario.setpoint_rate(t_s)
                offset += (*np.asarray(rate[0], dtype=float).tolist(), *np.asarray(rate[1], dtype=float).tolist())
        refs = (self.anchor_pos, self.anchor_R, self.hold, self.command)
        last = self._last_tcp
        if last is not None and last[2] == offset and all(a is b for a, b in zip(last[0], refs, strict=True)):
            return last[1]
        pos, R = self._tcp(t_s, offset_arrays)  # (the offset is computed once per cycle)
        if rate is not None and offset_arrays is not None:
            vel, acc = _trajectory_rates(np.asarray(offset_arrays[1], dtype=float), *rate)
            sp = TcpSetpoint(pos_W=pos, R_WD=R, vel_W=vel, acc_W=acc)
        else:
            sp = TcpSetpoint(pos_W=pos, R_WD=R)
        self._last_tcp = (refs, sp, offset)
        return sp


def _trajectory_rates(r: np.ndarray, v: np.ndarray, rdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ẋ_des (6,) [v m/s; ω rad/s] and ẍ_des (6,) [m/s²; rad/s²] in W of a scenario's TCP
    trajectory, for the feed-forward (13)-(14), from its rotation offset ``r`` (3,) rad and the
    rates :meth:`Scenario.setpoint_rate` gives (``v`` (3,) m/s, ``rdot`` (3,) rad/s). The position
    offset is piecewise linear (v its segment's slope, a = 0); R_WD = exp(r) R_anchor with r
    piecewise linear, so ω = J_l(r) ṙ (J_l the left Jacobian of SO(3): exp(r) · Jexp3(r)) and
    α = (d/dt J_l(r)) ṙ, here by a central difference along the segment (J_l is smooth)."""
    vel, acc = np.zeros(6), np.zeros(6)
    vel[:3] = v
    if float(np.dot(rdot, rdot)) > 0.0:
        def omega(rr: np.ndarray) -> np.ndarray:
            return pin.exp3(rr) @ pin.Jexp3(rr) @ rdot

        h = _RATE_STEP_S
        vel[3:] = omega(r)
        acc[3:] = (omega(r + h * rdot) - omega(r - h * rdot)) / (2.0 * h)
    return vel, acc
