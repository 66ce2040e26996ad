"""The master side: configure, enable and cyclically exchange with the CiA 402 drives of one bus.

:class:`DriveBus` is one physical bus. Start-up (:meth:`DriveBus.configure`) runs the
``canopen`` library's SDO client and NMT over the bus (with a receive thread that exists only
during configuration). The cycle is plain codec frames on the caller's thread, in the order of
ros2_control's read -> update -> write:

* :meth:`DriveBus.write` encodes the RPDO1 of every node *now* (quantisation, clamping toward
  zero at the command bound, controlword, arming) and returns what each frame carries
  (:class:`SentCommand`): what the log says went to a drive is what goes on the wire;
* :meth:`DriveBus.begin_exchange` sends those frames, SYNC and the master heartbeat;
* :meth:`DriveBus.finish_exchange` receives the TPDOs of that SYNC (blocking, never spinning).

Nothing is sent periodically by python-can or the kernel: a hung loop starves the drives'
watchdogs, as it must.

Clocks. On the wall clock (the rover) a window ends at its deadline and staleness is measured
in ``time.monotonic_ns``. In **lock-step** (``lockstep_period_ns`` set: against the emulator)
time is the SYNC count times the period, and only that: the window of SYNC ``k`` ends when every
expected TPDO arrived or the drive side closed its answer with a TIME frame (0x100, sent by the
emulator after its answers to every SYNC); a wall-clock *hang guard* of seconds only catches a
peer that is gone (a ``hang`` event). Two lock-step runs therefore exchange the same frames at
any machine load.

Arming. A drive's torque / position command is applied only once "operation enabled" was seen
on two consecutive SYNCs after its enable sequence; from then on a late or missing TPDO1 never
zeroes an enabled drive's command. The arming is lost when a fresh TPDO1 reports another state,
and on quick stop, disable or fault reset. Every command that was not the caller's is said so
in :attr:`SentCommand.withheld`.

Units of :class:`NodeCommand` / :class:`NodeFeedback` are OUTPUT (joint / wheel) side:
rad, rad/s, Nm; the per-actuator conversions are :class:`~drivers.spec.ActuatorSpec`'s.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Literal, NamedTuple

import can
import canopen

from drivers import codec
from drivers.bus import BusEvent, DriveCanBus, open_bus
from drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    Cia402State,
    state_from_statusword,
)
from drivers.codec import ClampCounter, FrameKind
from drivers.eds import object_dictionary
from drivers.errors import DriveStartupError, SpecError
from drivers.spec import ActuatorSpec, BusSpec

log = logging.getLogger(__name__)

HEARTBEAT_PRODUCER_MS = 20
HEARTBEAT_CONSUMER_MS = 50
ABORT_CONNECTION_QUICK_STOP = 3
#: 0x605A: slow down on the quick-stop ramp (0x6085), then switch on disabled: the brake holds
QUICK_STOP_OPTION = 2
#: start-up objects an older drive (EDS) may not have: then they are not written
OPTIONAL_OBJECTS = frozenset({(0x6085, 0)})
_FAULT_RESET_HOLD_CYCLES = 100
#: wall clock: the window of a start-up / shutdown exchange is at least this long [ns] (returns
#: as soon as every answer is in, so fast drives never wait for it)
STARTUP_WINDOW_NS = 100_000_000
_HUNG_GUARD_NS = 250_000_000  # lock-step window once the peer is presumed gone
_TPDO1_UNPACK = codec.TPDO1_STRUCT.unpack  # (statusword, position counts, torque permille)
_TPDO2_UNPACK = codec.TPDO2_STRUCT.unpack  # (velocity counts/s, error code, mode display)
# RPDO1 packers for values already in range: a controlword constant of cia402 and a target the
# spec's conversion has clamped (±max_torque_permille <= I16, I32 counts) -- codec.encode_rpdo1_*
# with nothing left to check or clamp
_RPDO1_CST_PACK = codec.RPDO1_CST_STRUCT.pack
_RPDO1_CSP_PACK = codec.RPDO1_CSP_STRUCT.pack
_SYNC_TRIES = 3  # attempts to send one SYNC before the window is given up (no answer can come)
_HB_OPERATIONAL = codec.encode_heartbeat(codec.HB_OPERATIONAL)
_new_tuple = tuple.__new__  # a NamedTuple of the hot path from its fields in order (no keyword parsing)
_NODE_FRAMES = frozenset({FrameKind.TPDO1, FrameKind.TPDO2, FrameKind.EMCY, FrameKind.HEARTBEAT})
#: frames only a CANopen master sends (besides its heartbeat, node MASTER_NODE_ID): a bus never
#: hears its own, so one received means another master drives these nodes too
_MASTER_FRAMES = frozenset({FrameKind.NMT, FrameKind.SYNC, FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.SDO_RX})


_MASTER_COBS = frozenset(
    cob for cob in range(0x800)
    if codec.classify(cob)[0] in _MASTER_FRAMES
    or codec.classify(cob) == (FrameKind.HEARTBEAT, codec.MASTER_NODE_ID))


def master_frame(cob: int) -> str | None:
    """What a master sent, when ``cob`` is a frame only a master sends (SYNC, NMT, RPDOs, SDO
    requests, the master's heartbeat) -- e.g. ``"SYNC (0x080)"``; None for any other frame."""
    if cob not in _MASTER_COBS:
        return None
    kind = codec.classify(cob)[0]
    name = "master heartbeat" if kind is FrameKind.HEARTBEAT else kind.value.upper().replace("_", " ")
    return f"{name} (0x{cob:03X})"


class RawFrame(NamedTuple):
    """One frame as seen by the master: ``t_ns`` (unix epoch ns; in lock-step the run's start
    plus the SYNC count times the period), direction, COB-ID, DLC, data bytes."""

    t_ns: int
    dir: Literal["rx", "tx"]
    id: int
    dlc: int
    data: bytes


class NodeFeedback(NamedTuple):
    """Decoded feedback of one node, OUTPUT side units.

    Attributes:
        node_id: CANopen node id.
        statusword: last statusword (0x6041).
        state: CiA 402 power state decoded from ``statusword``.
        position_rad: output angle, rad (last TPDO1).
        velocity_rad_s: output velocity, rad/s (last TPDO2).
        torque_nm: output torque, Nm (last TPDO1).
        error_code: 0x603F (last TPDO2 or EMCY).
        mode_display: 0x6061 (last TPDO2).
        fresh: the TPDO1 answering THIS exchange's SYNC arrived.
        age_cycles: exchanges since the last TPDO1 (0 if fresh).
        heartbeat_state: last NMT state from the drive's heartbeat, None if never seen.
        stale: no heartbeat or no TPDO1 for longer than ``heartbeat_timeout_ms``.
    """

    node_id: int
    statusword: int
    state: Cia402State
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    error_code: int
    mode_display: int
    fresh: bool
    age_cycles: int
    heartbeat_state: int | None
    stale: bool


class BusSnapshot(NamedTuple):
    """Result of one :meth:`DriveBus.exchange`.

    Attributes:
        bus: bus name.
        cycle: exchange counter (0, 1, 2, ... per DriveBus).
        nodes: node id -> :class:`NodeFeedback` (read-only mapping).
        complete: every TPDO expected for this SYNC arrived before the deadline.
        events: EMCY (decoded), bad frames, late frames, hangs and bus errors of this exchange.
        frames: every frame sent/received in this exchange, wire (local) order.
        dropped_frames: malformed or foreign frames dropped in this exchange.
        sent: node id -> :class:`SentCommand` of the RPDO1 this exchange sent.
    """

    bus: str
    cycle: int
    nodes: Mapping[int, NodeFeedback]
    complete: bool
    events: tuple[BusEvent, ...]
    frames: tuple[RawFrame, ...]
    dropped_frames: int
    sent: Mapping[int, SentCommand] = MappingProxyType({})


class NodeCommand(NamedTuple):
    """Command of one node, OUTPUT side: ``torque_nm`` (CST), ``position_rad`` (CSP; None
    holds the last actual position). The master chooses the controlword itself."""

    torque_nm: float = 0.0
    position_rad: float | None = None


_ZERO = NodeCommand()

#: Why a node's RPDO1 did not carry the caller's command (:attr:`SentCommand.withheld`).
WITHHELD_REASONS = ("unarmed_exchange", "not_armed", "controlword")


class SentCommand(NamedTuple):
    """What one node's RPDO1 carried, as encoded.

    Attributes:
        controlword: the controlword sent.
        raw: target torque [‰ of rated] (CST) or target position [counts] (CSP), as sent.
        value: ``raw`` in OUTPUT units: Nm (CST) or rad (CSP).
        withheld: None when the frame carries the caller's command (after quantisation and
            clamping); else why not: ``unarmed_exchange`` (the exchange was not armed: start-up,
            shutdown), ``not_armed`` (the drive has not shown "operation enabled" on two
            consecutive SYNCs since its enable sequence, or reported another state since),
            ``controlword`` (the bus is quick-stopping, disabled or resetting a fault).
        clamped: the command was outside the drive's range and was clamped.
    """

    controlword: int
    raw: int
    value: float
    withheld: str | None
    clamped: bool = False


_NEVER = -(1 << 62)  # "no SYNC yet" (exchange numbers start at 0)


class _NodeState:
    """Mutable per-node bookkeeping of the master (private). Times are the bus clock's ns."""

    def __init__(self, spec: ActuatorSpec, now_ns: int) -> None:
        self.spec = spec
        self.cw = CW_DISABLE_VOLTAGE
        self.fault_reset_cycles = 0
        self.statusword = 0
        self.position_counts = 0
        self.have_position = False
        self.torque_permille = 0
        self.velocity_counts_s = 0
        self.error_code = 0
        self.mode_display = 0
        self.tpdo1_sync = _NEVER  # SYNC (exchange number) the latest TPDO1 answered
        self.fresh1_sync = _NEVER  # ... and the latest one whose TPDO1 came within its window
        self.fresh2_sync = _NEVER  # SYNC whose TPDO2 came within its window
        self.last_tpdo1_ns = now_ns
        self.hb_state: int | None = None
        self.last_hb_ns = now_ns
        self.oe_streak = 0
        self.armed = False
        self.cw_at_reset = -1
        self.tpdo2_phase: int | None = 0 if spec.tpdo2_every == 1 else None


#: When an exchange takes its feedback: ``same_sync`` waits (up to the deadline) for the TPDOs that
#: answer this exchange's SYNC; ``previous_sync`` takes the TPDOs that answered the previous SYNC
#: (they arrived during the last period) and does not wait at all -- the classic cyclic process
#: image, one period older, for drive sides slower than the receive window (an emulator).
FEEDBACK_MODES = ("same_sync", "previous_sync")


def _resolve_eds(eds_path: str | Path, mode: str) -> Path:
    p = Path(eds_path)
    if p.is_dir():
        p = p / f"cia402_{mode}.eds"
    if not p.is_file():
        raise SpecError(f"EDS file not found: {p} (give an .eds file or a directory holding "
                        f"cia402_cst.eds / cia402_csp.eds)")
    return p


class _CanopenAdapter:
    """What ``canopen.Network`` needs of a bus during start-up: ``send``."""

    def __init__(self, bus: DriveCanBus) -> None:
        self._bus = bus
        self.channel_info = f"drivers bus {bus.name}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._bus.send(msg):
            raise can.CanOperationError(f"send on bus {self._bus.name} failed")


def pdo_configuration(a: ActuatorSpec, *, master_heartbeat_consumer_ms: int = HEARTBEAT_CONSUMER_MS
                      ) -> list[tuple[int, int, int, bool]]:
    """SDO writes of the start-up, in order: (index, subindex, value, read back?).

    ``master_heartbeat_consumer_ms`` is the drive's 0x1016:1 time for the master's heartbeat
    (the watchdog that quick-stops the drive when the loop hangs), 1..65535 ms."""
    n = a.node_id
    rpdo_target = 0x60710010 if a.mode == "cst" else 0x607A0020
    w: list[tuple[int, int, int, bool]] = [
        (0x6060, 0, a.mode_code, True),
        (0x1017, 0, HEARTBEAT_PRODUCER_MS, True),
        (0x1016, 1, (codec.MASTER_NODE_ID << 16) | int(master_heartbeat_consumer_ms), True),
        (0x6007, 0, ABORT_CONNECTION_QUICK_STOP, True),
        (0x605A, 0, QUICK_STOP_OPTION, True),
        (0x6085, 0, a.quick_stop_decel_counts_s2, True),
        (0x6072, 0, a.max_torque_permille, True),
        (0x6076, 0, max(1, round(a.rated_torque_nm * 1000)), True),
    ]
    pdos = [
        (0x1400, 0x1600, codec.COB_RPDO1 + n, 1, [0x60400010, rpdo_target]),
        (0x1800, 0x1A00, codec.COB_TPDO1 + n, 1, [0x60410010, 0x60640020, 0x60770010]),
        (0x1801, 0x1A01, codec.COB_TPDO2 + n, a.tpdo2_every, [0x606C0020, 0x603F0010, 0x60610008]),
    ]
    for comm, mapping, cob, ttype, entries in pdos:
        w.append((comm, 1, 0x80000000 | cob, False))  # disable while remapping
        w.append((mapping, 0, 0, False))
        for i, e in enumerate(entries, start=1):
            w.append((mapping, i, e, True))
        w.append((mapping, 0, len(entries), True))
        w.append((comm, 2, ttype, True))
        w.append((comm, 1, cob, True))
    return w


#: wall-clock time [ns] the frames waiting before a SYNC are read for at most, on the wall clock
#: (a 1 Mbit/s bus carries ~32 frames per 4 ms period: tens of us to read): if more still wait,
#: an ``overload`` event and the SYNC goes out, the rest is read after it (a flood faster than
#: the loop reads would otherwise hold the SYNC back for ever). Lock-step: the hang guard.
DRAIN_MAX_NS = 20_000_000


class DriveBus:
    """The master of one physical bus (context manager; :meth:`close` is idempotent).

    Args:
        spec: the bus; actuators: its drives; eds_path: an EDS file or a folder with
            ``cia402_cst.eds`` / ``cia402_csp.eds``.
        heartbeat_timeout_ms: a node whose heartbeat or TPDO1 is older is ``stale`` [ms].
        receive_timeout_s: wall-clock window after SYNC for the TPDOs (not in lock-step) [s].
        sdo_timeout_s / enable_step_timeout_s: start-up bounds [s] (in lock-step the enable
            steps are bounded in SYNCs: the same time divided by the period).
        bus: an already open :class:`~drivers.bus.DriveCanBus` (else the spec's is opened).
        master_heartbeat_consumer_ms: the drives' 0x1016:1 time for the master's heartbeat.
        feedback: ``same_sync`` or ``previous_sync`` (see :data:`FEEDBACK_MODES`; wall clock only).
        lockstep_period_ns: lock-step: the period [ns] of one SYNC (simulated time); None: wall clock.
        hang_guard_s: lock-step: a window still open after this many wall-clock seconds reports
            a ``hang`` event and closes.
    """

    def __init__(self, spec: BusSpec, actuators: Sequence[ActuatorSpec], eds_path: str | Path,
                 *, heartbeat_timeout_ms: int = 100, receive_timeout_s: float = 0.002,
                 sdo_timeout_s: float = 0.5, enable_step_timeout_s: float = 0.5,
                 bus: DriveCanBus | None = None,
                 master_heartbeat_consumer_ms: int = HEARTBEAT_CONSUMER_MS,
                 feedback: str = "same_sync", lockstep_period_ns: int | None = None,
                 hang_guard_s: float = 10.0) -> None:
        ids = [a.node_id for a in actuators]
        if len(set(ids)) != len(ids):
            raise SpecError(f"DriveBus {spec.name!r}: duplicate node ids {sorted(ids)}")
        if codec.MASTER_NODE_ID in ids:
            raise SpecError(f"DriveBus {spec.name!r}: node id 0x7F is the master's")
        if not heartbeat_timeout_ms > 0 or not receive_timeout_s > 0:
            raise SpecError("heartbeat_timeout_ms and receive_timeout_s must be > 0")
        if not 1 <= int(master_heartbeat_consumer_ms) <= 0xFFFF:
            raise SpecError(f"master_heartbeat_consumer_ms={master_heartbeat_consumer_ms}: choose 1..65535")
        if feedback not in FEEDBACK_MODES:
            raise SpecError(f"feedback={feedback!r}: choose one of {FEEDBACK_MODES}")
        if lockstep_period_ns is not None and not (isinstance(lockstep_period_ns, int) and lockstep_period_ns > 0):
            raise SpecError(f"lockstep_period_ns={lockstep_period_ns!r}: give the SYNC period in ns (> 0) or None")
        if not (math.isfinite(hang_guard_s) and hang_guard_s > 0):
            raise SpecError(f"hang_guard_s={hang_guard_s!r}: give a finite time > 0 [s]")
        self.master_heartbeat_consumer_ms = int(master_heartbeat_consumer_ms)
        self.feedback = feedback
        self.lockstep_period_ns = lockstep_period_ns
        self.hang_guard_ns = int(hang_guard_s * 1e9)
        self.spec = spec
        self.name = spec.name
        self.actuators = tuple(actuators)
        self._eds = {a.node_id: _resolve_eds(eds_path, a.mode) for a in self.actuators}
        self.heartbeat_timeout_ns = int(heartbeat_timeout_ms * 1_000_000)
        self.receive_timeout_ns = int(receive_timeout_s * 1e9)
        self.sdo_timeout_s = sdo_timeout_s
        self.enable_step_timeout_s = enable_step_timeout_s
        self._owns_bus = bus is None
        self.bus = bus if bus is not None else open_bus(spec)
        self.cycle = 0
        self._epoch0_ns = time.time_ns()
        now = self._now_ns()
        self._nodes = {a.node_id: _NodeState(a, now) for a in self.actuators}
        # the TPDOs of this bus's nodes by COB-ID: the frames of every cycle, decoded without
        # classifying them first (the same kind and node state the classification gives)
        self._tpdo_cobs: dict[int, tuple[FrameKind, _NodeState]] = {}
        for n, st in self._nodes.items():
            self._tpdo_cobs[codec.COB_TPDO1 + n] = (FrameKind.TPDO1, st)
            self._tpdo_cobs[codec.COB_TPDO2 + n] = (FrameKind.TPDO2, st)
        self.clamps = ClampCounter()
        self._closed = False
        self._pending_events: list[BusEvent] = []
        self._cycle_open = False
        self._t_sync = 0
        self._open: tuple = ()
        self._out: tuple[list[tuple[int, bytes]], dict[int, SentCommand]] | None = None
        self.hung = False  # lock-step: a window hit the hang guard (the drive side is gone)
        self._foreign_master: str | None = None  # configure: what another master was heard sending
        #: lock-step: the drive side ends its answers with a TIME frame (seen once; a drive side on
        #: the wall clock under a lock-step master sends none, and its windows close on the TPDOs)
        self.time_closes = False

    @property
    def lockstep(self) -> bool:
        """True when time is the SYNC count (against an emulator), False on the wall clock."""
        return self.lockstep_period_ns is not None

    def _now_ns(self) -> int:
        """The bus clock [ns]: SYNCs times the period in lock-step, else ``time.monotonic_ns``."""
        if self.lockstep_period_ns is not None:
            return self.cycle * self.lockstep_period_ns
        return time.monotonic_ns()

    def _stamp_ns(self) -> int:
        """Time stamp of a raw frame [unix ns]: the run's start plus simulated time in lock-step."""
        if self.lockstep_period_ns is not None:
            return self._epoch0_ns + self.cycle * self.lockstep_period_ns
        return time.time_ns()

    @property
    def enable_step_budget(self) -> int | None:
        """Lock-step: the enable sequence's bound per step in SYNCs; None on the wall clock."""
        if self.lockstep_period_ns is None:
            return None
        return max(1, math.ceil(self.enable_step_timeout_s * 1e9 / self.lockstep_period_ns))

    # --- start-up -------------------------------------------------------------------------
    def configure(self) -> None:
        """SDO-write and read back the start-up objects of every node (canopen SDO client),
        then NMT start. Raises :class:`DriveStartupError` naming node and object on failure."""
        network = canopen.Network(bus=_CanopenAdapter(self.bus))  # type: ignore[arg-type]
        stop = threading.Event()
        pump = threading.Thread(target=self._pump, args=(network, stop), daemon=True,
                                name=f"drivers-configure-{self.name}")
        remote: dict[int, canopen.RemoteNode] = {}
        for a in self.actuators:
            node = canopen.RemoteNode(a.node_id, object_dictionary(self._eds[a.node_id], a.node_id))
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
            network.add_node(node)
            remote[a.node_id] = node
        self._foreign_master = None
        pump.start()
        try:
            self._send(codec.COB_NMT, codec.encode_nmt(codec.NMT_PRE_OPERATIONAL, 0), None)
            for a in self.actuators:
                self._configure_node(a, remote[a.node_id])
            for a in self.actuators:
                self._send(codec.COB_NMT, codec.encode_nmt(codec.NMT_START, a.node_id), None)
        except Exception as err:
            if self._foreign_master is not None:  # the cause of the SDO failure, named
                raise DriveStartupError(self._foreign_master) from err
            raise
        finally:
            stop.set()
            pump.join()
        if self._foreign_master is not None:
            raise DriveStartupError(self._foreign_master)
        now = self._now_ns()
        for st in self._nodes.values():
            st.last_tpdo1_ns = now
            st.last_hb_ns = now if st.hb_state is None else st.last_hb_ns
            st.cw = CW_DISABLE_VOLTAGE
        log.info("bus %s: %d node(s) configured and started", self.name, len(self.actuators))

    def _second_master(self, what: str) -> str:
        return (f"another CANopen master is on bus {self.name} ({self.spec.channel}): it sent {what}; "
                "is a second rover-hil (or another tool) running on these CAN channels? Stop it, or "
                "give this run its own channels")

    def _pump(self, network: canopen.Network, stop: threading.Event) -> None:
        while not stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            if self._foreign_master is None and (what := master_frame(msg.arbitration_id)) is not None:
                self._foreign_master = self._second_master(what)
                continue
            kind, node = codec.classify(msg.arbitration_id)
            if kind is FrameKind.HEARTBEAT or kind is FrameKind.EMCY:
                self._note_async(kind, node, bytes(msg.data), self._now_ns(), None)
            network.notify(msg.arbitration_id, bytearray(msg.data), msg.timestamp)

    def _configure_node(self, a: ActuatorSpec, node: canopen.RemoteNode) -> None:
        od = node.object_dictionary
        writes = pdo_configuration(a, master_heartbeat_consumer_ms=self.master_heartbeat_consumer_ms)
        missing_optional = [(i, sb) for i, sb, _v, _c in writes
                            if (i, sb) in OPTIONAL_OBJECTS and od.get_variable(i, sb) is None]
        if missing_optional:  # an older drive / EDS: it keeps its own quick-stop behaviour
            log.warning("node %d (%s): EDS has no %s; written only where it has", a.node_id, a.name,
                        ", ".join(f"0x{i:04X}:{sb}" for i, sb in missing_optional))
            writes = [w for w in writes if (w[0], w[1]) not in missing_optional]
        for index, sub, value, _ in writes:
            var = od.get_variable(index, sub)
            if var is None:
                raise DriveStartupError(f"node {a.node_id} ({a.name}): object 0x{index:04X}:{sub} "
                                        f"is not in the EDS")
            try:
                node.sdo.download(index, sub, var.encode_raw(value))
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError,
                    can.CanError) as exc:
                raise DriveStartupError(f"node {a.node_id} ({a.name}): SDO write 0x{index:04X}:{sub}"
                                        f" = 0x{value:X} failed: {exc}") from exc
        for index, sub, value, check in writes:
            if not check:
                continue
            var = od.get_variable(index, sub)
            if var is None:  # (checked in the write pass above)
                continue
            try:
                raw = var.decode_raw(node.sdo.upload(index, sub))
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError,
                    can.CanError) as exc:
                raise DriveStartupError(f"node {a.node_id} ({a.name}): SDO read-back 0x{index:04X}:"
                                        f"{sub} failed: {exc}") from exc
            if not isinstance(raw, int):  # every object we write is an integer one
                raise DriveStartupError(f"node {a.node_id} ({a.name}): read-back of 0x{index:04X}:"
                                        f"{sub} gave {raw!r}, not an integer")
            got = raw
            if index in (0x1400, 0x1800, 0x1801) and sub == 1:
                got &= 0xBFFFFFFF  # bit 30 (RTR not allowed) is the drive's to choose
            if got != value:
                raise DriveStartupError(f"node {a.node_id} ({a.name}): read-back of 0x{index:04X}:"
                                        f"{sub} gave 0x{got:X}, wrote 0x{value:X}")

    def enable(self) -> None:
        """Fault reset (if needed), then controlword 0x06 -> 0x07 -> 0x0F, each step waiting
        (by exchanging SYNC cycles, torque 0) for statusword & 0x6F = 0x21 / 0x23 / 0x27 at
        most ``enable_step_timeout_s``. Raises :class:`DriveStartupError` naming node and step.
        Several buses: :func:`enable_buses` (the same sequence, in lock-step on all of them)."""
        enable_buses([self])

    # --- commands that change the controlword of the following exchanges --------------------
    def _disarm(self, node_ids: Iterable[int] | None = None) -> None:
        for n in self._nodes if node_ids is None else node_ids:
            st = self._nodes[n]
            st.armed = False
            st.oe_streak = 0

    def quick_stop(self, node_ids: Sequence[int] | None = None) -> None:
        """Controlword 0x0002 (quick stop) for every node (or ``node_ids``) from the next write
        on: the drive ramps to rest (0x6085), then its brake holds (0x605A = 2)."""
        targets = list(self._nodes) if node_ids is None else list(node_ids)
        self._disarm(targets)
        for n in targets:
            self._nodes[n].cw = CW_QUICK_STOP

    def disable(self) -> None:
        """Controlword 0x0006 (shutdown: power stage off) from the next write on."""
        self._disarm()
        for st in self._nodes.values():
            st.cw = CW_SHUTDOWN

    def fault_reset(self, node_id: int | None = None) -> None:
        """Controlword 0x0080 (rising edge) from the next write until the node leaves
        FAULT (at most 100 exchanges); then 0x0000. :meth:`enable` re-enables afterwards."""
        targets = list(self._nodes) if node_id is None else [node_id]
        for n in targets:
            if n not in self._nodes:
                raise SpecError(f"bus {self.name}: unknown node {n}; nodes: {sorted(self._nodes)}")
            st = self._nodes[n]
            st.fault_reset_cycles = _FAULT_RESET_HOLD_CYCLES
            st.cw_at_reset = st.cw
            st.armed = False
            st.oe_streak = 0

    def pre_operational(self) -> list[RawFrame]:
        """NMT pre-operational to every node now (PDOs stop); returns the frames that went out."""
        frames: list[RawFrame] = []
        for n in self._nodes:
            self._send(codec.COB_NMT, codec.encode_nmt(codec.NMT_PRE_OPERATIONAL, n), frames)
        if not self.bus.flush():
            frames.clear()
        return frames

    # --- the cycle --------------------------------------------------------------------------
    def _send(self, cob: int, data: bytes, frames: list[RawFrame] | None) -> bool:
        """Send one frame; only a frame that went out is logged as ``tx`` (a failure is a
        ``send_failed`` event of the bus)."""
        ok = self.bus.send_frame(cob, data)
        if ok and frames is not None:
            frames.append(RawFrame(self._stamp_ns(), "tx", cob, len(data), data))
        return ok

    def _encode(self, st: _NodeState, cmd: NodeCommand, armed: bool) -> tuple[bytes, SentCommand]:
        a = st.spec
        cw = CW_FAULT_RESET if st.fault_reset_cycles > 0 else st.cw
        withheld: str | None = None
        if not armed:
            withheld = "unarmed_exchange"
        elif cw != CW_ENABLE_OPERATION:
            withheld = "controlword"
        elif not st.armed:
            withheld = "not_armed"
        clamped = False
        if a.mode == "cst":
            permille = 0
            if withheld is None:
                permille, clamped = a.joint_torque_nm_to_permille_checked(cmd.torque_nm)
                self.clamps.count += clamped
            # (permille_to_joint_torque_nm written out: the same expression, the same bits)
            return (_RPDO1_CST_PACK(cw, permille),
                    _new_tuple(SentCommand, (cw, permille, permille * a.joint_nm_per_permille, withheld, clamped)))
        counts = st.position_counts  # (a decoded I32: in range)
        if withheld is None and cmd.position_rad is not None:
            counts, clamped = a.position_command_counts(cmd.position_rad)
            self.clamps.count += clamped
        return (_RPDO1_CSP_PACK(cw, counts),
                _new_tuple(SentCommand, (cw, counts, counts / a.counts_per_output_rad, withheld, clamped)))

    def write(self, commands: Mapping[int, NodeCommand], *, armed: bool = True) -> Mapping[int, SentCommand]:
        """Encode the RPDO1 of every node for the next exchange (a node missing from
        ``commands`` gets torque 0 / holds its position). Torque and position are applied only
        when ``armed`` and the node is armed (see the module docstring); the result says, per
        node, what the frame carries and why it is not the command where it is not."""
        frames: list[tuple[int, bytes]] = []
        sent: dict[int, SentCommand] = {}
        for n, st in self._nodes.items():
            data, s = self._encode(st, commands.get(n, _ZERO), armed)
            frames.append((codec.COB_RPDO1 + n, data))
            sent[n] = s
        self._out = (frames, sent)
        return MappingProxyType(sent)

    def exchange(self, commands: Mapping[int, NodeCommand] | None = None, *,
                 deadline_ns: int | None = None, armed: bool = True, wait: bool = False) -> BusSnapshot:
        """One cycle: :meth:`begin_exchange` then :meth:`finish_exchange` (with several buses,
        call ``begin_exchange`` on all of them first, see :func:`exchange_all`)."""
        self.begin_exchange(commands, armed=armed, wait=wait)
        return self.finish_exchange(deadline_ns=deadline_ns)

    def begin_exchange(self, commands: Mapping[int, NodeCommand] | None = None, *, armed: bool = True,
                       wait: bool = False) -> None:
        """First half of an exchange: take the frames that arrived since the previous one, send
        the RPDOs (of ``commands`` if given, else of the last :meth:`write`; neither: torque 0),
        SYNC and the master heartbeat, and put them on the wire.

        ``wait``: on the wall clock with ``feedback="previous_sync"``, wait for this SYNC's
        answers all the same (start-up and shutdown exchanges).
        """
        if self._closed:
            raise SpecError(f"bus {self.name}: exchange() after close()")
        if self._cycle_open:
            raise SpecError(f"bus {self.name}: begin_exchange() twice without finish_exchange()")
        if commands is not None:
            self.write(commands, armed=armed)
        elif self._out is None:
            self.write({}, armed=False)
        out, sent = self._out  # type: ignore[misc]
        self._out = None
        self._cycle_open = True
        frames: list[RawFrame] = []
        events: list[BusEvent] = self._pending_events
        self._pending_events = []
        dropped = 0
        # 1. frames that arrived since the previous exchange answer the previous SYNC
        window = self.feedback == "previous_sync" and not self.lockstep
        now = self._now_ns()
        fixed = self._stamp_ns() if self.lockstep else None  # lock-step: simulated time of this SYNC
        recv_frames, receive, prev = self.bus.recv_frames, self._receive, self.cycle - 1
        # a flood faster than we read must not hold the SYNC back for ever: DRAIN_MAX_NS at most
        # on the wall clock; in lock-step (where the frames must not depend on machine load) the
        # hang guard of seconds
        limit_ns = self.hang_guard_ns if self.lockstep else DRAIN_MAX_NS
        t_drain_end = time.monotonic_ns() + limit_ns
        wall_ns = time.time_ns
        while batch := recv_frames(0.0):
            for cob, data in batch:
                frames.append(_new_tuple(RawFrame, (fixed or wall_ns(), "rx", cob, len(data), data)))
                if receive(cob, data, prev, window, events, now) is None:
                    dropped += 1
            if time.monotonic_ns() >= t_drain_end and (rest := recv_frames(0.0)):
                self.bus.unread_frames_front(rest)
                events.append(BusEvent("overload", self.name, time.monotonic_ns(),
                                       detail=f"frames still waiting at SYNC {self.cycle} after "
                                              f"{limit_ns // 1_000_000} ms of reading: the bus carries "
                                              f"more than the loop reads (flood?); the rest is read later"))
                break
        # 2. outputs, SYNC, master heartbeat -- one burst on the wire
        sync_frame = (codec.COB_SYNC, codec.encode_sync())
        burst = [*out, sync_frame, (codec.COB_HEARTBEAT + codec.MASTER_NODE_ID, _HB_OPERATIONAL)]
        ok = self.bus.send_frames(burst)
        if not self.bus.flush():
            ok = [False] * len(burst)
        self._t_sync = time.monotonic_ns()
        stamp = self._stamp_ns()
        frames.extend(_new_tuple(RawFrame, (stamp, "tx", cob, len(data), data))
                      for (cob, data), sent_ok in zip(burst, ok, strict=True) if sent_ok)
        synced = ok[len(out)]
        for _ in range(_SYNC_TRIES - 1):
            # a SYNC the transport refused (ENOBUFS) is sent again at once: in lock-step the drive
            # side steps on it, so one lost SYNC would stall the simulated world
            if synced:
                break
            synced = self._send(*sync_frame, frames)
            self.bus.flush()
        same_sync = self.lockstep or self.feedback == "same_sync" or wait
        self._open = (frames, events, dropped, same_sync, synced, sent)

    def _note_async(self, kind: FrameKind, node: int, data: bytes, t_ns: int,
                    events: list[BusEvent] | None) -> bool:
        """Heartbeat / EMCY bookkeeping; False if malformed."""
        st = self._nodes.get(node)
        if st is None:
            return False
        sink = events if events is not None else self._pending_events
        try:
            if kind is FrameKind.HEARTBEAT:
                st.hb_state = codec.decode_heartbeat(data).state
                st.last_hb_ns = t_ns
            else:
                e = codec.decode_emcy(data)
                st.error_code = e.error_code
                sink.append(BusEvent("emcy", self.name, t_ns, node_id=node,
                                     arbitration_id=codec.COB_EMCY + node,
                                     detail=f"EMCY 0x{e.error_code:04X} reg 0x{e.error_register:02X}",
                                     emcy=e))
        except codec.FrameError as exc:
            sink.append(BusEvent("bad_frame", self.name, t_ns, node_id=node,
                                 arbitration_id=(codec.COB_HEARTBEAT if kind is FrameKind.HEARTBEAT
                                                 else codec.COB_EMCY) + node, detail=str(exc)))
            return False
        return True

    def _receive(self, cob: int, data: bytes, sync: int, in_window: bool,
                 events: list[BusEvent], t_ns: int) -> FrameKind | None:
        """Process one received frame (COB-ID, data) as an answer to SYNC ``sync``;
        ``in_window``: it came in time for it; ``t_ns``: the bus clock now. Returns its kind,
        None if it was dropped."""
        tpdo = self._tpdo_cobs.get(cob)  # (a TPDO of a node of this bus: no master's frame)
        if tpdo is not None:
            kind, st = tpdo
            node = cob & 0x7F
        else:
            kind, node = codec.classify(cob)
            if (what := master_frame(cob)) is not None:
                events.append(BusEvent("second_master", self.name, t_ns, node_id=node or None, arbitration_id=cob,
                                       detail=self._second_master(what)))
                return None
            if kind is FrameKind.TIME:  # lock-step: the drive side's answer to SYNC ``sync`` is complete
                self.time_closes = True
                if self.lockstep_period_ns is not None and len(data) == codec.DLC_TIME and \
                        codec.decode_time(data) == sync * self.lockstep_period_ns // 1_000_000:
                    return kind
                events.append(BusEvent("bad_frame", self.name, t_ns, arbitration_id=cob,
                                       detail="TIME frame that does not close this SYNC's answer"))
                return None
            found = self._nodes.get(node)
            if found is None or kind not in _NODE_FRAMES:
                if kind is FrameKind.SDO_TX and found is not None:
                    return kind  # a late SDO answer: harmless
                events.append(BusEvent("bad_frame", self.name, t_ns, node_id=node or None,
                                       arbitration_id=cob,
                                       detail=f"foreign or unknown frame ({kind.value})"))
                return None
            if kind in (FrameKind.HEARTBEAT, FrameKind.EMCY):
                return kind if self._note_async(kind, node, data, t_ns, events) else None
            st = found
        try:
            if kind is FrameKind.TPDO1:
                try:
                    st.statusword, st.position_counts, st.torque_permille = _TPDO1_UNPACK(data)
                except struct.error:
                    codec.decode_tpdo1(data)  # raises the FrameError that says why
                    raise
                st.have_position = True
                st.last_tpdo1_ns = t_ns
                if st.tpdo1_sync == sync:  # two in one window: the first answered an older SYNC
                    events.append(BusEvent("late_frame", self.name, t_ns, node_id=node,
                                           arbitration_id=cob,
                                           detail="second TPDO1 in one window"))
                st.tpdo1_sync = sync
                if in_window:
                    st.fresh1_sync = sync
            else:
                try:
                    st.velocity_counts_s, st.error_code, st.mode_display = _TPDO2_UNPACK(data)
                except struct.error:
                    codec.decode_tpdo2(data)  # raises the FrameError that says why
                    raise
                if st.spec.tpdo2_every > 1:  # learn on which SYNCs it comes
                    st.tpdo2_phase = sync % st.spec.tpdo2_every
                if in_window:
                    st.fresh2_sync = sync
        except codec.FrameError as exc:
            events.append(BusEvent("bad_frame", self.name, t_ns, node_id=node,
                                   arbitration_id=cob, detail=str(exc)))
            return None
        if not in_window:
            events.append(BusEvent("late_frame", self.name, t_ns, node_id=node,
                                   arbitration_id=cob,
                                   detail="arrived after the window of its SYNC"))
        return kind

    def _tpdo2_due(self, st: _NodeState, sync: int) -> bool:
        n = st.spec.tpdo2_every
        return st.tpdo2_phase is not None and sync % n == st.tpdo2_phase

    def _complete(self, sync: int) -> bool:
        return all(st.fresh1_sync == sync and (st.fresh2_sync == sync or not self._tpdo2_due(st, sync))
                   for st in self._nodes.values())

    def finish_exchange(self, *, deadline_ns: int | None = None) -> BusSnapshot:
        """Second half of an exchange: receive until the snapshot is complete or the window ends.

        The window: lock-step -- the drive side's TIME frame, or the hang guard; wall clock,
        ``same_sync`` -- ``deadline_ns`` (``time.monotonic_ns``; default SYNC time +
        ``receive_timeout_s``); ``previous_sync`` -- none (the feedback came before the SYNC).
        """
        if not self._cycle_open:
            raise SpecError(f"bus {self.name}: finish_exchange() without begin_exchange()")
        self._cycle_open = False
        frames, events, dropped, same_sync, synced, sent = self._open
        c = self.cycle
        if self.lockstep:  # after one hang, the peer is presumed gone: wait briefly only
            deadline = self._t_sync + (min(self.hang_guard_ns, _HUNG_GUARD_NS) if self.hung else self.hang_guard_ns)
        elif not same_sync:
            deadline = 0
        else:
            deadline = deadline_ns if deadline_ns is not None else self._t_sync + self.receive_timeout_ns
        now = self._now_ns()
        fixed = self._stamp_ns() if self.lockstep else None  # lock-step: simulated time of this SYNC
        bus = self.bus
        recv_frames, receive, mono = bus.recv_frames, self._receive, time.monotonic_ns
        wall_ns, bus_now = time.time_ns, self._now_ns
        want1 = {n for n, st in self._nodes.items() if st.fresh1_sync != c}
        want2 = {n for n, st in self._nodes.items() if st.fresh2_sync != c and self._tpdo2_due(st, c)}
        # frame by frame as they came (a batch only saves the receive call per frame; what is left
        # of it when the window closes goes back for the next exchange)
        batch: list[tuple[int, bytes]] = []
        i = 0
        # lock-step, once the drive side has shown it closes its answers with TIME: the window
        # closes on that TIME frame alone, never on the last TPDO -- a drive side whose TIME
        # follows its TPDOs in a second send (python-can virtual buses) would otherwise, when it
        # is descheduled between the two, deliver the TIME into the next window (a bad frame
        # there, and a frame order that depends on machine load)
        closing = self.lockstep and self.time_closes
        while same_sync and synced and (want1 or want2 or closing) and not bus.bus_off:
            remaining = deadline - mono()
            if remaining <= 0:
                if self.lockstep and not self.hung:
                    self.hung = True
                    events.append(BusEvent("hang", self.name, mono(),
                                           detail=f"lock-step: no complete answer to SYNC {c} within "
                                                  f"{self.hang_guard_ns / 1e9:.0f} s of wall-clock time "
                                                  f"(drive side gone or stopped?)"))
                break
            if i == len(batch):
                batch, i = recv_frames(remaining / 1e9), 0
                if not batch:
                    continue
            cob, data = batch[i]
            i += 1
            frames.append(_new_tuple(RawFrame, (fixed or wall_ns(), "rx", cob, len(data), data)))
            kind = receive(cob, data, c, True, events, now if fixed else bus_now())
            if kind is FrameKind.TPDO1:
                want1.discard(cob & 0x7F)
            elif kind is FrameKind.TPDO2:
                want2.discard(cob & 0x7F)
            elif kind is None:
                dropped += 1
            elif kind is FrameKind.TIME and self.lockstep:
                break  # the drive side closed its answer to this SYNC
        if i < len(batch):
            bus.unread_frames_front(batch[i:])
        # the sync whose answers this snapshot holds
        sync = c if same_sync else c - 1
        complete = self._complete(sync)
        # snapshot
        now = self._now_ns()
        nodes: dict[int, NodeFeedback] = {}
        for n, st in self._nodes.items():
            a = st.spec
            state = state_from_statusword(st.statusword) if st.have_position else Cia402State.UNKNOWN
            is_fresh = st.fresh1_sync == sync
            if is_fresh and state is Cia402State.OPERATION_ENABLED:
                st.oe_streak += 1
                if st.oe_streak >= 2:
                    st.armed = True
            elif is_fresh:
                st.oe_streak = 0
                st.armed = False  # the drive says it is not (or no longer) operation enabled
            if st.fault_reset_cycles > 0:
                st.fault_reset_cycles -= 1
                if (is_fresh and state is not Cia402State.FAULT) or st.fault_reset_cycles == 0:
                    st.fault_reset_cycles = 0
                    if st.cw == st.cw_at_reset:  # keep a controlword set since (e.g. by enable())
                        st.cw = CW_DISABLE_VOLTAGE
            stale = (now - st.last_hb_ns > self.heartbeat_timeout_ns
                     or now - st.last_tpdo1_ns > self.heartbeat_timeout_ns)
            # (positional, the spec's conversions written out: counts_to_rad, counts_s_to_rad_s,
            # permille_to_joint_torque_nm -- the same expressions, the same bits)
            per_rad = a.counts_per_output_rad
            nodes[n] = _new_tuple(NodeFeedback, (
                n, st.statusword, state, st.position_counts / per_rad, st.velocity_counts_s / per_rad,
                st.torque_permille * a.joint_nm_per_permille, st.error_code, st.mode_display, is_fresh,
                0 if is_fresh else c - max(st.tpdo1_sync, -1), st.hb_state, stale))
        events.extend(self.bus.drain_events())
        snap = BusSnapshot(bus=self.name, cycle=c, nodes=MappingProxyType(nodes),
                           complete=complete, events=tuple(events), frames=tuple(frames),
                           dropped_frames=dropped, sent=sent)
        self.cycle += 1
        return snap

    def close(self) -> None:
        """Release the bus if this DriveBus opened it (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> DriveBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def exchange_all(buses: Sequence[DriveBus], *, armed: bool = True, wait: bool = False,
                 deadline_ns: int | None = None, between: Callable[[], None] | None = None
                 ) -> list[BusSnapshot]:
    """One SYNC cycle on several buses with overlapping wire time: ``begin_exchange`` on every
    bus (each sends what its last :meth:`DriveBus.write` encoded), then ``finish_exchange`` on
    each (frames of later buses queue up meanwhile). Snapshots in the order of ``buses``.

    ``between``: called once every SYNC is on the wire, before collecting (work that may overlap
    the drives' answer, e.g. handing the previous cycle's record to a writer thread)."""
    for bus in buses:
        bus.begin_exchange(None, armed=armed, wait=wait)
    if between is not None:
        between()
    return [bus.finish_exchange(deadline_ns=deadline_ns) for bus in buses]


def _exchange_together(buses: Sequence[DriveBus]) -> list[BusSnapshot]:
    """One start-up SYNC cycle on every bus: all send (torque 0), then all collect, waiting
    for this SYNC's answers (lock-step: until the window closes; wall clock: the step window)."""
    for b in buses:
        b.write({}, armed=False)
    deadline = time.monotonic_ns() + max(STARTUP_WINDOW_NS, *(b.receive_timeout_ns for b in buses))
    return exchange_all(buses, armed=False, wait=True, deadline_ns=deadline)


class _StepClock:
    """Bound of one enable step: SYNCs in lock-step, wall-clock seconds otherwise."""

    def __init__(self, buses: Sequence[DriveBus], timeout_s: float) -> None:
        budgets = [b.enable_step_budget for b in buses]
        self._syncs = max(budgets) if all(x is not None for x in budgets) else None  # type: ignore[type-var]
        self._n = 0
        self._t_end = time.monotonic() + timeout_s

    def tick(self) -> None:
        self._n += 1

    @property
    def expired(self) -> bool:
        if self._syncs is not None:
            return self._n >= self._syncs
        return time.monotonic() > self._t_end


def enable_buses(buses: Sequence[DriveBus]) -> None:
    """The enable sequence of :meth:`DriveBus.enable` on several buses in lock-step.

    Every step exchanges one SYNC on *every* bus, so all buses see the same number of SYNCs (a
    drive side that steps on the SYNCs of all buses, like the emulator, stays in step) and no
    bus goes without master heartbeats while another one is enabled. Fault reset of faulted
    nodes first, then 0x06 -> 0x07 -> 0x0F, each step bounded by the buses' step timeout
    (in lock-step: that time in SYNCs, so a run never depends on the wall clock).
    """
    if not buses:
        return
    timeout_s = max(b.enable_step_timeout_s for b in buses)
    for b in buses:
        b._disarm()
    # Which nodes need a fault reset: decided on a fresh TPDO1 of *every* node (a drive whose first
    # answer misses one window would otherwise never be reset).
    last: dict[str, dict[int, Cia402State]] = {b.name: {} for b in buses}
    clock = _StepClock(buses, timeout_s)
    while True:
        for b, snap in zip(buses, _exchange_together(buses), strict=True):
            for n, fb in snap.nodes.items():
                if fb.fresh:
                    last[b.name][n] = fb.state
        clock.tick()
        unseen = {b.name: [n for n in b._nodes if n not in last[b.name]] for b in buses}
        if not any(unseen.values()):
            break
        if clock.expired:
            name, ns = next((k, v) for k, v in unseen.items() if v)
            raise DriveStartupError(f"bus {name}: node(s) {ns} sent no TPDO1 within {timeout_s} s of SYNCs "
                                    f"(not operational? check NMT state and PDO mapping)")
    faulted = {name: [n for n, st in states.items() if st is Cia402State.FAULT]
               for name, states in last.items()}
    steps: list[tuple[str, int, Cia402State, dict[str, list[int]]]] = []
    if any(faulted.values()):
        steps.append(("fault reset 0x0080", CW_FAULT_RESET, Cia402State.SWITCH_ON_DISABLED, faulted))
    everyone = {b.name: list(b._nodes) for b in buses}
    steps += [
        ("shutdown 0x0006", CW_SHUTDOWN, Cia402State.READY_TO_SWITCH_ON, everyone),
        ("switch on 0x0007", CW_SWITCH_ON, Cia402State.SWITCHED_ON, everyone),
        ("enable operation 0x000F", CW_ENABLE_OPERATION, Cia402State.OPERATION_ENABLED, everyone),
    ]
    for label, cw, target, nodes in steps:
        for b in buses:
            for n in nodes.get(b.name, []):
                b._nodes[n].cw = cw
        clock = _StepClock(buses, timeout_s)
        while True:
            snaps = _exchange_together(buses)
            clock.tick()
            waiting = {b.name: [n for n in nodes.get(b.name, [])
                                if not (s.nodes[n].fresh and s.nodes[n].state is target)]
                       for b, s in zip(buses, snaps, strict=True)}
            if not any(waiting.values()):
                break
            if clock.expired:
                name, ns = next((k, v) for k, v in waiting.items() if v)
                fb = next(s for s in snaps if s.bus == name).nodes[ns[0]]
                raise DriveStartupError(
                    f"bus {name}: node(s) {ns} did not reach {target.value} after {label} within "
                    f"{timeout_s} s (node {ns[0]}: statusword 0x{fb.statusword:04X}, state "
                    f"{fb.state.value}, fresh {fb.fresh})")
    for b in buses:
        log.info("bus %s: all nodes operation enabled", b.name)
