"""The drive side as a pure state machine (no bus): DriveNode fed with frames and a clock."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import codec
from drivers.cia402 import Cia402State
from drivers.codec import FrameKind
from drivers.demo import arm_actuators, wheels_actuators
from drivers.drive import EMCY_HEARTBEAT_ERROR, DriveFeedback, DriveNode
from drivers.errors import SpecError
from drivers.fake import eds_for

MS = 1_000_000
WHEEL = wheels_actuators()[2]  # node 3, CST
STEER = wheels_actuators()[4]  # node 5, CSP, TPDO2 every 5
FB = DriveFeedback(position_rad=1.0, velocity_rad_s=0.5, torque_nm=-1.0)


def msg(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def node(spec=WHEEL, **kw) -> DriveNode:
    return DriveNode(spec, eds_for(spec), **kw)


def sdo(n: DriveNode, data: bytes) -> codec.Sdo:
    out = n.handle(msg(0x600 + n.node_id, data), 0)
    assert len(out) == 1 and out[0].arbitration_id == 0x580 + n.node_id
    return codec.decode_sdo(bytes(out[0].data))


def start(n: DriveNode) -> None:
    assert n.handle(msg(0, codec.encode_nmt(codec.NMT_START, 0)), 0) == []


def cycle(n: DriveNode, cw: int, target: int, t: int = 0, fb: DriveFeedback = FB):
    enc = codec.encode_rpdo1_cst if n.spec.mode == "cst" else codec.encode_rpdo1_csp
    out = n.handle(msg(0x200 + n.node_id, enc(cw, target)), t)
    out += n.handle(msg(0x080, b""), t)
    return out + n.on_sync(fb, t)


def enable(n: DriveNode) -> None:
    for cw in (0x06, 0x07, 0x0F):
        cycle(n, cw, 0)
    assert n.state is Cia402State.OPERATION_ENABLED


def test_sdo_read_defaults_from_eds():
    n = node()
    r = sdo(n, codec.encode_sdo_upload_request(0x1000, 0))
    assert r.command == 0x43 and r.data == (0x00020192).to_bytes(4, "little")
    r = sdo(n, codec.encode_sdo_upload_request(0x1400, 1))
    assert int.from_bytes(r.data, "little") == 0x203  # $NODEID+0x200
    r = sdo(n, codec.encode_sdo_upload_request(0x6060, 0))
    assert codec.sdo_expedited_payload(r) == bytes([10])


def test_sdo_write_and_read_back():
    n = node()
    r = sdo(n, codec.encode_sdo_download_request(0x1017, 0, (50).to_bytes(2, "little")))
    assert r.command == 0x60 and (r.index, r.subindex) == (0x1017, 0)
    assert n.get(0x1017) == 50
    r = sdo(n, codec.encode_sdo_upload_request(0x1017, 0))
    assert codec.sdo_expedited_payload(r) == (50).to_bytes(2, "little")


@pytest.mark.parametrize("req, code", [
    (codec.encode_sdo_upload_request(0x2000, 0), codec.SDO_ABORT_NO_OBJECT),
    (codec.encode_sdo_upload_request(0x1018, 9), codec.SDO_ABORT_NO_SUBINDEX),
    (codec.encode_sdo_download_request(0x6041, 0, b"\x00\x00"), codec.SDO_ABORT_READ_ONLY),
    (codec.encode_sdo_download_request(0x1017, 0, b"\x01\x00\x00\x00"), codec.SDO_ABORT_LENGTH),
    (codec.encode_sdo_download_request(0x6060, 0, bytes([8])), codec.SDO_ABORT_VALUE_RANGE),
    (bytes([0xA0, 0x00, 0x10, 0, 0, 0, 0, 0]), codec.SDO_ABORT_COMMAND),  # block download
])
def test_sdo_aborts(req, code):
    r = sdo(node(), req)
    assert r.command == 0x80
    assert int.from_bytes(r.data, "little") == code


def test_nmt_and_pdos_only_when_operational():
    n = node()
    assert n.nmt_state == codec.HB_PRE_OPERATIONAL
    assert cycle(n, 0x06, 0) == []  # pre-operational: no PDO
    assert n.state is Cia402State.SWITCH_ON_DISABLED
    n.handle(msg(0, codec.encode_nmt(codec.NMT_START, 4)), 0)  # other node
    assert n.nmt_state == codec.HB_PRE_OPERATIONAL
    start(n)
    out = cycle(n, 0x06, 0)
    assert [m.arbitration_id for m in out] == [0x183, 0x283]
    tp1 = codec.decode_tpdo1(bytes(out[0].data))
    assert tp1.statusword & 0x6F == 0x21
    assert tp1.position_counts == WHEEL.rad_to_counts(1.0)
    assert tp1.torque_permille == WHEEL.joint_torque_nm_to_permille(-1.0)
    tp2 = codec.decode_tpdo2(bytes(out[1].data))
    assert tp2 == (WHEEL.rad_s_to_counts_s(0.5), 0, 10)
    n.handle(msg(0, codec.encode_nmt(codec.NMT_STOP, 3)), 0)
    assert n.handle(msg(0x603, codec.encode_sdo_upload_request(0x1000, 0)), 0) == []
    out = n.handle(msg(0, codec.encode_nmt(codec.NMT_RESET_NODE, 0)), 0)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x703, b"\x00")]
    assert n.nmt_state == codec.HB_PRE_OPERATIONAL


def test_cst_torque_applied_at_sync_and_clamped_to_6072():
    n = node()
    start(n)
    enable(n)
    n.handle(msg(0x203, codec.encode_rpdo1_cst(0x0F, 250)), 0)
    assert n.command.torque_nm == 0.0  # latched, not yet applied
    n.handle(msg(0x080, b""), 0)
    assert n.command.enabled and n.command.torque_nm == pytest.approx(2.5)
    cycle(n, 0x0F, 30000)
    assert n.command.torque_nm == pytest.approx(WHEEL.permille_to_joint_torque_nm(3000))
    assert n.clamped == 1
    cycle(n, 0x07, 250)  # disable operation -> no torque
    assert not n.command.enabled and n.command.torque_nm == 0.0


def test_csp_position_and_tpdo2_every_5th_sync():
    n = node(STEER)
    start(n)
    sent2 = []
    for k in range(12):
        out = cycle(n, (0x06, 0x07, 0x0F)[min(k, 2)], STEER.rad_to_counts(0.5))
        sent2.append(any(m.arbitration_id == 0x285 for m in out))
    assert sent2 == [k % 5 == 0 for k in range(12)]
    assert n.command.position_rad == pytest.approx(0.5, abs=1e-4)
    assert n.command.torque_nm == 0.0


def test_bad_rpdo_dlc_counted_and_ignored():
    n = node()
    start(n)
    enable(n)
    n.handle(msg(0x203, b"\x0f\x00\xfa"), 0)
    n.handle(msg(0x203, codec.encode_rpdo1_csp(0x0F, 1)), 0)  # CSP layout on a CST drive
    assert n.bad_frames == 2
    n.handle(msg(0x080, b""), 0)
    assert n.command.torque_nm == 0.0


def test_heartbeat_producer_period():
    n = node()
    times = [t for t in range(0, 100 * MS, MS) if n.tick(t)]
    assert times == [0, 20 * MS, 40 * MS, 60 * MS, 80 * MS]
    hb = n.tick(100 * MS)
    assert hb[0].arbitration_id == 0x703 and bytes(hb[0].data) == b"\x7f"


def _hb(t: int) -> can.Message:
    return msg(0x77F, b"\x05")


@pytest.mark.parametrize("reaction", ["quick_stop", "brake"])
def test_watchdog_trips_latches_and_resets(reaction):
    n = node(watchdog=reaction)
    n.handle(msg(0x603, codec.encode_sdo_download_request(0x1017, 0, b"\x00\x00")), 0)  # no hb
    start(n)
    enable(n)
    t = 0
    for _ in range(10):  # master alive every 4 ms
        n.handle(_hb(t), t)
        assert n.tick(t) == []
        t += 4 * MS
    assert n.tick(t + 40 * MS) == []  # 44 ms since last heartbeat: within 50 ms
    out = n.tick(t + 47 * MS)
    assert len(out) == 1 and out[0].arbitration_id == 0x083
    e = codec.decode_emcy(bytes(out[0].data))
    assert e.error_code == EMCY_HEARTBEAT_ERROR and e.error_register & 0x10
    # quick_stop: the fault reaction is the quick-stop ramp first; brake: the brake at once
    ramping = reaction == "quick_stop"
    assert n.state is (Cia402State.FAULT_REACTION_ACTIVE if ramping else Cia402State.FAULT)
    c = n.command
    assert c.fault and not c.enabled and c.torque_nm == 0.0 and c.reaction == reaction
    assert c.quick_stop == ramping and c.hold == ("ramp" if ramping else "brake")
    # master back: still latched (fault) until an explicit fault reset; once the ramp (from
    # 0.5 rad/s at 10 rad/s²: 50 ms) is over and the joint is at rest, the brake holds
    rest = DriveFeedback(position_rad=1.0, velocity_rad_s=0.0, torque_nm=0.0)
    n.handle(_hb(t + 60 * MS), t + 60 * MS)
    cycle(n, 0x0F, 250, t + 60 * MS, fb=rest)
    if ramping:
        assert n.state is Cia402State.FAULT_REACTION_ACTIVE and n.command.hold == "ramp"
        assert 0.0 < n.command.ramp_velocity_rad_s < 0.5
    cycle(n, 0x0F, 250, t + 100 * MS, fb=rest)
    assert n.state is Cia402State.FAULT and n.command.hold == "brake"
    assert n.command.fault and n.command.reaction == reaction and n.command.torque_nm == 0.0
    assert n.get(0x603F) == EMCY_HEARTBEAT_ERROR
    out = cycle(n, 0x80, 0, t + 101 * MS)
    emcy = [codec.decode_emcy(bytes(m.data)) for m in out if m.arbitration_id == 0x083]
    assert emcy and emcy[0].error_code == 0  # error reset EMCY
    assert n.state is Cia402State.SWITCH_ON_DISABLED
    assert n.command.reaction == "none" and not n.command.fault
    assert n.get(0x603F) == 0


def test_watchdog_off_and_not_armed_before_first_heartbeat():
    n = node(watchdog="off")
    start(n)
    n.handle(_hb(0), 0)
    assert all(m.arbitration_id != 0x083 for m in n.tick(10_000 * MS))
    m = node()
    start(m)
    assert all(x.arbitration_id != 0x083 for x in m.tick(10_000 * MS))  # never armed


def test_inject_fault_emits_emcy():
    n = node()
    start(n)
    enable(n)
    out = n.inject_fault(0x2310, 0)
    assert [(x.arbitration_id, bytes(x.data)) for x in out] == [
        (0x083, codec.encode_emcy(0x2310, 0x01))]
    tp = cycle(n, 0x0F, 100)
    assert codec.decode_tpdo1(bytes(tp[0].data)).statusword & 0x4F == 0x08
    assert codec.decode_tpdo2(bytes(tp[1].data)).error_code == 0x2310


def test_construction_misuse():
    with pytest.raises(SpecError, match="quick_stop"):
        DriveNode(WHEEL, eds_for(WHEEL), watchdog="explode")  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None)
@given(st.binary(min_size=0, max_size=8), st.integers(0, 0x7FF))
def test_garbage_never_raises(data, cob):
    n = node(arm_actuators()[0])
    start(n)
    out = n.handle(msg(cob, data), 0)
    kind, nid = codec.classify(cob)
    for m in out:  # only SDO answers / boot-up ever come back from handle()
        assert codec.classify(m.arbitration_id)[0] in (FrameKind.SDO_TX, FrameKind.HEARTBEAT,
                                                       FrameKind.EMCY)


def test_quick_stop_ramps_to_rest_then_switch_on_disabled():
    """0x605A = 2: quick stop active for the whole ramp (0.5 rad/s at 10 rad/s²: 50 ms) while the
    master keeps commanding quick stop, then switch on disabled with the brake, at rest."""
    n = node()
    assert n.get(0x605A) == 2
    start(n)
    enable(n)
    moving = DriveFeedback(position_rad=1.0, velocity_rad_s=0.5, torque_nm=0.0)
    cycle(n, 0x0F, 0, 0, fb=moving)
    states, holds, times = [], [], []
    for i in range(1, 25):  # quick stop every 4 ms; the joint follows the ramp target
        t = i * 4 * MS
        v = max(0.0, 0.5 - 10.0 * (t - 4 * MS) * 1e-9)
        cycle(n, 0x02, 0, t, fb=DriveFeedback(position_rad=1.0, velocity_rad_s=v, torque_nm=0.0))
        states.append(n.state)
        holds.append(n.command.hold)
        times.append(t)
    k = states.index(Cia402State.SWITCH_ON_DISABLED)  # the first SYNC at rest
    assert times[k] >= 54 * MS  # not before the ramp (from 4 ms, 50 ms long) is over
    assert all(s is Cia402State.QUICK_STOP_ACTIVE for s in states[:k]) and set(holds[:k]) == {"ramp"}
    assert all(s is Cia402State.SWITCH_ON_DISABLED for s in states[k:]) and set(holds[k:]) == {"brake"}


def test_sdo_server_is_canopens_and_answers_in_the_same_call_on_no_thread():
    """Issue 14: canopen's SdoServer answers (no LocalNode: its NMT slave would start a
    periodic heartbeat task on a 0x1017 write); the answer is returned by ``handle`` itself."""
    import threading

    import canopen.sdo

    n = node()
    assert isinstance(n.sdo, canopen.sdo.SdoServer)
    threads = threading.active_count()
    r = sdo(n, codec.encode_sdo_download_request(0x1017, 0, (7).to_bytes(2, "little")))
    assert r.command == 0x60 and n.get(0x1017) == 7
    assert threading.active_count() == threads


def test_sdo_expedited_download_without_size_takes_the_objects_size():
    """CiA 301 e=1, s=0: the size is the object's (canopen's SdoServer alone would take 4 bytes
    and abort 0x06070010 for a 16-bit object)."""
    n = node()
    r = sdo(n, bytes([0x22, 0x17, 0x10, 0x00, 0x21, 0x00, 0xAA, 0xBB]))
    assert r.command == 0x60 and n.get(0x1017) == 0x21


@pytest.mark.parametrize("req", [
    bytes([0x21, 0x17, 0x10, 0x00, 0x02, 0, 0, 0]),  # segmented download initiate
    bytes([0x00, 0, 0, 0, 0, 0, 0, 0]),  # download segment, no transfer in progress
    bytes([0x60, 0x00, 0x10, 0x00, 0, 0, 0, 0]),  # upload segment, no transfer in progress
    bytes([0xE0, 0x00, 0x10, 0x00, 0, 0, 0, 0]),  # no such command
])
def test_sdo_requests_without_a_transfer_abort_with_their_own_multiplexer(req):
    n = node()
    sdo(n, codec.encode_sdo_upload_request(0x1018, 1))  # a previous transfer (SdoServer keeps it)
    r = sdo(n, req)
    assert r.command == 0x80 and (r.index, r.subindex) == (req[1] | req[2] << 8, req[3])
    assert int.from_bytes(r.data, "little") in (codec.SDO_ABORT_UNSUPPORTED,
                                                codec.SDO_ABORT_COMMAND)


def test_sdo_short_and_empty_frames_are_counted_not_answered():
    n = node()
    for data in (b"", b"\x40", b"\x40\x00\x10\x00\x00\x00\x00"):
        assert n.handle(msg(0x603, data), 0) == []
    assert n.bad_frames == 3


def test_a_bug_inside_the_sdo_hooks_is_raised_not_turned_into_an_abort() -> None:
    """canopen's SdoServer answers any exception of a read/write hook with an abort and only logs
    it; a bug of ours there (here: the status update after a write) must fail loudly instead."""
    import can
    import pytest

    n = node()
    n.boot(0)
    rx = codec.cob_id(codec.FrameKind.SDO_RX, n.node_id)

    def sdo(payload: bytes) -> list[can.Message]:
        return n.handle(can.Message(arbitration_id=rx, data=payload, is_extended_id=False), 0)

    def broken() -> None:
        raise ZeroDivisionError("a bug in the state machine")

    n._update_status = broken  # type: ignore[method-assign]
    with pytest.raises(ZeroDivisionError, match="a bug in the state machine"):
        sdo(codec.encode_sdo_download_request(0x6040, 0, (0x0006).to_bytes(2, "little")))
    # a plain SDO error is still an abort on the wire, not an exception
    frames = sdo(codec.encode_sdo_upload_request(0x7777, 0))
    assert len(frames) == 1 and codec.decode_sdo(bytes(frames[0].data)).command == 0x80
