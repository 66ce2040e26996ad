"""The operator's commands as the daemon sees them: E-stop latch, fault-reset requests, setpoints.

:class:`OperatorLink` reads the E-stop latch and drains the zenoh command inbox once per cycle,
validates every payload with :class:`rover_hil.telemetry.commands.CommandValidator` and returns
what the cycle must act on as an :class:`OperatorUpdate` value.

Rules (DESIGN.md section 7):

* An E-stop always wins. It has its own path (:class:`rover_hil.telemetry.link.EstopLatch`, or
  :meth:`OperatorLink.estop`), so no flood of the inbox, no queue limit and no sequence number can
  drop or refuse it; an E-stop in the inbox latches too, whatever its payload.
* A fault reset clears the E-stop only if the E-stop arrived before the reset *and* was already
  latched in an earlier cycle: an E-stop that arrives at or after a fault reset, or together with
  it in one cycle, stays latched.
* The setpoint TTL runs on the monotonic clock from receipt (a wall-clock jump can neither stretch
  nor cut it), and never longer than ``safety.setpoint_ttl_max_s`` after receipt.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from rover_hil.daemon.feedback import Note

_ESTOP_KEY_SUFFIX = "/cmd/estop"


@dataclass
class OperatorUpdate:
    """What one poll of the operator link found (plain values)."""

    estop: bool = False  # an E-stop arrived (it is latched)
    fault_reset: bool = False  # a fault reset that may clear the latch (see the module rules)
    setpoint: Any | None = None  # a validated SetpointCommand
    hold: bool | None = None  # True: mode hold, False: mode track, None: no mode command
    notes: list[Note] = field(default_factory=list)


class OperatorLink:
    """E-stop latch + inbox + validator -> :class:`OperatorUpdate`; keeps the setpoint TTL.

    Args:
        inbox: the telemetry's command inbox (``drain() -> [(key, payload, att, recv_ns, arrival)]``)
            or None (commands off).
        validator: the command validator, or None (commands off).
        estop_latch: the E-stop's own subscriber (:class:`rover_hil.telemetry.link.EstopLatch`),
            or None.
        clock_ns: monotonic clock of the setpoint TTL (``time.monotonic_ns``).
    """

    def __init__(self, inbox: Any | None, validator: Any | None, *, estop_latch: Any | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.inbox = inbox
        self.validator = validator
        self.estop_latch = estop_latch
        self._clock_ns = clock_ns
        self.estop_latched = False
        self._estop_arrival = 0  # arrival number of the latest E-stop
        self._estop_cycle: int | None = None  # cycle in which the latch was first seen
        self._latch_seen = 0
        self._inbox_dropped = 0
        self._setpoint_expiry_ns = 0
        self._have_setpoint = False
        self.counters: dict[str, int] = {"commands_accepted": 0, "commands_rejected": 0,
                                         "commands_dropped": 0, "estops": 0, "fault_resets_refused": 0}

    @classmethod
    def from_telemetry(cls, telemetry: Any | None, enabled: bool, validator: Any | None) -> OperatorLink:
        """The link of a daemon: the telemetry's command inbox and E-stop latch when commands are
        ``enabled`` (``telemetry.commands.enabled``), else a link that never receives anything."""
        if telemetry is None or not enabled:
            return cls(None, validator)
        return cls(telemetry.subscribe_commands(), validator, estop_latch=telemetry.subscribe_estop())

    def estop(self, arrival: int | None = None) -> None:
        """Latch an E-stop now (the API path; received ones come through the latch or inbox)."""
        if self.estop_latch is not None and arrival is None:
            self.estop_latch.trigger()
            return
        self._latch(arrival if arrival is not None else self._estop_arrival + 1)

    def _latch(self, arrival: int) -> None:
        self.estop_latched = True
        self._estop_arrival = max(self._estop_arrival, arrival)
        self.counters["estops"] += 1

    def poll(self, cycle: int, workspace_center_W: Callable[[], tuple[float, float, float]]) -> OperatorUpdate:
        """Read the E-stop latch and drain the inbox once (cycle ``cycle``).
        ``workspace_center_W()`` gives the arm's shoulder in W (setpoints farther than the
        workspace radius from it are rejected)."""
        upd = OperatorUpdate()
        latch = self.estop_latch
        if latch is not None and latch.arrival != self._latch_seen:
            self._latch_seen = latch.arrival
            self._latch(latch.arrival)
            upd.estop = True
        resets: list[int] = []
        if self.inbox is not None and self.validator is not None:
            self._drain(upd, resets, workspace_center_W)
        if self.estop_latched and self._estop_cycle is None:
            self._estop_cycle = cycle
        for arrival in resets:
            if not self.estop_latched:
                upd.fault_reset = True
            elif self._estop_arrival < arrival and self._estop_cycle is not None and self._estop_cycle < cycle:
                self.clear_estop()
                upd.fault_reset = True
            else:
                self.counters["fault_resets_refused"] += 1
                upd.notes.append(Note("warning", "command", "fault reset refused: an E-stop arrived at or after it"))
        return upd

    def _drain(self, upd: OperatorUpdate, resets: list[int],
               workspace_center_W: Callable[[], tuple[float, float, float]]) -> None:
        dropped = int(getattr(self.inbox, "dropped", 0))
        if dropped > self._inbox_dropped:
            lost = dropped - self._inbox_dropped
            self._inbox_dropped = dropped
            self.counters["commands_dropped"] += lost
            upd.notes.append(Note("warning", "command", f"{lost} command(s) dropped: the inbox was full"))
        now = time.time_ns()
        items = self.inbox.drain()  # type: ignore[union-attr]
        if items:
            self.validator.workspace_center_m = workspace_center_W()  # type: ignore[union-attr]
        for item in items:
            key, payload, arrival = item[0], item[1], item[4] if len(item) > 4 else 0
            res = self.validator.validate(key, bytes(payload), now)  # type: ignore[union-attr]
            kind = type(res).__name__
            if key.endswith(_ESTOP_KEY_SUFFIX):  # whatever it says: an E-stop
                if self.estop_latch is None or arrival > self._latch_seen:
                    self._latch(arrival)
                    upd.estop = True
                if kind == "Rejected":
                    upd.notes.append(Note("warning", "command", f"E-stop honoured although {res.reason.value}: {res.detail}"))
                else:
                    self.counters["commands_accepted"] += 1
                continue
            if kind == "Rejected":
                self.counters["commands_rejected"] += 1
                upd.notes.append(Note("warning", "command",
                                      f"rejected {key}: {res.reason.value}: {res.detail}"))
                continue
            self.counters["commands_accepted"] += 1
            if kind == "FaultResetCommand":
                resets.append(arrival)
            elif kind == "SetpointCommand":
                upd.setpoint = res
                remaining_ns = max(0, res.expires_ns - now)
                self._setpoint_expiry_ns = self._clock_ns() + remaining_ns
                self._have_setpoint = True
            elif kind == "ModeCommand":
                upd.hold = res.mode == "hold"
                upd.notes.append(Note("info", "command", f"mode {res.mode}"))

    def setpoint_expired(self) -> bool:
        """True once (the setpoint is then forgotten) when the operator's setpoint outlived its TTL."""
        if not self._have_setpoint:
            return False
        if self._clock_ns() >= self._setpoint_expiry_ns:
            self._have_setpoint = False
            return True
        return False

    def apply(self, upd: OperatorUpdate, setpoints: Any, t_s: float) -> bool:
        """Put an update's setpoint and hold into ``setpoints``
        (:class:`~rover_hil.daemon.setpoints.SetpointSource`) at control time ``t_s``; True if it
        asks for a fault reset (the daemon's to do)."""
        if upd.setpoint is not None:
            setpoints.command = upd.setpoint
        if upd.hold is not None:
            setpoints.set_hold(t_s, upd.hold)
        return bool(upd.fault_reset)

    def expire_setpoint(self, setpoints: Any) -> bool:
        """True (and the operator's setpoint dropped) when it outlived its TTL."""
        if setpoints.command is None or not self.setpoint_expired():
            return False
        setpoints.command = None
        return True

    def clear_setpoint(self) -> None:
        """Forget the operator's setpoint (after a fault reset)."""
        self._have_setpoint = False

    def clear_estop(self) -> None:
        """Release the E-stop latch (a fault reset that is allowed to)."""
        self.estop_latched = False
        self._estop_cycle = None


class WorkspaceCentre:
    """Where setpoints are checked against ``safety.workspace_radius_m``: the arm's shoulder
    (joint 2) in W at the current base estimate.

    Args:
        shoulder_B: the shoulder in the base frame B [m] (3,), see :func:`shoulder_in_base`.
        pose: ``() -> (x m, y m, θ rad)``, the base estimate in W.
    """

    def __init__(self, shoulder_B: np.ndarray, pose: Callable[[], np.ndarray]) -> None:
        self.shoulder_B = np.asarray(shoulder_B, dtype=float)
        self._pose = pose

    def __call__(self) -> tuple[float, float, float]:
        """The shoulder (x, y, z) [m] in W at the current base estimate."""
        x, y, th = (float(v) for v in self._pose())
        p = self.shoulder_B
        c, s = math.cos(th), math.sin(th)
        return (x + c * p[0] - s * p[1], y + s * p[0] + c * p[1], float(p[2]))


def shoulder_in_base(model: Any) -> np.ndarray:
    """Position of arm joint 2 (the shoulder) in the base frame B at the neutral arm pose [m];
    the base origin's height above the ground if the model has no such joint."""
    pm = model.pin_model
    d = pm.createData()
    q = model.configuration(np.zeros(3), np.zeros(6))
    pin.forwardKinematics(pm, d, q)
    jid = pm.getJointId("arm_joint_2")
    if jid >= pm.njoints:
        return np.array([0.0, 0.0, float(model.base_height_m)])
    return np.asarray(d.oMi[jid].translation, dtype=float).copy()
