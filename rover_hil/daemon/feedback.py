"""Feedback: the buses' snapshots of one cycle as arrays, safety facts and notable events (values).

:class:`FeedbackReader` is the read step's interpretation, no I/O: it turns the
:class:`drivers.master.BusSnapshot` of every bus into a :class:`Feedback` (OUTPUT-side units;
the last good value where a node missed this SYNC), the :class:`~rover_hil.daemon.safety.CycleFacts`
the supervisor judges, and :class:`Note` values for the event log. It keeps the only state the
read step needs: last good values, per-node "not operation enabled" counters and counters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from rover_hil.config.rover import N_ARM, N_STEER, N_U, N_WHEELS, SafetyConfig
from rover_hil.daemon.actuation import ActuatorTable
from rover_hil.daemon.safety import CycleFacts

#: bus events that become a warning in the event log (the others are only counted)
NOTABLE_BUS_EVENTS = frozenset({"error_passive", "send_failed", "error_frame", "overload"})


@dataclass(frozen=True, slots=True)
class Feedback:
    """Drive feedback of one cycle, OUTPUT side (joint / wheel axis).

    Attributes:
        q_arm_rad, dq_arm_rad_s: (6,) arm joint angles [rad] and velocities [rad/s].
        steer_rad: (4,) measured steering angles [rad].
        wheel_omega_rad_s: (4,) wheel angular velocities [rad/s].
        torque_nm: (10,) drive torques [Nm]: 4 wheels then 6 arm joints.
        drives: actuator name -> its :class:`drivers.master.NodeFeedback` (``state``: the CiA 402
            state, ``fresh``: its TPDO1 answered this cycle's SYNC, ``age_cycles``); nodes never
            heard of are absent.
        complete: every TPDO expected for this SYNC arrived in time on every bus.
        finite: every value above is finite (else the arrays hold the last finite ones).
    """

    q_arm_rad: np.ndarray
    dq_arm_rad_s: np.ndarray
    steer_rad: np.ndarray
    wheel_omega_rad_s: np.ndarray
    torque_nm: np.ndarray
    drives: Mapping[str, Any]
    complete: bool
    finite: bool


class Note(NamedTuple):
    """Something for the event log: ``level`` (info / warning / error), topic ``name``, text."""

    level: str
    name: str
    message: str


@dataclass(frozen=True, slots=True)
class FeedbackRead:
    """What :meth:`FeedbackReader.read` returns for one cycle."""

    feedback: Feedback
    facts: CycleFacts
    notes: tuple[Note, ...] = ()


def _state_name(state: Any) -> str:
    return str(getattr(state, "value", state))


_FAULT_STATES = frozenset({"fault", "fault_reaction_active"})


def is_fault(state: Any) -> bool:
    """CiA 402 ``fault`` or ``fault_reaction_active``."""
    return _state_name(state) in _FAULT_STATES


@dataclass
class _LastGood:
    """The last finite feedback (plain floats, the arrays' layouts)."""

    q_arm: list[float] = field(default_factory=lambda: [0.0] * N_ARM)
    dq_arm: list[float] = field(default_factory=lambda: [0.0] * N_ARM)
    steer: list[float] = field(default_factory=lambda: [0.0] * N_STEER)
    wheel: list[float] = field(default_factory=lambda: [0.0] * N_WHEELS)
    tau: list[float] = field(default_factory=lambda: [0.0] * N_U)


class FeedbackReader:
    """Snapshots -> :class:`FeedbackRead` (see the module docstring).

    Args:
        table: where each actuator sits.
        safety: ``stale_cycles`` (feedback older than this is stale; a running drive out of
            "operation enabled" this many cycles trips ``drive_not_enabled``) and
            ``max_wheel_speed_rad_s``.
    """

    def __init__(self, table: ActuatorTable, safety: SafetyConfig) -> None:
        self.table = table
        # per actuator, what the loop reads of it (its fields looked up once)
        self._rows = tuple((a.bus, a.node, a.name, a.role, a.index, a.tag) for a in table)
        self._stale_cycles = int(safety.stale_cycles)
        self._max_wheel = float(safety.max_wheel_speed_rad_s)
        self._last = _LastGood()
        self._not_enabled: dict[str, int] = {}
        self.counters: dict[str, int] = {"incomplete_snapshots": 0, "stale_node_cycles": 0,
                                         "events": 0, "dropped_frames": 0}

    def reset_enable_counters(self) -> None:
        """Forget the "not operation enabled" counts (after a fault reset re-enabled the drives)."""
        self._not_enabled.clear()

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def read(self, snaps: Mapping[str, Any], *, running: bool) -> FeedbackRead:
        """Interpret one cycle's snapshots (``bus name -> BusSnapshot``).

        ``running``: the daemon is in ``running`` (only then does a drive out of "operation
        enabled" count towards ``drive_not_enabled``).
        """
        last, counters = self._last, self.counters  # (its four keys are there from the start)
        q_arm, dq_arm, steer = last.q_arm.copy(), last.dq_arm.copy(), last.steer.copy()
        wheel, tau = last.wheel.copy(), last.tau.copy()  # (lists of floats; arrays at the end)
        stale: list[str] = []
        faults: list[str] = []
        overspeed: list[str] = []
        not_enabled: list[str] = []
        emcy: list[str] = []
        bus_off: list[str] = []
        second_master: list[str] = []
        peer_lost: list[str] = []
        notes: list[Note] = []
        drives: dict[str, Any] = {}
        complete = True
        nodes_of = {name: snap.nodes for name, snap in snaps.items()}
        stale_cycles = self._stale_cycles
        for bus, node, name, role, index, tag in self._rows:
            nf = nodes_of[bus].get(node)
            if nf is None:
                stale.append(tag)
                continue
            state = nf.state  # a str enum: compares and encodes as its value
            drives[name] = nf
            fresh = nf.fresh
            if fresh:
                if role == "arm":
                    q_arm[index] = nf.position_rad
                    dq_arm[index] = nf.velocity_rad_s
                    tau[N_WHEELS + index] = nf.torque_nm
                elif role == "steer":
                    steer[index] = nf.position_rad
                else:
                    wheel[index] = nf.velocity_rad_s
                    tau[index] = nf.torque_nm
            else:
                complete = False
                counters["stale_node_cycles"] += 1
            if nf.stale or nf.age_cycles >= stale_cycles:
                stale.append(tag)
            if state in _FAULT_STATES:
                faults.append(tag)
            elif running and fresh:
                n_off = 0 if state == "operation_enabled" else self._not_enabled.get(tag, 0) + 1
                self._not_enabled[tag] = n_off
                if n_off >= stale_cycles:
                    not_enabled.append(f"{tag} {state.value}")
            if role == "wheel" and abs(nf.velocity_rad_s) > self._max_wheel:
                overspeed.append(f"{name} {nf.velocity_rad_s:.1f} rad/s")
        for bus_name, snap in snaps.items():
            complete = complete and bool(snap.complete)
            counters["dropped_frames"] += int(getattr(snap, "dropped_frames", 0))
            for ev in snap.events:
                kind = getattr(ev, "kind", "")
                counters["events"] += 1
                self._count(f"ev_{kind}")
                if kind == "emcy":
                    code = ev.emcy.error_code if ev.emcy is not None else 0
                    if code == 0:  # "error reset / no error" EMCY after a fault reset
                        continue
                    emcy.append(f"{bus_name}:{ev.node_id} code 0x{code:04X}")
                    notes.append(Note("error", "bus", f"{bus_name}: EMCY node {ev.node_id} code "
                                                      f"0x{code:04X} {ev.detail}"))
                elif kind == "bus_off":
                    bus_off.append(bus_name)
                    notes.append(Note("error", "bus", f"{bus_name}: bus off {ev.detail}"))
                elif kind == "second_master":
                    if bus_name not in second_master:  # (one note per bus and cycle: it sends many)
                        notes.append(Note("error", "bus", f"{bus_name}: {ev.detail}"))
                        second_master.append(bus_name)
                elif kind == "hang":
                    peer_lost.append(f"{bus_name}: {ev.detail}")
                    notes.append(Note("error", "bus", f"{bus_name}: {ev.detail}"))
                elif kind in NOTABLE_BUS_EVENTS:
                    notes.append(Note("warning", "bus", f"{bus_name}: {kind} {ev.detail}".strip()))
        # (a NaN or inf anywhere makes the sum non-finite, as the arrays' sums did)
        finite = math.isfinite(sum(q_arm) + sum(dq_arm) + sum(steer) + sum(wheel) + sum(tau))
        if finite:
            self._last = _LastGood(q_arm, dq_arm, steer, wheel, tau)
        if not complete:
            counters["incomplete_snapshots"] += 1
        fb = Feedback(q_arm_rad=np.array(q_arm), dq_arm_rad_s=np.array(dq_arm), steer_rad=np.array(steer),
                      wheel_omega_rad_s=np.array(wheel), torque_nm=np.array(tau), drives=drives,
                      complete=complete, finite=finite)
        facts = CycleFacts(stale_nodes=tuple(stale), fault_nodes=tuple(faults), emcy=tuple(emcy),
                           bus_off=tuple(bus_off), second_master=tuple(second_master),
                           non_finite_state=not finite,
                           overspeed=tuple(overspeed), not_enabled=tuple(not_enabled),
                           peer_lost=tuple(peer_lost))
        return FeedbackRead(fb, facts, tuple(notes))
