"""Master (DriveBus) against the drive side (FakeDrives) over python-can ``virtual`` buses."""

from __future__ import annotations

import time
import uuid

import can
import pytest

from drivers import codec
from drivers.bus import open_bus
from drivers.cia402 import Cia402State
from drivers.demo import arm_actuators, wheels_actuators
from drivers.drive import EMCY_HEARTBEAT_ERROR
from drivers.errors import DriveStartupError
from drivers.fake import EDS_DIR, FakeDrives
from drivers.master import HEARTBEAT_CONSUMER_MS, DriveBus, NodeCommand
from drivers.spec import BusSpec

OE = Cia402State.OPERATION_ENABLED


@pytest.fixture
def vspec():
    return BusSpec("wheels", "virtual", f"test-{uuid.uuid4().hex}")


def _rig(vspec, consumer_ms: int, lockstep_period_ns: int | None = None):
    drive_bus = open_bus(vspec)
    fake = FakeDrives(drive_bus, wheels_actuators(), lockstep_period_ns=lockstep_period_ns).start()
    master = DriveBus(vspec, wheels_actuators(), EDS_DIR, heartbeat_timeout_ms=60,
                      receive_timeout_s=0.05, enable_step_timeout_s=1.0,
                      master_heartbeat_consumer_ms=consumer_ms, lockstep_period_ns=lockstep_period_ns)
    master.configure()
    master.enable()
    return master, fake, drive_bus


LOCKSTEP_NS = 4_000_000


@pytest.fixture
def rig(vspec):
    """Configured + enabled master on the wheels set, fake drives in a thread, both in lock-step
    at 4 ms (SYNC counts are the clock; every answer ends with the drives' TIME frame): what the
    master sees does not depend on how a shared machine schedules the two threads."""
    master, fake, drive_bus = _rig(vspec, HEARTBEAT_CONSUMER_MS, lockstep_period_ns=LOCKSTEP_NS)
    yield master, fake, vspec
    master.close()
    fake.stop()
    drive_bus.shutdown()


@pytest.fixture
def wall_rig(vspec):
    """The rig on the wall clock (the rover's mode). The drives wait 1 s for the master's
    heartbeat: these tests are not about the watchdog, and a shared machine stalls a thread for
    tens of ms now and then (with the 50 ms default a stall during the enable sequence faults a
    drive halfway through it). Tests on it assert nothing a stall can change."""
    master, fake, drive_bus = _rig(vspec, 1000)
    yield master, fake, vspec
    master.close()
    fake.stop()
    drive_bus.shutdown()


@pytest.fixture
def watchdog_rig(vspec):
    """The wall-clock rig with the default 50 ms master-heartbeat consumer time (the watchdog's test)."""
    master, fake, drive_bus = _rig(vspec, HEARTBEAT_CONSUMER_MS)
    yield master, fake, vspec
    master.close()
    fake.stop()
    drive_bus.shutdown()


def _wait_until(cond, timeout_s: float = 5.0) -> float:
    """Poll ``cond`` until true; the wall-clock seconds it took (a bound of seconds, not a figure)."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"not within {timeout_s} s")
        time.sleep(0.001)
    return time.monotonic() - t0


def test_configure_writes_and_reads_back(rig):
    master, fake, _ = rig
    for n in fake.nodes:
        assert n.operational
        assert n.get(0x6060) == n.spec.mode_code
        assert n.get(0x1017) == 20
        assert n.get(0x1016, 1) == (0x7F << 16) | master.master_heartbeat_consumer_ms == (0x7F << 16) | 50
        assert n.get(0x6007) == 3
        assert n.get(0x1801, 2) == n.spec.tpdo2_every
        assert n.get(0x1600, 2) == (0x60710010 if n.spec.mode == "cst" else 0x607A0020)
        assert n.get(0x1800, 1) == 0x180 + n.node_id


def test_torque_gated_until_two_enabled_syncs_and_armed(rig):
    master, fake, _ = rig
    cmd = {1: NodeCommand(torque_nm=2.5), 5: NodeCommand(position_rad=0.7)}
    s0 = master.exchange(cmd)  # streak after enable() is 1: still zero torque
    assert fake.nodes[0].command.torque_nm == 0.0
    s1 = master.exchange(cmd)
    assert fake.nodes[0].command.torque_nm == pytest.approx(2.5)
    assert fake.nodes[4].command.position_rad == pytest.approx(0.7, abs=1e-4)
    assert s0.complete and s1.complete
    assert s1.nodes[1].torque_nm == pytest.approx(2.5) and s1.nodes[1].fresh
    assert s1.nodes[5].position_rad == pytest.approx(0.7, abs=1e-4)
    master.exchange(cmd, armed=False)
    assert fake.nodes[0].command.torque_nm == 0.0
    # frames of one exchange: RPDOs, SYNC, master heartbeat, then the answers
    ids = [f.id for f in s1.frames if f.dir == "tx"]
    assert ids == [0x201, 0x202, 0x203, 0x204, 0x205, 0x206, 0x207, 0x208, 0x080, 0x77F]
    rx = [f.id for f in s1.frames if f.dir == "rx"]
    assert {0x181 + i for i in range(8)} <= set(rx)
    assert all(f.t_ns <= g.t_ns for f, g in zip(s1.frames, s1.frames[1:], strict=False))


def test_out_of_range_commands_clamped_and_counted(rig):
    master, fake, _ = rig
    before = master.clamps.count
    for _ in range(3):
        master.exchange({2: NodeCommand(torque_nm=1e9), 6: NodeCommand(position_rad=-99.0)})
    assert fake.nodes[1].command.torque_nm == pytest.approx(30.0)  # 3000 permille
    assert fake.nodes[5].command.position_rad == pytest.approx(-3.0, abs=1e-4)
    assert master.clamps.count - before >= 4


def test_many_cycles_no_lost_or_misordered_snapshot(rig):
    """10 000 lock-step exchanges: every snapshot complete, fresh, enabled, in order. (On the
    wall clock a stall of the machine longer than the window makes a snapshot late -- correctly
    reported, but luck: the wall-clock path is the next test's.)"""
    master, _, _ = rig
    cycles = []
    incomplete = 0
    q = 0.0
    for k in range(10_000):
        q = 0.0001 * (k % 1000)
        s = master.exchange({5: NodeCommand(position_rad=q)})
        cycles.append(s.cycle)
        incomplete += not s.complete
        assert all(fb.fresh and fb.state is OE and not fb.stale for fb in s.nodes.values())
        assert s.dropped_frames == 0
    assert cycles == list(range(cycles[0], cycles[0] + 10_000))
    assert incomplete == 0
    assert s.nodes[5].position_rad == pytest.approx(q, abs=1e-4)


def test_wall_clock_cycles_numbered_in_order_whatever_arrives_late(wall_rig):
    """On the wall clock: 2000 exchanges are numbered without gaps and nothing is dropped; a
    snapshot that missed its window (a stall of the machine) says so (not complete, not fresh),
    and an exchange given a window of seconds is complete and reports the last command."""
    master, _, _ = wall_rig
    cycles = []
    for k in range(2000):
        s = master.exchange({5: NodeCommand(position_rad=0.0001 * (k % 1000))})
        cycles.append(s.cycle)
        assert s.dropped_frames == 0
        assert not s.complete or all(fb.fresh for fb in s.nodes.values())
    assert cycles == list(range(cycles[0], cycles[0] + 2000))
    s = master.exchange({5: NodeCommand(position_rad=0.05)}, deadline_ns=time.monotonic_ns() + 5_000_000_000)
    assert s.complete and s.nodes[5].position_rad == pytest.approx(0.05, abs=1e-4)


def test_fault_emcy_and_fault_reset(rig):
    master, fake, _ = rig
    master.exchange({})
    fake.inject_fault(3, 0x2310)  # in the answer to the next SYNC
    s = master.exchange({})
    emcy = [e for e in s.events if e.kind == "emcy"]
    assert emcy and emcy[0].node_id == 3 and emcy[0].emcy.error_code == 0x2310
    assert s.nodes[3].state is Cia402State.FAULT
    assert s.nodes[3].error_code == 0x2310
    master.fault_reset(3)
    s1 = master.exchange({})
    assert s1.nodes[3].state is Cia402State.SWITCH_ON_DISABLED
    s2 = master.exchange({})
    resets = [e for e in s1.events + s2.events if e.kind == "emcy" and e.emcy.error_code == 0]
    assert [e.node_id for e in resets] == [3]
    master.enable()
    s = master.exchange({})
    assert all(fb.state is OE for fb in s.nodes.values())


def test_quick_stop_and_disable(rig):
    master, fake, _ = rig
    master.quick_stop()
    s = master.exchange({1: NodeCommand(torque_nm=1.0)})
    assert s.nodes[1].state in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED)
    assert fake.nodes[0].command.torque_nm == 0.0
    master.enable()
    master.disable()
    s = master.exchange({})
    assert all(fb.state is Cia402State.READY_TO_SWITCH_ON for fb in s.nodes.values())


def test_silent_node_goes_stale_in_time(rig):
    """Node 4 stops answering SYNC: its feedback ages one cycle per SYNC and is stale from the
    first SYNC more than ``heartbeat_timeout_ms`` (60 ms = 15 periods of 4 ms) after its last
    TPDO1; the other nodes stay fresh; the window closes on the drives' TIME frame, not a timeout."""
    master, fake, _ = rig
    last = master.exchange({})
    assert last.nodes[4].fresh
    fake.silent = {4}
    snaps = [master.exchange({}) for _ in range(20)]
    assert [s.nodes[4].age_cycles for s in snaps] == list(range(1, 21))
    assert [s.nodes[4].stale for s in snaps] == [False] * 15 + [True] * 5
    assert not any(s.complete or s.nodes[4].fresh for s in snaps)
    assert all(fb.fresh and not fb.stale for s in snaps for n, fb in s.nodes.items() if n != 4)
    assert not any(e.kind == "hang" for s in snaps for e in s.events)


def test_bad_frames_counted_and_dropped(rig):
    master, _, vspec = rig
    s = master.exchange({})
    pos = s.nodes[1].position_rad
    with can.Bus(interface="virtual", channel=vspec.channel, receive_own_messages=False) as evil:
        for cob, data in [(0x181, b"\x37\x02\x40"),  # TPDO1 wrong DLC
                          (0x18A, bytes(8)),  # unknown node 10
                          (0x7F0, b"garbage!"),  # unknown COB-ID
                          (0x281, bytes(3))]:  # TPDO2 wrong DLC
            evil.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        evil.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8),
                              is_extended_id=False))
        s = master.exchange({})
    assert s.dropped_frames == 4
    kinds = [e.kind for e in s.events]
    assert kinds.count("bad_frame") == 4 and "bus_off" in kinds
    assert s.nodes[1].position_rad == pytest.approx(pos, abs=1e-3)


def test_master_silence_trips_drive_watchdog(watchdog_rig):
    master, fake, _ = watchdog_rig
    master.exchange({1: NodeCommand(torque_nm=1.0)})
    master.exchange({1: NodeCommand(torque_nm=1.0)})
    assert fake.nodes[0].command.torque_nm == pytest.approx(1.0)
    t_last_hb = time.monotonic()  # the loop "hangs" from here: no SYNC, no heartbeat
    tripped = _wait_until(lambda: all(n.command.fault for n in fake.nodes))
    assert time.monotonic() - t_last_hb >= 0.050  # never before the consumer time
    assert tripped < 5.0
    for n in fake.nodes:
        assert n.command.fault and n.command.reaction == "quick_stop"
        assert n.command.torque_nm == 0.0
    s = master.exchange({})
    emcy = {e.node_id: e.emcy.error_code for e in s.events if e.kind == "emcy"}
    assert emcy == {n: EMCY_HEARTBEAT_ERROR for n in range(1, 9)}
    assert all(fb.state is Cia402State.FAULT for fb in s.nodes.values())
    master.fault_reset()
    master.exchange({})
    master.enable()
    assert all(not n.command.fault and n.command.reaction == "none" for n in fake.nodes)


def test_configure_absent_node_raises_naming_node_and_object(vspec):
    with DriveBus(vspec, arm_actuators()[:1], EDS_DIR, sdo_timeout_s=0.05) as m:
        with pytest.raises(DriveStartupError, match=r"node 1 \(arm_j1\).*0x6060"):
            m.configure()


def test_enable_timeout_names_node(vspec):
    """Lock-step: the enable step's 0.1 s is 25 SYNCs, so only the silent node is named."""
    drive_bus = open_bus(vspec)
    fake = FakeDrives(drive_bus, wheels_actuators()[:2], lockstep_period_ns=LOCKSTEP_NS).start()
    try:
        with DriveBus(vspec, wheels_actuators()[:2], EDS_DIR, enable_step_timeout_s=0.1,
                      lockstep_period_ns=LOCKSTEP_NS) as m:
            m.configure()
            fake.silent = {2}
            with pytest.raises(DriveStartupError, match=r"node\(s\) \[2\] sent no TPDO1"):
                m.enable()
    finally:
        fake.stop()
        drive_bus.shutdown()


def test_exchange_after_close_is_misuse(vspec):
    m = DriveBus(vspec, arm_actuators(), EDS_DIR)
    m.close()
    m.close()
    with pytest.raises(Exception, match="close"):
        m.exchange({})


def test_late_frames_are_not_fresh(wall_rig):
    master, fake, vspec = wall_rig
    # answer the next SYNC only after the master's deadline
    s = master.exchange({}, deadline_ns=time.monotonic_ns())  # deadline already passed
    assert not s.complete
    assert not any(fb.fresh for fb in s.nodes.values())
    s = master.exchange({}, deadline_ns=time.monotonic_ns() + 5_000_000_000)
    assert s.complete
    assert sum(e.kind == "late_frame" for e in s.events) >= 8
    assert codec.COB_TPDO1 + 1 in [f.id for f in s.frames if f.dir == "rx"]


def test_previous_sync_feedback_never_waits_and_uses_last_periods_answers(vspec):
    """feedback="previous_sync": the TPDOs that answered SYNC k-1 (arrived during the period) are the
    fresh feedback of exchange k; the exchange does not wait for the answers to its own SYNC."""
    drive_bus = open_bus(vspec)
    fake = FakeDrives(drive_bus, wheels_actuators()).start()
    master = DriveBus(vspec, wheels_actuators(), EDS_DIR, heartbeat_timeout_ms=500,
                      receive_timeout_s=0.05, enable_step_timeout_s=1.0,
                      master_heartbeat_consumer_ms=1000)  # (a stall must not fault a drive here)
    try:
        master.configure()
        master.enable()
        master.close()  # release the bus object; reopen the master in previous-SYNC mode
        master = DriveBus(vspec, wheels_actuators(), EDS_DIR, heartbeat_timeout_ms=30_000,
                          receive_timeout_s=30.0, feedback="previous_sync", bus=None)
        answered = fake.syncs
        first = master.exchange({})
        assert not first.complete  # nothing answered a SYNC before the first one
        for _ in range(20):
            answered += 1
            _wait_until(lambda n=answered: fake.syncs >= n)  # the "period": the drives answer meanwhile
            s = master.exchange({})
            assert s.complete and all(fb.fresh for fb in s.nodes.values())
            assert not any(e.kind == "late_frame" for e in s.events)
        fake.stop()  # nobody answers any more: the exchange still does not wait its 30 s window
        t0 = time.monotonic_ns()
        master.exchange({})
        assert time.monotonic_ns() - t0 < 10e9
        with pytest.raises(Exception, match="feedback"):
            DriveBus(vspec, wheels_actuators(), EDS_DIR, feedback="sometimes")
    finally:
        master.close()
        fake.stop()
        drive_bus.shutdown()


def test_a_flood_faster_than_the_drain_does_not_hold_the_sync_back(wall_rig):
    """Wall clock: 50 000 junk frames wait when the exchange begins (more than any real bus
    carries in a second): they are read for DRAIN_MAX_NS at most, an ``overload`` event says so,
    the SYNC goes out, the rest is read later, every junk frame is counted as dropped, and the
    exchanges end instead of draining for ever (they once did, under a flood the loop could not
    keep up with). In lock-step the bound is the hang guard of seconds."""
    master, _, vspec = wall_rig
    master.exchange({}, deadline_ns=time.monotonic_ns() + 5_000_000_000)
    with can.Bus(interface="virtual", channel=vspec.channel, receive_own_messages=False) as evil:
        for _ in range(50_000):
            evil.send(can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False))
    s = master.exchange({})
    assert [e.kind for e in s.events].count("overload") == 1
    assert [f.id for f in s.frames if f.dir == "tx"].count(codec.COB_SYNC) == 1  # the SYNC went out
    assert 0 < next(i for i, f in enumerate(s.frames) if f.dir == "tx") < 50_000  # read before it
    dropped = s.dropped_frames
    for _ in range(200):
        if dropped >= 50_000:
            break
        s = master.exchange({})
        dropped += s.dropped_frames
    assert dropped == 50_000
    s = master.exchange({}, deadline_ns=time.monotonic_ns() + 5_000_000_000)
    assert s.complete and not any(e.kind == "overload" for e in s.events)


def test_a_second_master_on_the_bus_is_named_by_the_running_master(rig):
    """A frame only a master sends (an RPDO to a node we do not drive, a SYNC) from another
    participant: the next snapshot carries one ``second_master`` event per frame naming the bus,
    its channel and what was sent; the frame itself is dropped."""
    master, _fake, vspec = rig
    other = can.Bus(interface="virtual", channel=vspec.channel)
    try:
        other.send(can.Message(arbitration_id=0x264, data=bytes(8), is_extended_id=False))
        snaps = [master.exchange({}) for _ in range(3)]
    finally:
        other.shutdown()
    seen = [e for s in snaps for e in s.events if e.kind == "second_master"]
    assert len(seen) == 1 and seen[0].arbitration_id == 0x264
    assert f"another CANopen master is on bus wheels ({vspec.channel}): it sent RPDO1 (0x264)" in seen[0].detail
    assert sum(s.dropped_frames for s in snaps) >= 1
    assert not any(e.kind == "second_master" for e in master.exchange({}).events)


def test_configure_with_another_master_running_fails_naming_it(vspec):
    """Another master is already SYNCing the drives: start-up refuses with the cause named (not
    the SDO read-back error the collision would otherwise surface as)."""
    import threading

    drive_bus = open_bus(vspec)
    fake = FakeDrives(drive_bus, wheels_actuators()).start()
    other = can.Bus(interface="virtual", channel=vspec.channel)
    stop = threading.Event()

    def first_master() -> None:
        while not stop.is_set():
            other.send(can.Message(arbitration_id=codec.COB_SYNC, data=b"", is_extended_id=False))
            stop.wait(0.004)

    t = threading.Thread(target=first_master, daemon=True)
    t.start()
    master = DriveBus(vspec, wheels_actuators(), EDS_DIR, heartbeat_timeout_ms=60, receive_timeout_s=0.05)
    try:
        with pytest.raises(DriveStartupError, match=r"another CANopen master is on bus wheels .*it sent SYNC \(0x080\)"):
            master.configure()
    finally:
        stop.set()
        t.join()
        master.close()
        other.shutdown()
        fake.stop()
        drive_bus.shutdown()


class _LateTime:
    """The drive side's bus, sending each TIME frame 20 ms after the answer's TPDOs (a drive
    thread descheduled between its two sends, as a loaded machine does it now and then)."""

    def __init__(self, bus) -> None:
        self._bus = bus

    def send(self, msg):
        if msg.arbitration_id == codec.COB_TIME:
            time.sleep(0.02)
        return self._bus.send(msg)

    def __getattr__(self, name):
        return getattr(self._bus, name)


def test_lockstep_window_closes_on_its_own_time_frame_however_late(vspec):
    """Lock-step: every TPDO of SYNC k is in, but its TIME frame comes 20 ms later. Once the
    drive side has shown that it closes its answers with TIME (its first TIME, in the enable
    sequence), the window of SYNC k waits for it: no TIME spills into the next window (where it
    would be a bad frame, and the frame order would depend on the machine's load)."""
    drive_bus = open_bus(vspec)
    fake = FakeDrives(_LateTime(drive_bus), wheels_actuators(), lockstep_period_ns=LOCKSTEP_NS).start()
    master = DriveBus(vspec, wheels_actuators(), EDS_DIR, heartbeat_timeout_ms=60, receive_timeout_s=0.05,
                      enable_step_timeout_s=1.0, lockstep_period_ns=LOCKSTEP_NS)
    try:
        master.configure()
        master.enable()
        snaps = [master.exchange({}) for _ in range(20)]
    finally:
        master.close()
        fake.stop()
        drive_bus.shutdown()
    assert all(s.dropped_frames == 0 and not s.events for s in snaps), [
        (s.cycle, [(e.kind, e.detail) for e in s.events]) for s in snaps if s.dropped_frames or s.events]
    for s in snaps:  # each exchange ends with its own TIME, after this SYNC went out
        rx = [f.id for f in s.frames if f.dir == "rx"]
        tx_sync = next(i for i, f in enumerate(s.frames) if f.dir == "tx" and f.id == codec.COB_SYNC)
        assert rx[-1] == codec.COB_TIME and rx.count(codec.COB_TIME) == 1
        assert all(f.id != codec.COB_TIME for f in s.frames[:tx_sync])
