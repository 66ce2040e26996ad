"""Lifecycle and safety supervision (DESIGN.md section 7). Pure logic: no I/O, no clock.

``init -> configured -> enabled -> running``; any state -> ``safe`` on a trigger. ``safe`` is
latched: only an explicit fault reset leaves it (back through ``enabled``). The supervisor sees one
cycle's facts (:class:`CycleFacts`) and returns the triggers that fired; the daemon acts on them
in the same cycle, so entering ``safe`` takes at most one cycle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

from rover_hil.errors import LifecycleError


class Mode(str, Enum):
    """The daemon's lifecycle mode (``safe`` is latched; ``stopped`` is final)."""

    INIT = "init"
    CONFIGURED = "configured"
    ENABLED = "enabled"
    RUNNING = "running"
    SAFE = "safe"
    STOPPED = "stopped"


class Trigger(str, Enum):
    """Why the daemon entered ``safe``: one value per safety trigger of DESIGN.md section 7."""

    STALE_FEEDBACK = "stale_feedback"
    DRIVE_FAULT = "drive_fault"
    EMCY = "emcy"
    BUS_ERROR = "bus_error"
    QP_FAILURE = "qp_failure"
    DEADLINE_MISSES = "deadline_misses"
    ESTOP = "estop"
    SETPOINT_STALE = "setpoint_stale"
    NON_FINITE_STATE = "non_finite_state"
    OVERSPEED = "overspeed"
    DRIVE_NOT_ENABLED = "drive_not_enabled"
    PEER_LOST = "peer_lost"  # lock-step: the drive side stopped answering SYNCs (hang guard)
    COMMAND_WITHHELD = "command_withheld"  # a drive did not get the controller's command


class CycleFacts(NamedTuple):
    """What one cycle observed. ``stale_nodes`` etc. name nodes as ``bus:node``."""

    stale_nodes: tuple[str, ...] = ()
    fault_nodes: tuple[str, ...] = ()
    emcy: tuple[str, ...] = ()
    bus_off: tuple[str, ...] = ()
    #: buses on which a frame only a master sends came from someone else (the event names it)
    second_master: tuple[str, ...] = ()
    qp_failed: bool = False
    consecutive_deadline_misses: int = 0
    estop: bool = False
    setpoint_stale: bool = False
    non_finite_state: bool = False
    overspeed: tuple[str, ...] = ()
    not_enabled: tuple[str, ...] = ()
    peer_lost: tuple[str, ...] = ()
    withheld: tuple[str, ...] = ()


@dataclass(slots=True)
class SafetySupervisor:
    """Evaluates the triggers of DESIGN.md section 7; latches ``safe`` and keeps every reason
    that fired (once each, in order: the first is what tripped it)."""

    deadline_miss_limit: int
    mode: Mode = Mode.INIT
    reasons: list[tuple[Trigger, str]] = field(default_factory=list)

    def advance(self, to: Mode) -> None:
        """Lifecycle step; misuse (an illegal transition) raises."""
        legal = {
            Mode.INIT: {Mode.CONFIGURED},
            Mode.CONFIGURED: {Mode.ENABLED},
            Mode.ENABLED: {Mode.RUNNING},
            Mode.RUNNING: set(),
            Mode.SAFE: {Mode.ENABLED},
        }
        if to is Mode.SAFE or to is Mode.STOPPED or to in legal.get(self.mode, set()):
            self.mode = to
            return
        raise LifecycleError(f"illegal lifecycle transition {self.mode.value} -> {to.value}; "
                           f"allowed from {self.mode.value}: {sorted(m.value for m in legal.get(self.mode, ()))}")

    def evaluate(self, facts: CycleFacts) -> list[tuple[Trigger, str]]:
        """Triggers that fire for this cycle (empty list: none). Does not change the mode."""
        fired: list[tuple[Trigger, str]] = []
        if facts.stale_nodes:
            fired.append((Trigger.STALE_FEEDBACK, ", ".join(facts.stale_nodes)))
        if facts.fault_nodes:
            fired.append((Trigger.DRIVE_FAULT, ", ".join(facts.fault_nodes)))
        if facts.emcy:
            fired.append((Trigger.EMCY, ", ".join(facts.emcy)))
        if facts.bus_off or facts.second_master:
            fired.append((Trigger.BUS_ERROR, ", ".join((*facts.bus_off, *facts.second_master))))
        if facts.qp_failed:
            fired.append((Trigger.QP_FAILURE, "both QP solvers failed; bounded safe command sent"))
        if facts.consecutive_deadline_misses >= self.deadline_miss_limit:
            fired.append((Trigger.DEADLINE_MISSES, f"{facts.consecutive_deadline_misses} consecutive"))
        if facts.estop:
            fired.append((Trigger.ESTOP, "E-stop command"))
        if facts.setpoint_stale:
            fired.append((Trigger.SETPOINT_STALE, "setpoint stream older than its TTL"))
        if facts.non_finite_state:
            fired.append((Trigger.NON_FINITE_STATE, "non-finite feedback"))
        if facts.overspeed:
            fired.append((Trigger.OVERSPEED, ", ".join(facts.overspeed)))
        if facts.not_enabled:
            fired.append((Trigger.DRIVE_NOT_ENABLED, ", ".join(facts.not_enabled)))
        if facts.peer_lost:
            fired.append((Trigger.PEER_LOST, "; ".join(facts.peer_lost)))
        if facts.withheld:
            fired.append((Trigger.COMMAND_WITHHELD, ", ".join(facts.withheld)))
        return fired

    def trip(self, fired: list[tuple[Trigger, str]]) -> bool:
        """Enter (or stay in) ``safe``. Returns True when this call made the transition."""
        if not fired:
            return False
        was = self.mode
        known = {t for t, _ in self.reasons}
        self.reasons.extend((t, w) for t, w in fired if t not in known)  # each trigger once
        self.mode = Mode.SAFE
        return was is not Mode.SAFE

    def fault_reset(self) -> bool:
        """Leave ``safe`` towards ``enabled`` (the daemon re-enables the drives). False if not safe."""
        if self.mode is not Mode.SAFE:
            return False
        self.reasons.clear()
        self.mode = Mode.ENABLED
        return True
