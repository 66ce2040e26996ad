from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import codec
from drivers.codec import ClampCounter, FrameKind
from drivers.demo import arm_actuators, wheels_actuators
from drivers.errors import FrameError, SpecError
from drivers.spec import ActuatorSpec, BusSpec

u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-(1 << 15), (1 << 15) - 1)
i32 = st.integers(-(1 << 31), (1 << 31) - 1)


# --- golden vectors ------------------------------------------------------------------------
def test_worked_example_rpdo1_cst_node3():
    assert codec.cob_id(FrameKind.RPDO1, 3) == 0x203
    data = codec.encode_rpdo1_cst(0x000F, 250)
    assert data == bytes.fromhex("0F00FA00")
    assert len(data) == 4


def test_worked_example_tpdo1_node3():
    assert codec.classify(0x183) == (FrameKind.TPDO1, 3)
    rec = codec.decode_tpdo1(bytes.fromhex("370240E201009CFF"))
    assert rec == codec.Tpdo1(statusword=0x0237, position_counts=123456, torque_permille=-100)


@pytest.mark.parametrize(
    "data, expected",
    [
        (codec.encode_nmt(codec.NMT_START, 0), "0100"),
        (codec.encode_nmt(codec.NMT_STOP, 5), "0205"),
        (codec.encode_nmt(codec.NMT_PRE_OPERATIONAL, 0), "8000"),
        (codec.encode_nmt(codec.NMT_RESET_NODE, 0x7F), "817f"),
        (codec.encode_sync(), ""),
        (codec.encode_heartbeat(codec.HB_OPERATIONAL), "05"),
        (codec.encode_heartbeat(codec.HB_PRE_OPERATIONAL), "7f"),
        (codec.encode_heartbeat(codec.HB_BOOTUP), "00"),
        (codec.encode_rpdo1_cst(0x0006, -1), "0600ffff"),
        (codec.encode_rpdo1_csp(0x000F, 123456), "0f0040e20100"),
        (codec.encode_rpdo1_csp(0x0080, -2), "8000feffffff"),
        (codec.encode_tpdo1(0x0237, 123456, -100), "370240e201009cff"),
        (codec.encode_tpdo2(-4096, 0x2310, 10), "00f0ffff10230a"),
        (codec.encode_tpdo2(1, 0, 8), "01000000000008"),
        (codec.encode_emcy(0x8130, 0x11, b"\x01\x02\x03\x04\x05"), "3081110102030405"),
        (codec.encode_sdo_download_request(0x6060, 0, b"\x0a"), "2f6060000a000000"),
        (codec.encode_sdo_download_request(0x1017, 0, b"\x14\x00"), "2b17100014000000"),
        (codec.encode_sdo_download_request(0x1016, 1, (0x7F0032).to_bytes(4, "little")),
         "231610013200" + "7f00"),
        (codec.encode_sdo_upload_request(0x6041, 0), "4041600000000000"),
        (codec.encode_sdo_upload_response(0x6041, 0, b"\x37\x02"), "4b41600037020000"),
        (codec.encode_sdo_download_response(0x6060, 0), "6060600000000000"),
        (codec.encode_sdo_abort(0x1234, 1, codec.SDO_ABORT_NO_OBJECT), "8034120100000206"),
    ],
)
def test_golden_vectors(data, expected):
    assert data.hex() == expected


@pytest.mark.parametrize(
    "cob, expected",
    [
        (0x000, (FrameKind.NMT, 0)), (0x080, (FrameKind.SYNC, 0)), (0x083, (FrameKind.EMCY, 3)),
        (0x181, (FrameKind.TPDO1, 1)), (0x208, (FrameKind.RPDO1, 8)),
        (0x285, (FrameKind.TPDO2, 5)), (0x5FF, (FrameKind.SDO_TX, 127)),
        (0x601, (FrameKind.SDO_RX, 1)), (0x77F, (FrameKind.HEARTBEAT, 0x7F)),
        (0x180, (FrameKind.UNKNOWN, 0)), (0x7FF + 1, (FrameKind.UNKNOWN, 0)),
        (0x400, (FrameKind.UNKNOWN, 0)), (0x700, (FrameKind.UNKNOWN, 0)),
    ],
)
def test_classify(cob, expected):
    assert codec.classify(cob) == expected


def test_time_of_day_golden_bytes_and_roundtrip():
    """CiA 301 TIME_OF_DAY: ms after midnight (U28, LE) then days since 1984-01-01 (U16)."""
    assert codec.cob_id(FrameKind.TIME) == 0x100 and codec.classify(0x100) == (FrameKind.TIME, 0)
    # day 1, 00:00:01.500 -> ms 1500 = 0x5DC, days 1
    assert codec.encode_time(codec.MS_PER_DAY + 1500) == bytes([0xDC, 0x05, 0, 0, 0x01, 0x00])
    assert codec.decode_time(bytes([0xDC, 0x05, 0, 0xF0, 0x01, 0x00])) == codec.MS_PER_DAY + 1500  # reserved bits
    with pytest.raises(codec.FrameError):
        codec.encode_time(-1)
    with pytest.raises(codec.FrameError):
        codec.decode_time(b"\x00" * 5)


@given(st.sampled_from([k for k in FrameKind if k not in (FrameKind.UNKNOWN, FrameKind.NMT,
                                                          FrameKind.SYNC, FrameKind.TIME)]),
       st.integers(1, 127))
def test_cob_id_classify_roundtrip(kind, node):
    assert codec.classify(codec.cob_id(kind, node)) == (kind, node)


# --- round trips -------------------------------------------------------------------------
@given(u16, i16)
def test_rpdo1_cst_roundtrip(cw, tq):
    assert codec.decode_rpdo1_cst(codec.encode_rpdo1_cst(cw, tq)) == (cw, tq)


@given(u16, i32)
def test_rpdo1_csp_roundtrip(cw, pos):
    assert codec.decode_rpdo1_csp(codec.encode_rpdo1_csp(cw, pos)) == (cw, pos)


@given(u16, i32, i16)
def test_tpdo1_roundtrip(sw, pos, tq):
    assert codec.decode_tpdo1(codec.encode_tpdo1(sw, pos, tq)) == (sw, pos, tq)


@given(i32, u16, st.integers(-128, 127))
def test_tpdo2_roundtrip(v, err, mode):
    assert codec.decode_tpdo2(codec.encode_tpdo2(v, err, mode)) == (v, err, mode)


@given(u16, st.integers(0, 255), st.binary(min_size=5, max_size=5))
def test_emcy_roundtrip(code, reg, vendor):
    assert codec.decode_emcy(codec.encode_emcy(code, reg, vendor)) == (code, reg, vendor)


@given(st.sampled_from(codec.NMT_COMMANDS), st.integers(0, 127))
def test_nmt_roundtrip(cmd, node):
    assert codec.decode_nmt(codec.encode_nmt(cmd, node)) == (cmd, node)


@given(st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(min_size=1, max_size=4))
def test_sdo_expedited_roundtrip(index, sub, payload):
    for enc in (codec.encode_sdo_download_request, codec.encode_sdo_upload_response):
        frame = codec.decode_sdo(enc(index, sub, payload))
        assert (frame.index, frame.subindex) == (index, sub)
        assert codec.sdo_expedited_payload(frame) == payload


# --- clamping ------------------------------------------------------------------------------
@pytest.mark.parametrize("value, expected, clamped", [
    (32767, 32767, 0), (32768, 32767, 1), (10**9, 32767, 1),
    (-32768, -32768, 0), (-32769, -32768, 1), (-(10**9), -32768, 1),
])
def test_rpdo1_cst_clamps_never_wraps(value, expected, clamped):
    c = ClampCounter()
    rec = codec.decode_rpdo1_cst(codec.encode_rpdo1_cst(0x0F, value, c))
    assert rec.target_torque_permille == expected
    assert c.count == clamped


@given(st.integers(-(1 << 40), 1 << 40))
def test_rpdo1_csp_clamp_property(value):
    c = ClampCounter()
    got = codec.decode_rpdo1_csp(codec.encode_rpdo1_csp(0x0F, value, c)).target_position_counts
    assert got == max(min(value, (1 << 31) - 1), -(1 << 31))
    assert c.count == (0 if got == value else 1)
    assert (got >= 0) == (value >= 0)  # never wraps sign


@pytest.mark.parametrize("fn, n", [
    (codec.decode_tpdo1, 8), (codec.decode_tpdo2, 7), (codec.decode_rpdo1_cst, 4),
    (codec.decode_rpdo1_csp, 6), (codec.decode_emcy, 8), (codec.decode_heartbeat, 1),
    (codec.decode_nmt, 2), (codec.decode_sdo, 8), (codec.decode_sync, 0)])
def test_wrong_length_raises(fn, n):
    for bad in (n - 1, n + 1):
        if bad < 0:
            continue
        with pytest.raises(FrameError, match=str(n)):
            fn(b"\x00" * bad)


def test_protocol_field_misuse_raises():
    with pytest.raises(FrameError):
        codec.encode_rpdo1_cst(0x10000, 0)
    with pytest.raises(FrameError, match="0x1"):
        codec.encode_nmt(0x03, 1)
    with pytest.raises(FrameError):
        codec.encode_nmt(0x01, 128)
    with pytest.raises(FrameError):
        codec.cob_id(FrameKind.TPDO1, 0)
    with pytest.raises(FrameError):
        codec.encode_emcy(0, 0, b"123")


# --- unit conversion -------------------------------------------------------------------------
WHEEL = wheels_actuators()[0]
STEER = wheels_actuators()[4]
ARM4 = arm_actuators()[3]


def test_conversion_constants():
    # one output revolution = gear * counts
    assert WHEEL.rad_to_counts(2 * math.pi) == 409600
    assert STEER.rad_to_counts(-2 * math.pi) == -614400
    # 250 permille of 0.1 Nm rated through gear 100 = 2.5 Nm at the wheel
    assert WHEEL.permille_to_joint_torque_nm(250) == pytest.approx(2.5)
    assert WHEEL.joint_torque_nm_to_permille(2.5) == 250
    assert WHEEL.counts_s_to_rad_s(409600) == pytest.approx(2 * math.pi)
    assert ARM4.mode_code == 10 and STEER.mode_code == 8


def test_torque_clamp_at_and_beyond_limit():
    limit_nm = WHEEL.permille_to_joint_torque_nm(3000)  # 30 Nm
    assert WHEEL.joint_torque_nm_to_permille_checked(limit_nm) == (3000, False)
    assert WHEEL.joint_torque_nm_to_permille_checked(limit_nm + 0.01) == (3000, True)
    assert WHEEL.joint_torque_nm_to_permille_checked(-1e12) == (-3000, True)
    assert WHEEL.joint_torque_nm_to_permille_checked(math.inf) == (3000, True)
    assert WHEEL.joint_torque_nm_to_permille_checked(math.nan) == (0, True)


def test_position_limits_clamp():
    assert STEER.position_command_counts(3.0) == (STEER.rad_to_counts(3.0), False)
    assert STEER.position_command_counts(3.5) == (STEER.rad_to_counts(3.0), True)
    assert STEER.position_command_counts(-9.0) == (STEER.rad_to_counts(-3.0), True)
    assert WHEEL.rad_to_counts_checked(1e12) == ((1 << 31) - 1, True)


@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_position_roundtrip_within_one_count(q):
    c = WHEEL.rad_to_counts(q)
    assert abs(WHEEL.counts_to_rad(c) - q) <= 0.5 / WHEEL.counts_per_output_rad + 1e-12


@given(st.floats(-100, 100, allow_nan=False))
def test_torque_roundtrip_or_clamped(tau):
    p, clamped = ARM4.joint_torque_nm_to_permille_checked(tau)
    assert abs(p) <= ARM4.max_torque_permille
    back = ARM4.permille_to_joint_torque_nm(p)
    if clamped:
        assert abs(back) == pytest.approx(ARM4.permille_to_joint_torque_nm(1000))
        assert abs(tau) > abs(back)
    else:
        assert abs(back - tau) <= 0.5 * ARM4.joint_nm_per_permille + 1e-12


@pytest.mark.parametrize("kwargs, field", [
    ({"node_id": 0}, "node_id"), ({"node_id": 128}, "node_id"), ({"mode": "csv"}, "cst"),
    ({"gear_ratio": 0.0}, "gear_ratio"), ({"counts_per_rev": 0}, "counts_per_rev"),
    ({"rated_torque_nm": -1.0}, "rated_torque_nm"), ({"max_torque_permille": 40000}, "32767"),
    ({"position_limits_rad": (1.0, -1.0)}, "position_limits_rad"), ({"tpdo2_every": 0}, "tpdo2"),
])
def test_actuator_spec_validation(kwargs, field):
    base = dict(name="x", node_id=1, mode="cst", gear_ratio=1.0, counts_per_rev=1,
                rated_torque_nm=1.0, max_torque_permille=1000)
    base.update(kwargs)
    with pytest.raises(SpecError, match=field):
        ActuatorSpec(**base)


def test_bus_spec_validation():
    BusSpec("wheels", "udp_multicast", "239.74.163.2", port=43113)
    with pytest.raises(SpecError, match="virtual"):
        BusSpec("x", "pcan", "a")
    with pytest.raises(SpecError, match="port"):
        BusSpec("x", "udp_multicast", "239.74.163.2")
    with pytest.raises(SpecError, match="port"):
        BusSpec("x", "virtual", "a", port=1)
