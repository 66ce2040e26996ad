"""The operator's commands as the daemon sees them: E-stop latch, fault-reset requests, setpoints.

:class:`OperatorLink` drains the zenoh command inbox once per cycle, validates every payload with
:class:`rover_hil.telemetry.commands.CommandValidator` and returns what the cycle must act on as
an :class:`OperatorUpdate` value. The setpoint TTL runs on the monotonic clock from receipt (a
wall-clock jump can neither stretch nor cut it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rover_hil.daemon.feedback import Note


@dataclass
class OperatorUpdate:
    """What one poll of the operator link found (plain values)."""

    estop: bool = False
    fault_reset: bool = False
    setpoint: Any | None = None  # a validated SetpointCommand
    hold: bool | None = None  # True: mode hold, False: mode track, None: no mode command
    notes: list[Note] = field(default_factory=list)


class OperatorLink:
    """Inbox + validator -> :class:`OperatorUpdate`; keeps the E-stop latch and the setpoint TTL.

    Args:
        inbox: the telemetry's command inbox (``drain() -> [(key, payload, attachment, recv_ns)]``)
            or None (commands off).
        validator: the command validator, or None (commands off).
        clock_ns: monotonic clock of the setpoint TTL (``time.monotonic_ns``).
    """

    def __init__(self, inbox: Any | None, validator: Any | None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.inbox = inbox
        self.validator = validator
        self._clock_ns = clock_ns
        self.estop_latched = False
        self._setpoint_expiry_ns = 0
        self._have_setpoint = False
        self.counters: dict[str, int] = {"commands_accepted": 0, "commands_rejected": 0}

    def poll(self, workspace_center_W: Callable[[], tuple[float, float, float]]) -> OperatorUpdate:
        """Drain and validate the inbox once. ``workspace_center_W()`` gives the arm's shoulder in
        W (setpoints farther than the workspace radius from it are rejected)."""
        upd = OperatorUpdate()
        if self.inbox is None or self.validator is None:
            return upd
        now = time.time_ns()
        items = self.inbox.drain()
        if items:
            self.validator.workspace_center_m = workspace_center_W()
        for key, payload, _att, _recv in items:
            res = self.validator.validate(key, bytes(payload), now)
            kind = type(res).__name__
            if kind == "Rejected":
                self.counters["commands_rejected"] += 1
                upd.notes.append(Note("warning", "command",
                                      f"rejected {key}: {res.reason.value}: {res.detail}"))
                continue
            self.counters["commands_accepted"] += 1
            if kind == "EstopCommand":
                self.estop_latched = True
                upd.estop = True
            elif kind == "FaultResetCommand":
                upd.fault_reset = True
            elif kind == "SetpointCommand":
                upd.setpoint = res
                remaining_ns = max(0, res.expires_ns - now)
                self._setpoint_expiry_ns = self._clock_ns() + remaining_ns
                self._have_setpoint = True
            elif kind == "ModeCommand":
                upd.hold = res.mode == "hold"
                upd.notes.append(Note("info", "command", f"mode {res.mode}"))
        return upd

    def setpoint_expired(self) -> bool:
        """True once (the setpoint is then forgotten) when the operator's setpoint outlived its TTL."""
        if not self._have_setpoint:
            return False
        if self._clock_ns() >= self._setpoint_expiry_ns:
            self._have_setpoint = False
            return True
        return False

    def clear_setpoint(self) -> None:
        """Forget the operator's setpoint (after a fault reset)."""
        self._have_setpoint = False

    def clear_estop(self) -> None:
        """Release the E-stop latch (a fault reset that is allowed to)."""
        self.estop_latched = False
