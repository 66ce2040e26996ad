"""Actuation: the controller's ``u`` (or the hold / safe law) as node commands per bus.

Pure mapping, no I/O: the daemon's write step hands the result to the buses. The actuator table
(:class:`ActuatorTable`) says where each actuator sits (bus, node) and which entry of ``u`` it
takes; ``u`` is the paper's input vector (10,): 4 wheel forces [N] (fl, fr, rl, rr), then 6 arm
joint torques [Nm]. Wheel forces become wheel torques ``f * r`` [Nm] at the drive; steering
drives (CSP) always get the static steering set [rad].
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from drivers.master import NodeCommand
from rover_hil.config.rover import N_U, N_WHEELS, RoverConfig

Role = Literal["wheel", "steer", "arm"]
NodeCommands = dict[str, dict[int, NodeCommand]]  # bus name -> node id -> command
_NONE: Mapping[int, Any] = MappingProxyType({})  # (a bus that sent nothing)


@dataclass(frozen=True, slots=True)
class Actuator:
    """One actuator: ``name``, ``bus``, ``node``, ``role`` and ``index`` within its role
    (wheel 0..3, steer 0..3, arm 0..5); ``u_index`` is its entry in ``u`` (None for steering)."""

    name: str
    bus: str
    node: int
    role: Role
    index: int

    @property
    def u_index(self) -> int | None:
        """The actuator's entry in ``u`` (wheel: 0..3, arm: 4..9), None for a steering drive."""
        if self.role == "wheel":
            return self.index
        if self.role == "arm":
            return N_WHEELS + self.index
        return None

    @property
    def tag(self) -> str:
        """``bus:node``, the name safety reasons use."""
        return f"{self.bus}:{self.node}"


class ActuatorTable:
    """Every actuator of the config, wheels then steering then arm (the config's order in each)."""

    def __init__(self, cfg: RoverConfig) -> None:
        acts: list[Actuator] = []
        for role, group in (("wheel", cfg.wheels()), ("steer", cfg.steers()), ("arm", cfg.arm())):
            for i, a in enumerate(group):
                acts.append(Actuator(a.name, a.bus, a.node, role, i))  # type: ignore[arg-type]
        self.all: tuple[Actuator, ...] = tuple(acts)
        self.buses: tuple[str, ...] = tuple(cfg.buses)
        self.by_bus: Mapping[str, tuple[Actuator, ...]] = {
            b: tuple(a for a in acts if a.bus == b) for b in self.buses}

    def __iter__(self) -> Iterator[Actuator]:
        return iter(self.all)


class Actuation:
    """The write step's mapping: running command, start-up hold and the ``safe`` command.

    Args:
        table: where each actuator sits.
        cfg: the rover config (static steering set, actuator limits, safe arm damping).
        wheel_radius_m: wheel radius r [m] (wheel torque = force * r).
    """

    def __init__(self, table: ActuatorTable, cfg: RoverConfig, wheel_radius_m: float) -> None:
        self.table = table
        self._r = float(wheel_radius_m)
        self._steer = np.asarray(cfg.controller.steering_rad, dtype=float)
        self._arm_lim = np.asarray(cfg.controller.limits.arm_torque_nm, dtype=float)
        self._safe_rate = 1.0 / float(cfg.safety.safe_arm_stop_time_s)

    def _commands(self, u: np.ndarray, steer_rad: np.ndarray) -> NodeCommands:
        cmds: NodeCommands = {name: {} for name in self.table.buses}
        r = self._r
        u_l = np.asarray(u, dtype=float).tolist()  # (plain floats: the same values as float(u[i]))
        steer_l = np.asarray(steer_rad, dtype=float).tolist()
        for a in self.table:
            if a.role == "wheel":
                cmds[a.bus][a.node] = NodeCommand(u_l[a.index] * r, None)
            elif a.role == "arm":
                cmds[a.bus][a.node] = NodeCommand(u_l[N_WHEELS + a.index], None)
            else:
                cmds[a.bus][a.node] = NodeCommand(0.0, steer_l[a.index])
        return cmds

    def running(self, u: np.ndarray) -> NodeCommands:
        """``running``: the controller's total command ``u`` (10,); steering at the static set."""
        return self._commands(u, self._steer)

    def hold(self, g_u: np.ndarray) -> NodeCommands:
        """Before the first controlled cycle: wheels 0, arm gravity compensation (clipped to the
        limits), steering at the static set. ``g_u`` (10,) is the gravity term in ``u``'s layout."""
        u = np.zeros(N_U)
        u[N_WHEELS:] = np.clip(np.asarray(g_u, dtype=float)[N_WHEELS:], -self._arm_lim, self._arm_lim)
        return self._commands(u, self._steer)

    def sent_as_u(self, sent: Mapping[str, Mapping[int, Any]]) -> tuple[np.ndarray, dict[str, str]]:
        """What the last write encoded (``bus -> node -> SentCommand``) in the layout and units
        of ``u`` (10,): wheel torque / r [N], arm torque [Nm]; and actuator -> withheld reason."""
        u = [0.0] * N_U
        withheld: dict[str, str] = {}
        r = self._r
        for a in self.table:
            s = sent.get(a.bus, _NONE).get(a.node)
            if s is None:
                continue
            if s.withheld is not None:
                withheld[a.name] = s.withheld
            if a.role == "wheel":
                u[a.index] = s.value / r
            elif a.role == "arm":
                u[N_WHEELS + a.index] = s.value
        return np.array(u), withheld

    def safe(self, g_u: np.ndarray, M_arm: np.ndarray, dq_arm_rad_s: np.ndarray,
             steer_rad: np.ndarray) -> NodeCommands:
        """The command of a ``safe`` cycle: arm gravity compensation plus joint damping designed
        from the arm's inertia, ``tau = g - M_arm dq / safety.safe_arm_stop_time_s`` (what the
        arm gets while :class:`SafeStop` holds it: its motion decays with that time constant,
        whatever the joint; quick-stopped drives ignore their torque), wheels 0, steering held
        where it is. ``M_arm`` (6, 6): the arm block of M̄ [kg m²]."""
        u = np.zeros(N_U)
        tau = np.asarray(g_u, dtype=float)[N_WHEELS:] - self._safe_rate * (M_arm @ np.asarray(dq_arm_rad_s))
        u[N_WHEELS:] = np.clip(tau, -self._arm_lim, self._arm_lim)
        return self._commands(u, steer_rad)


class SafeStop:
    """How ``safe`` brings the rover to rest (DESIGN.md section 7; IEC 60204-1 stop category 1),
    written once, by case. It only decides *which drives get the quick stop when*; what a
    quick-stopped drive does (ramp to rest, then its holding brake) is the drive's.

    * On entering ``safe`` the wheel and steering drives are quick-stopped at once.
    * The arm: with fresh feedback of every arm drive, and every arm drive armed, the arm is held
      by gravity compensation plus joint damping (:meth:`Actuation.safe`) for
      ``safety.safe_hold_s``, then quick-stopped (its brakes engage at rest). With stale or
      missing arm feedback, a faulted arm drive, or an arm command the bus would withhold, the
      arm is quick-stopped at once: never a zero-torque command to an enabled drive.

    Args:
        table: where each actuator sits.
        hold_cycles: cycles of the arm's gravity hold before its quick stop.
    """

    def __init__(self, table: ActuatorTable, hold_cycles: int) -> None:
        self.table = table
        self.hold_cycles = int(hold_cycles)
        self.started: int | None = None  # cycle of the trip; None: not in safe
        self.arm_holding = False
        self.reason = ""

    def _nodes(self, roles: tuple[Role, ...]) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for a in self.table:
            if a.role in roles:
                out.setdefault(a.bus, []).append(a.node)
        return out

    def enter(self, cycle: int, arm_ok: bool) -> dict[str, list[int]]:
        """The trip: the nodes to quick-stop now (bus -> node ids). ``arm_ok``: every arm drive
        has fresh feedback, is not faulted and is armed (its command would reach it)."""
        self.started = cycle
        self.arm_holding = arm_ok
        self.reason = "" if arm_ok else "arm feedback stale / a drive faulted or not armed: quick stop at once"
        return self._nodes(("wheel", "steer") if arm_ok else ("wheel", "steer", "arm"))

    def step(self, cycle: int, arm_ok: bool) -> dict[str, list[int]]:
        """A later ``safe`` cycle: the arm nodes to quick-stop now (empty while it is held)."""
        if not self.arm_holding:
            return {}
        if not arm_ok:
            self.reason = "arm feedback lost during the hold: quick stop"
        elif self.started is not None and cycle - self.started >= self.hold_cycles:
            self.reason = "gravity hold over: quick stop (brakes)"
        else:
            return {}
        self.arm_holding = False
        return self._nodes(("arm",))

    def leave(self) -> None:
        """A fault reset re-enabled the drives."""
        self.started = None
        self.arm_holding = False


def arm_holdable(table: ActuatorTable, drives: Mapping[str, Any], unusable: set[str],
                 sent: Mapping[str, Mapping[int, Any]]) -> bool:
    """Can the arm be held by torque? Every arm drive answered this SYNC (``drives``: actuator
    -> NodeFeedback), is operation enabled, is not stale or faulted (``unusable``: ``bus:node``
    tags) and got its last command (``sent``: bus -> node -> SentCommand, none withheld)."""
    for a in table:
        if a.role != "arm":
            continue
        d = drives.get(a.name)
        s = sent.get(a.bus, {}).get(a.node)
        if d is None or not d.fresh or d.state != "operation_enabled" or a.tag in unusable \
                or s is None or s.withheld is not None:
            return False
    return True


class WithheldCounter:
    """Running: every drive that did not get the controller's command, counted per actuator and
    reason (``counters``: ``withheld.<actuator>.<reason>``) and in a row (``over_limit``: the
    actuators withheld ``limit`` cycles in a row, the safety trigger ``command_withheld``)."""

    def __init__(self, table: ActuatorTable, limit: int) -> None:
        self.table = table
        self.limit = int(limit)
        self.counters: dict[str, int] = {}
        self._run: dict[str, int] = {}

    def count(self, sent: Mapping[str, Mapping[int, Any]]) -> None:
        """One running cycle's write (bus -> node -> SentCommand)."""
        run = self._run
        for a in self.table:
            s = sent.get(a.bus, _NONE).get(a.node)
            if s is None or s.withheld is None:
                if run:
                    run.pop(a.name, None)
                continue
            key = f"withheld.{a.name}.{s.withheld}"
            self.counters[key] = self.counters.get(key, 0) + 1
            self._run[a.name] = self._run.get(a.name, 0) + 1

    def over_limit(self) -> tuple[str, ...]:
        """``"<actuator> (<n> cycles)"`` for every actuator withheld ``limit`` cycles in a row."""
        return tuple(f"{n} ({c} cycles)" for n, c in self._run.items() if c >= self.limit)

    def clear_runs(self) -> None:
        """After a fault reset: the runs start again (the counts stay)."""
        self._run.clear()
