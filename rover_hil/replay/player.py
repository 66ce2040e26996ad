"""The recorded drive side: answers the replayed daemon's frames from a log.

:class:`RecordedDrives` is the logic, no I/O: ``on_frame(bus, msg)`` returns the frames the
drive side sends in reply.

* **Start-up** (before :meth:`RecordedDrives.begin_playback`): real
  :class:`drivers.drive.DriveNode` objects answer SDO, NMT and the enable sequence; every SYNC is
  answered with TPDO1 + TPDO2 of every operational node carrying the feedback of the recorded
  cycle 0 (CSP nodes report the position the daemon commanded in cycle 0), then a TIME frame
  (the lock-step end of an answer). Heartbeats and the watchdog run on the SYNC count.
* **Playback**: SYNC ``j`` (``j = 0`` for ``run()``'s first, unarmed exchange) is answered with
  exactly the rx frames recorded for cycle ``j`` of that bus, in recorded order: first those
  received after that cycle's SYNC, closed by a TIME frame if the recording has none there, then
  those the daemon found queued at the start of cycle ``j + 1`` (late frames, heartbeats). The
  daemon's window rules (complete, or TIME) put every frame into the same half of the same
  exchange as in the recording.
* SYNCs beyond the recorded cycles (the daemon's shutdown exchanges) are answered by the drive
  models, fed with the daemon's latest RPDO of each node; ``syncs_unmatched`` counts them.

Transports: :class:`PlayerBus` is a python-can interface whose ``send`` calls ``on_frame`` in the
caller's thread and queues the replies for its ``recv`` -- the synchronous player, no threads,
no waiting (a python-can interface double: the drives of a log cannot be a real peer).
:class:`ThreadedPlayer` serves the same logic from one thread per python-can ``virtual`` bus:
the baseline ``rover-hil bench`` measures the synchronous player against.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import can

from drivers import codec
from drivers.burst import new_message
from drivers.drive import DriveFeedback, DriveNode
from rover_hil.config.drives import actuator_spec
from rover_hil.replay.input import BusRecord

log = logging.getLogger(__name__)


def _msg(cob: int, data: bytes) -> can.Message:
    return new_message(cob, data)


def _time(sync: int, period_ns: int) -> can.Message:
    """The lock-step TIME frame that closes the answer to SYNC number ``sync``."""
    return _msg(codec.COB_TIME, codec.encode_time(sync * period_ns // 1_000_000))


class RecordedDrives:
    """The drive side of every bus, played from a log (see the module docstring).

    Args:
        cfg: the replayed config (buses, actuators, EDS, period).
        buses: the recorded frames of every bus (:class:`BusRecord`).
    """

    def __init__(self, cfg: Any, buses: Mapping[str, BusRecord]) -> None:
        self.cfg = cfg
        self.records = buses
        self.period_ns = int(cfg.period_ns)
        self.playing = False
        self.syncs_unmatched = 0
        self._nodes: dict[str, dict[int, DriveNode]] = {}
        self._fb0: dict[str, dict[int, DriveFeedback]] = {}
        self._sync_no: dict[str, int] = {}
        self._startup_syncs: dict[str, int] = {}
        # per bus and node, the daemon's latest frame in playback (a burst's RPDO1 kept as
        # (COB-ID, data): it becomes a message only if the log ends before the daemon does)
        self._last_rpdo: dict[str, dict[int, can.Message | tuple[int, bytes]]] = {name: {} for name in cfg.buses}
        self._answers: dict[str, dict[int, list[can.Message]]] = {}
        for name in cfg.buses:
            acts = [a for a in cfg.actuators if a.bus == name]
            specs = {a.node: actuator_spec(a) for a in acts}
            self._nodes[name] = {n: DriveNode(s, cfg.eds_path(s.mode), watchdog="off") for n, s in specs.items()}
            self._fb0[name] = self._feedback0(name, specs)
            self._sync_no[name] = 0
            self._startup_syncs[name] = 0

    def _feedback0(self, bus: str, specs: Mapping[int, Any]) -> dict[int, DriveFeedback]:
        """Start-up feedback per node from the recorded cycle 0 (OUTPUT side units)."""
        rec = self.records[bus]
        pos: dict[int, int] = {}
        vel: dict[int, int] = {}
        tq: dict[int, int] = {}
        for cid, data in rec.pre.get(0, []) + rec.post.get(0, []):
            kind, node = codec.classify(cid)
            try:
                if kind is codec.FrameKind.TPDO1:
                    t1 = codec.decode_tpdo1(data)
                    pos[node], tq[node] = t1.position_counts, t1.torque_permille
                elif kind is codec.FrameKind.TPDO2:
                    vel[node] = codec.decode_tpdo2(data).velocity_counts_s
            except codec.FrameError:
                continue
        for node, data in rec.rpdo.get(0, {}).items():
            s = specs.get(node)
            if s is not None and s.mode == "csp":
                try:
                    pos[node] = codec.decode_rpdo1_csp(data).target_position_counts
                except codec.FrameError:
                    pass
        return {node: DriveFeedback(position_rad=s.counts_to_rad(pos.get(node, 0)),
                                    velocity_rad_s=s.counts_s_to_rad_s(vel.get(node, 0)),
                                    torque_nm=s.permille_to_joint_torque_nm(tq.get(node, 0)))
                for node, s in specs.items()}

    def boot(self, bus: str) -> list[can.Message]:
        """The boot-up frames of every drive of ``bus``."""
        return [m for n in self._nodes[bus].values() for m in n.boot(0)]

    def begin_playback(self) -> dict[str, list[can.Message]]:
        """Switch to playback (after ``Daemon.start()`` returned, before ``run()``): builds the
        answer to every recorded SYNC now (out of the replayed loop) and returns, per bus, the rx
        frames recorded before cycle 0's first tx, to be queued now."""
        self.playing = True
        self._answers = {name: self._answers_of(name) for name in self.records}
        return {name: [_msg(cid, data) for cid, data in self.records[name].pre.get(0, [])]
                for name in self.records}

    def _answers_of(self, bus: str) -> dict[int, list[can.Message]]:
        """Per playback SYNC ``j``: the recorded frames after it, a TIME frame closing the
        answer (a recorded TIME is re-stamped with this run's SYNC number: the recording's
        start-up may have had another length), then those found queued at the start of j + 1.

        Equal recorded frames (COB-ID and data) share one message object (the master only reads
        the frames it receives; a heartbeat or an unchanged TPDO is one object, not one per
        cycle)."""
        rec = self.records[bus]
        shared: dict[tuple[int, bytes], can.Message] = {}

        def add(msgs: list[can.Message], frames: Iterable[tuple[int, bytes]], closing: can.Message) -> bool:
            """Append ``frames`` as messages (a TIME frame as ``closing``); whether one was TIME."""
            closed = False
            for fr in frames:
                if fr[0] == codec.COB_TIME:
                    msgs.append(closing)
                    closed = True
                    continue
                m = shared.get(fr)
                if m is None:
                    m = shared[fr] = _msg(fr[0], fr[1])
                msgs.append(m)
            return closed

        out: dict[int, list[can.Message]] = {}
        for j, post in rec.post.items():
            closing = _time(self._startup_syncs[bus] + j, self.period_ns)
            msgs: list[can.Message] = []
            if not add(msgs, post, closing):
                msgs.append(closing)
            add(msgs, rec.pre.get(j + 1, ()), closing)
            out[j] = msgs
        return out

    def on_frames(self, bus: str, frames: list[tuple[int, bytes]]) -> list[can.Message]:
        """:meth:`on_frame` for a burst of 11-bit data frames ``(COB-ID, data)``."""
        if not self.playing:
            return [m for cob, data in frames for m in self.on_frame(bus, _msg(cob, data))]
        out: list[can.Message] = []
        last = self._last_rpdo[bus]
        for cob, data in frames:
            if cob == codec.COB_SYNC:
                out += self._play_sync(bus)
            elif codec.COB_RPDO1 < cob < codec.COB_RPDO1 + 0x80:
                last[cob - codec.COB_RPDO1] = (cob, bytes(data))  # for the live answers after the log
        return out

    def on_frame(self, bus: str, msg: can.Message) -> list[can.Message]:
        """The drive side's reply to one frame the daemon sent on ``bus`` (maybe none)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return []
        kind, node = codec.classify(msg.arbitration_id)
        nodes = self._nodes[bus]
        if kind is codec.FrameKind.SYNC:
            return self._play_sync(bus) if self.playing else self._startup_sync(bus, msg)
        if kind in (codec.FrameKind.NMT, codec.FrameKind.HEARTBEAT):
            now = self._startup_syncs[bus] * self.period_ns
            out = [m for n in nodes.values() for m in n.handle(msg, now)]
            return [] if self.playing else out
        target = nodes.get(node)
        if target is None:
            return []
        if self.playing:  # kept for the live answers after the log (shutdown exchanges)
            self._last_rpdo[bus][node] = msg
            return []
        return target.handle(msg, self._startup_syncs[bus] * self.period_ns)

    def _startup_sync(self, bus: str, sync: can.Message) -> list[can.Message]:
        """Start-up SYNC: TPDO1 + TPDO2 of every operational node with the cycle-0 feedback.

        TPDO2 goes out on *every* start-up SYNC (also for nodes mapped to every N-th): the master
        then expects the N-th-SYNC TPDO2 at a fixed place relative to run cycle 0 whatever the
        length of the start-up, and re-learns the recorded phase from the first recorded TPDO2
        of the playback, so no cycle waits for a TPDO2 the log does not have."""
        now = self._startup_syncs[bus] * self.period_ns
        self._startup_syncs[bus] += 1
        out: list[can.Message] = []
        fb = self._fb0[bus]
        for nid, n in self._nodes[bus].items():
            out += n.handle(sync, now)
            out += n.tick(now)
            msgs = n.on_sync(fb[nid], now)
            cob2 = n.get(0x1801, 1)
            if n.operational and not cob2 & 0x80000000 and all(m.arbitration_id != cob2 & 0x7FF for m in msgs):
                vel = n.spec.rad_s_to_counts_s(fb[nid].velocity_rad_s)
                msgs.append(_msg(cob2 & 0x7FF, codec.encode_tpdo2(vel, n.get(0x603F, 0), n.get(0x6061, 0))))
            out += msgs
        out.append(_time(self._startup_syncs[bus] - 1, self.period_ns))
        return out

    def _play_sync(self, bus: str) -> list[can.Message]:
        j = self._sync_no[bus]
        self._sync_no[bus] = j + 1
        rec = self.records[bus]
        if j not in rec.post:  # past the log (the daemon's shutdown exchanges): answer live
            self.syncs_unmatched += 1
            now = (self._startup_syncs[bus] + j) * self.period_ns
            fb = self._fb0[bus]
            out: list[can.Message] = []
            for nid, n in self._nodes[bus].items():
                last = self._last_rpdo[bus].pop(nid, None)
                if last is not None:
                    n.handle(last if isinstance(last, can.Message) else _msg(*last), now)
                out += n.on_sync(fb[nid], now)
            out.append(_time(self._startup_syncs[bus] + j, self.period_ns))
            return out
        return self._answers[bus][j]


class PlayerBus(can.BusABC):
    """A python-can interface whose peer is :class:`RecordedDrives`, in the caller's thread.

    ``send`` hands the frame to the drives and queues their replies; ``recv`` returns queued
    replies (waiting up to its timeout only while the queue is empty: the ``canopen`` SDO client
    of the start-up sends from one thread and receives in another).
    """

    def __init__(self, channel: str, drives: RecordedDrives, **kwargs: Any) -> None:
        self.channel_info = f"replay player {channel}"
        self._bus = channel
        self._drives = drives
        self._rx: collections.deque[can.Message] = collections.deque()
        self._cv = threading.Condition()
        self._closed = False
        super().__init__(channel=channel, **kwargs)
        self.deliver(drives.boot(channel))

    def deliver(self, msgs: list[can.Message]) -> None:
        """Queue frames for this bus's receiver (the player's own message objects: the master
        only reads them)."""
        if not msgs:
            return
        with self._cv:
            self._rx.extend(msgs)
            self._cv.notify_all()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand one frame to the drives and queue their replies (``timeout`` is not used)."""
        self.deliver(self._drives.on_frame(self._bus, msg))

    def send_frames(self, frames: list[tuple[int, bytes]], timeout: float | None = None) -> None:
        """A burst of 11-bit data frames (the hook of ``drivers.bus.DriveCanBus.send_frames``)."""
        self.deliver(self._drives.on_frames(self._bus, frames))

    def recv_all(self, timeout: float | None = None) -> list[can.Message]:
        """Every queued frame, waiting up to ``timeout`` s while none is (the hook of
        ``drivers.bus.DriveCanBus``)."""
        with self._cv:
            if not self._rx and timeout != 0 and not self._closed:
                self._cv.wait(timeout)
            out = list(self._rx)
            self._rx.clear()
        return out

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        with self._cv:
            if not self._rx and timeout != 0 and not self._closed:
                self._cv.wait(timeout)
            return (self._rx.popleft() if self._rx else None), False

    def shutdown(self) -> None:
        """Close the bus: a waiting receiver returns at once, later ones do not wait."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        super().shutdown()


class ThreadedPlayer:
    """:class:`RecordedDrives` served from one thread per python-can ``virtual`` bus (the old way,
    kept as the baseline of ``rover-hil bench``): every reply crosses a thread and a queue."""

    def __init__(self, drives: RecordedDrives, bus_factory: Callable[[str], Any]) -> None:
        self.drives = drives
        self._buses = {name: bus_factory(name) for name in drives.records}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.errors: list[str] = []

    def start(self) -> None:
        """Send every bus's boot-up frames, then serve each bus from its own daemon thread."""
        for name, bus in self._buses.items():
            for m in self.drives.boot(name):
                bus.send(m)
            th = threading.Thread(target=self._serve, args=(name,), name=f"rover_hil-replay-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def begin_playback(self) -> None:
        """Switch the drives to playback and send the rx frames recorded before cycle 0."""
        for name, msgs in self.drives.begin_playback().items():
            for m in msgs:
                self._buses[name].send(m)

    def _serve(self, name: str) -> None:
        bus = self._buses[name]
        try:
            while not self._stop.is_set():
                msg = bus.recv(0.02)
                if msg is not None:
                    for m in self.drives.on_frame(name, msg):
                        bus.send(m)
        except Exception as err:  # noqa: BLE001 - reported with the result, never silent
            log.exception("replay player bus %s failed", name)
            self.errors.append(f"bus {name}: {err}")

    def stop(self) -> None:
        """Stop the serving threads (joined, at most 5 s each) and shut every bus down."""
        self._stop.set()
        for th in self._threads:
            th.join(5.0)
        for bus in self._buses.values():
            bus.shutdown()
