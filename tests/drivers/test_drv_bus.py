"""Bus layer over real python-can virtual buses (udp_multicast: see test_drv_udp.py)."""

from __future__ import annotations

import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.bus import classify_error_frame, open_bus
from drivers.demo import wheels_actuators
from drivers.fake import EDS_DIR
from drivers.master import DriveBus
from drivers.spec import BusSpec


@pytest.fixture
def spec():
    return BusSpec("wheels", "virtual", f"bus-{uuid.uuid4().hex}")


def test_send_recv_and_stats(spec):
    with open_bus(spec) as a, open_bus(spec) as b:
        assert a.send_frame(0x203, bytes.fromhex("0F00FA00"))
        m = b.recv(1.0)
        assert m.arbitration_id == 0x203 and bytes(m.data) == bytes.fromhex("0F00FA00")
        assert a.recv(0.01) is None  # receive_own_messages=False
        assert a.stats.sent == 1 and b.stats.received == 1


def test_a_batch_keeps_order_and_what_is_put_back_comes_first(spec):
    """recv_batch hands out what has arrived, in order; unread_front puts the unused rest back
    ahead of everything else, so taking frames in batches changes no frame's order."""
    with open_bus(spec) as a, open_bus(spec) as b:
        assert b.recv_batch(0.0) == []
        for i in range(5):
            assert a.send_frame(0x181 + i, bytes([i]))
        got = []
        while len(got) < 5:
            got += b.recv_batch(1.0)
        assert [m.arbitration_id for m in got] == [0x181, 0x182, 0x183, 0x184, 0x185]
        assert b.stats.received == 5
        b.unread_front(got[2:])
        assert b.stats.received == 2
        assert a.send_frame(0x190, b"")
        assert b.recv(1.0).arbitration_id == 0x183  # what was put back comes first ...
        rest = b.recv_batch(1.0)
        while not any(m.arbitration_id == 0x190 for m in rest):
            rest += b.recv_batch(1.0)
        assert [m.arbitration_id for m in rest] == [0x184, 0x185, 0x190]  # ... then the new frame
        assert b.stats.received == 6


def test_frames_as_pairs_keep_order_and_what_is_put_back_comes_first(spec):
    """recv_frames (an interface without the hook: from recv_batch) hands out (id, bytes)
    pairs in order; unread_frames_front puts the rest back ahead of everything, for recv,
    recv_batch and recv_frames alike."""
    with open_bus(spec) as a, open_bus(spec) as b:
        assert b.recv_frames(0.0) == []
        for i in range(5):
            assert a.send_frame(0x181 + i, bytes([i, 0xAA]))
        got: list[tuple[int, bytes]] = []
        while len(got) < 5:
            got += b.recv_frames(1.0)
        assert got == [(0x181 + i, bytes([i, 0xAA])) for i in range(5)]
        assert {type(d) for _, d in got} == {bytes} and b.stats.received == 5
        b.unread_frames_front(got[1:])
        assert b.stats.received == 1
        assert a.send_frame(0x190, b"\x01")
        m = b.recv(1.0)
        assert (m.arbitration_id, bytes(m.data)) == got[1]  # put back: first, also for recv
        assert [(x.arbitration_id, bytes(x.data)) for x in b.recv_batch(1.0)] == got[2:]
        rest = b.recv_frames(1.0)
        while not rest:
            rest = b.recv_frames(1.0)
        assert rest == [(0x190, b"\x01")] and b.stats.received == 6


def test_env_and_canrc_are_ignored(spec, monkeypatch, tmp_path):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "239.0.0.1")
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can9\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    with open_bus(spec) as a:
        assert isinstance(a.raw, VirtualBus)
        assert a.raw.channel_id == spec.channel
        assert a.raw.receive_own_messages is False
        assert a.raw.preserve_timestamps is False


@pytest.mark.parametrize("cls, data, kind", [
    (0x40, bytes(8), "bus_off"),
    (0x04, bytes([0, 0x10, 0, 0, 0, 0, 0, 0]), "error_passive"),
    (0x04, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]), "error_passive"),
    (0x04, bytes([0, 0x04, 0, 0, 0, 0, 0, 0]), "error_frame"),  # warning only
    (0x08, bytes(8), "error_frame"),
])
def test_error_frames_become_events(spec, cls, data, kind):
    msg = can.Message(arbitration_id=cls, data=data, is_error_frame=True, is_extended_id=False)
    assert classify_error_frame(msg) == kind
    with open_bus(spec) as a, open_bus(spec) as b:
        a.send(msg)
        a.send_frame(0x181, bytes(8))
        if kind == "bus_off":  # bus off: recv returns at once so the caller sees it
            assert b.recv(1.0) is None and b.bus_off
        got = b.recv(1.0)
        assert got.arbitration_id == 0x181  # error frame skipped, data frame delivered
        ev = b.drain_events()
        assert [e.kind for e in ev] == [kind] and ev[0].bus == "wheels"
        assert b.stats.error_frames == 1
        assert b.drain_events() == ()


def test_send_failure_is_a_value_not_an_exception(spec):
    bus = open_bus(spec)
    bus.raw.shutdown()  # underlying bus broken under us: python-can raises CanOperationError
    assert bus.send_frame(0x080, b"") is False
    ev = bus.drain_events()
    assert ev[0].kind == "send_failed" and "CanOperationError" in ev[0].detail
    assert bus.recv(0.02) is None
    assert [e.kind for e in bus.drain_events()][:1] == ["recv_failed"]
    bus.shutdown()
    bus.shutdown()  # idempotent
    assert bus.send_frame(0x080, b"") is False


def test_master_exchange_survives_a_dead_bus(spec):
    bus = open_bus(spec)
    with DriveBus(spec, wheels_actuators()[:2], EDS_DIR, bus=bus,
                  receive_timeout_s=0.01) as m:
        bus.raw.shutdown()
        s = m.exchange({})
        assert not s.complete
        kinds = {e.kind for e in s.events}
        assert {"send_failed", "recv_failed"} <= kinds
        assert all(not fb.fresh for fb in s.nodes.values())
    bus.shutdown()


def test_drivers_never_import_rover_hil_or_sim_backend():
    import subprocess
    import sys

    code = ("import sys, drivers.master, drivers.drive, drivers.fake, drivers.load, "
            "drivers.bus, drivers.codec; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rover_hil', 'sim_backend')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_message_put_back_over_pairs_keeps_its_place(spec):
    """recv() of a pair that was put back, then unread_front of that message: it comes first
    again, ahead of the pairs still unread (one order, whichever receive a caller uses)."""
    with open_bus(spec) as a, open_bus(spec) as b:
        for i in range(3):
            assert a.send_frame(0x181 + i, bytes([i]))
        got: list[tuple[int, bytes]] = []
        while len(got) < 3:
            got += b.recv_frames(1.0)
        b.unread_frames_front(got)
        m = b.recv(1.0)
        assert (m.arbitration_id, bytes(m.data)) == got[0] and m.channel == spec.channel
        b.unread_front([m])
        assert b.recv_frames(1.0) == got
