"""The daemon's response to ``safe``, in one place: trip, quick stops by case, events.

:class:`~rover_hil.daemon.safety.SafetySupervisor` judges the facts (pure); the policy of which
drives get the quick stop when is :class:`~rover_hil.daemon.actuation.SafeStop` (pure); what the
drives get meanwhile is :meth:`~rover_hil.daemon.actuation.Actuation.safe`. :class:`SafeResponse`
joins them to the drive set: on the transition it trips the supervisor, quick-stops what
:class:`SafeStop` says and tells why (once); in every later ``safe`` cycle it keeps the reasons and
sends the arm's quick stop when its hold ends or its feedback goes stale (DESIGN.md section 7).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from rover_hil.daemon.actuation import ActuatorTable, SafeStop, arm_holdable
from rover_hil.daemon.drives import DriveSet
from rover_hil.daemon.feedback import FeedbackRead, Note
from rover_hil.daemon.safety import Mode, SafetySupervisor, Trigger

log = logging.getLogger(__name__)

Fired = list[tuple[Trigger, str]]


class SafeResponse:
    """Entering and holding ``safe`` (IEC 60204-1 stop category 1).

    Args:
        table: where each actuator sits.
        supervisor: the lifecycle / safety state machine (it latches ``safe``).
        safe_stop: which drives to quick-stop when.
        drives: the drive buses (their quick stop).
        note: where events go (the cycle's event log).
    """

    def __init__(self, table: ActuatorTable, supervisor: SafetySupervisor, safe_stop: SafeStop,
                 drives: DriveSet, note: Callable[[Note], None]) -> None:
        self.table, self.supervisor, self.safe_stop = table, supervisor, safe_stop
        self.drives, self._note = drives, note
        self.counters = {"safe_entries": 0}

    def arm_ok(self, read: FeedbackRead) -> bool:
        """Every arm drive has fresh feedback, is not faulted and is armed (can be held)."""
        return arm_holdable(self.table, read.feedback.drives,
                            set(read.facts.stale_nodes) | set(read.facts.fault_nodes), self.drives.sent)

    def respond(self, cycle: int, fired: Fired, read: FeedbackRead) -> None:
        """This cycle's part: enter ``safe`` if a trigger fired while not in it; in ``safe``, keep
        the later reasons and send the quick stops that are due."""
        if fired and self.supervisor.mode is not Mode.SAFE:
            self.enter(cycle, fired, read)
        elif self.supervisor.mode is Mode.SAFE:
            self.supervisor.trip(fired)  # later reasons are kept too
            self._quick_stop(self.safe_stop.step(cycle, self.arm_ok(read)), self.safe_stop.reason)

    def enter(self, cycle: int, fired: Fired, read: FeedbackRead) -> None:
        """Trip the supervisor; on the transition start the safe stop and say why (once)."""
        if not self.supervisor.trip(fired):
            return
        self.counters["safe_entries"] += 1
        for trig, why in fired:
            self._note(Note("error", "safety", f"safe: {trig.value}: {why}"))
        log.warning("entered safe: %s", "; ".join(f"{t.value}: {w}" for t, w in fired))
        nodes = self.safe_stop.enter(cycle, self.arm_ok(read))
        self._quick_stop(nodes, self.safe_stop.reason or "wheels and steering: quick stop; arm: gravity hold")

    def leave(self) -> None:
        """A fault reset succeeded (the drives are enabled again): the supervisor leaves ``safe``
        for ``running`` and the next trip starts afresh."""
        self.supervisor.fault_reset()
        self.supervisor.advance(Mode.RUNNING)
        self.safe_stop.leave()

    def _quick_stop(self, nodes: dict[str, list[int]], why: str) -> None:
        if nodes:
            self.drives.quick_stop(nodes)
            self._note(Note("warning", "safety",
                            f"quick stop {', '.join(f'{b}:{ids}' for b, ids in nodes.items())}: {why}"))
