"""python-can interface ``rover_hil_burst``: classic CAN frames in bursts over UDP multicast.

python-can's ``udp_multicast`` sends one msgpack datagram per frame and echoes a bus's own
frames back to it (45-70 us a frame on the CI machine). This interface packs a whole burst of
frames (e.g. all frames a control cycle sends) into ONE datagram, drops a bus's own
datagrams before decoding them (in the kernel, by a socket filter on the sender id, where Linux
allows it) and numbers every datagram, so receivers can count losses.
Any python-can program can join once the entry point is registered::

    bus = can.Bus(interface="rover_hil_burst", channel="239.74.163.2", port=43113)

From python-can's command-line tools, bus keywords go through ``--bus-kwargs`` (an
``--port=N`` after the options is handed to the *log writer*, not to the bus, and silently
ignored by the console printer)::

    python -m can.logger -i rover_hil_burst -c 239.74.163.2 --bus-kwargs port=43113

Transport: IPv4 UDP multicast to ``channel:port``, hop limit (TTL) 0 so datagrams never
leave the host, multicast loop on (other processes on the host hear them), sent from and
joined on the loopback interface (``if_address``, default 127.0.0.1). Every bus instance of
every process bound to the same group and port hears every datagram of every other one
(``SO_REUSEADDR`` + ``SO_REUSEPORT``; the socket is bound to the group address, so other
groups on the same port are not heard). Give each CAN bus its own port.

Datagram layout, version 1 (all integers little-endian)::

    offset  size  field
    0       2     magic b"RB"
    2       1     version = 1
    3       1     flags = 0 (reserved; receivers ignore it)
    4       8     sender id, u64: random per bus instance
    12      4     sequence number, u32: per sender, +1 per datagram, wraps at 2**32
    16      2     frame count n, u16 (0..MAX_BURST_FRAMES)
    18      2     reserved = 0
    20      13*n  n frame records:
            +0  4   id word, u32, SocketCAN style: bit 31 extended id (CAN_EFF_FLAG),
                    bit 30 remote frame (CAN_RTR_FLAG), bit 29 error frame (CAN_ERR_FLAG),
                    bits 0..28 the arbitration id (error frames: the error class)
            +4  1   DLC 0..8 (remote frames: the requested length; no data follows)
            +5  8   data: the first DLC bytes are the payload (none for remote frames),
                    the rest is zero padding

A datagram is exactly ``20 + 13 * n`` bytes; anything else (or a wrong magic/version or a
DLC > 8) is malformed: counted and dropped, never raised. Records have a fixed size so a
datagram is decoded with one :meth:`struct.Struct.iter_unpack`. Classic CAN only (no FD).

Sending: with ``burst=False`` (default) every :meth:`BurstMulticastBus.send` is one datagram
right away, so foreign tools that only send work unchanged. With ``burst=True`` frames are
collected and sent as one datagram when (a) this bus's ``recv()`` is next called, (b)
:meth:`~BurstMulticastBus.flush` is called, (c) the burst holds ``max_burst_frames`` frames,
(d) on :meth:`~BurstMulticastBus.shutdown`, or (e) at once if another thread is blocked
in ``recv()`` on this bus (e.g. canopen's SDO client sending while a receive thread waits).
A thread that sends while another thread is *receiving but not blocked* has its frames
flushed by that thread's next ``recv()`` call. With a python-can ``Notifier`` (a receive
thread almost always blocked in ``recv``) every send is therefore sent at once.

Receiving: a datagram is decoded at once into :class:`can.Message` objects (``timestamp``
= receipt time, :func:`time.time`, s; ``channel`` = the group string), handed out one by one;
the socket is only waited on (``poll``, never spinning) when none are queued. Sequence gaps
per foreign sender are counted (:attr:`BurstStats.datagrams_lost`,
:meth:`~BurstMulticastBus.take_lost`); the first datagram seen of a sender starts its count.

This module depends on python-can only (never on ``rover_hil`` or ``sim_backend``).
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import math
import os
import secrets
import select
import socket
import struct
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import can
from can import BusABC, BusState, CanProtocol, Message

log = logging.getLogger(__name__)
_BUS_LOG = logging.getLogger("can.bus")  # python-can's BusABC.recv logs each frame here

#: Interface name under which the entry point ``can.interface`` registers this module.
INTERFACE_NAME = "rover_hil_burst"
#: Default multicast group (the ``channel``), same as python-can's udp_multicast IPv4 default.
DEFAULT_GROUP = "239.74.163.2"
#: Default UDP port.
DEFAULT_PORT = 43113
#: Default burst size limit, frames per datagram.
DEFAULT_MAX_BURST_FRAMES = 255
#: Largest allowed ``max_burst_frames`` (a datagram then is 53 268 bytes < 65 507).
MAX_BURST_FRAMES = 4096
#: Default receive buffer request, bytes (best effort; Linux caps it at net.core.rmem_max).
DEFAULT_RCVBUF_BYTES = 4 * 1024 * 1024

MAGIC = b"RB"
VERSION = 1

#: Datagram header: magic, version, flags, sender id, sequence, frame count, reserved.
HEADER = struct.Struct("<2sBBQIHH")
#: One frame record: id word, DLC, 8 data bytes (zero padded).
RECORD = struct.Struct("<IB8s")
HEADER_SIZE = HEADER.size  # 20
RECORD_SIZE = RECORD.size  # 13

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_ID_MASK = 0x1FFFFFFF
_SFF_MAX = 0x7FF
_SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31

_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux, not exported by Python
#: One received frame without a Message object: (id word -- the arbitration id with the SocketCAN
#: flags CAN_EFF_FLAG / CAN_RTR_FLAG / CAN_ERR_FLAG --, DLC, data bytes (none for a remote
#: frame), receipt time [s, time.time], is_rx). :meth:`BurstMulticastBus.recv_frames` returns them.
FrameRecord = tuple[int, int, bytes, float, bool]

_RX_BUFFER_BYTES = 65536  # > largest UDP payload: a datagram is never truncated
_MAX_DROPS_UNCHECKED = 1024  # dropped datagrams read in a row before the timeout is checked
_MAX_SENDERS = 4096  # sequence state kept for at most this many senders (oldest evicted)

_HDR_pack = HEADER.pack
_HDR_unpack_from = HEADER.unpack_from
_REC_pack = RECORD.pack
_REC_iter_unpack = RECORD.iter_unpack

# Building Message objects by assigning their slots is ~2.5x faster than the keyword
# constructor; only used while Message has exactly the slots known here (python-can 4.x).
_MESSAGE_SLOTS = frozenset({
    "__weakref__", "arbitration_id", "bitrate_switch", "channel", "data", "dlc",
    "error_state_indicator", "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame",
    "is_rx", "timestamp"})
_FAST_MESSAGE = frozenset(getattr(Message, "__slots__", ())) == _MESSAGE_SLOTS


@dataclass(frozen=True)
class BurstStats:
    """Cumulative counters of one :class:`BurstMulticastBus` (a snapshot).

    Attributes:
        datagrams_sent: datagrams sent.
        frames_sent: frames sent (in those datagrams).
        flushes: burst datagrams sent in burst mode (always 0 with ``burst=False``).
        send_errors: datagrams that could not be sent (their frames are lost).
        datagrams_received: valid datagrams accepted (own ones only with
            ``receive_own_messages=True``).
        frames_received: frames decoded from those datagrams.
        own_dropped: own datagrams dropped unread in this process (``receive_own_messages=False``;
            with :attr:`own_filter` on, the kernel drops them before: not counted).
        malformed_dropped: datagrams dropped for a wrong size, magic, version or DLC.
        datagrams_lost: datagrams missing from sequence gaps, summed over all senders.
        out_of_order: datagrams older than (or equal to) one already seen of their sender;
            still delivered.
        senders: distinct senders whose datagrams were accepted.
        own_filter: own datagrams are dropped in the kernel (a socket filter on the sender
            id), never read.
    """

    datagrams_sent: int
    frames_sent: int
    flushes: int
    send_errors: int
    datagrams_received: int
    frames_received: int
    own_dropped: int
    malformed_dropped: int
    datagrams_lost: int
    out_of_order: int
    senders: int
    own_filter: bool = False


def encode_record(msg: Message) -> bytes:
    """Encode one python-can message as a 13-byte frame record.

    Args:
        msg: a classic CAN message. Data frames put ``len(msg.data)`` (0..8) bytes on the
            wire and that length as DLC; remote frames carry ``msg.dlc`` (0..8) and no data;
            error frames keep their error class as id and their data.

    Returns:
        The record bytes (see the module docstring).

    Raises:
        can.CanOperationError: ``msg`` is a CAN FD frame.
        ValueError: the id or the data length does not fit classic CAN.
    """
    if msg.is_fd:
        raise can.CanOperationError(f"{INTERFACE_NAME}: CAN FD frames are not supported "
                                    "(classic CAN only)")
    aid = msg.arbitration_id
    word = aid
    if msg.is_extended_id:
        word |= CAN_EFF_FLAG
    elif aid > _SFF_MAX and not msg.is_error_frame:
        raise ValueError(f"11-bit arbitration id out of range: 0x{aid:X}")
    if not 0 <= aid <= CAN_ID_MASK:
        raise ValueError(f"arbitration id out of range: {aid!r}")
    if msg.is_error_frame:
        word |= CAN_ERR_FLAG
    if msg.is_remote_frame:
        dlc = msg.dlc or 0
        if not 0 <= dlc <= 8:
            raise ValueError(f"remote frame DLC must be 0..8, got {dlc}")
        return _REC_pack(word | CAN_RTR_FLAG, dlc, b"")
    data = msg.data
    if data is None:
        data = b""
    elif not isinstance(data, (bytes, bytearray)):
        data = bytes(data)
    n = len(data)
    if n > 8:
        raise ValueError(f"classic CAN data is 0..8 bytes, got {n}")
    return _REC_pack(word, n, data)


def new_message(arbitration_id: int, data: bytes, timestamp: float = 0.0, channel: str | None = None,
                is_rx: bool = True) -> Message:
    """A classic 11/29-bit data frame as a :class:`can.Message` (29-bit above 0x7FF), built fast
    (by :func:`message_of`)."""
    word = arbitration_id | CAN_EFF_FLAG if arbitration_id > _SFF_MAX else arbitration_id
    return message_of((word, len(data), data, timestamp, is_rx), channel)


def build_datagram(sender_id: int, seq: int, messages: Iterable[Message]) -> bytes:
    """Build one version-1 datagram (for tools and tests; the bus builds its own).

    Args:
        sender_id: sender id, 0..2**64-1.
        seq: datagram sequence number, 0..2**32-1.
        messages: classic CAN messages, at most :data:`MAX_BURST_FRAMES`.

    Returns:
        The datagram bytes.

    Raises:
        ValueError: too many frames or a frame that does not fit (see :func:`encode_record`).
    """
    records = [encode_record(m) for m in messages]
    if len(records) > MAX_BURST_FRAMES:
        raise ValueError(f"at most {MAX_BURST_FRAMES} frames per datagram, got {len(records)}")
    return _HDR_pack(MAGIC, VERSION, 0, sender_id, seq % _SEQ_MOD, len(records), 0) + \
        b"".join(records)


class BurstMulticastBus(BusABC):
    """A CAN bus shared by processes on one host: bursts of frames in UDP multicast datagrams.

    ``send``/``flush`` may be called from any thread while another one calls ``recv``; frames
    are received by one thread at a time (as with python-can's own interfaces). Use as a
    context manager or call :meth:`shutdown` (idempotent).

    Args:
        channel: IPv4 multicast group, e.g. ``"239.74.163.2"`` (None: :data:`DEFAULT_GROUP`).
        port: UDP port, 1..65535 (one per CAN bus).
        burst: collect sent frames into bursts (see the module docstring); False sends
            each frame as its own datagram at once.
        receive_own_messages: also deliver this instance's own frames (``is_rx=False``),
            in the order sent.
        max_burst_frames: a burst is sent once it holds this many frames, 1..4096.
        rcvbuf_bytes: requested ``SO_RCVBUF``, bytes (best effort, 0 keeps the default).
        if_address: local IPv4 address of the interface to send from and join on
            (loopback by default).
        fd: must be False: CAN FD is not supported.
        can_filters: python-can filters (applied in software by ``recv``).
        own_filter: with ``receive_own_messages=False``, have the kernel drop this instance's
            own datagrams (a classic BPF socket filter on the header's sender id, Linux; where
            it cannot be attached they are dropped after reading, as with False). They never
            wake a receiver or cost a read.
        **kwargs: other python-can keywords (``bitrate``, ``data_bitrate``, ``timing``,
            ``single_handle``, ...) are accepted and ignored.

    Raises:
        can.CanInterfaceNotImplementedError: ``fd=True`` was asked for.
        ValueError: a bad channel, port or ``max_burst_frames``.
        can.CanInitializationError: the socket could not be set up.
    """

    def __init__(
        self,
        channel: str | None = DEFAULT_GROUP,
        port: int = DEFAULT_PORT,
        *,
        burst: bool = False,
        receive_own_messages: bool = False,
        max_burst_frames: int = DEFAULT_MAX_BURST_FRAMES,
        rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES,
        own_filter: bool = True,
        if_address: str = "127.0.0.1",
        fd: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        if fd:
            raise can.CanInterfaceNotImplementedError(
                f"{INTERFACE_NAME}: fd=True is not supported (classic CAN only); pass fd=False")
        group = DEFAULT_GROUP if channel is None else str(channel)
        try:
            group_ip = ipaddress.IPv4Address(group)
        except ValueError:
            raise ValueError(f"{INTERFACE_NAME}: channel must be an IPv4 multicast group "
                             f"address, got {channel!r}") from None
        if not group_ip.is_multicast:
            raise ValueError(f"{INTERFACE_NAME}: channel {group!r} is not a multicast "
                             "address (224.0.0.0/4)")
        try:
            port_i = int(port)
        except (TypeError, ValueError):
            raise ValueError(f"{INTERFACE_NAME}: port must be an integer, got {port!r}") from None
        if not 0 < port_i < 65536:
            raise ValueError(f"{INTERFACE_NAME}: port must be 1..65535, got {port_i}")
        max_frames = int(max_burst_frames)
        if not 1 <= max_frames <= MAX_BURST_FRAMES:
            raise ValueError(f"{INTERFACE_NAME}: max_burst_frames must be 1..{MAX_BURST_FRAMES}, "
                             f"got {max_burst_frames!r}")

        self.group = group
        self.port = port_i
        self.burst = bool(burst)
        self.receive_own_messages = bool(receive_own_messages)
        self.max_burst_frames = max_frames
        self.channel_info = f"{INTERFACE_NAME} {group}:{port_i}" + (" burst" if burst else "")
        self._channel = group
        self._dest = (group, port_i)
        self._sender_id = secrets.randbits(64)
        self._can_protocol = CanProtocol.CAN_20

        # send side (guarded by _lock)
        self._lock = threading.Lock()
        self._pending: list[bytes] = [b""]  # [0] is the header slot, records follow
        self._seq = 0
        self._rx_waiting = 0  # threads blocked in poll() inside recv()
        self._closed = False
        self._datagrams_sent = self._frames_sent = self._flushes = self._send_errors = 0

        # receive side (one receiving thread at a time; lost counters under _stats_lock)
        self._stats_lock = threading.Lock()
        self._rxq: collections.deque[FrameRecord] = collections.deque()  # decoded, not handed out
        self._buf = bytearray(_RX_BUFFER_BYTES)
        self._mv = memoryview(self._buf)
        self._last_seq: dict[int, int] = {}
        self._datagrams_received = self._frames_received = 0
        self._own_dropped = self._malformed = self._out_of_order = 0
        self._lost_total = self._lost_pending = 0
        self._tls = threading.local()

        # readiness mirror for fileno() users (epoll over the socket + an eventfd that is
        # readable while decoded frames are queued); created on the first fileno() call
        self._epoll: select.epoll | None = None
        self._event_fd = -1
        self._signalled = False

        self._sock = self._open_socket(if_address, int(rcvbuf_bytes))
        self._fd = self._sock.fileno()
        self._own_filter = bool(own_filter) and not self.receive_own_messages and \
            _attach_own_filter(self._sock, self._sender_id)
        try:
            super().__init__(channel=group, can_filters=can_filters, **kwargs)
        except BaseException:
            self._sock.close()
            raise

    # --- set-up ------------------------------------------------------------------------------
    def _open_socket(self, if_address: str, rcvbuf_bytes: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        step = "create"
        try:
            step = "SO_REUSEADDR/SO_REUSEPORT"
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            step = "IP_MULTICAST_TTL=0"
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            step = "IP_MULTICAST_LOOP=1"
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            step = f"IP_MULTICAST_IF {if_address}"
            if_bin = socket.inet_aton(if_address)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, if_bin)
            try:  # only datagrams of groups this socket joined (Linux)
                sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            except OSError:
                pass
            if rcvbuf_bytes > 0:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
                except OSError as exc:  # best effort
                    log.debug("%s: SO_RCVBUF %d refused: %s", self.channel_info,
                              rcvbuf_bytes, exc)
            step = f"bind {self.group}:{self.port}"
            sock.bind((self.group, self.port))
            step = f"join {self.group} on {if_address}"
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                            socket.inet_aton(self.group) + if_bin)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(
                f"{INTERFACE_NAME}: cannot set up the multicast socket for "
                f"{self.group}:{self.port} ({step}): {exc}") from exc
        return sock

    # --- properties --------------------------------------------------------------------------
    @property
    def sender_id(self) -> int:
        """This instance's random 64-bit sender id (as in its datagrams)."""
        return self._sender_id

    @property
    def pending(self) -> int:
        """Frames waiting in the current burst (always 0 with ``burst=False``)."""
        return len(self._pending) - 1

    @property
    def blocked_receivers(self) -> int:
        """Threads currently blocked waiting for a datagram inside ``recv()`` on this bus."""
        return self._rx_waiting

    @property
    def stats(self) -> BurstStats:
        """A snapshot of the cumulative counters."""
        return BurstStats(
            datagrams_sent=self._datagrams_sent, frames_sent=self._frames_sent,
            flushes=self._flushes, send_errors=self._send_errors,
            datagrams_received=self._datagrams_received,
            frames_received=self._frames_received, own_dropped=self._own_dropped,
            malformed_dropped=self._malformed, datagrams_lost=self._lost_total,
            out_of_order=self._out_of_order, senders=len(self._last_seq), own_filter=self._own_filter)

    def take_lost(self) -> int:
        """Datagrams lost (sequence gaps) since the previous call; resets that count.

        Returns:
            Number of datagrams found missing since the last call (0 if none).
        """
        with self._stats_lock:
            n = self._lost_pending
            self._lost_pending = 0
        return n

    @property
    def state(self) -> BusState:
        """Always :attr:`can.BusState.ACTIVE`."""
        return BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state is not BusState.ACTIVE:
            raise NotImplementedError(f"{INTERFACE_NAME}: only BusState.ACTIVE is supported")

    # --- sending -----------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Send a frame (now, or as part of the current burst with ``burst=True``).

        Args:
            msg: a classic CAN message (see :func:`encode_record`).
            timeout: how long a datagram send may wait for socket buffer space, s
                (None: no limit). Sending to loopback practically never waits.

        Raises:
            can.CanOperationError: FD frame, bus shut down, or the datagram could not be sent
                (its frames are lost and counted in ``send_errors``).
            can.CanTimeoutError: no buffer space within ``timeout``.
            ValueError: the frame does not fit classic CAN.
        """
        rec = encode_record(msg)
        with self._lock:
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
            pending = self._pending
            pending.append(rec)
            if not self.burst or len(pending) > self.max_burst_frames or self._rx_waiting:
                self._flush_locked(timeout)

    def send_frames(self, frames: Sequence[tuple[int, bytes]], timeout: float | None = None) -> None:
        """Send classic 11-bit data frames ``(arbitration_id, data)`` as one burst: no
        :class:`can.Message` objects (the hook ``drivers.bus.DriveCanBus.send_frames`` uses).

        With ``burst=True`` they join the current burst (flushed as :meth:`send` describes),
        else they go out as one datagram now. Raises as :meth:`send` does.
        """
        pack = _REC_pack
        recs = []
        for aid, data in frames:
            if not 0 <= aid <= _SFF_MAX or len(data) > 8:
                raise ValueError(f"send_frames: 11-bit id and 0..8 data bytes, got 0x{aid:X} / {len(data)}")
            recs.append(pack(aid, len(data), data))
        with self._lock:
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
            pending = self._pending
            for rec in recs:
                pending.append(rec)
                if len(pending) > self.max_burst_frames:
                    self._flush_locked(timeout)
            if not self.burst or self._rx_waiting:
                self._flush_locked(timeout)

    def flush(self, timeout: float | None = None) -> int:
        """Send the current burst now as one datagram.

        Args:
            timeout: see :meth:`send`, s.

        Returns:
            Number of frames sent (0 if the burst was empty: then nothing is sent).

        Raises:
            can.CanOperationError: the datagram could not be sent.
            can.CanTimeoutError: no buffer space within ``timeout``.
        """
        with self._lock:
            return self._flush_locked(timeout)

    def flush_tx_buffer(self) -> None:
        """Discard the frames of the current burst without sending them."""
        with self._lock:
            del self._pending[1:]

    def _flush_locked(self, timeout: float | None) -> int:
        pending = self._pending
        n = len(pending) - 1
        if n <= 0:
            return 0
        seq = self._seq
        pending[0] = _HDR_pack(MAGIC, VERSION, 0, self._sender_id, seq, n, 0)
        data = b"".join(pending)
        del pending[1:]
        try:
            self._sendto(data, timeout)
        except BaseException:
            self._send_errors += 1
            raise
        self._seq = (seq + 1) & 0xFFFFFFFF
        self._datagrams_sent += 1
        self._frames_sent += n
        if self.burst:
            self._flushes += 1
        return n

    def _flush_quiet_locked(self) -> None:
        """Flush on behalf of recv()/shutdown(): a failure is logged and counted, not raised."""
        try:
            self._flush_locked(0.0)
        except (can.CanError, OSError) as exc:
            log.warning("%s: a burst could not be sent and is lost: %s", self.channel_info, exc)

    def _sendto(self, data: bytes, timeout: float | None) -> None:
        sock = self._sock
        try:
            sock.sendto(data, self._dest)
            return
        except BlockingIOError:
            pass
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc
        # no socket buffer space: wait (poll, no spinning) up to timeout, then retry once
        p = select.poll()
        p.register(self._fd, select.POLLOUT)
        if not p.poll(_poll_ms(timeout)):
            raise can.CanTimeoutError(f"{self.channel_info}: send timed out after {timeout} s")
        try:
            sock.sendto(data, self._dest)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}") from exc

    # --- receiving ---------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> Message | None:
        """Next frame, or None after ``timeout`` s (None: wait without limit).

        Same semantics as :meth:`can.BusABC.recv` (filters, a pending burst is flushed
        first); frames already decoded are returned without its per-call overhead.

        Raises:
            can.CanOperationError: the bus is shut down, or the socket failed.
        """
        rxq = self._rxq
        if rxq and self._filters is None and len(self._pending) == 1 and not self._closed \
                and not _BUS_LOG.isEnabledFor(BusABC.RECV_LOGGING_LEVEL):
            rec = rxq.popleft()
            self._signal_queued()
            return message_of(rec, self._channel)
        return super().recv(timeout)

    def recv_all(self, timeout: float | None = None) -> list[Message]:
        """Every frame there is, waiting up to ``timeout`` s for the first (like :meth:`recv`;
        the hook ``drivers.bus.DriveCanBus`` uses): a whole datagram for one call."""
        if self._filters is None and not _BUS_LOG.isEnabledFor(BusABC.RECV_LOGGING_LEVEL):
            channel = self._channel
            return [message_of(rec, channel) for rec in self._take_all(timeout)]
        first = self.recv(timeout)  # (python-can's filters and receive logging, frame by frame)
        return [] if first is None else [first]

    def recv_frames(self, timeout: float | None = None) -> list[FrameRecord]:
        """Every frame there is as a plain :data:`FrameRecord` ``(id_word, dlc, data,
        timestamp, is_rx)``, waiting up to ``timeout`` s (None: without limit) for the first;
        [] after the timeout. :meth:`recv_all` without a :class:`can.Message` per frame (the hook
        ``drivers.bus.DriveCanBus.recv_frames`` uses): ``id_word`` is the datagram's id word
        (SocketCAN flags in bits 29-31, see the module docstring), ``data`` the payload (empty
        for a remote frame, whose requested length is ``dlc``), ``timestamp`` the receipt time
        (:func:`time.time`, s), ``is_rx`` False for this bus's own frames. The frames and their
        order are those :meth:`recv` would hand out; with ``can_filters`` set (or python-can's
        receive logging on) they are :meth:`recv_all`'s, filtered, as records.

        Raises:
            can.CanOperationError: the bus is shut down, or the socket failed.
        """
        if self._filters is not None or _BUS_LOG.isEnabledFor(BusABC.RECV_LOGGING_LEVEL):
            return [record_of(m) for m in self.recv_all(timeout)]
        return self._take_all(timeout)

    def _take_all(self, timeout: float | None) -> list[FrameRecord]:
        """Every queued frame record, waiting up to ``timeout`` s for the first (no filters)."""
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
        if len(self._pending) > 1:  # (a sender turning to receiving: its burst goes out first)
            with self._lock:
                self._flush_quiet_locked()
        rxq = self._rxq
        if not rxq and not self._wait_queued(timeout):
            return []
        out = list(rxq)
        rxq.clear()
        if self._signalled:
            self._clear_signal()
        return out

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
        if len(self._pending) > 1:
            with self._lock:
                self._flush_quiet_locked()
        if self._rxq or self._wait_queued(timeout):
            return self._pop(), False
        return None, False

    def _wait_queued(self, timeout: float | None) -> bool:
        """Read datagrams until a frame is queued (True) or ``timeout`` s have passed (False;
        also when the bus is shut down meanwhile). The socket is only waited on with ``poll``."""
        rxq = self._rxq
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        recv_into = self._sock.recv_into
        buf = self._buf
        dropped = 0
        while True:
            try:
                n = recv_into(buf)
            except BlockingIOError:
                n = -1
            except OSError as exc:
                if self._closed:
                    return False
                raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}") \
                    from exc
            if n >= 0:
                if self._closed:
                    return False
                self._ingest(n)
                if rxq:
                    return True
                # a dropped datagram (own or malformed): read on while datagrams are queued,
                # so recv(0) never misses a frame queued behind one; a flood of them only
                # bounds the call by the timeout every _MAX_DROPS_UNCHECKED datagrams
                dropped += 1
                if dropped % _MAX_DROPS_UNCHECKED == 0 and deadline is not None \
                        and time.monotonic() >= deadline:
                    return False
                continue
            # nothing queued in the socket: block until readable or the deadline
            if deadline is None:
                ms = -1
            else:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                ms = _poll_ms(remaining)
            poller = getattr(self._tls, "poller", None)
            if poller is None:
                poller = self._tls.poller = select.poll()
                poller.register(self._fd, select.POLLIN)
            with self._lock:
                if len(self._pending) > 1:
                    self._flush_quiet_locked()
                self._rx_waiting += 1
            try:
                ready = poller.poll(ms)
            finally:
                with self._lock:
                    self._rx_waiting -= 1
            if self._closed:
                return False
            if not ready and deadline is not None and time.monotonic() >= deadline:
                return False

    def _pop(self) -> Message:
        rxq = self._rxq
        rec = rxq.popleft()
        self._signal_queued()
        return message_of(rec, self._channel)

    def _signal_queued(self) -> None:
        """After a receive took some of the queued frames: the eventfd of :meth:`fileno` is
        set while frames are left queued, clear once none are (no syscall when it already is)."""
        if self._rxq:
            if not self._signalled and self._epoll is not None:
                self._set_signal()
        elif self._signalled:
            self._clear_signal()

    def _ingest(self, n: int) -> None:
        """Decode the datagram of ``n`` bytes in the receive buffer into the queue."""
        if n < HEADER_SIZE:
            self._malformed += 1
            return
        magic, version, _flags, sender, seq, count, _res = _HDR_unpack_from(self._buf)
        if magic != MAGIC or version != VERSION or n != HEADER_SIZE + count * RECORD_SIZE:
            self._malformed += 1
            return
        own = sender == self._sender_id
        if own and not self.receive_own_messages:
            self._own_dropped += 1
            return
        msgs = _decode_records(self._mv[HEADER_SIZE:n], time.time(), not own)
        if msgs is None:
            self._malformed += 1
            return
        last = self._last_seq.get(sender)
        if last is None:
            if len(self._last_seq) >= _MAX_SENDERS:
                del self._last_seq[next(iter(self._last_seq))]
            self._last_seq[sender] = seq
        else:
            gap = (seq - last - 1) % _SEQ_MOD
            if gap == 0:
                self._last_seq[sender] = seq
            elif gap < _SEQ_HALF:
                self._last_seq[sender] = seq
                with self._stats_lock:
                    self._lost_total += gap
                    self._lost_pending += gap
            else:
                self._out_of_order += 1
        self._datagrams_received += 1
        self._frames_received += len(msgs)
        self._rxq.extend(msgs)  # (the eventfd: set by the receive that leaves frames queued)

    # --- readiness for select()/asyncio users --------------------------------------------------
    def fileno(self) -> int:
        """A file descriptor that is readable while ``recv(0)`` would return a frame.

        It is an epoll descriptor over the socket and an eventfd that is set while decoded
        frames are queued (one datagram holds many frames, so the socket alone would not stay
        readable). Created on the first call; from then on a ``recv`` that leaves frames of a
        datagram queued costs an eventfd write, and the one that takes the last an eventfd
        read (``recv_all`` and ``recv_frames`` take them all and cost neither).

        Returns:
            The descriptor (valid until :meth:`shutdown`).
        """
        with self._lock:
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
            if self._epoll is None:
                efd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
                ep = select.epoll()
                ep.register(self._fd, select.EPOLLIN)
                ep.register(efd, select.EPOLLIN)
                self._event_fd = efd
                self._epoll = ep
                if self._rxq:
                    self._set_signal()
            return self._epoll.fileno()

    def _set_signal(self) -> None:
        self._signalled = True
        try:
            os.eventfd_write(self._event_fd, 1)
        except OSError:
            pass

    def _clear_signal(self) -> None:
        self._signalled = False
        try:
            os.eventfd_read(self._event_fd)
        except OSError:
            pass

    # --- life cycle --------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Send the pending burst, close the socket (idempotent).

        A thread blocked in ``recv()`` on this bus wakes up; python-can's ``recv`` then
        raises :class:`can.CanOperationError` ("bus is shut down"), as any later call does.
        """
        with self._lock:
            if not self._closed:
                self._flush_quiet_locked()
                self._closed = True
                closing = True
            else:
                closing = False
        if closing:
            try:  # wakes threads blocked in poll() on this socket (Linux, also for UDP)
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()
            if self._epoll is not None:
                self._epoll.close()
                os.close(self._event_fd)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> Sequence[can.typechecking.AutoDetectedConfig]:
        return [{"interface": INTERFACE_NAME, "channel": DEFAULT_GROUP,  # type: ignore[typeddict-unknown-key]
                 "port": DEFAULT_PORT}]  # (python-can's TypedDict has no port; its udp_multicast adds one too)


_SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)  # Linux
_UDP_HEADER = 8  # a UDP socket's filter sees the UDP header, then the datagram


def own_filter_program(sender_id: int) -> list[tuple[int, int, int, int]]:
    """The classic BPF program (``(code, jt, jf, k)`` instructions) that drops a version-1
    datagram of this interface whose header carries ``sender_id`` and accepts everything else:
    anything shorter than a header (the receiver counts it as malformed), another magic or
    version, another sender."""
    b = sender_id.to_bytes(8, "little")  # (BPF loads words big-endian)
    hi, lo = int.from_bytes(b[:4], "big"), int.from_bytes(b[4:], "big")
    ld_len, ld_w, ld_h, ld_b, jge, jeq, ret = 0x80, 0x20, 0x28, 0x30, 0x35, 0x15, 0x06
    accept = 11  # (jump offsets count from the next instruction: target - (index + 1))
    return [
        (ld_len, 0, 0, 0),
        (jge, 0, accept - 2, _UDP_HEADER + HEADER_SIZE),  # 1: a whole header?
        (ld_h, 0, 0, _UDP_HEADER),  # 2: the magic
        (jeq, 0, accept - 4, int.from_bytes(MAGIC, "big")),
        (ld_b, 0, 0, _UDP_HEADER + 2),  # 4: the version
        (jeq, 0, accept - 6, VERSION),
        (ld_w, 0, 0, _UDP_HEADER + 4),  # 6: sender id, bytes 0-3
        (jeq, 0, accept - 8, hi),
        (ld_w, 0, 0, _UDP_HEADER + 8),  # 8: sender id, bytes 4-7
        (jeq, 0, accept - 10, lo),
        (ret, 0, 0, 0),  # 10: drop, our own
        (ret, 0, 0, 0xFFFFFFFF),  # 11: accept
    ]


def _attach_own_filter(sock: socket.socket, sender_id: int) -> bool:
    """Attach :func:`own_filter_program` to ``sock``; False where the system refuses it."""
    import ctypes

    ins = own_filter_program(sender_id)
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in ins))
    try:  # (struct sock_fprog: the count, then a pointer to the instructions)
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, struct.pack("HL", len(ins), ctypes.addressof(code)))
    except (OSError, AttributeError) as exc:
        log.debug("no kernel filter for own datagrams (%s): they are dropped after reading", exc)
        return False
    return True


def _poll_ms(timeout: float | None) -> int:
    """poll() timeout in whole ms, rounded up so a short wait never becomes a busy loop."""
    if timeout is None:
        return -1
    if timeout <= 0:
        return 0
    return math.ceil(timeout * 1000.0)


def _decode_records(payload: memoryview, ts: float, is_rx: bool) -> list[FrameRecord] | None:
    """Frame records of a datagram -> :data:`FrameRecord` tuples (None if one is invalid)."""
    out: list[FrameRecord] = []
    append = out.append
    for word, dlc, data in _REC_iter_unpack(payload):
        if dlc > 8:
            return None
        if word & CAN_RTR_FLAG:
            data = b""
        elif dlc != 8:
            data = data[:dlc]
        append((word, dlc, data, ts, is_rx))
    return out


def message_of(rec: FrameRecord, channel: str | None) -> Message:
    """The :class:`can.Message` of a :data:`FrameRecord` (what ``recv`` hands out)."""
    word, dlc, data, ts, is_rx = rec
    if _FAST_MESSAGE:
        m = Message.__new__(Message)
        m.timestamp = ts
        m.arbitration_id = word & CAN_ID_MASK
        m.is_extended_id = word & CAN_EFF_FLAG != 0
        m.is_error_frame = word & CAN_ERR_FLAG != 0
        m.channel = channel
        m.is_fd = False
        m.is_rx = is_rx
        m.bitrate_switch = False
        m.error_state_indicator = False
        m.dlc = dlc
        m.is_remote_frame = word & CAN_RTR_FLAG != 0
        m.data = bytearray(data)
        return m
    rtr = word & CAN_RTR_FLAG != 0  # pragma: no cover - only with a python-can whose Message has other slots
    return Message(timestamp=ts, arbitration_id=word & CAN_ID_MASK,  # pragma: no cover
                   is_extended_id=word & CAN_EFF_FLAG != 0, is_remote_frame=rtr,
                   is_error_frame=word & CAN_ERR_FLAG != 0, channel=channel,
                   dlc=dlc, data=None if rtr else data, is_rx=is_rx)


def record_of(msg: Message) -> FrameRecord:
    """The :data:`FrameRecord` of a classic CAN message (the inverse of what ``recv`` builds)."""
    word = msg.arbitration_id
    if msg.is_extended_id:
        word |= CAN_EFF_FLAG
    if msg.is_error_frame:
        word |= CAN_ERR_FLAG
    if msg.is_remote_frame:
        return (word | CAN_RTR_FLAG, msg.dlc or 0, b"", msg.timestamp, msg.is_rx)
    data = bytes(msg.data or b"")
    return (word, len(data), data, msg.timestamp, msg.is_rx)
