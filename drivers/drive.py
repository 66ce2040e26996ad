"""The drive side of the protocol: a CiA 402 servo drive as a pure state machine.

:class:`DriveNode` is one node (no I/O, clock passed in as ``now_ns`` =
``time.monotonic_ns()`` style integer nanoseconds): SDO server (expedited) over the object
dictionary of an EDS (``configs/eds/``, parsed by :mod:`drivers.eds`), NMT slave,
CiA 402 power state machine driven by the controlword, heartbeat producer (0x1017),
EMCY producer, heartbeat consumer watchdog on the master (0x1016:1) with a latched
reaction, TPDO1/TPDO2 on SYNC. :class:`DriveServer` routes the frames of one bus to its
nodes (this is the part that does I/O) and is what the emulator's loop calls.

Timing of a cycle (lock-step): RPDO1 frames are latched; when the SYNC arrives
(:meth:`DriveServer.poll` returns) the latched controlword/targets are applied and
:attr:`DriveNode.command` tells the physics what to apply; after stepping, the emulator calls
:meth:`DriveServer.answer_sync` with the new feedback, which sends TPDO1 (every SYNC) and
TPDO2 (every N-th SYNC, 0x1801:2 = N) of every operational node.

Simplifications (documented in docs/can.md): expedited SDO only (all objects are <= 4
bytes); PDO mappings written by the master are stored and read back but the PDO layouts are
the fixed ones of DESIGN.md §3; the watchdog reaction comes from the constructor, not 0x6007;
PDO COB-IDs with bit 31 set disable the PDO.

What is canopen's and what is ours (issue 14). The SDO protocol (command specifiers, expedited
sizes, the answer frames, abort frames from :class:`canopen.SdoAbortedError`) is canopen's
:class:`canopen.sdo.SdoServer`, fed synchronously: :meth:`DriveNode.handle` calls its
``on_request`` and returns what it sent through ``_SdoWire`` (a ``send_message`` that keeps the
frame), in the same call, on no thread; the node is the server's ``get_data`` / ``set_data``
(the drive's integer store, the 0x6060 mode check). Compared frame by frame with the former
hand-written server (62 652 requests on three nodes: every object, sizes, random bytes), every
answer and every stored value is the same. Kept ours, and why:

* ``canopen.LocalNode`` is not used: its NMT slave starts ``network.send_periodic`` (a
  python-can periodic task: a thread on the wall clock) when 0x1017 is written or the node boots
  (``NmtSlave.on_write`` / ``send_command``), and its store is raw bytes; the drive's heartbeat, NMT, EMCY and PDOs run on the
  ``now_ns`` passed in (lock-step: simulated time), as before.
* Before SdoServer sees a request, :meth:`DriveNode._on_sdo` answers what SdoServer gets wrong:
  a frame of fewer than 8 bytes (SdoServer raises ``struct.error`` out of ``on_request`` on an
  empty one and answers a short one; here it is counted in ``bad_frames``); a segment request, a
  block request or an invalid command (SdoServer aborts with the index of the *previous*
  transfer, or raises when there was none: ``struct.pack`` of ``None``; here the abort names the
  request's own object, 0x05040001); a segmented download (SdoServer would accept it; every
  object is <= 4 bytes, 0x06010000 as before); an expedited download without its size bit
  (SdoServer takes 4 bytes and aborts 0x06070010 for a 16-bit object; CiA 301 lets the object
  give the size, so the request is passed on with the object's size indicated). Each has a test
  in tests/drivers/test_drv_drive.py.
* The CiA 402 state machine (:mod:`drivers.cia402`): canopen's p402 is the master side.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple, cast

import can
import canopen
import canopen.sdo

from drivers import codec
from drivers.bus import DriveCanBus
from drivers.cia402 import QUICK_STOP_OPTIONS_STAY, STATUSWORD_OF, Cia402State, next_state
from drivers.codec import FrameKind
from drivers.eds import object_dictionary
from drivers.errors import SpecError
from drivers.spec import I16_MAX, I16_MIN, I32_MAX, I32_MIN, ActuatorSpec

log = logging.getLogger(__name__)

WatchdogReaction = Literal["off", "quick_stop", "brake"]
WATCHDOG_REACTIONS = ("off", "quick_stop", "brake")

EMCY_HEARTBEAT_ERROR = 0x8130  # CiA 301: life guard / heartbeat error
EMCY_ERROR_RESET = 0x0000
ERR_REG_GENERIC = 0x01
ERR_REG_COMMUNICATION = 0x10

_NS_PER_MS = 1_000_000
#: a quick-stop ramp has ended when its target is 0 and the joint moves slower than this [rad/s]
RAMP_STOPPED_RAD_S = 0.02
#: the state machine is a pure function of few inputs: evaluated once per distinct input
_next_state = functools.lru_cache(maxsize=1024)(next_state)
#: heartbeat data of each NMT state (codec.encode_heartbeat's, once)
_HB_DATA = {s: codec.encode_heartbeat(s) for s in codec.HB_STATES}
_TPDO1_pack = codec.TPDO1_STRUCT.pack
_TPDO2_pack = codec.TPDO2_STRUCT.pack
_OPERATION_ENABLED = Cia402State.OPERATION_ENABLED
_QUICK_STOP_ACTIVE = Cia402State.QUICK_STOP_ACTIVE
_FAULT = Cia402State.FAULT
_FAULT_REACTION_ACTIVE = Cia402State.FAULT_REACTION_ACTIVE
_RPDO1, _SYNC, _HEARTBEAT = FrameKind.RPDO1, FrameKind.SYNC, FrameKind.HEARTBEAT
_I32_MIN_F, _I32_MAX_F = float(I32_MIN), float(I32_MAX)
_I16_MIN_F, _I16_MAX_F = float(I16_MIN), float(I16_MAX)


class DriveFeedback(NamedTuple):
    """Measured state of the actuator, OUTPUT side: angle rad, velocity rad/s, torque Nm."""

    position_rad: float
    velocity_rad_s: float
    torque_nm: float


@dataclass(frozen=True)
class DriveCommand:
    """What the physics must apply now (OUTPUT side units).

    Attributes:
        enabled: power state is "operation enabled" (torque / position applied).
        torque_nm: CST target torque, Nm (0 when not enabled, quick-stopped or CSP).
        position_rad: CSP target angle, rad (None when not enabled or CST).
        quick_stop: the drive is stopping (quick stop active or watchdog quick-stop reaction).
        fault: the drive is in FAULT (or its fault reaction).
        reaction: latched watchdog reaction in force: ``"none"``, ``"quick_stop"`` or ``"brake"``.
        hold: what holds the joint when no torque / position is applied: ``"none"`` (operation
            enabled), ``"ramp"`` (the quick-stop ramp: the drive's velocity loop brings the
            joint to rest, up to its torque limit), ``"brake"`` (the holding brake).
        ramp_velocity_rad_s: target velocity of the ramp now [rad/s] (0 unless ramping).
        hold_torque_nm: force limit of the hold [Nm]: the drive's torque limit during the ramp,
            the brake's holding torque (0x2110) afterwards.
    """

    enabled: bool
    torque_nm: float
    position_rad: float | None
    quick_stop: bool
    fault: bool
    reaction: str
    hold: str = "brake"
    ramp_velocity_rad_s: float = 0.0
    hold_torque_nm: float = 0.0


@dataclass(frozen=True)
class SyncEvent:
    """A SYNC arrived at ``t_ns`` (clock of the ``now_ns`` callable given to ``poll``)."""

    t_ns: int


def _msg(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                       is_fd=False)


class _SdoWire:
    """The network canopen's SdoServer answers through (``send_message``): keeps the frames
    for :meth:`DriveNode.handle` to return, in the same call, on no thread."""

    __slots__ = ("frames",)

    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def send_message(self, can_id: int, data: bytes | bytearray, remote: bool = False) -> None:
        """Keep one frame of the server's answer."""
        self.frames.append(_msg(can_id, bytes(data)))


class DriveNode:
    """One CiA 402 drive (pure state machine, no I/O; ``now_ns`` is passed in)."""

    def __init__(self, spec: ActuatorSpec, eds_path: str | Path, *,
                 watchdog: WatchdogReaction = "quick_stop") -> None:
        if watchdog not in WATCHDOG_REACTIONS:
            raise SpecError(f"watchdog must be one of {WATCHDOG_REACTIONS}, got {watchdog!r}")
        self.spec = spec
        self.node_id = spec.node_id
        self.watchdog = watchdog
        # per-node constants of the frames handled every cycle (the spec is frozen)
        self._cst = spec.mode == "cst"
        self._target_key = (0x6071, 0) if self._cst else (0x607A, 0)
        self._cpr = spec.counts_per_output_rad
        self._nm_per_permille = spec.joint_nm_per_permille
        self._hb_cob = codec.cob_id(FrameKind.HEARTBEAT, self.node_id)
        self.od = object_dictionary(eds_path, spec.node_id)
        self.object_dictionary = self.od  # (what canopen's SdoServer reads of its node)
        self._wire = _SdoWire()
        self._sdo_bug: Exception | None = None  # an exception of ours inside SdoServer's hooks
        self.sdo = canopen.sdo.SdoServer(codec.cob_id(FrameKind.SDO_RX, self.node_id),
                                         codec.cob_id(FrameKind.SDO_TX, self.node_id), self)
        self.sdo.network = cast("canopen.Network", self._wire)
        self._store: dict[tuple[int, int], int] = {}  # decoded values of every object
        self.bad_frames = 0
        self.clamped = 0
        self._reset_application()
        self._reset_communication()
        self.nmt_state = codec.HB_PRE_OPERATIONAL

    # --- object dictionary -------------------------------------------------------------------
    def _variables(self, comm_only: bool) -> Iterator[canopen.objectdictionary.ODVariable]:
        for obj in self.od.values():
            if comm_only and not 0x1000 <= obj.index <= 0x1FFF:
                continue
            if isinstance(obj, canopen.objectdictionary.ODVariable):
                yield obj
            else:
                yield from obj.values()

    def _load_defaults(self, comm_only: bool) -> None:
        for var in self._variables(comm_only):
            default = var.default if var.default is not None else 0
            value = var.decode_raw(var.encode_raw(default))
            # the drive keeps integer objects only (every object of our EDS is one); others read 0
            self._store[(var.index, var.subindex)] = value if isinstance(value, int) else 0
        # the drive is built for its actuator: its own defaults follow the spec
        self._set(0x1801, 2, self.spec.tpdo2_every)
        if not comm_only:
            self._set(0x6060, 0, self.spec.mode_code)
            self._set(0x6072, 0, self.spec.max_torque_permille)
            self._set(0x6076, 0, max(1, round(self.spec.rated_torque_nm * 1000)))
            self._set(0x6085, 0, self.spec.quick_stop_decel_counts_s2)
            self._set(0x2110, 0, self.spec.brake_torque_permille)

    def get(self, index: int, subindex: int = 0) -> int:
        """Current value of an object (decoded; ints for all objects of the EDS)."""
        try:
            return self._store[(index, subindex)]
        except KeyError:
            raise SpecError(f"object 0x{index:04X}:{subindex} is not in the EDS of node "
                            f"{self.node_id}") from None

    def _set(self, index: int, subindex: int, value: int) -> None:
        if (index, subindex) in self._store:
            self._store[(index, subindex)] = value

    def _reset_application(self) -> None:
        self._load_defaults(comm_only=False)
        self.state = Cia402State.NOT_READY_TO_SWITCH_ON
        self._cw = 0
        self._prev_cw = 0
        self._target = 0
        self._pending: tuple[int, int] | None = None
        self._reaction = "none"
        self._fault_emcy_pending = False
        self._sync_applied = False
        self._velocity_rad_s = 0.0  # last measured (on_sync)
        self._ramp: tuple[float, int] | None = None  # (velocity at its start [rad/s], start [ns])
        self._ramp_target = 0.0
        self._command_key: tuple | None = None
        self._command_clamped = 0
        self._command: DriveCommand | None = None  # built from _command_fields when read
        self._command_fields: tuple = ()
        self._hold_key: tuple | None = None
        self._hold_nm = (0.0, 0.0)
        self.state = next_state(self.state, 0, 0)  # automatic: -> switch on disabled
        self._update_command()
        self._update_status()

    def _reset_communication(self) -> None:
        self._load_defaults(comm_only=True)
        self._last_hb_tx_ns: int | None = None
        self._last_master_hb_ns: int | None = None
        self._sync_count = 0

    # --- state ------------------------------------------------------------------------------
    @property
    def command(self) -> DriveCommand:
        """What the physics must apply now (updated when a SYNC is applied)."""
        c = self._command
        if c is None:
            c = self._command = DriveCommand(*self._command_fields)
        return c

    @property
    def command_fields(self) -> tuple[bool, float, float | None, bool, bool, str, str, float, float]:
        """:attr:`command` as the tuple of its fields in declaration order (``enabled``,
        ``torque_nm``, ``position_rad``, ``quick_stop``, ``fault``, ``reaction``, ``hold``,
        ``ramp_velocity_rad_s``, ``hold_torque_nm``), without building the object: what the
        emulator reads for every node every cycle."""
        return self._command_fields

    @property
    def statusword(self) -> int:
        """The CiA 402 statusword (0x6041) of the current power state."""
        return STATUSWORD_OF[self.state]

    @property
    def operational(self) -> bool:
        """Whether the node is NMT operational (PDOs are exchanged)."""
        return self.nmt_state == codec.HB_OPERATIONAL

    def _update_status(self) -> None:
        self._set(0x6041, 0, self.statusword)
        self._set(0x6061, 0, self.get(0x6060, 0))

    def _hold_limits(self) -> tuple[float, float]:
        """(drive torque limit, holding brake torque) at the output [Nm]."""
        s = self.spec
        store = self._store
        limit = self.get(0x6072, 0)
        brake = store.get((0x2110, 0), s.brake_torque_permille)  # (an older EDS: the spec's)
        key = (limit, brake)
        if key != self._hold_key:  # (a pure function of the two objects: once per change)
            self._hold_key = key
            self._hold_nm = (s.permille_to_joint_torque_nm(min(limit, 0x7FFF)),
                             s.permille_to_joint_torque_nm(brake))
        return self._hold_nm

    def _update_command(self) -> None:
        """:attr:`command` from the state now (its fields; the object is built when read)."""
        store = self._store
        state = self.state
        key = (state, self._target, self._reaction, self._ramp is not None, self._ramp_target,
               store.get((0x6072, 0)), store.get((0x2110, 0)))
        if key == self._command_key:  # the same inputs: the same command (and its clamp count)
            self.clamped += self._command_clamped
            return
        self._command_key = key
        self._command_clamped = 0
        enabled = state is _OPERATION_ENABLED
        fault = state is _FAULT or state is _FAULT_REACTION_ACTIVE
        qs = state is _QUICK_STOP_ACTIVE or self._reaction == "quick_stop"
        torque = 0.0
        position = None
        ramp_velocity = 0.0
        if enabled:
            hold, hold_torque = "none", 0.0
            if self._cst:
                limit = min(self.get(0x6072, 0), 0x7FFF)
                permille = max(-limit, min(limit, self._target))
                if permille != self._target:
                    self.clamped += 1
                    self._command_clamped = 1
                torque = permille * self._nm_per_permille  # (spec.permille_to_joint_torque_nm)
            else:
                position = self._target / self._cpr  # (spec.counts_to_rad)
        else:
            drive_lim, brake_lim = self._hold_limits()
            if self._ramp is not None:
                hold, hold_torque, ramp_velocity = "ramp", drive_lim, self._ramp_target
            else:
                hold, hold_torque = "brake", brake_lim
        self._command_fields = (enabled, torque, position, qs, fault, self._reaction, hold,
                                ramp_velocity, hold_torque)
        self._command = None

    def _start_ramp(self, now_ns: int) -> None:
        """The quick-stop ramp (0x6085) from the velocity the joint has now."""
        self._ramp = (self._velocity_rad_s, now_ns)
        self._ramp_target = self._velocity_rad_s

    def _advance_ramp(self, now_ns: int) -> None:
        """Ramp target at ``now_ns``; at rest the ramp ends: quick stop active -> switch on
        disabled (0x605A 1..4) or stays (5..8), fault reaction -> fault; the brake holds."""
        if self._ramp is None:
            return
        v0, t0 = self._ramp
        decel = self._store.get((0x6085, 0), self.spec.quick_stop_decel_counts_s2) / self.spec.counts_per_output_rad  # rad/s²
        left = max(0.0, abs(v0) - decel * (now_ns - t0) * 1e-9)
        self._ramp_target = math.copysign(left, v0)
        if left == 0.0 and abs(self._velocity_rad_s) < RAMP_STOPPED_RAD_S:
            self._ramp = None
            if self.state is Cia402State.FAULT_REACTION_ACTIVE:
                self.state = Cia402State.FAULT
            elif self.state is Cia402State.QUICK_STOP_ACTIVE and self.get(0x605A, 0) not in QUICK_STOP_OPTIONS_STAY:
                self.state = Cia402State.SWITCH_ON_DISABLED
            self._update_status()

    def _apply_latched(self, now_ns: int) -> None:
        """Apply the latched RPDO1 (controlword + target) to the state machine at ``now_ns``."""
        store = self._store
        pending = self._pending
        if pending is not None:
            self._cw, self._target = pending
            if (0x6040, 0) in store:
                store[(0x6040, 0)] = self._cw
            if self._target_key in store:
                store[self._target_key] = self._target
        before = self.state
        cw = self._cw
        qs_option = store[(0x605A, 0)] if (0x605A, 0) in store else self.get(0x605A, 0)
        self.state = state = _next_state(before, cw, self._prev_cw, qs_option)
        self._prev_cw = cw
        if state is _QUICK_STOP_ACTIVE:
            if before is not _QUICK_STOP_ACTIVE:
                self._start_ramp(now_ns)
        elif self._ramp is not None and state is not _FAULT_REACTION_ACTIVE:
            self._ramp = None  # left quick stop (e.g. disable voltage): the brake takes over
        was_fault = before is _FAULT
        if was_fault and state is not _FAULT:
            self._reaction = "none"
            self._set(0x603F, 0, 0)
            self._set(0x1001, 0, 0)
            self._fault_emcy_pending = True  # error-reset EMCY goes out with the next answer
        self._update_command()
        if state is not before or was_fault:
            self._update_status()

    # --- frame handling -----------------------------------------------------------------------
    def handle(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        """Handle one received frame; returns frames to send (SDO answers, boot-up...)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        kind, node = codec.classify(msg.arbitration_id)
        data = bytes(msg.data)
        if kind is FrameKind.NMT:
            return self._on_nmt(data, now_ns)
        if kind is FrameKind.SYNC:
            return self.sync(now_ns)
        if kind is FrameKind.HEARTBEAT:
            self._on_heartbeat(node, len(data), now_ns)
            return []
        if node != self.node_id:
            return []
        if kind is FrameKind.SDO_RX:
            if self.nmt_state == codec.HB_STOPPED:
                return []
            return self._on_sdo(data)
        if kind is FrameKind.RPDO1:
            self._on_rpdo1(data)
        return []

    def _on_rpdo1(self, data: bytes) -> None:
        """Latch an RPDO1 (controlword, target) of this node; applied at the next SYNC."""
        if self.nmt_state != codec.HB_OPERATIONAL:
            return
        try:  # (the record is a (controlword, target) tuple)
            self._pending = codec.decode_rpdo1_cst(data) if self._cst else codec.decode_rpdo1_csp(data)
        except codec.FrameError:
            self.bad_frames += 1

    def _on_heartbeat(self, sender: int, dlc: int, now_ns: int) -> None:
        """A heartbeat of node ``sender`` with ``dlc`` data bytes: the master's re-arms the
        watchdog (0x1016:1 names the master)."""
        if sender == (self.get(0x1016, 1) >> 16) & 0x7F and dlc == 1:
            self._last_master_hb_ns = now_ns

    def sync(self, now_ns: int) -> list[can.Message]:
        """A SYNC arrived: an operational node applies its latched RPDO now; returns frames to
        send (the error-reset EMCY after a fault reset)."""
        if self.nmt_state != codec.HB_OPERATIONAL:
            return []
        self._apply_latched(now_ns)
        self._sync_applied = True
        return self._drain_reset_emcy() if self._fault_emcy_pending else []

    def _drain_reset_emcy(self) -> list[can.Message]:
        if not self._fault_emcy_pending:
            return []
        self._fault_emcy_pending = False
        return [_msg(codec.cob_id(FrameKind.EMCY, self.node_id),
                     codec.encode_emcy(EMCY_ERROR_RESET, 0))]

    def boot(self, now_ns: int) -> list[can.Message]:
        """Boot-up frame (0x700+n [1] 00); the node is pre-operational afterwards."""
        self.nmt_state = codec.HB_PRE_OPERATIONAL
        self._last_hb_tx_ns = now_ns
        return [_msg(codec.cob_id(FrameKind.HEARTBEAT, self.node_id),
                     codec.encode_heartbeat(codec.HB_BOOTUP))]

    def _on_nmt(self, data: bytes, now_ns: int) -> list[can.Message]:
        try:
            cmd, target = codec.decode_nmt(data)
        except codec.FrameError:
            self.bad_frames += 1
            return []
        if target not in (0, self.node_id):
            return []
        if cmd == codec.NMT_START:
            if not self.operational:
                self._sync_count = 0
            self.nmt_state = codec.HB_OPERATIONAL
        elif cmd == codec.NMT_STOP:
            self.nmt_state = codec.HB_STOPPED
        elif cmd == codec.NMT_PRE_OPERATIONAL:
            self.nmt_state = codec.HB_PRE_OPERATIONAL
        elif cmd == codec.NMT_RESET_NODE:
            self._reset_application()
            self._reset_communication()
            return self.boot(now_ns)
        elif cmd == codec.NMT_RESET_COMMUNICATION:
            self._reset_communication()
            return self.boot(now_ns)
        else:
            self.bad_frames += 1
        return []

    def _sdo_reply(self, data: bytes) -> list[can.Message]:
        return [_msg(codec.cob_id(FrameKind.SDO_TX, self.node_id), data)]

    def _on_sdo(self, data: bytes) -> list[can.Message]:
        """One SDO request: canopen's :class:`~canopen.sdo.SdoServer` answers the expedited
        ones (through :meth:`get_data` / :meth:`set_data`); what it cannot take is answered here
        (the module docstring says why)."""
        try:
            req = codec.decode_sdo(data)
        except codec.FrameError:  # (SdoServer would answer a short frame, or raise on an empty one)
            self.bad_frames += 1
            return []
        ccs = req.command >> 5
        if ccs == 4:  # abort from the client: nothing to answer
            return []
        if ccs not in (1, 2):  # segments (no transfer is ever in progress), block, invalid
            return self._sdo_reply(codec.encode_sdo_abort(req.index, req.subindex,
                                                          codec.SDO_ABORT_COMMAND))
        if ccs == 1 and not req.command & 0x02:  # segmented download: every object is <= 4 bytes
            try:
                self._variable(req.index, req.subindex, write=True)
                code = codec.SDO_ABORT_UNSUPPORTED
            except canopen.SdoAbortedError as exc:
                code = exc.code
            return self._sdo_reply(codec.encode_sdo_abort(req.index, req.subindex, code))
        request = bytearray(data)
        if ccs == 1 and req.command & 0x03 == 0x02:  # expedited, size not indicated (CiA 301):
            var = self.od.get_variable(req.index, req.subindex)  # the object's own size, which
            if var is not None and 1 <= len(var) // 8 <= 4:  # SdoServer would take as 4 bytes
                request[0] = (req.command & 0xF0) | ((4 - len(var) // 8) << 2) | 0x03
        self._sdo_bug = None
        self.sdo.on_request(self.sdo.rx_cobid, request, 0.0)  # answers into _wire, now
        out, self._wire.frames = self._wire.frames, []
        bug, self._sdo_bug = self._sdo_bug, None
        if bug is not None:  # (SdoServer turns any exception into an abort: ours are bugs, raised)
            raise bug
        return out

    def _hook(self, fn: Callable[[], Any]) -> Any:
        """Run one of SdoServer's read/write hooks: its abort as is; anything else is a bug of
        ours, kept to be raised once ``on_request`` returned (canopen would only log it)."""
        try:
            return fn()
        except canopen.SdoAbortedError:
            raise
        except Exception as exc:
            self._sdo_bug = exc
            raise canopen.SdoAbortedError(codec.SDO_ABORT_GENERAL) from exc

    def _variable(self, index: int, subindex: int, *, read: bool = False,
                  write: bool = False) -> canopen.objectdictionary.ODVariable:
        var = self.od.get_variable(index, subindex)
        if var is None:
            raise canopen.SdoAbortedError(codec.SDO_ABORT_NO_SUBINDEX if index in self.od
                                          else codec.SDO_ABORT_NO_OBJECT)
        if read and not var.readable:
            raise canopen.SdoAbortedError(codec.SDO_ABORT_WRITE_ONLY)
        if write and not var.writable:
            raise canopen.SdoAbortedError(codec.SDO_ABORT_READ_ONLY)
        return var

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        """The SDO server's read of an object (canopen's ``LocalNode.get_data`` interface):
        its raw bytes; :class:`canopen.SdoAbortedError` with the abort code otherwise."""
        return self._hook(lambda: self._get_data(index, subindex, check_readable))

    def _get_data(self, index: int, subindex: int, check_readable: bool) -> bytes:
        var = self._variable(index, subindex, read=check_readable)
        return var.encode_raw(self._store[(index, subindex)])

    def set_data(self, index: int, subindex: int, data: bytes,
                 check_writable: bool = False) -> None:
        """The SDO server's write of an object (canopen's ``LocalNode.set_data`` interface):
        ``data`` must be the object's size, an integer, and for 0x6060 the drive's own mode;
        :class:`canopen.SdoAbortedError` with the abort code otherwise."""
        self._hook(lambda: self._set_data(index, subindex, data, check_writable))

    def _set_data(self, index: int, subindex: int, data: bytes, check_writable: bool) -> None:
        var = self._variable(index, subindex, write=check_writable)
        if 8 * len(data) != len(var):
            raise canopen.SdoAbortedError(codec.SDO_ABORT_LENGTH)
        value = var.decode_raw(bytes(data))
        if not isinstance(value, int) or (index == 0x6060 and value != self.spec.mode_code):
            raise canopen.SdoAbortedError(codec.SDO_ABORT_VALUE_RANGE)  # (integer objects only)
        self._store[(index, subindex)] = value
        if index == 0x1016:
            self._last_master_hb_ns = None  # re-arm on the next heartbeat
        self._update_status()

    # --- SYNC / time ------------------------------------------------------------------------
    def on_sync(self, feedback: DriveFeedback, now_ns: int) -> list[can.Message]:
        """Apply the latched RPDO (idempotent if ``handle`` already did on this SYNC) and
        return TPDO1 (+ TPDO2 every N-th SYNC) with ``feedback``; nothing unless operational."""
        return [_msg(aid, data) for aid, data in self.on_sync_frames(feedback, now_ns)]

    def on_sync_frames(self, feedback: DriveFeedback, now_ns: int) -> list[tuple[int, bytes]]:
        """:meth:`on_sync` as ``(arbitration_id, data)`` pairs (no :class:`can.Message`)."""
        if self.nmt_state != codec.HB_OPERATIONAL:
            return []
        if not self._sync_applied:
            self._apply_latched(now_ns)
        self._sync_applied = False
        velocity_rad_s = feedback.velocity_rad_s
        self._velocity_rad_s = float(velocity_rad_s)  # (observe, inlined)
        if self._ramp is not None:
            self._advance_ramp(now_ns)
            self._update_command()
        out: list[tuple[int, bytes]] = []
        if self._fault_emcy_pending:
            out += [(m.arbitration_id, bytes(m.data)) for m in self._drain_reset_emcy()]
        # the spec's rad_to_counts / rad_s_to_counts_s / joint_torque_nm_to_actual_permille, that
        # is round_clamp_int of each, inlined (this runs for every node every cycle): NaN -> 0,
        # at or beyond a bound -> the bound, else the nearest int (then within the bounds)
        # (the bounds compared as the floats they are exactly: the same outcome as the ints)
        cpr = self._cpr
        x = feedback.position_rad * cpr
        pos = 0 if x != x else I32_MAX if x >= _I32_MAX_F else I32_MIN if x <= _I32_MIN_F else round(x)
        x = velocity_rad_s * cpr
        vel = 0 if x != x else I32_MAX if x >= _I32_MAX_F else I32_MIN if x <= _I32_MIN_F else round(x)
        x = feedback.torque_nm / self._nm_per_permille
        tq = 0 if x != x else I16_MAX if x >= _I16_MAX_F else I16_MIN if x <= _I16_MIN_F else round(x)
        store = self._store
        if (0x6064, 0) in store:
            store[(0x6064, 0)] = pos
        if (0x606C, 0) in store:
            store[(0x606C, 0)] = vel
        if (0x6077, 0) in store:
            store[(0x6077, 0)] = tq
        # TPDO layouts packed directly: codec.encode_tpdo1 / encode_tpdo2 would only check and
        # clamp what is in range here already (statusword of a state, clamped pos / vel / tq)
        cob1 = store[(0x1800, 1)]
        if not cob1 & 0x80000000:
            out.append((cob1 & 0x7FF, _TPDO1_pack(STATUSWORD_OF[self.state], pos, tq)))
        every = store[(0x1801, 2)]
        cob2 = store[(0x1801, 1)]
        if 1 <= every <= 240 and not cob2 & 0x80000000 and self._sync_count % every == 0:
            try:
                error_code, mode = store[(0x603F, 0)], store[(0x6061, 0)]
            except KeyError:  # (get's error, naming the object)
                error_code, mode = self.get(0x603F, 0), self.get(0x6061, 0)
            if 0 <= error_code <= 0xFFFF and -128 <= mode <= 127:
                out.append((cob2 & 0x7FF, _TPDO2_pack(vel, error_code, mode)))
            else:  # (what the codec says of a value out of its field)
                out.append((cob2 & 0x7FF, codec.encode_tpdo2(vel, error_code, mode)))
        self._sync_count += 1
        return out

    def observe(self, feedback: DriveFeedback, now_ns: int) -> None:
        """The drive's own sensors at ``now_ns`` (every period, with or without a SYNC): a
        quick-stop ramp takes its next target; at rest it ends (then the brake holds)."""
        self._velocity_rad_s = float(feedback.velocity_rad_s)
        if self._ramp is not None:
            self._advance_ramp(now_ns)
            self._update_command()

    def tick(self, now_ns: int) -> list[can.Message]:
        """Heartbeat producer (0x1017 ms) and master-heartbeat watchdog (0x1016:1)."""
        return [_msg(aid, data) for aid, data in self.tick_frames(now_ns)]

    def tick_frames(self, now_ns: int) -> list[tuple[int, bytes]]:
        """:meth:`tick` as ``(arbitration_id, data)`` pairs (no :class:`can.Message`)."""
        out: list[tuple[int, bytes]] = []
        store = self._store
        try:
            period_ms, consumer = store[(0x1017, 0)], store[(0x1016, 1)]
        except KeyError:  # (get's error, naming the object)
            period_ms, consumer = self.get(0x1017, 0), self.get(0x1016, 1)
        last_tx = self._last_hb_tx_ns
        if period_ms and (last_tx is None or now_ns - last_tx >= period_ms * _NS_PER_MS):
            self._last_hb_tx_ns = now_ns
            state = self.nmt_state
            out.append((self._hb_cob, _HB_DATA[state] if state in _HB_DATA
                        else codec.encode_heartbeat(state)))
        consumer_ms = consumer & 0xFFFF
        last = self._last_master_hb_ns
        if (consumer_ms and last is not None and self.watchdog != "off"
                and now_ns - last > consumer_ms * _NS_PER_MS):
            self._last_master_hb_ns = None  # one trip per loss; re-armed by the next heartbeat
            log.warning("node %d: master heartbeat lost for > %d ms, reaction %s",
                        self.node_id, consumer_ms, self.watchdog)
            out += [(m.arbitration_id, bytes(m.data)) for m in self._enter_fault(
                EMCY_HEARTBEAT_ERROR, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, self.watchdog, now_ns)]
        return out

    def _enter_fault(self, error_code: int, error_register: int, reaction: str, now_ns: int
                     ) -> list[can.Message]:
        """FAULT (EMCY out). With ``reaction == "quick_stop"`` from operation enabled, the fault
        reaction is the quick-stop ramp first (fault reaction active), then FAULT and the brake."""
        if reaction == "quick_stop" and self.state is Cia402State.OPERATION_ENABLED:
            self.state = Cia402State.FAULT_REACTION_ACTIVE
            self._start_ramp(now_ns)
        else:
            self.state = Cia402State.FAULT
            self._ramp = None
        self._reaction = reaction
        self._fault_emcy_pending = False
        self._set(0x603F, 0, error_code)
        self._set(0x1001, 0, error_register)
        self._update_command()
        self._update_status()
        if self.nmt_state == codec.HB_STOPPED:
            return []
        return [_msg(codec.cob_id(FrameKind.EMCY, self.node_id),
                     codec.encode_emcy(error_code, error_register))]

    def inject_fault(self, error_code: int, now_ns: int) -> list[can.Message]:
        """Drive fault (e.g. 0x2310 over-current): FAULT state, 0x603F, EMCY frame."""
        return self._enter_fault(error_code, ERR_REG_GENERIC, self._reaction, now_ns)


class DriveServer:
    """All drive nodes of one bus: routes frames by node id, sends replies, runs ``tick``.

    Counters: ``bad_frames`` (malformed frames addressed to a node), ``foreign_frames``
    (frames for node ids not served here).
    """

    TICK_PERIOD_S = 0.002

    def __init__(self, bus: DriveCanBus, nodes: Sequence[DriveNode]) -> None:
        ids = [n.node_id for n in nodes]
        if len(set(ids)) != len(ids):
            raise SpecError(f"DriveServer: duplicate node ids in {ids}")
        self.bus = bus
        self.nodes: dict[int, DriveNode] = {n.node_id: n for n in nodes}
        self.foreign_frames = 0
        self._booted = False
        self._next_tick_ns = 0

    @property
    def bad_frames(self) -> int:
        """Malformed frames addressed to the nodes of this server, summed over the nodes."""
        return sum(n.bad_frames for n in self.nodes.values())

    def _send_all(self, msgs: list[can.Message]) -> None:
        for m in msgs:
            self.bus.send(m)

    def _send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """Send ``(arbitration_id, data)`` frames in order: in one call where the bus takes a
        list (``send_frames``), else frame by frame."""
        send_frames = getattr(self.bus, "send_frames", None)
        if send_frames is not None:
            send_frames(frames)
        else:
            self._send_all([_msg(aid, data) for aid, data in frames])

    def boot(self, now_ns: int) -> None:
        """Send the boot-up frames of all nodes (done by the first ``poll`` automatically)."""
        self._booted = True
        for n in self.nodes.values():
            self._send_all(n.boot(now_ns))

    def _tick(self, t: int) -> None:
        if t >= self._next_tick_ns:
            self._next_tick_ns = t + int(self.TICK_PERIOD_S * 1e9)
            self.tick(t)

    def tick(self, now_ns: int) -> None:
        """Heartbeat producer and master-heartbeat watchdog of every node at ``now_ns`` (the
        caller's clock: wall time, or the simulated time of a SYNC in lock-step); the frames of
        all nodes in one send, in node order."""
        frames: list[tuple[int, bytes]] = []
        for n in self.nodes.values():
            out = n.tick_frames(now_ns)
            if out:
                frames += out
        if frames:
            self._send_frames(frames)

    def handle(self, msg: can.Message, now_ns: int) -> SyncEvent | None:
        """Route one received frame to its node(s) and send their replies; a SYNC returns its
        :class:`SyncEvent` (the nodes applied their latched RPDOs), anything else None."""
        kind, node = codec.classify(msg.arbitration_id)
        plain = not (msg.is_error_frame or msg.is_remote_frame)
        if kind is _RPDO1:  # (what DriveNode.handle does with one, without its routing)
            target = self.nodes.get(node)
            if target is None:
                self.foreign_frames += 1
            elif plain:
                target._on_rpdo1(bytes(msg.data))
            return None
        if kind is _SYNC and plain:
            for n in self.nodes.values():
                out = n.sync(now_ns)
                if out:
                    self._send_all(out)
            return SyncEvent(now_ns)
        if kind is _HEARTBEAT and plain:  # (likewise)
            dlc = len(msg.data)
            for n in self.nodes.values():
                n._on_heartbeat(node, dlc, now_ns)
            return None
        if kind in (FrameKind.NMT, FrameKind.SYNC, FrameKind.HEARTBEAT):
            for n in self.nodes.values():
                self._send_all(n.handle(msg, now_ns))
            return SyncEvent(now_ns) if kind is FrameKind.SYNC else None
        if kind is FrameKind.TIME:
            return None  # another drive side's lock-step TIME: nothing for a drive
        target = self.nodes.get(node)
        if target is None:
            self.foreign_frames += 1
            return None
        self._send_all(target.handle(msg, now_ns))
        return None

    def poll(self, timeout_s: float, now_ns: Callable[[], int]) -> SyncEvent | None:
        """Receive and handle frames until a SYNC arrives (its event is returned) or
        ``timeout_s`` of wall-clock time passes (None). Blocks in the bus receive, never spins.

        ``now_ns`` is the drives' clock for their timers: ``time.monotonic_ns``, or in
        lock-step the simulated time of the next SYNC, which stands still between SYNCs (then
        the timers only run at a SYNC, and the wait is bounded by ``timeout_s`` alone).
        """
        if not self._booted:
            self.boot(now_ns())
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            # Frames already queued (e.g. the master's heartbeat after this process stalled) are
            # handled before any watchdog check, so a stall of the drive side never trips it.
            msg = self.bus.recv(0.0)
            if msg is None:
                t = now_ns()
                self._tick(t)
                remaining_ns = deadline - time.monotonic_ns()
                if remaining_ns <= 0:
                    return None
                wait_ns = min(remaining_ns, max(self._next_tick_ns - t, 0))
                msg = self.bus.recv(wait_ns / 1e9)
                if msg is None:
                    continue
            t = now_ns()
            ev = self.handle(msg, t)
            if ev is not None:
                self._tick(t)
                return ev

    def answer_sync(self, feedback: Mapping[int, DriveFeedback], now_ns: int, *,
                    close_ns: int | None = None) -> None:
        """``on_sync`` for every node with its feedback (missing: node stays silent), send
        (all frames in one call where the bus takes a list: ``send_frames``). With ``close_ns``
        the answer ends as :meth:`close_answer` ends it (the TIME frame of ``close_ns`` in the
        same send, then the burst on the wire)."""
        frames: list[tuple[int, bytes]] = []
        for node_id, n in self.nodes.items():
            fb = feedback.get(node_id)
            if fb is not None:
                frames += n.on_sync_frames(fb, now_ns)
        if close_ns is not None:
            frames.append(self._time_frame(close_ns))
        if frames:
            self._send_frames(frames)
        if close_ns is not None:
            self._flush()

    @staticmethod
    def _time_frame(sim_time_ns: int) -> tuple[int, bytes]:
        return codec.COB_TIME, codec.encode_time(sim_time_ns // 1_000_000)

    def _flush(self) -> None:
        flush = getattr(self.bus, "flush", None)
        if flush is not None:
            flush()

    def close_answer(self, sim_time_ns: int) -> None:
        """Lock-step: end the answer to a SYNC with a TIME frame carrying the simulated time of
        that SYNC (ms since 1984-01-01), then put the burst on the wire."""
        self.bus.send(_msg(*self._time_frame(sim_time_ns)))
        self._flush()
