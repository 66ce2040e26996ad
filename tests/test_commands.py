"""Command validation (rover_hil.commands): schema, replay/time rules, fuzzing, security audit."""

from __future__ import annotations

import json
import math
import random
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.config.rover import CommandsConfig, TelemetryConfig
from rover_hil.errors import ConfigError, RoverHilError
from rover_hil.telemetry.commands import (
    SCHEMAS,
    ZENOH_CONFIG_MAX_BYTES,
    CommandError,
    CommandValidator,
    EstopCommand,
    FaultResetCommand,
    ModeCommand,
    Rejected,
    RejectReason,
    SetpointCommand,
    check_zenoh_security,
    command_key,
    load_zenoh_config,
    parse_json5,
)

REPO = Path(__file__).resolve().parents[1]
ZENOH_DIR = REPO / "configs" / "zenoh"
NOW = 1_800_000_000_000_000_000  # ns, Unix epoch
CENTER = (0.5, 0.0, 0.6)
RADIUS = 0.8
SP = "rover/lru/cmd/setpoint"
ESTOP = "rover/lru/cmd/estop"
RESET = "rover/lru/cmd/fault_reset"
MODE = "rover/lru/cmd/mode"


def make_validator(**kw) -> CommandValidator:
    args = dict(rover_id="lru", ttl_max_s=0.5, workspace_center_m=CENTER, workspace_radius_m=RADIUS)
    args.update(kw)
    return CommandValidator(**args)


def enc(obj) -> bytes:
    return json.dumps(obj).encode()


def tcp(seq=1, issued_ns=NOW, ttl_s=0.2, pos_m=(0.6, 0.1, 0.5), quat=(1.0, 0.0, 0.0, 0.0), **extra):
    d = dict(seq=seq, issued_ns=issued_ns, ttl_s=ttl_s, kind="tcp", pos_m=list(pos_m))
    d["quat_wxyz"] = list(quat)
    d.update(extra)
    return d


def platform(seq=1, issued_ns=NOW, ttl_s=0.2, xytheta=(0.2, -0.1, 0.3)):
    return dict(seq=seq, issued_ns=issued_ns, ttl_s=ttl_s, kind="platform", xytheta=list(xytheta))


def reason(result) -> RejectReason:
    assert isinstance(result, Rejected), result
    return result.reason


# --- accepted commands -----------------------------------------------------------------------


def test_tcp_setpoint_accepted_with_its_fields():
    v = make_validator()
    r = v.validate(SP, enc(tcp(seq=7, pos_m=(0.6, 0.1, 0.5), quat=(0.0, 1.0, 0.0, 0.0))), NOW)
    assert r == SetpointCommand(7, NOW, 0.2, "tcp", (0.6, 0.1, 0.5), (0.0, 1.0, 0.0, 0.0), None,
                                NOW + 200_000_000)  # expires issued + ttl (within ttl_max of receipt)
    assert v.counters["accepted"] == 1
    assert v.last_seq(SP) == 7


def test_platform_setpoint_accepted_with_xytheta():
    v = make_validator()
    r = v.validate(SP, enc(platform(xytheta=(0.2, -0.1, 0.3))), NOW)
    assert isinstance(r, SetpointCommand)
    assert r.kind == "platform"
    assert r.xytheta == (0.2, -0.1, 0.3)
    assert r.pos_m == (0.2, -0.1, 0.0)
    assert r.quat_wxyz is None


def test_estop_reset_and_mode_accepted():
    v = make_validator()
    assert v.validate(ESTOP, enc(dict(seq=1, issued_ns=NOW, reason="pushed")), NOW) == (
        EstopCommand(1, NOW, "pushed")
    )
    assert v.validate(ESTOP, enc(dict(seq=2, issued_ns=NOW)), NOW) == EstopCommand(2, NOW, "")
    assert v.validate(RESET, enc(dict(seq=1, issued_ns=NOW)), NOW) == FaultResetCommand(1, NOW)
    assert v.validate(MODE, enc(dict(seq=1, issued_ns=NOW, mode="track")), NOW) == (
        ModeCommand(1, NOW, "track")
    )
    assert v.counters["accepted"] == 4


def test_slightly_denormalised_quaternion_is_normalised():
    v = make_validator()
    r = v.validate(SP, enc(tcp(quat=(1.0005, 0.0, 0.0, 0.0))), NOW)
    assert isinstance(r, SetpointCommand)
    assert math.isclose(math.fsum(c * c for c in r.quat_wxyz), 1.0, rel_tol=1e-12)


def test_command_key_names_valid_choices():
    assert command_key("lru", "estop") == ESTOP
    with pytest.raises(CommandError, match="setpoint, estop, fault_reset, mode"):
        command_key("lru", "launch")


# --- sequence and time rules -----------------------------------------------------------------


def test_replay_of_accepted_command_is_duplicate_and_lower_seq_is_regressing():
    v = make_validator()
    payload = enc(tcp(seq=5))
    assert isinstance(v.validate(SP, payload, NOW), SetpointCommand)
    assert reason(v.validate(SP, payload, NOW + 1000)) is RejectReason.DUPLICATE
    assert reason(v.validate(SP, enc(tcp(seq=4)), NOW)) is RejectReason.REGRESSING
    assert isinstance(v.validate(SP, enc(tcp(seq=6)), NOW), SetpointCommand)
    assert v.counters["duplicate"] == 1 and v.counters["regressing"] == 1


def test_sequence_is_per_key():
    v = make_validator()
    assert isinstance(v.validate(SP, enc(tcp(seq=100)), NOW), SetpointCommand)
    assert isinstance(v.validate(ESTOP, enc(dict(seq=1, issued_ns=NOW)), NOW), EstopCommand)
    assert isinstance(v.validate(RESET, enc(dict(seq=1, issued_ns=NOW)), NOW), FaultResetCommand)


def test_rejected_command_does_not_advance_sequence():
    v = make_validator()
    assert reason(v.validate(SP, enc(tcp(seq=50, pos_m=(9, 9, 9))), NOW)) is (
        RejectReason.OUT_OF_WORKSPACE
    )
    assert v.last_seq(SP) is None
    assert isinstance(v.validate(SP, enc(tcp(seq=1)), NOW), SetpointCommand)


def test_expired_setpoint_rejected_and_is_expired_boundary():
    v = make_validator()
    ttl_ns = 200_000_000
    assert reason(v.validate(SP, enc(tcp(issued_ns=NOW - ttl_ns)), NOW)) is RejectReason.EXPIRED
    cmd = v.validate(SP, enc(tcp(seq=2, issued_ns=NOW - ttl_ns + 1)), NOW)
    assert isinstance(cmd, SetpointCommand)
    assert not v.is_expired(cmd, NOW)
    assert v.is_expired(cmd, NOW + 1)
    assert cmd.expires_ns == NOW + 1


def test_future_command_beyond_skew_rejected_within_skew_accepted():
    v = make_validator(max_clock_skew_s=0.5)
    assert reason(v.validate(SP, enc(tcp(issued_ns=NOW + 600_000_000)), NOW)) is (
        RejectReason.FUTURE
    )
    assert isinstance(v.validate(SP, enc(tcp(issued_ns=NOW + 400_000_000)), NOW), SetpointCommand)


def test_stale_reset_and_mode_rejected_but_old_estop_honoured():
    v = make_validator(max_age_s=1.0)
    old = NOW - 2_000_000_000
    assert reason(v.validate(RESET, enc(dict(seq=1, issued_ns=old)), NOW)) is RejectReason.STALE
    assert reason(v.validate(MODE, enc(dict(seq=1, issued_ns=old, mode="hold")), NOW)) is (
        RejectReason.STALE
    )
    assert isinstance(v.validate(ESTOP, enc(dict(seq=1, issued_ns=old)), NOW), EstopCommand)


def test_ttl_bounds():
    v = make_validator(ttl_max_s=0.5)
    assert reason(v.validate(SP, enc(tcp(ttl_s=0.6)), NOW)) is RejectReason.TTL_TOO_LONG
    assert reason(v.validate(SP, enc(tcp(ttl_s=0)), NOW)) is RejectReason.MALFORMED
    assert reason(v.validate(SP, enc(tcp(ttl_s=-1.0)), NOW)) is RejectReason.MALFORMED
    assert isinstance(v.validate(SP, enc(tcp(ttl_s=0.5)), NOW), SetpointCommand)


# --- content checks --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b"\xff\xfe", RejectReason.MALFORMED),
        (b"not json", RejectReason.MALFORMED),
        (b"[1, 2]", RejectReason.MALFORMED),
        (b'"a string"', RejectReason.MALFORMED),
        (b"[" * 3000 + b"]" * 3000, RejectReason.OVERSIZE),
        (b"[" * 2000 + b"]" * 2000, RejectReason.MALFORMED),  # deep nesting within the size limit
        (b'{"seq": 1, "seq": 2}', RejectReason.MALFORMED),
        (b'{"seq": NaN}', RejectReason.NON_FINITE),
        (b'{"seq": -Infinity}', RejectReason.NON_FINITE),
        (b'{"seq": 1, "issued_ns": 1}', RejectReason.MISSING_FIELD),
        (b'{"seq": "1", "issued_ns": 1, "ttl_s": 0.1, "kind": "tcp"}', RejectReason.MISSING_FIELD),
        (b'{"seq": 1, "issued_ns": 1, "bogus": 0}', RejectReason.UNKNOWN_FIELD),
        (b'{"seq": 1, "issued_ns": 1, "kind": 3}', RejectReason.WRONG_TYPE),
        (b'{"seq": 1, "issued_ns": 1, "ttl_s": 0.1, "kind": "arm"}', RejectReason.MALFORMED),
        (b"9" * 5000, RejectReason.OVERSIZE),
    ],
)
def test_malformed_payloads(payload, expected):
    v = make_validator()
    assert reason(v.validate(SP, payload, NOW)) is expected


@pytest.mark.parametrize(
    ("mutation", "expected"),
    [
        ({"seq": True}, RejectReason.WRONG_TYPE),
        ({"seq": 1.0}, RejectReason.WRONG_TYPE),
        ({"seq": -1}, RejectReason.MALFORMED),
        ({"seq": 2**64}, RejectReason.MALFORMED),
        ({"issued_ns": "now"}, RejectReason.WRONG_TYPE),
        ({"ttl_s": None}, RejectReason.WRONG_TYPE),
        ({"ttl_s": 10**400}, RejectReason.NON_FINITE),
        ({"pos_m": [1.0, 2.0]}, RejectReason.WRONG_TYPE),
        ({"pos_m": [0.5, 0.0, False]}, RejectReason.WRONG_TYPE),
        ({"pos_m": [0.5, 0.0, 1e400]}, RejectReason.NON_FINITE),
        ({"quat_wxyz": [0.0, 0.0, 0.0, 0.0]}, RejectReason.BAD_QUATERNION),
        ({"quat_wxyz": [1.0, 1.0, 0.0, 0.0]}, RejectReason.BAD_QUATERNION),
        ({"pos_m": [0.5, 0.0, 0.6 + RADIUS + 1e-6]}, RejectReason.OUT_OF_WORKSPACE),
        ({"xytheta": [0.0, 0.0, 0.0]}, RejectReason.UNKNOWN_FIELD),
        ({"extra": {}}, RejectReason.UNKNOWN_FIELD),
    ],
)
def test_tcp_setpoint_field_checks(mutation, expected):
    v = make_validator()
    d = tcp()
    d.update(mutation)
    assert reason(v.validate(SP, enc(d), NOW)) is expected
    assert v.counters["accepted"] == 0


def test_platform_setpoint_workspace_is_horizontal_disc():
    v = make_validator()
    cx, cy, _ = CENTER
    inside = v.validate(SP, enc(platform(seq=1, xytheta=(cx + RADIUS * 0.99, cy, 3.0))), NOW)
    assert isinstance(inside, SetpointCommand)
    out = v.validate(SP, enc(platform(seq=2, xytheta=(cx, cy + RADIUS * 1.01, 0.0))), NOW)
    assert reason(out) is RejectReason.OUT_OF_WORKSPACE
    d = platform(seq=3)
    d["pos_m"] = [0, 0, 0]
    assert reason(v.validate(SP, enc(d), NOW)) is RejectReason.UNKNOWN_FIELD


def test_unknown_mode_names_valid_modes():
    v = make_validator()
    r = v.validate(MODE, enc(dict(seq=1, issued_ns=NOW, mode="dance")), NOW)
    assert reason(r) is RejectReason.UNKNOWN_MODE
    assert "hold" in r.detail and "track" in r.detail


def test_estop_reason_too_long_is_oversize():
    v = make_validator()
    r = v.validate(ESTOP, enc(dict(seq=1, issued_ns=NOW, reason="x" * 300)), NOW)
    assert reason(r) is RejectReason.OVERSIZE


@pytest.mark.parametrize(
    "key",
    ["rover/lru/cmd/launch", "rover/other/cmd/estop", "rover/lru/tlm/cycle", "", "rover/lru/cmd/"],
)
def test_unknown_keys(key):
    v = make_validator()
    r = v.validate(key, enc(dict(seq=1, issued_ns=NOW)), NOW)
    assert reason(r) is RejectReason.UNKNOWN_KEY
    assert r.key == key


def test_not_enabled_rejects_everything():
    v = make_validator(enabled=False)
    assert reason(v.validate(ESTOP, enc(dict(seq=1, issued_ns=NOW)), NOW)) is (
        RejectReason.NOT_ENABLED
    )
    assert v.counters["not_enabled"] == 1


def test_misuse_raises_command_error():
    v = make_validator()
    with pytest.raises(CommandError):
        v.validate(SP, "{}", NOW)  # type: ignore[arg-type]
    with pytest.raises(CommandError):
        v.validate(SP, b"{}", float(NOW))  # type: ignore[arg-type]
    with pytest.raises(CommandError):
        v.validate(b"key", b"{}", NOW)  # type: ignore[arg-type]
    with pytest.raises(CommandError):
        v.is_expired(EstopCommand(1, NOW, ""), NOW)  # type: ignore[arg-type]
    for bad in (
        dict(ttl_max_s=0.0),
        dict(workspace_radius_m=float("nan")),
        dict(workspace_center_m=(0.0, 0.0)),
        dict(rover_id="a/b"),
        dict(max_payload_bytes=0),
        dict(max_clock_skew_s=-1.0),
    ):
        with pytest.raises(CommandError):
            make_validator(**bad)
    assert issubclass(CommandError, RoverHilError)


def test_counters_are_a_read_only_snapshot():
    v = make_validator()
    c = v.counters
    with pytest.raises(TypeError):
        c["accepted"] = 5  # type: ignore[index]
    v.validate(SP, b"x", NOW)
    assert c["malformed"] == 0 and v.counters["malformed"] == 1
    assert set(v.counters) == {"accepted"} | {r.value for r in RejectReason}


# --- fuzzing ---------------------------------------------------------------------------------

_KEYS = (SP, ESTOP, RESET, MODE, "rover/lru/cmd/other", "rover/x/cmd/estop")
_WEIRD = [
    None,
    True,
    False,
    0,
    -1,
    2**63,
    10**30,
    1.5,
    -0.0,
    1e308,
    "",
    "tcp",
    "platform",
    "hold",
    "x" * 50,
    [],
    [1],
    [1, 2, 3],
    [1, 0, 0, 0],
    [0.5, 0.0, 0.6],
    {},
    {"a": 1},
]
_TOKENS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "9" * 400, "[[[[", "}", '"\\ud800"']


def _random_payload(rng: random.Random, seq_pool: list[int]) -> tuple[str, bytes]:
    key = rng.choice(_KEYS)
    roll = rng.random()
    if roll < 0.05:
        return key, rng.randbytes(rng.randint(0, 64))
    if roll < 0.08:
        return key, b'{"seq": 1, "pad": "' + b"a" * rng.randint(4090, 6000) + b'"}'
    # start from a (mostly) valid payload of some key, then mutate it
    base_kind = rng.random()
    seq_roll = rng.random()
    if seq_roll < 0.25:  # replay an accepted sequence number
        seq = seq_pool[-1] if rng.random() < 0.5 else rng.choice(seq_pool)
    elif seq_roll < 0.3:
        seq = rng.randint(0, 10**6)
    else:  # the next one of a well-behaved sender
        seq = seq_pool[-1] + rng.randint(1, 3)
    if rng.random() < 0.7:  # fresh
        issued = NOW + rng.randint(-50_000_000, 10_000_000)
    else:  # stale, expired or from the future
        issued = NOW + rng.randint(-2_000_000_000, 1_000_000_000)
    if base_kind < 0.5:
        d = tcp(
            seq=seq,
            issued_ns=issued,
            ttl_s=rng.uniform(-0.1, 0.7) if rng.random() < 0.3 else 0.3,
            pos_m=[rng.uniform(-1, 2) for _ in range(3)],
            quat=[rng.gauss(0, 1) for _ in range(4)] if rng.random() < 0.3 else (1, 0, 0, 0),
        )
    elif base_kind < 0.7:
        d = platform(
            seq=seq,
            issued_ns=issued,
            ttl_s=rng.uniform(0.0, 0.6),
            xytheta=[rng.uniform(-1.5, 2), rng.uniform(-1.5, 1.5), rng.uniform(-7, 7)],
        )
    elif base_kind < 0.8:
        d = dict(seq=seq, issued_ns=issued, reason=rng.choice(["", "op", "x" * 300]))
    elif base_kind < 0.9:
        d = dict(seq=seq, issued_ns=issued, mode=rng.choice(["hold", "track", "fly", ""]))
    else:
        d = dict(seq=seq, issued_ns=issued)
    for _ in range(rng.choice((0, 0, 1, 1, 2, 3))):
        op = rng.random()
        fields = list(d)
        if op < 0.3 and fields:
            del d[rng.choice(fields)]
        elif op < 0.7 and fields:
            d[rng.choice(fields)] = rng.choice(_WEIRD)
        elif op < 0.85:
            d[rng.choice(["extra", "Seq", "ttl", "kind2", ""])] = rng.choice(_WEIRD)
        elif fields:
            f = rng.choice(fields)
            if isinstance(d[f], list) and d[f]:
                d[f] = list(d[f])
                d[f][rng.randrange(len(d[f]))] = rng.choice(_WEIRD)
    if rng.random() < 0.8:  # mostly on the key the payload was built for
        key = (
            SP
            if base_kind < 0.7
            else ESTOP
            if base_kind < 0.8
            else MODE
            if base_kind < 0.9
            else rng.choice((RESET, ESTOP))
        )
    text = json.dumps(d)
    if rng.random() < 0.15:  # splice a raw token into the JSON text (NaN, overflow, garbage)
        pos = rng.randrange(len(text) + 1)
        text = text[:pos] + rng.choice(_TOKENS) + text[pos:]
    return key, text.encode()


def test_fuzz_100k_random_payloads_never_raise_and_never_accept_bad_setpoints():
    rng = random.Random(20240607)
    v = make_validator()
    seq_pool: list[int] = [1, 2, 3]
    n = 100_000
    accepted_by_key: dict[str, list[int]] = {}
    n_rejected = 0
    for i in range(n):
        key, payload = _random_payload(rng, seq_pool)
        now = NOW + i * 1000
        r = v.validate(key, payload, now)
        if isinstance(r, Rejected):
            n_rejected += 1
            assert isinstance(r.reason, RejectReason)
            assert r.key == key
            continue
        assert isinstance(r, (SetpointCommand, EstopCommand, FaultResetCommand, ModeCommand))
        assert key in (SP, ESTOP, RESET, MODE)
        accepted_by_key.setdefault(key, []).append(r.seq)
        seq_pool.append(r.seq)  # later payloads replay accepted sequence numbers
        assert 0 <= r.seq < 2**63
        if isinstance(r, SetpointCommand):
            assert key == SP
            assert 0 < r.ttl_s <= v.ttl_max_s
            assert not v.is_expired(r, now)
            assert r.issued_ns <= now + 500_000_000
            if r.kind == "tcp":
                assert all(math.isfinite(c) for c in (*r.pos_m, *r.quat_wxyz))
                assert math.dist(r.pos_m, CENTER) <= RADIUS
                assert abs(math.hypot(*r.quat_wxyz) - 1.0) < 1e-9
            else:
                assert all(math.isfinite(c) for c in r.xytheta)
                assert math.hypot(r.xytheta[0] - CENTER[0], r.xytheta[1] - CENTER[1]) <= RADIUS
        elif isinstance(r, ModeCommand):
            assert r.mode in ("hold", "track")
    counters = v.counters
    assert sum(counters.values()) == n
    assert counters["accepted"] == n - n_rejected
    for key, seqs in accepted_by_key.items():  # replays never accepted: strictly increasing per key
        if key != ESTOP:  # (E-stops are idempotent: never refused for their seq)
            assert all(a < b for a, b in zip(seqs, seqs[1:], strict=False))
    # the generator reaches every class of rejection the daemon counts (except those it cannot
    # make: commands off, a setpoint kind the controller does not run, a seq jump of > 1e6)
    for r_ in RejectReason:
        if r_ not in (RejectReason.NOT_ENABLED, RejectReason.WRONG_KIND, RejectReason.SEQ_JUMP):
            assert counters[r_.value] > 0, r_
    assert counters["accepted"] > 100


_json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(
            st.sampled_from(
                [
                    "seq",
                    "issued_ns",
                    "ttl_s",
                    "kind",
                    "pos_m",
                    "quat_wxyz",
                    "xytheta",
                    "reason",
                    "mode",
                    "x",
                ]
            ),
            children,
            max_size=8,
        )
    ),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(value=_json_values, key=st.sampled_from(_KEYS))
def test_property_any_json_value_gives_command_or_rejected(value, key):
    v = make_validator()
    r = v.validate(key, json.dumps(value).encode(), NOW)
    assert isinstance(r, (Rejected, SetpointCommand, EstopCommand, FaultResetCommand, ModeCommand))
    assert sum(v.counters.values()) == 1


_finite = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(pos=st.tuples(_finite, _finite, _finite))
def test_property_tcp_setpoint_accepted_iff_inside_workspace(pos):
    v = make_validator()
    r = v.validate(SP, enc(tcp(pos_m=pos)), NOW)
    inside = math.dist(pos, CENTER) <= RADIUS
    if inside:
        assert isinstance(r, SetpointCommand) and r.pos_m == pos
    else:
        assert reason(r) is RejectReason.OUT_OF_WORKSPACE


@settings(max_examples=200, deadline=None)
@given(seqs=st.lists(st.integers(0, 50), min_size=1, max_size=40))
def test_property_accepted_sequence_is_the_running_strict_maximum(seqs):
    v = make_validator()
    best = -1
    for s in seqs:
        r = v.validate(RESET, enc(dict(seq=s, issued_ns=NOW)), NOW)
        if s > best:
            assert isinstance(r, FaultResetCommand)
            best = s
        else:
            assert reason(r) is (RejectReason.DUPLICATE if s == best else RejectReason.REGRESSING)


def test_estops_are_never_refused_for_seq_or_clock():
    """An E-stop with seq 2**63 - 1 does not lock later ones out; any seq, replayed or not,
    and any issue time is accepted."""
    v = make_validator()
    for s, t in ((2**63 - 1, NOW), (0, NOW), (0, NOW), (5, NOW + 10**12), (3, 0)):
        assert isinstance(v.validate(ESTOP, enc(dict(seq=s, issued_ns=t)), NOW), EstopCommand)


def test_seq_jump_and_wrong_setpoint_kind_are_rejected():
    v = make_validator()
    assert isinstance(v.validate(RESET, enc(dict(seq=1, issued_ns=NOW)), NOW), FaultResetCommand)
    r = v.validate(RESET, enc(dict(seq=2 + 1_000_000, issued_ns=NOW)), NOW)
    assert reason(r) is RejectReason.SEQ_JUMP and "1000000" in r.detail
    assert isinstance(v.validate(RESET, enc(dict(seq=1_000_001, issued_ns=NOW)), NOW), FaultResetCommand)
    tcp_only = make_validator(setpoint_kinds=("tcp",))
    r = tcp_only.validate(SP, enc(dict(seq=1, issued_ns=NOW, ttl_s=0.2, kind="platform",
                                       xytheta=[0.1, 0.0, 0.0])), NOW)
    assert reason(r) is RejectReason.WRONG_KIND and "platform" in r.detail


def test_setpoint_issued_ahead_lives_at_most_ttl_max_after_receipt():
    """Issued 0.49 s ahead (within the clock-skew allowance) with ttl 0.5 (= ttl_max): valid
    0.5 s after receipt, not 0.99 s."""
    v = make_validator()
    r = v.validate(SP, enc(dict(seq=1, issued_ns=NOW + 490_000_000, ttl_s=0.5, kind="tcp",
                                pos_m=[0.6, 0.1, 0.5], quat_wxyz=[1.0, 0.0, 0.0, 0.0])), NOW)
    assert isinstance(r, SetpointCommand)
    assert r.expires_ns == NOW + round(v.ttl_max_s * 1e9)


def test_schemas_are_json_schemas_of_every_command():
    assert set(SCHEMAS) == {"setpoint", "estop", "fault_reset", "mode"}
    kinds = {d["properties"]["kind"]["const"]: d for d in SCHEMAS["setpoint"]["$defs"].values()}
    assert set(kinds["tcp"]["properties"]) == {"seq", "issued_ns", "ttl_s", "kind", "pos_m",
                                               "quat_wxyz"}
    assert set(kinds["platform"]["required"]) == {"seq", "issued_ns", "ttl_s", "kind", "xytheta"}
    assert kinds["tcp"]["properties"]["quat_wxyz"]["minItems"] == 4
    assert kinds["tcp"]["properties"]["quat_wxyz"]["maxItems"] == 4
    assert SCHEMAS["estop"]["required"] == ["seq", "issued_ns"]
    assert SCHEMAS["mode"]["properties"]["seq"]["maximum"] == 2**63 - 1
    for d in (*kinds.values(), SCHEMAS["estop"], SCHEMAS["fault_reset"], SCHEMAS["mode"]):
        assert d["additionalProperties"] is False
    json.dumps(SCHEMAS["setpoint"])  # plain JSON, ready to publish


def test_schemas_agree_with_the_validator_on_the_schema_part():
    """What the validator accepts is valid under SCHEMAS; what it refuses for a schema reason
    (unknown / missing field, wrong type or length, seq range) is not. (One difference: JSON
    Schema counts ``1.0`` as an integer, the validator does not.)"""
    jsonschema = pytest.importorskip("jsonschema")
    good = {SP: tcp(), ESTOP: dict(seq=1, issued_ns=NOW, reason="op"),
            RESET: dict(seq=1, issued_ns=NOW), MODE: dict(seq=1, issued_ns=NOW, mode="hold")}
    for key, d in [*good.items(), (SP, platform())]:
        assert not isinstance(make_validator().validate(key, enc(d), NOW), Rejected)
        jsonschema.validate(d, SCHEMAS[key.rsplit("/", 1)[1]])
    for mutation in ({"seq": True}, {"seq": -1}, {"kind": "arm"}, {"pos_m": [1.0, 2.0]},
                     {"quat_wxyz": [1, 0, 0, 0, 0]}, {"extra": 1}, {"ttl_s": 0}):
        d = {**tcp(), **mutation}
        assert isinstance(make_validator().validate(SP, enc(d), NOW), Rejected)
        assert not jsonschema.Draft202012Validator(SCHEMAS["setpoint"]).is_valid(d), mutation


@pytest.mark.parametrize(
    ("key", "mutation", "expected", "words"),
    [
        (SP, {"seq": True}, RejectReason.WRONG_TYPE, ("seq", "integer", "True")),
        (SP, {"issued_ns": 1.5}, RejectReason.WRONG_TYPE, ("issued_ns", "integer")),
        (SP, {"ttl_s": "0.2"}, RejectReason.WRONG_TYPE, ("ttl_s", "number")),
        (SP, {"pos_m": [1.0, 2.0]}, RejectReason.WRONG_TYPE, ("pos_m", "at least 3")),
        (SP, {"quat_wxyz": [1, 0, 0, 0, 0]}, RejectReason.WRONG_TYPE, ("quat_wxyz", "at most 4")),
        (SP, {"pos_m": [0.5, 0.0, False]}, RejectReason.WRONG_TYPE, ("pos_m.2", "number")),
        (SP, {"ttl_s": 10**400}, RejectReason.NON_FINITE, ("ttl_s", "overflows")),
        (SP, {"seq": -1}, RejectReason.MALFORMED, ("seq", "greater than or equal to 0")),
        (SP, {"ttl_s": 0.0}, RejectReason.MALFORMED, ("ttl_s", "greater than 0")),
        (SP, {"extra": 1, "more": 2}, RejectReason.UNKNOWN_FIELD, ("extra", "more", "pos_m")),
        (SP, {"kind": None}, RejectReason.WRONG_TYPE, ("kind", "tcp, platform")),
        (ESTOP, {"reason": 3}, RejectReason.WRONG_TYPE, ("reason", "string")),
        (ESTOP, {"reason": "x" * 257}, RejectReason.OVERSIZE, ("reason", "256")),
        (MODE, {"mode": ["hold"]}, RejectReason.WRONG_TYPE, ("mode", "string")),
        (RESET, {"mode": "hold"}, RejectReason.UNKNOWN_FIELD, ("mode", "seq, issued_ns")),
    ],
)
def test_rejections_name_the_field_and_what_is_valid(key, mutation, expected, words):
    base = {SP: tcp(), ESTOP: dict(seq=1, issued_ns=NOW), RESET: dict(seq=1, issued_ns=NOW),
            MODE: dict(seq=1, issued_ns=NOW, mode="hold")}[key]
    r = make_validator().validate(key, enc({**base, **mutation}), NOW)
    assert reason(r) is expected
    for w in words:
        assert w in r.detail, (w, r.detail)


def test_number_overflowing_a_double_is_non_finite_and_named():
    r = make_validator().validate(SP, enc(tcp()).replace(b"[0.6, 0.1", b"[0.6, 1e400"), NOW)
    assert reason(r) is RejectReason.NON_FINITE and r.detail.startswith("pos_m.1: ")
    assert "finite" in r.detail


def test_type_errors_are_reported_before_range_errors_and_in_field_order():
    r = make_validator().validate(SP, enc(tcp(seq=-1, ttl_s="x", pos_m=(0.0, None, 0.0))), NOW)
    assert reason(r) is RejectReason.WRONG_TYPE and r.detail.startswith("ttl_s:")
    r = make_validator().validate(SP, enc({**tcp(seq=-1), "quat_wxyz": None}), NOW)
    assert reason(r) is RejectReason.WRONG_TYPE and r.detail.startswith("quat_wxyz:")
    r = make_validator().validate(SP, enc({**tcp(ttl_s="x"), "bogus": 1}), NOW)
    assert reason(r) is RejectReason.UNKNOWN_FIELD


def test_duplicate_field_and_nan_anywhere_in_the_payload_are_refused():
    v = make_validator()
    r = v.validate(SP, b'{"seq": 1, "issued_ns": 1, "seq": 2}', NOW)
    assert reason(r) is RejectReason.MALFORMED and "duplicate key 'seq'" in r.detail
    r = v.validate(ESTOP, b'{"seq": 1, "issued_ns": 1, "reason": "a", "x": {"y": NaN}}', NOW)
    assert reason(r) is RejectReason.NON_FINITE


# --- JSON5 and config loading ----------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    value=st.recursive(
        st.none()
        | st.booleans()
        | st.integers()
        | st.floats(allow_nan=False, allow_infinity=False)
        | st.text(),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(), c, max_size=4),
        max_leaves=20,
    )
)
def test_property_parse_json5_reads_plain_json(value):
    assert parse_json5(json.dumps(value)) == value
    assert parse_json5(json.dumps(value, indent=2, ensure_ascii=False)) == value


def test_parse_json5_extensions():
    text = """
    // comment
    {
      mode: 'peer', /* block
      comment */ "listen": { endpoints: ["tls/127.0.0.1:7447",], },
      n: 0x10, f: .5, g: +1, h: 5., s: 'it\\'s "q"', url: "http://x//y",
    }
    """
    assert parse_json5(text) == {
        "mode": "peer",
        "listen": {"endpoints": ["tls/127.0.0.1:7447"]},
        "n": 16,
        "f": 0.5,
        "g": 1,
        "h": 5.0,
        "s": 'it\'s "q"',
        "url": "http://x//y",
    }
    with pytest.raises(ConfigError, match="line 3"):
        parse_json5("{\n a: 1,\n b: @\n}")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{\n  mode: "peer",\n  mode: "client",\n}\n', "line 3: duplicate key 'mode'"),
        ("{a: {enabled: true},\n b: {enabled: true, s: 'enabled: 1',\n 'enabled': false}}",
         "line 3: duplicate key 'enabled'"),
        ('{"x": 1, /* x: 2 */\n\n "x": 3}', "line 3: duplicate key 'x'"),
        ("[{a: 1}, {a: 2, b: 1, b: 2}]", "line 1: duplicate key 'b'"),
        ("{a: 1,\n a: 2,\n a: 3}", "duplicate key 'a'"),  # three times: no single line
        ("{\n a: 1,\n b: 'open\n}", "line 3, column"),
        ("{a: [[[[" + "[" * 5000 + "]}", "nested too deeply"),
        ("", "not valid JSON5"),
    ],
)
def test_parse_json5_refuses_with_the_line(text, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_json5(text)


def test_parse_json5_joins_escaped_surrogate_pairs():
    assert parse_json5(r'{"\ud834\udd1e": ["\ud83d\ude00", "\udc00"]}') == {"𝄞": ["😀", "\udc00"]}
    assert parse_json5("{a: NaN, b: -Infinity}")["b"] == -math.inf


def test_load_zenoh_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_zenoh_config(tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: peer }")
    with pytest.raises(ConfigError, match="bad.json5"):
        load_zenoh_config(bad)
    unknown = tmp_path / "unknown.json5"
    unknown.write_text("{ mode: 'peer', not_a_zenoh_key: 1 }")
    with pytest.raises(ConfigError, match="zenoh rejects"):
        load_zenoh_config(unknown)
    assert load_zenoh_config(unknown, validate_with_zenoh=False)["not_a_zenoh_key"] == 1
    dup = tmp_path / "dup.json5"
    dup.write_text("{\n mode: 'peer',\n mode: 'client' }")
    for zenoh_too in (True, False):
        with pytest.raises(ConfigError, match=r"dup\.json5: line 3: duplicate key 'mode'"):
            load_zenoh_config(dup, validate_with_zenoh=zenoh_too)
    big = tmp_path / "big.json5"
    big.write_text("{mode: 'peer', // " + "x" * (ZENOH_CONFIG_MAX_BYTES + 1) + "\n}")
    with pytest.raises(ConfigError, match=r"big\.json5: .*larger than 128 KiB"):
        load_zenoh_config(big)
    top = tmp_path / "top.json5"
    top.write_text("[1]")
    with pytest.raises(ConfigError, match="object at the top level"):
        load_zenoh_config(top)


def test_shipped_zenoh_configs_load_and_match_zenohs_parser():
    import zenoh

    files = sorted(ZENOH_DIR.glob("*.json5"))
    assert len(files) >= 6
    for f in files:
        mine = load_zenoh_config(f)
        theirs = zenoh.Config.from_file(str(f))
        assert json.loads(theirs.get_json("mode")) == mine["mode"]
        tls = mine["transport"]["link"]["tls"]
        assert (
            json.loads(theirs.get_json("transport/link/tls/root_ca_certificate"))
            == (tls["root_ca_certificate"])
        )
        assert json.loads(theirs.get_json("scouting/multicast/enabled")) is False


# --- check_zenoh_security --------------------------------------------------------------------


def _prod(listen=("tls/127.0.0.1:7447",), enabled=True, auth="password", **kw) -> TelemetryConfig:
    return TelemetryConfig(
        listen=listen,
        profile="production",
        zenoh_config="zenoh/router-password.json5",
        commands=CommandsConfig(enabled=enabled, auth=auth),
        **kw,
    )


def test_shipped_router_configs_pass_the_audit():
    pw = load_zenoh_config(ZENOH_DIR / "router-password.json5")
    mtls = load_zenoh_config(ZENOH_DIR / "router-mtls.json5")
    assert check_zenoh_security(_prod(auth="password"), pw) == []
    assert check_zenoh_security(_prod(auth="mtls"), mtls) == []
    # the auth mode must match the file
    assert any("enable_mtls" in f for f in check_zenoh_security(_prod(auth="mtls"), pw))
    assert any("dictionary_file" in f for f in check_zenoh_security(_prod(auth="password"), mtls))


def test_shipped_example_passwords_are_refused(tmp_path):
    """The credentials the examples ship with (change-me-*) are flagged by name, and so is a
    credentials file that is not there; a real one passes."""
    pw = load_zenoh_config(ZENOH_DIR / "router-password.json5")
    creds = tmp_path / "configs" / "zenoh" / "credentials.txt"
    creds.parent.mkdir(parents=True)
    missing = check_zenoh_security(_prod(auth="password"), pw, base_dir=tmp_path)
    assert any("cannot be read" in f for f in missing)
    creds.write_text((ZENOH_DIR / "credentials.example.txt").read_text())
    found = check_zenoh_security(_prod(auth="password"), pw, base_dir=tmp_path)
    assert len(found) == 2 and all("example password" in f for f in found)
    assert any("'operator'" in f for f in found)
    creds.write_text("operator:x7-Rq!v2\nviewer:Zp4-0q\n")
    assert check_zenoh_security(_prod(auth="password"), pw, base_dir=tmp_path) == []


def test_development_default_is_clean():
    assert check_zenoh_security(TelemetryConfig(), None) == []
    assert check_zenoh_security({"listen": ["tcp/127.0.0.1:7447"]}, None) == []


def test_production_plain_tcp_listen_is_flagged():
    pw = load_zenoh_config(ZENOH_DIR / "router-password.json5")
    findings = check_zenoh_security(_prod(listen=("tcp/127.0.0.1:7447",)), pw)
    assert any("telemetry.listen" in f and "tcp/127.0.0.1:7447" in f for f in findings)
    zc = json.loads(json.dumps(pw))
    zc["listen"]["endpoints"] = ["tcp/0.0.0.0:7447"]
    findings = check_zenoh_security(_prod(), zc)
    assert any("listen.endpoints" in f and "tcp/0.0.0.0:7447" in f for f in findings)
    # a dict telemetry section works the same
    findings = check_zenoh_security(
        {"profile": "production", "listen": ["tcp/127.0.0.1:7447"], "commands": {"enabled": False}},
        pw,
    )
    assert any("tcp/127.0.0.1:7447" in f for f in findings)


@pytest.mark.parametrize("acl_change", ["allow", "missing", "disabled"])
def test_production_acl_not_default_deny_is_flagged(acl_change):
    zc = load_zenoh_config(ZENOH_DIR / "router-password.json5")
    if acl_change == "allow":
        zc["access_control"]["default_permission"] = "allow"
        needle = "default_permission"
    elif acl_change == "missing":
        del zc["access_control"]
        needle = "access_control: missing"
    else:
        zc["access_control"]["enabled"] = False
        needle = "access_control.enabled"
    for tel in (_prod(), _prod(enabled=False)):
        assert any(needle in f for f in check_zenoh_security(tel, zc)), tel


def test_commands_with_auth_none_is_flagged_in_any_profile():
    dev = TelemetryConfig(commands=CommandsConfig(enabled=True, auth="none"))
    findings = check_zenoh_security(dev, None)
    assert any("telemetry.commands.auth" in f and "password, mtls" in f for f in findings)
    assert any("zenoh_config" in f for f in findings)
    assert any("tcp/127.0.0.1:7447" in f for f in findings)  # commands over plain tcp


def test_production_without_zenoh_config_or_with_multicast_is_flagged():
    findings = check_zenoh_security(_prod(enabled=False, multicast_scouting=True), None)
    assert any("telemetry.zenoh_config" in f for f in findings)
    assert any("multicast" in f for f in findings)
