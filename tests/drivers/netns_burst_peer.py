"""Scenarios for ``drivers.burst`` run INSIDE a loopback-only network namespace.

Used by ``tests/drivers/test_drv_burst.py`` (through ``tests/netns.py``); every scenario
prints ONE JSON line (its observations) as the last line of stdout and exits 0, or exits
non-zero with a traceback. Only loopback and the multicast group are ever addressed.

    python netns_burst_peer.py ping  --port P --cycles N   # with an `echo` process
    python netns_burst_peer.py echo  --port P --cycles N
    python netns_burst_peer.py own | burst | blocked | malformed | nonblocking | gap |
                               roundtrip | frames | notifier | shutdown | canbus [--port P]
    python netns_burst_peer.py send-until --port P --file F --needle S   # feeds can.logger
    python netns_burst_peer.py bench [--port P]                          # costs (not a test)

Blocking waits are bounded by generous hang guards (``HANG_S``), never used as timing
assertions.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.burst import (  # noqa: E402
    DEFAULT_GROUP,
    HEADER,
    RECORD,
    BurstMulticastBus,
)

GROUP = DEFAULT_GROUP
HANG_S = 30.0  # hang guard for every blocking wait (never a timing assertion)
READY_ID = 0x7E5  # echo -> ping: "I have joined"
BURST = 18  # frames per ping burst


def _out(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _stats(bus: BurstMulticastBus) -> dict:
    return dict(bus.stats.__dict__)


def _frame(m: can.Message) -> list:
    return [m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc,
            bytes(m.data).hex(), m.is_fd, m.is_rx, m.channel]


def _recv(bus: can.BusABC, timeout: float = HANG_S) -> can.Message:
    m = bus.recv(timeout)
    if m is None:
        raise SystemExit(f"hang guard: nothing received within {timeout} s on {bus}")
    return m


def _raw_sender() -> socket.socket:
    """A plain UDP socket that sends to the group on loopback only (TTL 0)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    return s


def _datagram(sender: int, seq: int, frames: list[tuple[int, int, bytes]]) -> bytes:
    """Hand-built version-1 datagram (independent of the module's encoder)."""
    return HEADER.pack(b"RB", 1, 0, sender, seq, len(frames), 0) + b"".join(
        RECORD.pack(w, dlc, d) for w, dlc, d in frames)


def ping_frames(cycle: int) -> list[can.Message]:
    """A burst of BURST frames covering ids, flags and every DLC, varying per cycle."""
    c = cycle & 0xFF
    msgs = [
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),  # SYNC, DLC 0
        can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE00 | c, data=bytes([c] * 8), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x1FFFFFFF, is_remote_frame=True, dlc=0, is_extended_id=True),
        can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes([c, 0, 0, 0, 0, 0, 0, 1])),
    ]
    for i in range(BURST - len(msgs)):
        n = i % 9
        msgs.append(can.Message(arbitration_id=0x201 + i, is_extended_id=False,
                                data=bytes((c + i + k) & 0xFF for k in range(n))))
    return msgs


# --- two processes ------------------------------------------------------------------------
def cmd_echo(a: argparse.Namespace) -> None:
    """Announce READY until the first burst arrives; then echo every burst of BURST frames
    back (as one burst: the echoes are flushed by the next recv())."""
    bus = BurstMulticastBus(GROUP, a.port, burst=True)
    readies = 0
    first: can.Message | None = None
    t_end = time.monotonic() + HANG_S
    while first is None:
        if time.monotonic() > t_end:
            raise SystemExit("hang guard: no ping arrived")
        bus.send(can.Message(arbitration_id=READY_ID, data=b"R", is_extended_id=False))
        bus.flush()
        readies += 1
        first = bus.recv(0.05)
    for cycle in range(a.cycles):
        got = [first] if cycle == 0 else []
        while len(got) < BURST:
            got.append(_recv(bus))
        for m in got:
            bus.send(m)
    bus.flush()
    out = {"role": "echo", "readies": readies, "stats": _stats(bus),
           "lost": bus.take_lost()}
    bus.shutdown()
    _out(out)


def cmd_ping(a: argparse.Namespace) -> None:
    """Wait for the echo's READY, send a.cycles bursts, check each echoed burst in order."""
    bus = BurstMulticastBus(GROUP, a.port, burst=True)
    while _recv(bus).arbitration_id != READY_ID:
        pass
    mismatches = 0
    received = 0
    readies_after = 0
    first_bad = None
    for cycle in range(a.cycles):
        sent = ping_frames(cycle)
        for m in sent:
            bus.send(m)
        got: list[can.Message] = []
        while len(got) < BURST:
            m = _recv(bus)  # this recv() flushes the burst
            if m.arbitration_id == READY_ID and not m.is_extended_id:
                readies_after += 1
                continue
            got.append(m)
        received += len(got)
        for s, g in zip(sent, got, strict=True):
            if _frame(s)[:6] != _frame(g)[:6] or g.channel != GROUP or not g.is_rx:
                mismatches += 1
                first_bad = first_bad or [_frame(s), _frame(g)]
    out = {"role": "ping", "mismatches": mismatches, "first_bad": first_bad,
           "received": received, "stats": _stats(bus), "lost": bus.take_lost()}
    bus.shutdown()
    _out(out)


# --- single-process scenarios ---------------------------------------------------------------
def cmd_own(a: argparse.Namespace) -> None:
    """receive_own_messages=False drops own datagrams (after reading them with
    own_filter=False, in the kernel by default); True delivers own frames in order."""
    mine = BurstMulticastBus(GROUP, a.port, burst=True, receive_own_messages=True)
    other = BurstMulticastBus(GROUP, a.port, own_filter=False)
    filtered = BurstMulticastBus(GROUP, a.port)
    sent = [can.Message(arbitration_id=0x181 + i, data=bytes([i] * 3), is_extended_id=False)
            for i in range(5)]
    for m in sent:
        mine.send(m)
    mine.flush()
    own_got = [_frame(_recv(mine)) for _ in sent]
    other_got = [_frame(_recv(other)) for _ in sent]
    for i in range(3):
        other.send(can.Message(arbitration_id=0x281 + i, data=b"\x01", is_extended_id=False))
    mine_got = [_frame(_recv(mine)) for _ in range(3)]
    # the kernel queues a multicast datagram at every member socket in one pass: once `mine`
    # has read other's 3 datagrams, other's own copies are queued too; recv() drops them
    other_echo = other.recv(0.2)
    filtered_got = [_frame(_recv(filtered)) for _ in range(len(sent) + 3)]  # (mine's and other's)
    for i in range(2):
        filtered.send(can.Message(arbitration_id=0x381 + i, data=b"\x03", is_extended_id=False))
    mine_got_filtered = [_frame(_recv(mine)) for _ in range(2)]
    filtered_echo = filtered.recv(0.2)
    out = {"sent": [_frame(m) for m in sent], "own_got": own_got, "other_got": other_got,
           "mine_got": mine_got, "other_echo": None if other_echo is None else _frame(other_echo),
           "filtered_got": filtered_got, "mine_got_filtered": mine_got_filtered,
           "filtered_echo": None if filtered_echo is None else _frame(filtered_echo),
           "mine": _stats(mine), "other": _stats(other), "filtered": _stats(filtered)}
    mine.shutdown()
    other.shutdown()
    filtered.shutdown()
    _out(out)


def cmd_burst(a: argparse.Namespace) -> None:
    """N sends -> one datagram on recv() / flush() / max_burst_frames / shutdown()."""
    tx = BurstMulticastBus(GROUP, a.port, burst=True)
    rx = BurstMulticastBus(GROUP, a.port)
    out: dict = {}
    for i in range(10):
        tx.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
    out["pending_before"] = tx.pending
    out["sent_before"] = tx.stats.datagrams_sent
    out["rx_before"] = rx.recv(0.0) is None
    out["tx_recv"] = tx.recv(0.0) is None  # turning to receive flushes the burst
    out["after_recv"] = _stats(tx)
    out["got1"] = [_recv(rx).arbitration_id for _ in range(10)]
    out["rx1"] = _stats(rx)
    for i in range(5):
        tx.send(can.Message(arbitration_id=0x400 + i, data=b"", is_extended_id=False))
    out["flush_n"] = tx.flush()
    out["flush_empty"] = tx.flush()
    out["got2"] = [_recv(rx).arbitration_id for _ in range(5)]
    out["rx2"] = _stats(rx)
    small = BurstMulticastBus(GROUP, a.port, burst=True, max_burst_frames=4)
    for i in range(10):
        small.send(can.Message(arbitration_id=0x500 + i, data=b"", is_extended_id=False))
    out["small_sent"] = small.stats.datagrams_sent
    out["small_pending"] = small.pending
    small.send(can.Message(arbitration_id=0x5FF, data=b"", is_extended_id=False))
    small.flush_tx_buffer()  # discards 0x508, 0x509, 0x5FF
    out["small_after_discard"] = small.pending
    small.send(can.Message(arbitration_id=0x50A, data=b"", is_extended_id=False))
    small.shutdown()  # flushes 0x50A
    out["small_stats"] = _stats(small)
    out["got3"] = [_recv(rx).arbitration_id for _ in range(9)]
    out["rx3"] = _stats(rx)
    # immediate mode: one datagram per send
    imm = BurstMulticastBus(GROUP, a.port)
    for i in range(3):
        imm.send(can.Message(arbitration_id=0x600 + i, data=b"", is_extended_id=False))
    out["imm_stats"] = _stats(imm)
    out["got4"] = [_recv(rx).arbitration_id for _ in range(3)]
    for b in (tx, rx, imm):
        b.shutdown()
    _out(out)


def cmd_blocked(a: argparse.Namespace) -> None:
    """A send while another thread is blocked in recv() on the same bus goes out at once."""
    bus = BurstMulticastBus(GROUP, a.port, burst=True)
    peer = BurstMulticastBus(GROUP, a.port)
    result: list = []
    t = threading.Thread(target=lambda: result.append(bus.recv(HANG_S)), daemon=True)
    t.start()
    t_end = time.monotonic() + HANG_S
    while bus.blocked_receivers == 0:
        if time.monotonic() > t_end:
            raise SystemExit("hang guard: receiver thread never blocked")
        time.sleep(0.001)
    sdo = can.Message(arbitration_id=0x601, data=bytes.fromhex("4000100000000000"),
                      is_extended_id=False)
    bus.send(sdo)
    out: dict = {"pending_after_send": bus.pending}
    got = _recv(peer)
    out["peer_got"] = _frame(got)
    # nothing for `bus` has been sent yet (its own datagram is dropped): the thread still waits
    out["still_blocked"] = t.is_alive() and not result
    peer.send(can.Message(arbitration_id=0x581, data=bytes.fromhex("4300100092010200"),
                          is_extended_id=False))
    t.join(HANG_S)
    out["thread_got"] = _frame(result[0]) if result and result[0] is not None else None
    out["stats"] = _stats(bus)
    bus.shutdown()
    peer.shutdown()
    _out(out)


def cmd_malformed(a: argparse.Namespace) -> None:
    """Malformed datagrams are counted and dropped; recv() never raises for them."""
    rx = BurstMulticastBus(GROUP, a.port)
    raw = _raw_sender()
    good_rec = (0x123, 2, b"\xAA\xBB")
    bad = [
        b"",  # empty datagram
        b"RB\x01",  # shorter than a header
        b"XX" + _datagram(7, 0, [good_rec])[2:],  # bad magic
        _datagram(7, 0, [good_rec])[:2] + b"\x02" + _datagram(7, 0, [good_rec])[3:],  # version
        _datagram(7, 0, [good_rec, good_rec])[:-1],  # length != 20 + 13 n
        HEADER.pack(b"RB", 1, 0, 7, 0, 2, 0) + RECORD.pack(*good_rec),  # count too high
        _datagram(7, 0, [(0x123, 9, b"\x00" * 8)]),  # DLC 9
        os.urandom(100),
    ]
    for d in bad:
        raw.sendto(d, (GROUP, a.port))
    raw.sendto(_datagram(8, 0, [good_rec]), (GROUP, a.port))
    m = _recv(rx)
    out = {"bad_sent": len(bad), "got": _frame(m), "stats": _stats(rx),
           "then": rx.recv(0.0) is None}
    raw.close()
    rx.shutdown()
    _out(out)


def cmd_nonblocking(a: argparse.Namespace) -> None:
    """recv(0) returns a frame queued behind dropped (own, malformed) datagrams."""
    bus = BurstMulticastBus(GROUP, a.port, burst=True, own_filter=False)  # (dropped after reading)
    foreign = BurstMulticastBus(GROUP, a.port)
    witness = BurstMulticastBus(GROUP, a.port)
    raw = _raw_sender()
    bus.send(can.Message(arbitration_id=0x111, data=b"\x01", is_extended_id=False))
    bus.flush()  # own datagram: queued at bus's socket, dropped by it
    raw.sendto(b"garbage", (GROUP, a.port))
    foreign.send(can.Message(arbitration_id=0x222, data=b"\x02", is_extended_id=False))
    # every member socket gets a datagram in the same kernel pass: once the witness has read
    # both frames, all three datagrams are queued at bus's socket too
    witness_got = [_recv(witness).arbitration_id for _ in range(2)]
    m = bus.recv(0.0)
    out = {"witness_got": witness_got, "got": None if m is None else m.arbitration_id,
           "stats": _stats(bus)}
    for b in (bus, foreign, witness):
        b.shutdown()
    raw.close()
    _out(out)


def cmd_gap(a: argparse.Namespace) -> None:
    """Sequence gaps per sender are counted; take_lost() returns and resets them."""
    rx = BurstMulticastBus(GROUP, a.port)
    raw = _raw_sender()
    plan = [  # (sender, seq)
        (0xA, 0), (0xA, 1), (0xA, 5), (0xA, 6), (0xA, 10),  # lost 3 + 3
        (0xA, 8),  # older than the last one: out of order, still delivered
        (0xB, 100),  # a new sender starts its count: no gap
        (0xC, 0xFFFFFFFF), (0xC, 0), (0xC, 2),  # wraps without a gap, then loses 1
    ]
    for i, (sender, seq) in enumerate(plan):
        raw.sendto(_datagram(sender, seq, [(0x100 + i, 1, bytes([i]))]), (GROUP, a.port))
    got = [_recv(rx).arbitration_id - 0x100 for _ in plan]
    out = {"got": got, "lost1": rx.take_lost(), "lost2": rx.take_lost(), "stats": _stats(rx)}
    raw.sendto(_datagram(0xB, 103, [(0x1FF, 0, b"")]), (GROUP, a.port))
    _recv(rx)
    out["lost3"] = rx.take_lost()
    out["stats_after"] = _stats(rx)
    raw.close()
    rx.shutdown()
    _out(out)


def cmd_roundtrip(a: argparse.Namespace) -> None:
    """Every id/flag/DLC combination crosses between two instances unchanged; bad frames
    are refused at send."""
    tx = BurstMulticastBus(GROUP, a.port)
    rx = BurstMulticastBus(GROUP, a.port)
    msgs = [
        can.Message(arbitration_id=0x000, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x00000000, data=b"\xFF", is_extended_id=True),
        can.Message(arbitration_id=0x1FFFFFFF, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=0, is_extended_id=False),
        can.Message(arbitration_id=0x456, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x1234567, is_remote_frame=True, dlc=3, is_extended_id=True),
        can.Message(is_error_frame=True, arbitration_id=0x40,
                    data=bytes([0, 0, 0, 0, 0, 0, 0, 0])),
        can.Message(is_error_frame=True, arbitration_id=0x04, is_extended_id=False,
                    data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])),
    ] + [can.Message(arbitration_id=0x180 + n, data=bytes(range(0xF0, 0xF0 + n)),
                     is_extended_id=False) for n in range(9)]
    for m in msgs:
        tx.send(m)
    got = [_recv(rx) for _ in msgs]
    out: dict = {"sent": [_frame(m) for m in msgs], "got": [_frame(m) for m in got],
                 "timestamps_ok": all(isinstance(m.timestamp, float) and m.timestamp > 0
                                      for m in got),
                 "data_types": sorted({type(m.data).__name__ for m in got})}
    refused = {}
    for name, m in {
        "fd": can.Message(arbitration_id=0x1, data=bytes(12), is_fd=True, is_extended_id=False),
        "nine_bytes": can.Message(arbitration_id=0x1, data=bytes(9), is_extended_id=False),
        "sff_too_big": can.Message(arbitration_id=0x800, data=b"", is_extended_id=False),
        "eff_too_big": can.Message(arbitration_id=0x20000000, data=b"", is_extended_id=True),
        "rtr_dlc_9": can.Message(arbitration_id=0x1, is_remote_frame=True, dlc=9,
                                 is_extended_id=False),
    }.items():
        try:
            tx.send(m)
            refused[name] = None
        except (ValueError, can.CanError) as exc:
            refused[name] = [type(exc).__name__, str(exc)]
    out["refused"] = refused
    out["tx"] = _stats(tx)
    out["nothing_more"] = rx.recv(0.2) is None
    tx.shutdown()
    rx.shutdown()
    _out(out)


def cmd_frames(a: argparse.Namespace) -> None:
    """recv_frames hands out, as plain records, the frames recv would (order, ids, flags, DLC,
    data); DriveCanBus.recv_frames turns them into (id, data) pairs and error frames into
    events, and frames put back come first for either kind of receive."""
    from drivers.burst import message_of, record_of
    from drivers.bus import DriveCanBus
    from drivers.spec import BusSpec

    tx = BurstMulticastBus(GROUP, a.port)
    rx = BurstMulticastBus(GROUP, a.port)
    msgs = [
        can.Message(arbitration_id=0x181, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1FFFFFFF, data=b"\x09", is_extended_id=True),
        can.Message(arbitration_id=0x456, is_remote_frame=True, dlc=5, is_extended_id=False),
        can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes(8)),
    ] + [can.Message(arbitration_id=0x280 + n, data=bytes(range(n)), is_extended_id=False)
         for n in range(9)]
    for m in msgs:
        tx.send(m)
    recs: list = []
    t_end = time.monotonic() + HANG_S
    while len(recs) < len(msgs) and time.monotonic() < t_end:
        recs += rx.recv_frames(1.0)
    out: dict = {"sent": [_frame(m) for m in msgs],
                 "records": [_frame(message_of(r, GROUP)) for r in recs],
                 "record_of_inverts": all(record_of(message_of(r, GROUP)) == r for r in recs),
                 "rx_flags": sorted({r[4] for r in recs}),
                 "nothing_more": rx.recv_frames(0.05) == []}
    rx.shutdown()
    drx = DriveCanBus(BusSpec("wheels", "rover_hil_burst", GROUP, port=a.port),
                      BurstMulticastBus(GROUP, a.port))
    for m in msgs:
        tx.send(m)
    pairs: list = []
    data_frames = [m for m in msgs if not m.is_error_frame]
    t_end = time.monotonic() + HANG_S
    while len(pairs) < len(data_frames) and time.monotonic() < t_end:
        pairs += drx.recv_frames(1.0)
    out["pairs"] = [[cob, data.hex(), type(data).__name__] for cob, data in pairs]
    out["events"] = [e.kind for e in drx.drain_events()]
    drx.unread_frames_front(pairs[3:])
    first = drx.recv(1.0)
    out["first_after_put_back"] = [first.arbitration_id, bytes(first.data).hex()]
    out["rest_after_put_back"] = [[c, d.hex()] for c, d in drx.recv_frames(1.0)]
    out["received"] = drx.stats.received
    tx.shutdown()
    drx.shutdown()
    _out(out)


def cmd_notifier(a: argparse.Namespace) -> None:
    """can.Notifier + can.BufferedReader (thread) and an asyncio Notifier (fileno) get
    every frame of multi-frame bursts."""
    rx = BurstMulticastBus(GROUP, a.port)
    tx = BurstMulticastBus(GROUP, a.port, burst=True)
    reader = can.BufferedReader()
    notifier = can.Notifier(rx, [reader], timeout=0.1)
    expected = []
    for burst in range(3):
        for i in range(20):
            aid = 0x100 + burst * 0x20 + i
            expected.append(aid)
            tx.send(can.Message(arbitration_id=aid, data=bytes([i]), is_extended_id=False))
        tx.flush()
    got = []
    for _ in expected:
        m = reader.get_message(HANG_S)
        if m is None:
            break
        got.append(m.arbitration_id)
    notifier.stop()
    out: dict = {"expected": expected, "thread_got": got}
    rx.shutdown()

    async def run_async() -> list[int]:
        arx = BurstMulticastBus(GROUP, a.port + 1)
        atx = BurstMulticastBus(GROUP, a.port + 1, burst=True)
        areader = can.AsyncBufferedReader()
        anotifier = can.Notifier(arx, [areader], loop=asyncio.get_running_loop())
        for i in range(20):
            atx.send(can.Message(arbitration_id=0x700 + i, data=b"", is_extended_id=False))
        atx.flush()
        agot = []
        try:
            for _ in range(20):
                m = await asyncio.wait_for(areader.get_message(), HANG_S)
                agot.append(m.arbitration_id)
        except asyncio.TimeoutError:
            pass
        anotifier.stop()
        arx.shutdown()
        atx.shutdown()
        return agot

    out["async_got"] = asyncio.run(run_async())
    tx.shutdown()
    _out(out)


def cmd_shutdown(a: argparse.Namespace) -> None:
    """shutdown() wakes a blocked receiver, is idempotent, and later use raises."""
    bus = BurstMulticastBus(GROUP, a.port, burst=True)
    result: list = []

    def wait() -> None:
        try:
            result.append(("ok", bus.recv(HANG_S)))
        except can.CanError as exc:
            result.append(("error", type(exc).__name__))

    t = threading.Thread(target=wait, daemon=True)
    t.start()
    t_end = time.monotonic() + HANG_S
    while bus.blocked_receivers == 0 and time.monotonic() < t_end:
        time.sleep(0.001)
    bus.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
    bus.shutdown()
    bus.shutdown()
    t.join(HANG_S)
    out: dict = {"woken": not t.is_alive(), "result": [result[0][0], repr(result[0][1])]
                 if result else None}
    for name, call in (("send", lambda: bus.send(can.Message(arbitration_id=1, data=b""))),
                       ("recv", lambda: bus.recv(0.0)), ("fileno", bus.fileno)):
        try:
            call()
            out[name] = None
        except can.CanError as exc:
            out[name] = type(exc).__name__
    with BurstMulticastBus(GROUP, a.port, burst=True) as ctx:
        ctx.send(can.Message(arbitration_id=0x2, data=b"", is_extended_id=False))
    out["ctx_stats"] = _stats(ctx)
    out["ctx_shut"] = ctx._is_shutdown
    _out(out)


def cmd_canbus(a: argparse.Namespace) -> None:
    """can.Bus(interface="rover_hil_burst", ...) through the can.interface entry point."""
    out: dict = {"registered": "rover_hil_burst" in can.interfaces.BACKENDS,
                 "backend": list(can.interfaces.BACKENDS.get("rover_hil_burst", ()))}
    a_bus = can.Bus(interface="rover_hil_burst", channel=GROUP, port=a.port, burst=True,
                    ignore_config=True)
    b_bus = can.Bus(interface="rover_hil_burst", channel=GROUP, port=a.port,
                    receive_own_messages=False, bitrate=1_000_000, fd=False, can_filters=[
                        {"can_id": 0x180, "can_mask": 0x780, "extended": False}])
    out["classes"] = [type(a_bus).__name__, type(b_bus).__name__]
    out["protocol"] = b_bus.protocol.name
    out["state"] = b_bus.state.name
    out["channel_info"] = b_bus.channel_info
    for aid in (0x181, 0x201, 0x182):
        a_bus.send(can.Message(arbitration_id=aid, data=b"\x01", is_extended_id=False))
    a_bus.flush()
    out["filtered_got"] = [_recv(b_bus).arbitration_id for _ in range(2)]
    out["configs"] = [dict(c) for c in can.detect_available_configs("rover_hil_burst")]
    a_bus.shutdown()
    b_bus.shutdown()
    _out(out)


def cmd_send_until(a: argparse.Namespace) -> None:
    """Feed a foreign tool (can.logger): send a frame every 50 ms until `needle` shows up in
    the tool's output file (a hang guard bounds it)."""
    bus = BurstMulticastBus(GROUP, a.port)
    path = Path(a.file)
    t_end = time.monotonic() + HANG_S
    sent = 0
    while time.monotonic() < t_end:
        bus.send(can.Message(arbitration_id=0x1A5, data=bytes.fromhex("DEADBEEF"),
                             is_extended_id=False))
        sent += 1
        if path.exists() and a.needle.lower() in path.read_text(errors="replace").lower():
            break
        time.sleep(0.05)
    seen = path.exists() and a.needle.lower() in path.read_text(errors="replace").lower()
    bus.shutdown()
    _out({"seen": seen, "sent": sent})


# --- costs (for the report, not asserted anywhere) ---------------------------------------------
def cmd_bench(a: argparse.Namespace) -> None:
    """Costs per control cycle (18 frames sent, 30 received) of this interface vs python-can's
    udp_multicast, in us, best of 7 runs of ``--rounds`` cycles. Receivers are drained outside
    the timed sections; receive timings start with all datagrams already queued."""
    from can.interfaces.udp_multicast import UdpMulticastBus

    n = a.rounds
    tx_frames = [can.Message(arbitration_id=0x201 + i, data=bytes(range(6)), is_extended_id=False)
                 for i in range(18)]
    rx_frames = [can.Message(arbitration_id=0x181 + i, data=bytes(range(8)), is_extended_id=False)
                 for i in range(30)]
    res: dict = {"rounds": n}

    def drain(*buses: can.BusABC) -> None:
        for bus in buses:
            while bus.recv(0.01) is not None:
                pass

    def best(setup, timed, runs: int = 7) -> float:
        vals = []
        for _ in range(runs):
            setup()
            t0 = time.perf_counter()
            timed()
            vals.append(time.perf_counter() - t0)
        return min(vals) / n * 1e6

    def recv_n(bus: can.BusABC, count: int) -> None:
        for _ in range(count):
            if bus.recv(1.0) is None:
                raise SystemExit(f"bench: frames lost on {bus}")

    # --- rover_hil_burst
    tx = BurstMulticastBus(GROUP, a.port, burst=True)
    rx = BurstMulticastBus(GROUP, a.port, rcvbuf_bytes=64 << 20)

    def burst_send(frames: list[can.Message]) -> None:
        for _ in range(n):
            for m in frames:
                tx.send(m)
            tx.flush()

    res["burst_send_18"] = best(lambda: drain(rx, tx), lambda: burst_send(tx_frames))
    res["burst_recv_30"] = best(lambda: (drain(rx, tx), burst_send(rx_frames)),
                                lambda: recv_n(rx, 30 * n))
    res["burst_own_drop_1"] = best(lambda: (drain(rx, tx), burst_send(tx_frames)),
                                   lambda: tx.recv(0.0))  # drops n own datagrams
    res["burst_rx_lost"] = rx.stats.datagrams_lost
    tx.shutdown()
    rx.shutdown()

    # --- python-can udp_multicast (its receive buffers enlarged so nothing is dropped)
    utx = UdpMulticastBus(channel=GROUP, port=a.port + 1, hop_limit=0, fd=False)
    urx = UdpMulticastBus(channel=GROUP, port=a.port + 1, hop_limit=0, fd=False)
    for b in (utx, urx):
        b._multicast._socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)

    def udp_send(frames: list[can.Message]) -> None:
        for _ in range(n):
            for m in frames:
                utx.send(m)

    res["udp_send_18"] = best(lambda: drain(urx, utx), lambda: udp_send(tx_frames))
    res["udp_recv_30"] = best(lambda: (drain(urx, utx), udp_send(rx_frames)),
                              lambda: recv_n(urx, 30 * n))
    # udp_multicast hands a bus its own frames back: the sender reads and filters 18 a cycle
    res["udp_echo_18"] = best(lambda: (drain(urx, utx), udp_send(tx_frames)),
                              lambda: recv_n(utx, 18 * n))
    utx.shutdown()
    urx.shutdown()
    res["udp_cycle"] = res["udp_send_18"] + res["udp_recv_30"] + res["udp_echo_18"]
    res["burst_cycle"] = res["burst_send_18"] + res["burst_recv_30"] + res["burst_own_drop_1"]
    _out({k: round(v, 2) if isinstance(v, float) else v for k, v in res.items()})


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario")
    p.add_argument("--port", type=int, default=43180)
    p.add_argument("--cycles", type=int, default=200)
    p.add_argument("--rounds", type=int, default=2000)
    p.add_argument("--file", default="")
    p.add_argument("--needle", default="")
    a = p.parse_args(argv)
    fn = globals().get("cmd_" + a.scenario.replace("-", "_"))
    if fn is None:
        p.error(f"unknown scenario {a.scenario!r}")
    fn(a)


if __name__ == "__main__":
    main()
