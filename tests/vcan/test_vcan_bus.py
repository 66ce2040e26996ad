"""The bus layer (drivers.bus) on real SocketCAN sockets: vcan0/vcan1 (marker ``vcan``).

What the ``virtual`` and ``udp_multicast`` stand-ins cannot show: the kernel's own-frame
handling (``local_loopback`` / ``receive_own_messages``), its receive filters, error frames
through ``CAN_RAW_ERR_FILTER``, two interfaces that are separate buses, and a send on an
interface that is down. Lock-step only: every assertion is about frames, none about time.
"""

from __future__ import annotations

import subprocess

import can
import pytest

from drivers.bus import open_bus, open_raw_bus, socketcan_available
from drivers.errors import BusOpenError
from drivers.spec import BusSpec

pytestmark = pytest.mark.vcan

T = 10.0  # receive timeout [s]: generous, the VM is slow (a frame that comes comes at once)


def sc(name: str, channel: str = "vcan0", *, own: bool = False) -> BusSpec:
    return BusSpec(name, "socketcan", channel, receive_own_messages=own)


def test_socketcan_available_probe():
    assert socketcan_available("vcan0") and socketcan_available("vcan1")
    assert not socketcan_available("vcan9")


def test_open_a_missing_interface_is_a_typed_error():
    with pytest.raises(BusOpenError, match="socketcan.*vcan9"):
        open_bus(sc("x", "vcan9"))


def test_lockstep_send_receive_keeps_every_frame_in_order_and_never_returns_own_frames():
    """1000 frames each way in lock-step: all arrive, equal and in order; a socket never
    receives what it sent (receive_own_messages=False), the other socket does (local loopback)."""
    with open_bus(sc("a")) as a, open_bus(sc("b")) as b:
        for i in range(1000):
            cob, data = 0x181 + i % 8, i.to_bytes(2, "little") + bytes([i % 7] * (i % 7))
            assert a.send_frame(cob, data)
            m = b.recv(T)
            assert m is not None and (m.arbitration_id, bytes(m.data)) == (cob, data)
            assert not m.is_extended_id and not m.is_remote_frame and not m.is_fd
            assert b.send_frame(0x201 + i % 8, data[::-1])
            m = a.recv(T)
            assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x201 + i % 8, data[::-1])
        assert a.recv(0.2) is None and b.recv(0.2) is None  # no echo of one's own frames
        assert a.stats.sent == b.stats.sent == 1000
        assert a.stats.received == b.stats.received == 1000
        assert a.stats.echoes_dropped == b.stats.echoes_dropped == 0  # (the kernel filters them)
        assert a.drain_events() == () and b.drain_events() == ()


def test_a_batch_is_received_whole_and_in_order():
    with open_bus(sc("a")) as a, open_bus(sc("b")) as b:
        frames = [(0x180 + n, bytes([n] * 8)) for n in range(1, 65)]
        assert a.send_frames(frames) == [True] * len(frames)
        got: list[can.Message] = []
        while len(got) < len(frames):
            batch = b.recv_batch(T)
            assert batch, f"only {len(got)} of {len(frames)} frames arrived"
            got += batch
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames


def test_receive_own_messages_gives_a_socket_its_own_frames_back():
    with open_bus(sc("own", own=True)) as a, open_bus(sc("other")) as b:
        assert a.send_frame(0x77F, b"\x05")
        mine = a.recv(T)
        assert mine is not None and (mine.arbitration_id, bytes(mine.data)) == (0x77F, b"\x05")
        theirs = b.recv(T)
        assert theirs is not None and (theirs.arbitration_id, bytes(theirs.data)) == (0x77F, b"\x05")
        assert a.recv(0.2) is None and b.recv(0.2) is None  # once each


def test_vcan0_and_vcan1_are_separate_buses():
    with open_bus(sc("w0")) as w0, open_bus(sc("r0")) as r0, \
            open_bus(sc("w1", "vcan1")) as w1, open_bus(sc("r1", "vcan1")) as r1:
        assert w0.send_frame(0x080, b"")
        assert w1.send_frame(0x081, b"\x01")
        m0, m1 = r0.recv(T), r1.recv(T)
        assert m0 is not None and m0.arbitration_id == 0x080 and m0.channel == "vcan0"
        assert m1 is not None and m1.arbitration_id == 0x081 and m1.channel == "vcan1"
        assert r0.recv(0.2) is None and r1.recv(0.2) is None


def test_kernel_receive_filters():
    """python-can's filters on socketcan are the kernel's (CAN_RAW_FILTER): only matching
    COB-IDs reach the socket; the bus layer itself opens with none (every frame)."""
    with open_bus(sc("tx")) as tx, open_bus(sc("rx")) as rx, open_bus(sc("all")) as everything:
        rx.raw.set_filters([{"can_id": 0x180, "can_mask": 0x780, "extended": False}])  # TPDO1s
        sent = [(0x181, b"\x01"), (0x281, b"\x02"), (0x182, b"\x03"), (0x080, b""), (0x18F, b"\x04")]
        for cob, data in sent:
            assert tx.send_frame(cob, data)
        got = []
        while (m := rx.recv(1.0)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
        assert got == [(0x181, b"\x01"), (0x182, b"\x03"), (0x18F, b"\x04")]
        alls = [everything.recv(T) for _ in sent]
        assert [(m.arbitration_id, bytes(m.data)) for m in alls if m is not None] == sent


def _send_error_frame(raw: can.BusABC, cls: int, data: bytes) -> None:
    try:
        raw.send(can.Message(arbitration_id=cls, data=data, is_error_frame=True, is_extended_id=False))
    except (can.CanError, OSError) as exc:  # pragma: no cover - depends on the kernel
        pytest.skip(f"this kernel's vcan does not carry error frames sent from user space: {exc!r}")


def test_error_frames_become_events_and_bus_off_ends_receiving():
    """vcan has no controller, but it carries error frames another socket sends: the bus layer
    (ignore_rx_error_frames=False) turns them into typed events, never into data frames."""
    raw = open_raw_bus(sc("errors"))
    try:
        with open_bus(sc("rx")) as rx:
            _send_error_frame(raw, 0x04, bytes([0, 0x10, 0, 0, 0, 0, 0, 0]))  # controller: rx passive
            _send_error_frame(raw, 0x08, bytes(8))  # protocol violation
            raw.send(can.Message(arbitration_id=0x181, data=b"\x11", is_extended_id=False))
            m = rx.recv(T)
            assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x181, b"\x11")
            assert [e.kind for e in rx.drain_events()] == ["error_passive", "error_frame"]
            assert rx.stats.error_frames == 2 and not rx.bus_off
            _send_error_frame(raw, 0x40, bytes(8))  # bus off
            assert rx.recv(T) is None  # returns at once: nothing more will come
            assert rx.bus_off and [e.kind for e in rx.drain_events()] == ["bus_off"]
    finally:
        raw.shutdown()


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", "link", "set", *args], capture_output=True, text=True, timeout=30,
                          check=False)


def test_send_on_an_interface_that_is_down_is_an_event_not_an_exception():
    with open_bus(sc("tx", "vcan1")) as tx, open_bus(sc("rx", "vcan1")) as rx:
        r = _ip("vcan1", "down")
        if r.returncode != 0:
            pytest.skip(f"cannot set vcan1 down here (needs root): {r.stderr.strip()}")
        try:
            assert tx.send_frame(0x201, b"\x00") is False
            events = tx.drain_events()
            assert [e.kind for e in events] == ["send_failed"] and events[0].arbitration_id == 0x201
            assert tx.stats.send_failed == 1
        finally:
            assert _ip("vcan1", "up").returncode == 0
        assert tx.send_frame(0x202, b"\x01")  # the same socket works again once it is up
        m = rx.recv(T)
        assert m is not None and m.arbitration_id == 0x202
