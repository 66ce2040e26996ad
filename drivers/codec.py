"""Byte-exact CANopen / CiA 402 frame codec (DESIGN.md §3), little-endian, 11-bit IDs.

Pure functions over ``bytes`` with precompiled :class:`struct.Struct` layouts; no I/O.
Encoders clamp out-of-range *command values* (never wrap) and count each clamp in an
optional :class:`ClampCounter`; out-of-type *protocol fields* (controlword, node id, ...)
are misuse and raise :class:`~drivers.errors.FrameError`. Decoders raise
:class:`~drivers.errors.FrameError` on a wrong data length.

Frame table (COB-ID / DLC / layout):

* NMT 0x000 [2] ``cmd U8, node U8`` (node 0 = all)
* SYNC 0x080 [0]
* EMCY 0x080+n [8] ``error code U16, error register U8, 5 vendor bytes``
* TPDO1 0x180+n [8] ``statusword U16, position 0x6064 I32 counts, torque 0x6077 I16 ‰``
* RPDO1 0x200+n: CST [4] ``controlword U16, target torque 0x6071 I16 ‰``;
  CSP [6] ``controlword U16, target position 0x607A I32 counts``
* TPDO2 0x280+n [7] ``velocity 0x606C I32 counts/s, error code 0x603F U16, mode 0x6061 I8``
* SDO 0x600+n (client->server) / 0x580+n (server->client) [8] expedited
* heartbeat 0x700+n [1] ``NMT state U8``
"""

from __future__ import annotations

import struct
from enum import Enum
from typing import NamedTuple

from drivers.errors import FrameError

# --- COB-IDs ------------------------------------------------------------------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_TIME = 0x100  # CANopen TIME (time of day); in lock-step it closes the drive side's answer
COB_EMCY = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_TPDO2 = 0x280
COB_RPDO2 = 0x300
COB_SDO_TX = 0x580  # server -> client (drive answers)
COB_SDO_RX = 0x600  # client -> server (master requests)
COB_HEARTBEAT = 0x700

MASTER_NODE_ID = 0x7F

# NMT commands
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_COMMANDS = (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE,
                NMT_RESET_COMMUNICATION)

# NMT states (heartbeat byte)
HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F
HB_STATES = (HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL)

U16_MAX = 0xFFFF
I8_MIN, I8_MAX = -128, 127
I16_MIN, I16_MAX = -(1 << 15), (1 << 15) - 1
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1

# --- layouts --------------------------------------------------------------------------------
_NMT = struct.Struct("<BB")
_HB = struct.Struct("<B")
_RPDO1_CST = struct.Struct("<Hh")
_RPDO1_CSP = struct.Struct("<Hi")
_TPDO1 = struct.Struct("<Hih")
_TPDO2 = struct.Struct("<iHb")
_EMCY = struct.Struct("<HB5s")
_SDO = struct.Struct("<BHB4s")
_TIME = struct.Struct("<IH")

DLC_NMT = _NMT.size  # 2
DLC_SYNC = 0
DLC_HEARTBEAT = _HB.size  # 1
DLC_RPDO1_CST = _RPDO1_CST.size  # 4
DLC_RPDO1_CSP = _RPDO1_CSP.size  # 6
DLC_TPDO1 = _TPDO1.size  # 8
TPDO1_STRUCT = _TPDO1  # statusword u16, position i32, torque i16 (for a decoder in a hot loop)
TPDO2_STRUCT = _TPDO2  # velocity i32, error code u16, mode display i8
RPDO1_CST_STRUCT = _RPDO1_CST  # controlword u16, target torque i16 (for an encoder in a hot loop
RPDO1_CSP_STRUCT = _RPDO1_CSP  # controlword u16, target position i32  that has range-checked both)
DLC_TPDO2 = _TPDO2.size  # 7
DLC_EMCY = _EMCY.size  # 8
DLC_SDO = _SDO.size  # 8
DLC_TIME = _TIME.size  # 6
MS_PER_DAY = 86_400_000


class FrameKind(str, Enum):
    """What a COB-ID carries (see :func:`classify`)."""

    NMT = "nmt"
    SYNC = "sync"
    TIME = "time"
    EMCY = "emcy"
    TPDO1 = "tpdo1"
    RPDO1 = "rpdo1"
    TPDO2 = "tpdo2"
    RPDO2 = "rpdo2"
    SDO_TX = "sdo_tx"
    SDO_RX = "sdo_rx"
    HEARTBEAT = "heartbeat"
    UNKNOWN = "unknown"


_BASES = (
    (COB_EMCY, FrameKind.EMCY),
    (COB_TPDO1, FrameKind.TPDO1),
    (COB_RPDO1, FrameKind.RPDO1),
    (COB_TPDO2, FrameKind.TPDO2),
    (COB_RPDO2, FrameKind.RPDO2),
    (COB_SDO_TX, FrameKind.SDO_TX),
    (COB_SDO_RX, FrameKind.SDO_RX),
    (COB_HEARTBEAT, FrameKind.HEARTBEAT),
)
_KIND_BASE = {k: b for b, k in _BASES}


def _classify(arbitration_id: int) -> tuple[FrameKind, int]:
    if arbitration_id == COB_NMT:
        return FrameKind.NMT, 0
    if arbitration_id == COB_SYNC:
        return FrameKind.SYNC, 0
    if arbitration_id == COB_TIME:
        return FrameKind.TIME, 0
    base = arbitration_id & 0x780
    node = arbitration_id & 0x7F
    if node:
        for b, kind in _BASES:
            if b == base:
                return kind, node
    return FrameKind.UNKNOWN, 0


_CLASSIFIED = tuple(_classify(i) for i in range(0x800))  # every 11-bit COB-ID, looked up


def classify(arbitration_id: int) -> tuple[FrameKind, int]:
    """Map an 11-bit COB-ID to ``(kind, node_id)``; node 0 for NMT/SYNC/TIME, UNKNOWN otherwise."""
    if 0 <= arbitration_id < 0x800:
        return _CLASSIFIED[arbitration_id]
    return FrameKind.UNKNOWN, 0


def cob_id(kind: FrameKind, node_id: int = 0) -> int:
    """COB-ID of ``kind`` for ``node_id`` (1..127; ignored for NMT, SYNC and TIME)."""
    if kind is FrameKind.NMT:
        return COB_NMT
    if kind is FrameKind.SYNC:
        return COB_SYNC
    if kind is FrameKind.TIME:
        return COB_TIME
    if kind not in _KIND_BASE:
        raise FrameError(f"no COB-ID for kind {kind!r}; valid kinds: "
                         f"{[k.value for k in FrameKind if k is not FrameKind.UNKNOWN]}")
    _check_node(node_id)
    return _KIND_BASE[kind] + node_id


def _check_node(node_id: int, allow_zero: bool = False) -> None:
    lo = 0 if allow_zero else 1
    if not isinstance(node_id, int) or not lo <= node_id <= 127:
        raise FrameError(f"node id must be an int in {lo}..127, got {node_id!r}")


def _check_u16(name: str, v: int) -> None:
    if not isinstance(v, int) or not 0 <= v <= U16_MAX:
        raise FrameError(f"{name} must be an int in 0..0xFFFF, got {v!r}")


def _check_len(name: str, data: bytes, n: int) -> None:
    if len(data) != n:
        raise FrameError(f"{name} needs {n} data bytes, got {len(data)}")


class ClampCounter:
    """Counts clamped command values (mutable; one per bus/exchange owner)."""

    __slots__ = ("count",)

    def __init__(self) -> None:
        self.count = 0

    def clamp(self, v: int, lo: int, hi: int) -> int:
        """Return ``v`` clamped to [lo, hi], counting a clamp when it happens."""
        if v < lo:
            self.count += 1
            return lo
        if v > hi:
            self.count += 1
            return hi
        return v


def _clamp(v: int, lo: int, hi: int, counter: ClampCounter | None) -> int:
    if not isinstance(v, int):
        raise FrameError(f"command value must be an int, got {type(v).__name__}")
    if counter is not None:
        return counter.clamp(v, lo, hi)
    return lo if v < lo else hi if v > hi else v


# --- records ------------------------------------------------------------------------------
class Nmt(NamedTuple):
    command: int
    node_id: int


class Heartbeat(NamedTuple):
    state: int


class Rpdo1Cst(NamedTuple):
    controlword: int
    target_torque_permille: int


class Rpdo1Csp(NamedTuple):
    controlword: int
    target_position_counts: int


class Tpdo1(NamedTuple):
    statusword: int
    position_counts: int
    torque_permille: int


class Tpdo2(NamedTuple):
    velocity_counts_s: int
    error_code: int
    mode_display: int


class Emcy(NamedTuple):
    error_code: int
    error_register: int
    vendor: bytes


class Sdo(NamedTuple):
    """An expedited SDO frame: raw command specifier byte, index, subindex, 4 data bytes."""

    command: int
    index: int  # type: ignore[assignment]  # (the CiA 301 name; shadows tuple.index, unused here)
    subindex: int
    data: bytes


# --- NMT / SYNC / heartbeat ---------------------------------------------------------------
def encode_nmt(command: int, node_id: int = 0) -> bytes:
    """NMT command (one of :data:`NMT_COMMANDS`) for ``node_id`` (0 = all nodes)."""
    if command not in NMT_COMMANDS:
        raise FrameError(f"NMT command must be one of {[hex(c) for c in NMT_COMMANDS]}, "
                         f"got {command!r}")
    _check_node(node_id, allow_zero=True)
    return _NMT.pack(command, node_id)


def decode_nmt(data: bytes) -> Nmt:
    _check_len("NMT", data, DLC_NMT)
    return Nmt(*_NMT.unpack(data))


def encode_sync() -> bytes:
    """SYNC has no data (DLC 0)."""
    return b""


def decode_sync(data: bytes) -> None:
    _check_len("SYNC", data, DLC_SYNC)


def encode_time(ms_since_1984: int) -> bytes:
    """CANopen TIME_OF_DAY (CiA 301): ms after midnight (28 bits) + days since 1984-01-01 (U16).

    ``ms_since_1984``: milliseconds since 1984-01-01 00:00 (>= 0). In lock-step the emulator
    sends it after its answers to every SYNC with the *simulated* time of that SYNC.
    """
    if not isinstance(ms_since_1984, int) or ms_since_1984 < 0:
        raise FrameError(f"TIME: ms_since_1984 must be an int >= 0, got {ms_since_1984!r}")
    days, ms = divmod(ms_since_1984, MS_PER_DAY)
    if days > U16_MAX:
        raise FrameError(f"TIME: {days} days since 1984 do not fit in 16 bits")
    return _TIME.pack(ms, days)


def decode_time(data: bytes) -> int:
    """Milliseconds since 1984-01-01 00:00 of a TIME_OF_DAY frame (the 4 reserved bits ignored)."""
    _check_len("TIME", data, DLC_TIME)
    ms, days = _TIME.unpack(data)
    return days * MS_PER_DAY + (ms & 0x0FFFFFFF)


def encode_heartbeat(state: int) -> bytes:
    """Heartbeat / boot-up: one NMT state byte (one of :data:`HB_STATES`)."""
    if state not in HB_STATES:
        raise FrameError(f"heartbeat state must be one of {[hex(s) for s in HB_STATES]}, "
                         f"got {state!r}")
    return _HB.pack(state)


def decode_heartbeat(data: bytes) -> Heartbeat:
    _check_len("heartbeat", data, DLC_HEARTBEAT)
    return Heartbeat(data[0] & 0x7F)


# --- PDOs -----------------------------------------------------------------------------------
def encode_rpdo1_cst(controlword: int, target_torque_permille: int,
                     counter: ClampCounter | None = None) -> bytes:
    """RPDO1 in CST: controlword U16, target torque I16 ‰ (clamped to I16)."""
    _check_u16("controlword", controlword)
    return _RPDO1_CST.pack(controlword, _clamp(target_torque_permille, I16_MIN, I16_MAX, counter))


def decode_rpdo1_cst(data: bytes) -> Rpdo1Cst:
    _check_len("RPDO1 (CST)", data, DLC_RPDO1_CST)
    return Rpdo1Cst(*_RPDO1_CST.unpack(data))


def encode_rpdo1_csp(controlword: int, target_position_counts: int,
                     counter: ClampCounter | None = None) -> bytes:
    """RPDO1 in CSP: controlword U16, target position I32 counts (clamped to I32)."""
    _check_u16("controlword", controlword)
    return _RPDO1_CSP.pack(controlword, _clamp(target_position_counts, I32_MIN, I32_MAX, counter))


def decode_rpdo1_csp(data: bytes) -> Rpdo1Csp:
    _check_len("RPDO1 (CSP)", data, DLC_RPDO1_CSP)
    return Rpdo1Csp(*_RPDO1_CSP.unpack(data))


def encode_tpdo1(statusword: int, position_counts: int, torque_permille: int,
                 counter: ClampCounter | None = None) -> bytes:
    """TPDO1: statusword U16, position actual I32 counts, torque actual I16 ‰ (clamped)."""
    _check_u16("statusword", statusword)
    return _TPDO1.pack(statusword, _clamp(position_counts, I32_MIN, I32_MAX, counter),
                       _clamp(torque_permille, I16_MIN, I16_MAX, counter))


def decode_tpdo1(data: bytes) -> Tpdo1:
    try:
        return Tpdo1._make(_TPDO1.unpack(data))
    except struct.error:
        raise FrameError(f"TPDO1 needs {DLC_TPDO1} data bytes, got {len(data)}") from None


def encode_tpdo2(velocity_counts_s: int, error_code: int, mode_display: int,
                 counter: ClampCounter | None = None) -> bytes:
    """TPDO2: velocity actual I32 counts/s (clamped), error code U16, mode display I8."""
    _check_u16("error_code", error_code)
    if not isinstance(mode_display, int) or not I8_MIN <= mode_display <= I8_MAX:
        raise FrameError(f"mode_display must be an int in -128..127, got {mode_display!r}")
    return _TPDO2.pack(_clamp(velocity_counts_s, I32_MIN, I32_MAX, counter), error_code,
                       mode_display)


def decode_tpdo2(data: bytes) -> Tpdo2:
    try:
        return Tpdo2._make(_TPDO2.unpack(data))
    except struct.error:
        raise FrameError(f"TPDO2 needs {DLC_TPDO2} data bytes, got {len(data)}") from None


# --- EMCY -----------------------------------------------------------------------------------
def encode_emcy(error_code: int, error_register: int, vendor: bytes = b"\x00" * 5) -> bytes:
    """EMCY: error code U16, error register U8, exactly 5 vendor bytes."""
    _check_u16("error_code", error_code)
    if not isinstance(error_register, int) or not 0 <= error_register <= 0xFF:
        raise FrameError(f"error_register must be an int in 0..0xFF, got {error_register!r}")
    if len(vendor) != 5:
        raise FrameError(f"EMCY vendor field needs 5 bytes, got {len(vendor)}")
    return _EMCY.pack(error_code, error_register, bytes(vendor))


def decode_emcy(data: bytes) -> Emcy:
    _check_len("EMCY", data, DLC_EMCY)
    return Emcy(*_EMCY.unpack(data))


# --- expedited SDO (CiA 301) ------------------------------------------------------------------
SDO_CCS_DOWNLOAD_INIT = 0x20  # client: initiate download (write)
SDO_CCS_UPLOAD_INIT = 0x40  # client: initiate upload (read)
SDO_SCS_UPLOAD_INIT = 0x40  # server: upload response
SDO_SCS_DOWNLOAD_INIT = 0x60  # server: download response
SDO_ABORT = 0x80

SDO_ABORT_TOGGLE = 0x05030000
SDO_ABORT_TIMEOUT = 0x05040000
SDO_ABORT_COMMAND = 0x05040001
SDO_ABORT_UNSUPPORTED = 0x06010000
SDO_ABORT_READ_ONLY = 0x06010002
SDO_ABORT_WRITE_ONLY = 0x06010001
SDO_ABORT_NO_OBJECT = 0x06020000
SDO_ABORT_LENGTH = 0x06070010
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_VALUE_RANGE = 0x06090030
SDO_ABORT_GENERAL = 0x08000000
SDO_ABORT_GENERAL = 0x08000000
SDO_ABORT_STATE = 0x08000022


def _check_index(index: int, subindex: int) -> None:
    if not isinstance(index, int) or not 0 <= index <= 0xFFFF:
        raise FrameError(f"SDO index must be an int in 0..0xFFFF, got {index!r}")
    if not isinstance(subindex, int) or not 0 <= subindex <= 0xFF:
        raise FrameError(f"SDO subindex must be an int in 0..0xFF, got {subindex!r}")


def _expedited(cs: int, index: int, subindex: int, payload: bytes) -> bytes:
    _check_index(index, subindex)
    n = len(payload)
    if not 1 <= n <= 4:
        raise FrameError(f"expedited SDO carries 1..4 bytes, got {n}")
    cmd = cs | ((4 - n) << 2) | 0x03  # e=1, s=1
    return _SDO.pack(cmd, index, subindex, bytes(payload).ljust(4, b"\x00"))


def encode_sdo_download_request(index: int, subindex: int, payload: bytes) -> bytes:
    """Client expedited write of 1..4 bytes (size indicated)."""
    return _expedited(SDO_CCS_DOWNLOAD_INIT, index, subindex, payload)


def encode_sdo_upload_request(index: int, subindex: int) -> bytes:
    """Client read request."""
    _check_index(index, subindex)
    return _SDO.pack(SDO_CCS_UPLOAD_INIT, index, subindex, b"\x00" * 4)


def encode_sdo_upload_response(index: int, subindex: int, payload: bytes) -> bytes:
    """Server expedited read answer with 1..4 bytes (size indicated)."""
    return _expedited(SDO_SCS_UPLOAD_INIT, index, subindex, payload)


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    """Server acknowledgement of a write."""
    _check_index(index, subindex)
    return _SDO.pack(SDO_SCS_DOWNLOAD_INIT, index, subindex, b"\x00" * 4)


def encode_sdo_abort(index: int, subindex: int, abort_code: int) -> bytes:
    """SDO abort transfer with a CiA 301 abort code (U32)."""
    _check_index(index, subindex)
    if not isinstance(abort_code, int) or not 0 <= abort_code <= 0xFFFFFFFF:
        raise FrameError(f"abort code must be a U32, got {abort_code!r}")
    return _SDO.pack(SDO_ABORT, index, subindex, abort_code.to_bytes(4, "little"))


def decode_sdo(data: bytes) -> Sdo:
    """Split an 8-byte SDO frame into command byte, index, subindex and 4 data bytes."""
    _check_len("SDO", data, DLC_SDO)
    return Sdo(*_SDO.unpack(data))


def sdo_expedited_payload(frame: Sdo) -> bytes:
    """Payload of an expedited SDO with the size bit: ``data[:4-n]``; all 4 if size unset."""
    if not frame.command & 0x02:
        raise FrameError(f"SDO command 0x{frame.command:02X} is not expedited")
    if frame.command & 0x01:
        return frame.data[: 4 - ((frame.command >> 2) & 0x03)]
    return frame.data


__all__ = [name for name in dir() if not name.startswith("_")]
