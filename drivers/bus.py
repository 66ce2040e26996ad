"""The CAN bus layer: open a python-can bus from a :class:`~drivers.spec.BusSpec`.

Every behaviour-changing python-can keyword is passed explicitly and the interface class
is instantiated directly (never ``can.Bus(...)``), so ``~/.canrc`` and ``CAN_*`` environment
variables are never consulted.

* ``socketcan``: ``receive_own_messages``, ``local_loopback=True``, ``fd=False``,
  ``ignore_rx_error_frames=False`` (error frames become :class:`BusEvent`).
* ``rover_hil_burst`` (:mod:`drivers.burst`, the emulated buses of ``sim``/CI): the spec's
  ``channel`` (group) and ``port``, ``burst=True`` (the frames sent until the next receive or
  :meth:`DriveCanBus.flush` travel as one datagram), ``receive_own_messages=False`` (own
  datagrams are dropped before decoding), ``fd=False``; lost datagrams become ``gap`` events.
* ``udp_multicast``: ``hop_limit=0`` always (frames never leave the host), the spec's
  ``port``, ``fd=False``, ``receive_own_messages=False``. The interface echoes a bus's own
  frames back and may drop frames under bursts, so every sent frame is tagged in its
  ``channel`` field with ``"<token>:<sequence>"``: frames with our own token are dropped
  (echoes) and sequence gaps of every other sender are counted (``gap`` events).
* ``virtual``: ``receive_own_messages``, ``preserve_timestamps=False``, classic CAN.

``send`` never raises for transport trouble (``CanError``/``OSError``, e.g. ENOBUFS): it
returns False and records a ``send_failed`` event. ``recv`` returns data frames only;
error frames and receive failures become events, drained with :meth:`DriveCanBus.drain_events`.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import can

from drivers.burst import message_of, new_message
from drivers.codec import Emcy
from drivers.errors import BusOpenError
from drivers.spec import BusSpec

log = logging.getLogger(__name__)

BusEventKind = Literal[
    "bus_off", "error_passive", "error_frame", "send_failed", "recv_failed", "gap",
    "bad_frame", "emcy", "late_frame", "hang", "overload", "second_master",
]
BUS_EVENT_KINDS: tuple[str, ...] = ("bus_off", "error_passive", "error_frame", "send_failed",
                                    "recv_failed", "gap", "bad_frame", "emcy", "late_frame", "hang",
                                    "overload", "second_master")

# Linux SocketCAN error-class bits (linux/can/error.h)
_CAN_ERR_CRTL = 0x00000004
_CAN_ERR_BUSOFF = 0x00000040
_CAN_ERR_CRTL_RX_PASSIVE = 0x10
_CAN_ERR_CRTL_TX_PASSIVE = 0x20

_MAX_EVENTS = 4096
_SFF_MAX = 0x7FF  # largest 11-bit arbitration id


@dataclass(frozen=True)
class BusEvent:
    """Something that happened on a bus (a value, never an exception).

    Attributes:
        kind: one of :data:`BUS_EVENT_KINDS`.
        bus: bus name.
        t_ns: ``time.monotonic_ns()`` when it was seen.
        node_id: node concerned, if any.
        arbitration_id: COB-ID of the frame concerned, if any.
        count: how many (e.g. frames lost in a ``gap``).
        detail: human-readable detail.
        emcy: the decoded EMCY (``kind == "emcy"`` only).
    """

    kind: BusEventKind
    bus: str
    t_ns: int
    node_id: int | None = None
    arbitration_id: int | None = None
    count: int = 1
    detail: str = ""
    emcy: Emcy | None = None


@dataclass(frozen=True)
class BusStats:
    """Cumulative counters of one :class:`DriveCanBus`."""

    sent: int
    send_failed: int
    received: int
    echoes_dropped: int
    gaps: int
    error_frames: int
    events_overflowed: int


def classify_error_frame(msg: can.Message) -> str:
    """Map a python-can error frame to ``"bus_off"``, ``"error_passive"`` or ``"error_frame"``."""
    cls = msg.arbitration_id
    if cls & _CAN_ERR_BUSOFF:
        return "bus_off"
    if cls & _CAN_ERR_CRTL and len(msg.data) > 1 and msg.data[1] & (
            _CAN_ERR_CRTL_RX_PASSIVE | _CAN_ERR_CRTL_TX_PASSIVE):
        return "error_passive"
    return "error_frame"


class DriveCanBus:
    """A python-can bus with echo filtering, gap counting and typed events.

    Use as a context manager or call :meth:`shutdown` (idempotent). ``send`` may be called
    from one thread while another one calls ``recv``.
    """

    def __init__(self, spec: BusSpec, raw: can.BusABC, *, send_timeout_s: float = 0.005) -> None:
        self.spec = spec
        self.name = spec.name
        self.raw = raw
        self._tagged = spec.interface == "udp_multicast"
        self._token = uuid.uuid4().hex[:12]
        self._seq = itertools.count()
        self._last_seq: dict[str, int] = {}
        self._send_timeout_s = send_timeout_s
        self._events: deque[BusEvent] = deque()
        self._events_lock = threading.Lock()
        self._closed = False
        self.bus_off = False  # a bus-off error frame was seen: the controller is off the bus
        self._unread: deque[can.Message] = deque()  # taken from the interface, not yet handed out
        # (id, data) a recv_frames caller put back: handed out first, by whichever receive
        self._unread_frames: deque[tuple[int, bytes]] = deque()
        self._recv_all = getattr(raw, "recv_all", None)
        self._recv_frames = getattr(raw, "recv_frames", None) if not self._tagged else None
        self._sent = self._send_failed = self._received = 0
        self._echoes = self._gaps = self._error_frames = self._overflow = 0

    # --- events ----------------------------------------------------------------------------
    def record(self, event: BusEvent) -> None:
        """Queue an event (bounded; overflow is counted, oldest kept)."""
        with self._events_lock:
            if len(self._events) >= _MAX_EVENTS:
                self._overflow += 1
                return
            self._events.append(event)

    def drain_events(self) -> tuple[BusEvent, ...]:
        """Return and forget all queued events, oldest first."""
        take_lost = getattr(self.raw, "take_lost", None)  # rover_hil_burst: lost datagrams
        if take_lost is not None:
            lost = int(take_lost())
            if lost:
                self._gaps += lost
                self.record(BusEvent("gap", self.name, time.monotonic_ns(), count=lost,
                                     detail=f"{lost} datagram(s) lost"))
        with self._events_lock:
            out = tuple(self._events)
            self._events.clear()
        return out

    @property
    def stats(self) -> BusStats:
        """The bus's cumulative counters so far, a snapshot."""
        return BusStats(self._sent, self._send_failed, self._received, self._echoes, self._gaps,
                        self._error_frames, self._overflow)

    # --- I/O -------------------------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (and a ``send_failed`` event) on any transport failure."""
        if self._closed:
            self._send_failed += 1
            self.record(BusEvent("send_failed", self.name, time.monotonic_ns(),
                                 arbitration_id=msg.arbitration_id, detail="bus is shut down"))
            return False
        if self._tagged:
            msg.channel = f"{self._token}:{next(self._seq)}"
        try:
            self.raw.send(msg, timeout=self._send_timeout_s)
        except (can.CanError, OSError) as exc:
            self._send_failed += 1
            self.record(BusEvent("send_failed", self.name, time.monotonic_ns(),
                                 arbitration_id=msg.arbitration_id, detail=repr(exc)))
            return False
        self._sent += 1
        return True

    def send_frame(self, arbitration_id: int, data: bytes) -> bool:
        """Send an 11-bit data frame (see :meth:`send`)."""
        return self.send(new_message(arbitration_id, data, is_rx=False))

    def send_frames(self, frames: Sequence[tuple[int, bytes]]) -> list[bool]:
        """Send 11-bit data frames ``(arbitration_id, data)`` in order; per frame, whether it
        went out. An interface with the hook ``send_frames`` (``rover_hil_burst``, the replay
        player) takes the whole list at once (all or none); others frame by frame."""
        hook = getattr(self.raw, "send_frames", None) if not self._tagged else None
        if hook is None or self._closed:
            return [self.send_frame(aid, data) for aid, data in frames]
        try:
            hook(frames, timeout=self._send_timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self._send_failed += len(frames)
            self.record(BusEvent("send_failed", self.name, time.monotonic_ns(),
                                 detail=f"{len(frames)} frame(s): {exc!r}"))
            return [False] * len(frames)
        self._sent += len(frames)
        return [True] * len(frames)

    def flush(self) -> bool:
        """Put frames the interface holds back (a ``rover_hil_burst`` burst) on the wire now.

        Call it where a sender stops sending without receiving next; a no-op for interfaces that
        send every frame at once. False if the held frames could not be sent (they are lost; a
        ``send_failed`` event says so)."""
        flush = getattr(self.raw, "flush", None)
        if flush is None or self._closed:
            return not self._closed
        try:
            flush()
        except (can.CanError, OSError) as exc:
            self._send_failed += 1
            self.record(BusEvent("send_failed", self.name, time.monotonic_ns(), detail=repr(exc)))
            return False
        return True

    def recv(self, timeout_s: float | None) -> can.Message | None:
        """Next data frame from another node, or None after ``timeout_s`` seconds (blocking).

        An interface with the hook ``recv_all(timeout)`` (``rover_hil_burst``, the replay
        player: every frame already there at once) fills a local queue, so a frame costs a pop;
        frames are still handed out one by one (what a caller leaves stays for its next call)."""
        if self._unread_frames:
            self._received += 1
            return self._message_of_pair(self._unread_frames.popleft())
        unread = self._unread
        if unread:
            self._received += 1
            return unread.popleft()
        deadline = None if timeout_s is None else time.monotonic() + max(timeout_s, 0.0)
        recv_all = self._recv_all
        while True:
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                msgs = recv_all(remaining) if recv_all is not None else [self.raw.recv(remaining)]
            except (can.CanError, OSError, ValueError) as exc:
                self.record(BusEvent("recv_failed", self.name, time.monotonic_ns(),
                                     detail=repr(exc)))
                if self._closed:
                    return None
                # a broken receive path must not make callers spin: wait out the timeout
                if remaining is None or remaining > 0:
                    time.sleep(min(remaining if remaining is not None else 0.01, 0.01))
                msgs = []
            for msg in msgs:
                if msg is not None and self._accept(msg):
                    unread.append(msg)
            if unread:
                self._received += 1
                return unread.popleft()
            if self.bus_off or self._closed or (deadline is not None and time.monotonic() >= deadline):
                return None  # bus off: nothing more will come, let the caller see it now

    def _accept(self, msg: can.Message) -> bool:
        """Whether a received frame is a data frame for the caller: an error frame becomes an
        event (bus off sets :attr:`bus_off`), an echo of our own (udp_multicast) is dropped."""
        if msg.is_error_frame:
            self._error_frames += 1
            kind = classify_error_frame(msg)
            self.record(BusEvent(kind, self.name,  # type: ignore[arg-type]
                                 time.monotonic_ns(), arbitration_id=msg.arbitration_id,
                                 detail=bytes(msg.data).hex()))
            if kind == "bus_off":
                self.bus_off = True
            return False
        return not self._tagged or self._accept_tagged(msg)

    def recv_frames(self, timeout_s: float | None) -> list[tuple[int, bytes]]:
        """:meth:`recv_batch` as ``(arbitration_id, data bytes)`` pairs: every data frame
        already taken from the interface, in order, waiting up to ``timeout_s`` seconds for the
        first; [] after the timeout. Over an interface with the hook ``recv_frames``
        (``rover_hil_burst``) no :class:`can.Message` is built for an 11-bit data frame; any
        other frame goes the way of :meth:`recv` (error frames become events). What a caller
        does not use goes back with :meth:`unread_frames_front`."""
        if self._unread_frames:
            out = list(self._unread_frames)
            self._unread_frames.clear()
            self._received += len(out)
            return out
        hook = self._recv_frames
        if hook is None or self._unread:
            return [(m.arbitration_id, bytes(m.data)) for m in self.recv_batch(timeout_s)]
        deadline = None if timeout_s is None else time.monotonic() + max(timeout_s, 0.0)
        channel = self.spec.channel
        while True:
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            try:
                recs = hook(remaining)
            except (can.CanError, OSError, ValueError) as exc:
                self.record(BusEvent("recv_failed", self.name, time.monotonic_ns(),
                                     detail=repr(exc)))
                if self._closed:
                    return []
                if remaining is None or remaining > 0:  # (as recv: never make a caller spin)
                    time.sleep(min(remaining if remaining is not None else 0.01, 0.01))
                recs = []
            out = []
            for rec in recs:
                word = rec[0]
                if word <= _SFF_MAX:  # an 11-bit data frame: no flag bit set
                    out.append((word, rec[2]))
                    continue
                msg = message_of(rec, channel)
                if self._accept(msg):
                    out.append((msg.arbitration_id, bytes(msg.data)))
            if out:
                self._received += len(out)
                return out
            if self.bus_off or self._closed or (deadline is not None and time.monotonic() >= deadline):
                return []

    def unread_frames_front(self, frames: Sequence[tuple[int, bytes]]) -> None:
        """Put ``(arbitration_id, data)`` pairs of a :meth:`recv_frames` back, in order, ahead
        of everything unread (the next receive of either kind hands them out first; to
        :meth:`recv` / :meth:`recv_batch` as data frames -- 29-bit above 0x7FF -- stamped when
        handed out: a caller that needs a frame's flags or receipt time puts back Messages
        with :meth:`unread_front`)."""
        self._unread_frames.extendleft(reversed(frames))
        self._received -= len(frames)

    def _message_of_pair(self, pair: tuple[int, bytes]) -> can.Message:
        return new_message(pair[0], pair[1], time.time(), self.spec.channel)

    def recv_batch(self, timeout_s: float | None) -> list[can.Message]:
        """Every data frame already taken from the interface, in order, waiting up to
        ``timeout_s`` seconds (like :meth:`recv`) while there is none; [] after the timeout.
        What a caller does not use goes back with :meth:`unread_front`, so a batch changes no
        frame's order or fate, only the cost per frame."""
        if self._unread_frames:  # (put back by a recv_frames caller: they come first)
            out = [self._message_of_pair(p) for p in self._unread_frames]
            self._received += len(out)
            self._unread_frames.clear()
            return out
        unread = self._unread
        if not unread:
            first = self.recv(timeout_s)  # (fills the local queue with the rest of its batch)
            if first is None:
                return []
            out = [first]
        else:
            out = []
        self._received += len(unread)
        out.extend(unread)
        unread.clear()
        return out

    def unread_front(self, msgs: Sequence[can.Message]) -> None:
        """Put frames of a :meth:`recv_batch` back, in order, ahead of everything unread."""
        if self._unread_frames:  # (pairs are handed out first: these go ahead of them)
            self._unread_frames.extendleft((m.arbitration_id, bytes(m.data)) for m in reversed(msgs))
        else:
            self._unread.extendleft(reversed(msgs))
        self._received -= len(msgs)

    def _accept_tagged(self, msg: can.Message) -> bool:
        tag = msg.channel if isinstance(msg.channel, str) else ""
        token, _, seq_s = tag.partition(":")
        if token == self._token:
            self._echoes += 1
            return False
        if seq_s.isdigit():
            seq = int(seq_s)
            last = self._last_seq.get(token)
            if last is not None and seq > last + 1:
                lost = seq - last - 1
                self._gaps += lost
                self.record(BusEvent("gap", self.name, time.monotonic_ns(), count=lost,
                                     arbitration_id=msg.arbitration_id,
                                     detail=f"sender {token}: {lost} frame(s) lost"))
            if last is None or seq > last:
                self._last_seq[token] = seq
        return True

    def fileno(self) -> int:
        """File descriptor of the underlying interface (for ``select``), as python-can gives it."""
        return self.raw.fileno()

    def shutdown(self) -> None:
        """Close the underlying bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.raw.shutdown()
        except (can.CanError, OSError) as exc:  # pragma: no cover - best effort
            log.warning("bus %s: shutdown failed: %r", self.name, exc)

    def __enter__(self) -> DriveCanBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def open_raw_bus(spec: BusSpec) -> can.BusABC:
    """Instantiate the python-can interface class of ``spec`` with explicit keywords."""
    try:
        if spec.interface == "virtual":
            from can.interfaces.virtual import VirtualBus

            return VirtualBus(channel=spec.channel,
                              receive_own_messages=spec.receive_own_messages,
                              rx_queue_size=0, preserve_timestamps=False,
                              protocol=can.CanProtocol.CAN_20)
        port = spec.port if spec.port is not None else 0  # (BusSpec requires one for multicast)
        if spec.interface == "rover_hil_burst":
            from drivers.burst import BurstMulticastBus

            return BurstMulticastBus(channel=spec.channel, port=port, burst=True,
                                     receive_own_messages=spec.receive_own_messages, fd=False)
        if spec.interface == "udp_multicast":
            from can.interfaces.udp_multicast import UdpMulticastBus

            return UdpMulticastBus(channel=spec.channel, port=port, hop_limit=0,
                                   receive_own_messages=False, fd=False)
        from can.interfaces.socketcan import SocketcanBus

        return SocketcanBus(channel=spec.channel, receive_own_messages=spec.receive_own_messages,
                            local_loopback=True, fd=False, can_filters=None,
                            ignore_rx_error_frames=False)
    except (can.CanError, OSError, ImportError) as exc:
        raise BusOpenError(f"cannot open bus {spec.name!r} (interface {spec.interface!r}, "
                           f"channel {spec.channel!r}, port {spec.port!r}): {exc}") from exc


def open_bus(spec: BusSpec, *, send_timeout_s: float = 0.005) -> DriveCanBus:
    """Open the bus of ``spec``; raises :class:`~drivers.errors.BusOpenError` if impossible."""
    return DriveCanBus(spec, open_raw_bus(spec), send_timeout_s=send_timeout_s)


def socketcan_available(channel: str = "vcan0") -> bool:
    """True if a SocketCAN ``channel`` can be opened here (False on kernels without it)."""
    try:
        raw = open_raw_bus(BusSpec("probe", "socketcan", channel))
    except BusOpenError:
        return False
    raw.shutdown()
    return True
