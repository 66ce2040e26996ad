"""The emulator: all drives of the rover config on its CAN buses, stepped on SYNC.

:class:`Emulator` plays the drive side of DESIGN.md §3 for every actuator (one
:class:`drivers.drive.DriveNode` each, one :class:`drivers.drive.DriveServer` per bus) over the
pybullet rover :class:`sim_backend.physics.RoverSim`. It is single-threaded: one loop waits on
all buses (``select`` where the interfaces have file descriptors), never spins.

One cycle (the physics clock):

1. Frames of every bus are handled in arrival order (SDO and NMT during start-up, RPDOs, master
   heartbeat); a bus's SYNC applies its nodes' latched RPDOs, and that bus's later frames wait
   for the next cycle.
2. At its SYNC a bus answers at once, as a real drive samples its sensors at the SYNC: TPDO1 /
   TPDO2 of every operational node from the state *at* the SYNC, through the fault injector; in
   lock-step the answer closes with a TIME frame.
3. When every bus has its SYNC (a bus whose next SYNC is already queued while another bus had
   none makes the cycle go on with the buses that did): the ground truth of the cycle (that same
   state at the SYNC), then every node's :class:`DriveCommand` and step the physics ONCE by one control period
   (while the master computes its next command): wheel and arm torques (the decoded ‰ torque
   *is* the command quantisation; the drive's saturation ``max_torque_permille`` clamps it), CSP
   steering targets, brakes, the scenario's external wrenches at the cycle's control time.

So a command computed from the TPDOs of SYNC ``k`` acts from SYNC ``k + 1`` for one period, the
one-period transport delay of synchronous PDOs on the rover (CiA 301: TPDOs sampled and RPDOs
actuated at the SYNC), and the master and the emulator work in parallel, not in turn.

Clocks (``clock``): ``"sync"`` (lock-step, the default): every timer of the drives -- heartbeat
producer, master-heartbeat watchdog -- runs on simulated time, the SYNC count times the period,
so two runs give the same frames at any wall-clock speed or machine load; ``"wall"``
(``rover-hil sim --realtime``): the timers run on ``time.monotonic_ns``, as on a real drive.
Control time of cycle ``k`` is ``k * period`` in both; the scenario's wrenches and faults are
scheduled on it.

Drive behaviour seen by the physics (wheels and arm joints; steering is position-held):

* operation enabled: CST torque / CSP target;
* quick stop (controlword 0x0002, or the watchdog's ``quick_stop`` reaction as the fault
  reaction): the drive's quick-stop ramp (0x6085) brings the joint to rest with its own velocity
  loop, up to its torque limit (0x6072); at rest the drive leaves quick stop (0x605A = 2: to
  switch on disabled; a fault reaction: to fault) and the holding brake engages;
* every other state (switch on disabled, ready, switched on, fault, the watchdog's ``brake``
  reaction, not yet enabled): the holding brake holds the joint, up to its holding torque
  (0x2110, ‰ of rated); beyond that it slips.

On the wall clock the world does not wait for a silent master: after ``FREE_RUN_PERIODS``
periods without a SYNC the physics steps on its own, one period per period, with what the drives
have (their truth records say ``free_run``); in lock-step time only advances with SYNC.
"""

from __future__ import annotations

import logging
import math
import random
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import can
import numpy as np

from drivers import codec
from drivers.bus import DriveCanBus, open_bus
from drivers.codec import FrameKind
from drivers.drive import DriveFeedback, DriveNode, DriveServer
from rover_hil.config.drives import actuator_spec, bus_spec
from rover_hil.config.rover import RoverConfig
from rover_hil.config.scenario import FrameFault, Scenario
from sim_backend.errors import SimError
from sim_backend.physics import ExternalWrench, RoverSim, SimParams

log = logging.getLogger(__name__)

WATCHDOGS = ("off", "quick_stop", "brake")
CLOCKS = ("sync", "wall")
EmulatorClock = Literal["sync", "wall"]
WALL_TICK_NS = 2_000_000  # wall clock: heartbeat / watchdog evaluation period
FREE_RUN_PERIODS = 3  # wall clock: periods without a SYNC before the physics runs on by itself
TruthSink = Callable[[int, int, dict[str, Any]], None]
CAN_ERR_BUSOFF_ID = 0x00000040  # SocketCAN error class: bus-off


@dataclass(frozen=True)
class InjectedFault:
    """One fault action taken by the emulator: ``cycle``, ``bus``, ``action`` (``dropped``,
    ``corrupted``, ``delayed``, ``silenced``, ``drive_fault``, ``bus_off``), the frame's
    ``arbitration_id`` (-1 if none) and ``detail``."""

    cycle: int
    bus: str
    action: str
    arbitration_id: int = -1
    detail: str = ""


@dataclass
class EmulatorStats:
    """Result of :meth:`Emulator.run`: ``cycles`` stepped, ``exit_reason`` (``stop``,
    ``max_cycles``, ``idle``), per-cycle cost of truth + physics in µs (``step_us``, wall
    clock; the answers go out before it), frames sent per bus, injected faults."""

    cycles: int = 0
    exit_reason: str = ""
    step_us: list[float] = field(default_factory=list)
    frames_sent: dict[str, int] = field(default_factory=dict)
    faults: list[InjectedFault] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        """Median / p99 / max of the per-cycle cost, µs."""
        if not self.step_us:
            return {"median_us": math.nan, "p99_us": math.nan, "max_us": math.nan}
        a = np.asarray(self.step_us)
        return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
                "max_us": float(a.max())}


class FaultyBus:
    """Sending side of one bus with the scenario's frame faults in between (DriveServer talks to
    it as to a :class:`DriveCanBus`). Random draws come only from each fault's own seed, one per
    candidate frame in send order, so the faulted frames are the same in every run. Frame faults
    hit the SYNC-driven frames (TPDOs, EMCY, SDO answers), not the heartbeats, which run on the
    wall clock."""

    def __init__(self, bus: DriveCanBus, name: str, scenario: Scenario, period_ns: int,
                 log_sink: list[InjectedFault]) -> None:
        self.bus = bus
        self.name = name
        self._period_ns = period_ns
        self._log = log_sink
        self._frame_faults = [f for f in scenario.faults if isinstance(f, FrameFault) and f.bus == name]
        self._rng = {id(f): random.Random(f.seed) for f in self._frame_faults}
        self._silent = {f.node: f.t_s for f in scenario.faults
                        if f.kind == "node_silent" and f.bus == name}
        offs = [f.t_s for f in scenario.faults if f.kind == "bus_off" and f.bus == name]
        self._bus_off_t = min(offs) if offs else None
        self._bus_off_sent = False
        self._delayed: list[tuple[int, int, can.Message]] = []  # (release cycle, seq, msg)
        self._seq = 0
        self._faultless = not (self._frame_faults or self._silent or offs)
        self.cycle = 0
        self.sent = 0

    @property
    def t_s(self) -> float:
        """The fault clock [s]: the current cycle (:meth:`start_cycle`) times the period."""
        return self.cycle * self._period_ns * 1e-9

    def __getattr__(self, item: str) -> Any:  # recv, fileno, stats, drain_events, ...
        return getattr(self.bus, item)

    def flush(self) -> bool:
        """Put the frames the bus holds back on the wire now (:meth:`DriveCanBus.flush`)."""
        return self.bus.flush()

    def _raw_send(self, msg: can.Message) -> bool:
        ok = self.bus.send(msg)
        self.sent += int(ok)
        return ok

    def send(self, msg: can.Message) -> bool:
        """Send ``msg`` through the bus's faults in force now; False if it did not go out."""
        if self._faultless:
            return self._raw_send(msg)
        t = self.t_s
        if self._bus_off_t is not None and t >= self._bus_off_t:
            return False
        kind, node = codec.classify(msg.arbitration_id)
        if node is not None and node in self._silent and t >= self._silent[node]:
            self._log.append(InjectedFault(self.cycle, self.name, "silenced", msg.arbitration_id))
            return False
        for f in self._frame_faults:
            if not f.t_s[0] <= t < f.t_s[1] or (f.node is not None and node != f.node):
                continue
            if kind in (FrameKind.HEARTBEAT, FrameKind.TIME):
                continue  # heartbeats may run on the wall clock: faulting them would make the
                # seeded draws depend on timing (use node_silent to stop a node's heartbeat);
                # TIME is the lock-step clock, not a drive's frame
            rng = self._rng[id(f)]
            if rng.random() >= f.probability:
                continue
            if f.kind == "drop_frames":
                self._log.append(InjectedFault(self.cycle, self.name, "dropped", msg.arbitration_id))
                return False
            if f.kind == "corrupt_frames" and msg.dlc > 0:
                data = bytearray(msg.data)
                i = rng.randrange(len(data))
                mask = rng.randrange(1, 256)
                data[i] ^= mask
                msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                  is_extended_id=False, is_fd=False)
                self._log.append(InjectedFault(self.cycle, self.name, "corrupted", msg.arbitration_id,
                                               f"byte {i} ^ 0x{mask:02x}"))
                break
            if f.kind == "delay_frames":
                cycles = max(1, math.ceil(f.delay_ms * 1e6 / self._period_ns))
                self._seq += 1
                self._delayed.append((self.cycle + cycles, self._seq, msg))
                self._log.append(InjectedFault(self.cycle, self.name, "delayed", msg.arbitration_id,
                                               f"{cycles} cycle(s)"))
                return True
        return self._raw_send(msg)

    def send_frames(self, frames: list[tuple[int, bytes]]) -> list[bool]:
        """Send ``(arbitration_id, data)`` frames in order, each through the faults in force."""
        if self._faultless:
            ok = self.bus.send_frames(frames)
            self.sent += sum(ok)
            return ok
        return [self.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False,
                                      is_fd=False)) for aid, data in frames]

    def start_cycle(self, cycle: int) -> None:
        """Advance the fault clock to ``cycle``; release due delayed frames; send the bus-off
        error frame when its time has come."""
        self.cycle = cycle
        if not self._delayed and self._bus_off_t is None:
            return  # (nothing delayed, no bus-off: nothing to do)
        if self._bus_off_t is not None and self.t_s >= self._bus_off_t and not self._bus_off_sent:
            self._bus_off_sent = True
            err = can.Message(arbitration_id=CAN_ERR_BUSOFF_ID, is_error_frame=True, dlc=8,
                              data=bytes(8), is_extended_id=False)
            self.bus.send(err)
            self._log.append(InjectedFault(cycle, self.name, "bus_off", CAN_ERR_BUSOFF_ID))
        due = sorted(d for d in self._delayed if d[0] <= cycle)
        self._delayed = [d for d in self._delayed if d[0] > cycle]
        for _, _, m in due:
            if self._bus_off_t is None or self.t_s < self._bus_off_t:
                self._raw_send(m)


def sim_params_from_config(cfg: RoverConfig) -> SimParams:
    """Drive saturation limits and joint names of the physics from the rover config."""
    def limit(a: Any) -> float:
        return actuator_spec(a).permille_to_joint_torque_nm(a.max_torque_permille)

    steer_lim = min(limit(a) for a in cfg.steers())
    return SimParams(
        wheel_torque_limit_nm=tuple(limit(a) for a in cfg.wheels()),
        arm_torque_limit_nm=tuple(limit(a) for a in cfg.arm()),
        steer_torque_limit_nm=steer_lim,
        wheel_joints=tuple(a.joint for a in cfg.wheels()),
        steer_joints=tuple(a.joint for a in cfg.steers()),
        arm_joints=tuple(a.joint for a in cfg.arm()),
        tcp_link=cfg.controller.tcp_frame,
    )


class Emulator:
    """All drives of ``cfg`` on its buses over the pybullet rover, lock-step on SYNC.

    :param cfg: the rover config (the scenario's overrides need not be applied: the emulator
        uses buses, actuators, URDF and rate only).
    :param scenario: terrain, initial state, external wrenches and fault injections.
    :param buses: already open buses by name (e.g. python-can ``virtual`` in tests); None opens
        the config's buses (closed again by :meth:`close`).
    :param truth_sink: called every cycle with ``(cycle, t_ns, truth)`` (DESIGN.md §6 fields).
    :param watchdog: drive reaction on master-heartbeat loss: ``off``, ``quick_stop``, ``brake``.
    :param substeps: physics sub-steps per control period.
    :param clock: ``"sync"`` (lock-step: the drives' timers on simulated time) or ``"wall"``.
    :param clock_ns: the wall clock of ``clock="wall"`` (default ``time.monotonic_ns``).
    """

    def __init__(self, cfg: RoverConfig, scenario: Scenario, *,
                 buses: Mapping[str, DriveCanBus] | None = None,
                 truth_sink: TruthSink | None = None, watchdog: str = "quick_stop",
                 substeps: int = 2, clock: EmulatorClock = "sync",
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if watchdog not in WATCHDOGS:
            raise SimError(f"watchdog must be one of {WATCHDOGS}, got {watchdog!r}")
        if clock not in CLOCKS:
            raise SimError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.clock: EmulatorClock = clock
        scenario.check_against(cfg)
        self.cfg = cfg
        self.scenario = scenario
        self.truth_sink = truth_sink
        self.clock_ns = clock_ns
        self.period_ns = cfg.period_ns
        self.faults: list[InjectedFault] = []
        self._own_buses = buses is None
        if buses is None:
            opened: dict[str, DriveCanBus] = {}
            try:
                for name, b in cfg.buses.items():
                    opened[name] = open_bus(bus_spec(name, b))
            except Exception:
                for bb in opened.values():
                    bb.shutdown()
                raise
            buses = opened
        missing = [n for n in cfg.buses if n not in buses]
        if missing:
            raise SimError(f"buses {missing} not given; needed: {sorted(cfg.buses)}")
        self.buses = dict(buses)
        self._faulty = {n: FaultyBus(self.buses[n], n, scenario, self.period_ns, self.faults)
                        for n in cfg.buses}
        self.nodes: dict[str, dict[int, DriveNode]] = {n: {} for n in cfg.buses}
        for a in cfg.actuators:
            self.nodes[a.bus][a.node] = DriveNode(actuator_spec(a), cfg.eds_path(a.mode),
                                                  watchdog=watchdog)  # type: ignore[arg-type]
        self.servers = {n: DriveServer(self._faulty[n], list(self.nodes[n].values()))  # type: ignore[arg-type]
                        for n in cfg.buses}
        self._wheels = [(a.bus, a.node, a.joint) for a in cfg.wheels()]
        self._steers = [(a.bus, a.node, a.joint) for a in cfg.steers()]
        self._arm = [(a.bus, a.node, a.joint) for a in cfg.arm()]
        # the drives of the physics inputs, in their order: wheels then arm (torque), steering
        self._torque_nodes = [self.nodes[b][n] for b, n, _ in self._wheels + self._arm]
        self._steer_nodes = [self.nodes[b][n] for b, n, _ in self._steers]
        self._joint_of = {(a.bus, a.node): a.joint for a in cfg.actuators}
        self._drive_faults: dict[str, list[tuple[float, int, Any]]] = {
            n: sorted(((f.t_s, i, f) for i, f in enumerate(scenario.faults)
                       if f.kind == "drive_fault" and f.bus == n), key=lambda x: (x[0], x[1]))
            for n in cfg.buses}
        self.sim = RoverSim(cfg.urdf_path, period_s=cfg.period_s, substeps=substeps,
                            terrain=scenario.terrain, initial=scenario.initial,
                            params=sim_params_from_config(cfg))
        names = self.sim.joint_names()
        self._feedback_index = [(bus, node, names.index(joint))
                                for (bus, node), joint in self._joint_of.items()]
        self.cycle = 0
        self._booted = False
        self._closed = False
        self._backlog: dict[str, deque[can.Message]] = {n: deque() for n in self.servers}
        self._free_steps = 0  # wall clock: periods stepped since the last SYNC
        self._last_step_ns = 0
        self._fb: dict[str, dict[int, DriveFeedback]] | None = None  # sensors at the next SYNC

    # --- one cycle ------------------------------------------------------------------------
    def _physics_inputs(self) -> tuple[list[float], list[float], list[float], list[bool],
                                       list[float], list[float]]:
        """(wheel torques [Nm] (4,), arm torques [Nm] (6,), steering targets [rad] (4,), held
        (10,), hold velocities [rad/s] (10,), hold torques [Nm] (10,)): an operation-enabled
        drive applies its torque; any other one holds its joint by its quick-stop ramp or, at
        rest and whenever it is not enabled, by its holding brake."""
        tau = [0.0] * 10
        held = [False] * 10
        hold_v = [0.0] * 10
        hold_f = [0.0] * 10
        for i, node in enumerate(self._torque_nodes):
            # (DriveCommand's fields: enabled, torque_nm, position_rad, quick_stop, fault,
            # reaction, hold, ramp_velocity_rad_s, hold_torque_nm)
            _en, torque, _pos, _qs, _fault, _reaction, hold, ramp_v, hold_torque = node.command_fields
            if hold == "none":
                tau[i] = torque
            else:
                held[i] = True
                hold_v[i] = ramp_v
                hold_f[i] = hold_torque
        steer = self.sim.steer_target_rad.tolist()
        for i, node in enumerate(self._steer_nodes):
            enabled, _tq, position, quick_stop = node.command_fields[:4]
            if enabled and position is not None and not quick_stop:
                steer[i] = position
        return tau[:4], tau[4:], steer, held, hold_v, hold_f

    def _external(self, t_s: float) -> list[ExternalWrench]:
        if not any(w.t_s[0] <= t_s < w.t_s[1] for w in self.scenario.wrenches):
            return []  # (no wrench acts now: what the sum below finds, without it)
        out = []
        for body, w in self.scenario.wrenches_at(t_s).items():
            if np.any(w):
                out.append(ExternalWrench(body, tuple(w[:3]), tuple(w[3:])))
        return out

    def _feedback(self) -> dict[str, dict[int, DriveFeedback]]:
        """What every drive's sensors measure now, by bus and node."""
        fb = self.sim.joint_feedback_list()
        out: dict[str, dict[int, DriveFeedback]] = {n: {} for n in self.nodes}
        for bus, node, i in self._feedback_index:
            out[bus][node] = DriveFeedback._make(fb[i])
        return out

    def now_ns(self) -> int:
        """The drives' clock [ns]: simulated time of the current cycle (``sync``) or wall time."""
        if self.clock == "sync":
            return self.cycle * self.period_ns
        return self.clock_ns()

    def step_cycle(self, buses: list[str] | None = None) -> None:
        """One whole cycle at once: answer the SYNC on ``buses`` (default: all; the buses whose
        SYNC of this cycle arrived), then step the physics (what :meth:`run` does bus by bus)."""
        for n in self.servers:
            if buses is None or n in buses:
                self._answer(n)
        self._step_physics()

    def _begin_bus_cycle(self, name: str) -> None:
        """Bus ``name`` at its SYNC of this cycle: its fault clock, its due drive faults, its
        drives' timers (each bus only at its own SYNC, so what a bus sends never depends on
        when another bus's frames came)."""
        now = self.now_ns()
        fbus = self._faulty[name]
        fbus.start_cycle(self.cycle)  # fault clock; frames delayed to this cycle go out first
        due = self._drive_faults[name]
        t_s = self.cycle * self.period_ns * 1e-9 if due else 0.0
        while due and due[0][0] <= t_s:
            _, _, f = due.pop(0)
            for m in self.nodes[name][f.node].inject_fault(f.error_code, now):
                fbus.send(m)
            self.faults.append(InjectedFault(self.cycle, name, "drive_fault",
                                             0x80 + f.node, f"0x{f.error_code:04x}"))
        if self.clock == "sync":  # heartbeats and the watchdog at this SYNC's simulated time
            self.servers[name].tick(now)

    def _answer(self, name: str) -> None:
        """Bus ``name`` has its SYNC: its drives answer at once with what their sensors read at
        the SYNC (the state the physics reached at the end of the previous period)."""
        self._begin_bus_cycle(name)
        if self._fb is None:
            self._fb = self._feedback()
        now = self.now_ns()
        if self.clock == "sync":  # the answer closed by its TIME frame (close_answer), one send
            self.servers[name].answer_sync(self._fb[name], now, close_ns=now)
        else:
            self.servers[name].answer_sync(self._fb[name], now)
            self._faulty[name].flush()

    def _step_physics(self) -> None:
        """Every bus that will has its SYNC: the cycle's truth (the state at the SYNC), then one
        period of physics with the drives' commands, while the master computes its next one."""
        k = self.cycle
        self._emit_truth(k, k * self.period_ns, free_run=False)
        wheel, arm, steer, held, hold_v, hold_f = self._physics_inputs()
        self.sim.step(wheel, arm, steer, self._external(k * self.period_ns * 1e-9), brake=held,
                      hold_velocity_rad_s=hold_v, hold_torque_nm=hold_f)
        self.cycle += 1
        self._free_steps = 0
        self._fb = self._feedback()  # what the sensors read at the next SYNC (off its path)

    def _emit_truth(self, k: int, t_ns: int, *, free_run: bool) -> None:
        """Ground truth of the state now, at control time ``t_ns``: of SYNC ``k`` (the state its
        TPDOs carry), or, stepping without a SYNC (wall clock, the master silent), of a later
        period labelled with the last SYNC's number ``k``."""
        if self.truth_sink is not None:
            truth = self.sim.truth()
            truth["cycle"] = k
            truth["t"] = t_ns * 1e-9
            truth["free_run"] = free_run
            self.truth_sink(k, t_ns, truth)

    def free_step(self) -> None:
        """Wall clock only: one period of physics without a SYNC (the master is silent; the world
        does not wait for it). The drives sample their sensors (their ramps advance) and apply
        what they have latched, their ramps and brakes act; nothing is sent."""
        t_ns = (self.cycle + self._free_steps) * self.period_ns
        now = self.now_ns()
        for srv in self.servers.values():
            srv.tick(now)
        for bus, per_node in self._feedback().items():
            for node, fb1 in per_node.items():
                self.nodes[bus][node].observe(fb1, now)
        self._emit_truth(self.cycle - 1, t_ns, free_run=True)
        wheel, arm, steer, held, hold_v, hold_f = self._physics_inputs()
        self.sim.step(wheel, arm, steer, self._external(t_ns * 1e-9), brake=held,
                      hold_velocity_rad_s=hold_v, hold_torque_nm=hold_f)
        self._free_steps += 1
        self._fb = None

    def run(self, *, stop: threading.Event | None = None, max_cycles: int | None = None,
            idle_timeout_s: float = 5.0) -> EmulatorStats:
        """Serve the buses until ``stop`` is set, ``max_cycles`` were stepped, or no SYNC came
        for ``idle_timeout_s`` (wall clock: the only wall-clock bound of a lock-step run).

        One thread (the caller's). Frames are handled as they come; a bus's frames after its
        SYNC wait in a backlog until the cycle stepped. The physics steps once every bus has its
        SYNC, or when a bus that has one already holds its next SYNC while another bus had none
        (a master that syncs only some buses): then with the buses that did.
        """
        if self._closed:
            raise SimError("Emulator is closed")
        stats = EmulatorStats(faults=self.faults)
        names = list(self.servers)
        if not self._booted:  # every drive announces its boot-up at once, as at power-on
            self._booted = True
            for n in names:
                self.servers[n].boot(self.now_ns())
                self._faulty[n].flush()
        for fb in self._faulty.values():
            fb.start_cycle(self.cycle)
        backlog = self._backlog
        synced: set[str] = set()
        ahead: set[str] = set()  # synced buses whose backlog holds the next SYNC
        fds = self._fds()
        next_tick = 0
        last_sync = time.monotonic()
        while True:
            if max_cycles is not None and stats.cycles >= max_cycles:
                stats.exit_reason = "max_cycles"
                break
            if stop is not None and stop.is_set():
                stats.exit_reason = "stop"
                break
            if synced and (len(synced) == len(names) or ahead):
                t0 = time.perf_counter_ns()
                if len(synced) < len(names):
                    log.debug("cycle %d: SYNC missing on %s; stepped anyway", self.cycle,
                              sorted(set(names) - synced))
                self._step_physics()
                self._last_step_ns = self.clock_ns()
                stats.step_us.append((time.perf_counter_ns() - t0) / 1e3)
                stats.cycles += 1
                synced.clear()
                ahead.clear()
                last_sync = time.monotonic()
                continue
            progressed = False
            for n in names:
                if n in synced:
                    if n not in ahead:  # look ahead (without handling) for its next SYNC
                        while (m := self.buses[n].recv(0.0)) is not None:
                            backlog[n].append(m)
                        if any(m.arbitration_id == codec.COB_SYNC for m in backlog[n]):
                            ahead.add(n)
                    continue
                if self._pump(n, backlog[n]):
                    synced.add(n)
                    progressed = True
                    self._answer(n)
            if self.clock == "wall":
                now = self.clock_ns()
                if now >= next_tick:
                    next_tick = now + WALL_TICK_NS
                    for n in names:
                        self.servers[n].tick(now)
                        self._faulty[n].flush()
                # the world does not wait for a silent master: after FREE_RUN_PERIODS without
                # a SYNC, one period of physics per period of wall time
                if self.cycle > 0 and not synced and \
                        now - self._last_step_ns > FREE_RUN_PERIODS * self.period_ns + self._free_steps * self.period_ns:
                    self.free_step()
            if progressed or (synced and (len(synced) == len(names) or ahead)):
                continue
            if time.monotonic() - last_sync > idle_timeout_s:
                stats.exit_reason = "idle"
                break
            waiting = [n for n in names if n not in synced] + [n for n in names if n in synced and n not in ahead]
            self._wait(waiting, fds, WALL_TICK_NS / 1e9 if self.clock == "wall" else 0.05)
        stats.frames_sent = {n: fb.sent for n, fb in self._faulty.items()}
        return stats

    def _pump(self, name: str, backlog: deque[can.Message]) -> bool:
        """Handle the frames of bus ``name`` that are there (backlog first); True at its SYNC."""
        handle = self.servers[name].handle
        recv = self.buses[name].recv
        sync_clock = self.clock == "sync"
        now = self.now_ns()  # (lock-step: the cycle's, constant while it pumps)
        got_sync = False
        while not got_sync:
            msg = backlog.popleft() if backlog else recv(0.0)
            if msg is None:
                break
            got_sync = handle(msg, now if sync_clock else self.now_ns()) is not None
        self._faulty[name].flush()  # SDO answers, boot-up: out now (lock-step TPDOs go in step)
        return got_sync

    def _fds(self) -> dict[str, int] | None:
        """File descriptors of the buses, or None if some interface has none (python-can virtual)."""
        out = {}
        for n, b in self.buses.items():
            try:
                out[n] = b.fileno()
            except (NotImplementedError, AttributeError, OSError, ValueError):
                return None
        return out

    def _wait(self, names: list[str], fds: dict[str, int] | None, timeout_s: float) -> None:
        """Block until a frame may be there on one of ``names`` (or ``timeout_s``), never spin."""
        if fds is not None:
            select.select([fds[n] for n in names], [], [], timeout_s)
            return
        # interfaces without a descriptor: block on the first bus, put what comes in its backlog
        # by handing it straight back through recv's queue (virtual buses keep order per bus)
        msg = self.buses[names[0]].recv(timeout_s)
        if msg is not None:
            self._backlog[names[0]].append(msg)

    def close(self) -> None:
        """Stop the physics and close the buses this emulator opened. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.sim.close()
        if self._own_buses:
            for b in self.buses.values():
                b.shutdown()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
