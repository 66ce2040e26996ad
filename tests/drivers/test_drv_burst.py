"""drivers.burst: the ``rover_hil_burst`` python-can interface (bursts over UDP multicast).

Everything that opens a socket runs inside a loopback-only network namespace
(``tests/netns.py``), through the scenarios of ``netns_burst_peer.py``; each prints its
observations as one JSON line, asserted here. No timing assertions: waits are hang guards.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest
from netns import REPO_ROOT, netns_shell, requires_netns, run_in_netns

from drivers import burst
from drivers.burst import (
    DEFAULT_GROUP,
    HEADER_SIZE,
    INTERFACE_NAME,
    RECORD_SIZE,
    BurstMulticastBus,
    build_datagram,
    encode_record,
)

PEER = str(Path(__file__).with_name("netns_burst_peer.py"))
ENTRY_POINT = f"{INTERFACE_NAME} = drivers.burst:BurstMulticastBus"
BURST = 18


def _last_json(r: subprocess.CompletedProcess[str]) -> dict:
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _scenario(name: str, *args: str, env: dict[str, str] | None = None,
              timeout_s: float = 120) -> dict:
    return _last_json(run_in_netns([sys.executable, PEER, name, *args], timeout_s=timeout_s,
                                   env=env))


@pytest.fixture
def entry_point_path(tmp_path: Path) -> str:
    """A PYTHONPATH on which importlib.metadata finds a distribution that registers the
    ``can.interface`` entry point (what the pyproject entry point will do once installed)."""
    dist = tmp_path / "rover_hil_burst_ep-0.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: rover-hil-burst-ep\n"
                                   "Version: 0.0\n")
    (dist / "entry_points.txt").write_text(f"[can.interface]\n{ENTRY_POINT}\n")
    return f"{tmp_path}:{REPO_ROOT}"


def _f(m: can.Message) -> list:
    """The fields a frame must keep across the wire."""
    return [m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc,
            bytes(m.data).hex()]


# --- no sockets needed ------------------------------------------------------------------------
def test_fd_true_is_rejected_naming_the_option():
    with pytest.raises(can.CanInterfaceNotImplementedError, match=r"fd=True"):
        BurstMulticastBus(DEFAULT_GROUP, 43113, fd=True)


@pytest.mark.parametrize("kwargs, match", [
    ({"channel": "can0"}, "IPv4 multicast"),
    ({"channel": "10.1.2.3"}, "not a multicast"),
    ({"port": 0}, "port"),
    ({"port": 70000}, "port"),
    ({"port": "x"}, "port"),
    ({"max_burst_frames": 0}, "max_burst_frames"),
    ({"max_burst_frames": 5000}, "max_burst_frames"),
])
def test_bad_arguments_are_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BurstMulticastBus(**kwargs)


def test_datagram_layout_is_the_documented_one():
    assert (HEADER_SIZE, RECORD_SIZE) == (20, 13)
    msgs = [
        can.Message(arbitration_id=0x123, data=b"\xAA", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True),
        can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes(range(1, 9))),
    ]
    d = build_datagram(0x0102030405060708, 7, msgs)
    assert d == bytes.fromhex(
        "5242" "01" "00" "0807060504030201" "07000000" "0400" "0000"
        "23010000" "01" "aa00000000000000"          # 11-bit id, DLC 1
        "f0debc9a" "00" "0000000000000000"          # bit 31: extended, DLC 0
        "ff070040" "08" "0000000000000000"          # bit 30: RTR, requested DLC 8, no data
        "400000a0" "08" "0102030405060708")         # bits 31+29: error frame class 0x40
    assert len(d) == HEADER_SIZE + 4 * RECORD_SIZE
    assert build_datagram(1, 2**32 + 5, [])[12:16] == (5).to_bytes(4, "little")


def test_encode_record_refuses_what_classic_can_cannot_carry():
    with pytest.raises(can.CanOperationError, match="FD"):
        encode_record(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
    with pytest.raises(ValueError, match="0..8 bytes"):
        encode_record(can.Message(arbitration_id=1, data=bytes(9), is_extended_id=False))
    with pytest.raises(ValueError, match="11-bit"):
        encode_record(can.Message(arbitration_id=0x800, is_extended_id=False))
    with pytest.raises(ValueError, match="too many|at most"):
        build_datagram(1, 0, [can.Message(arbitration_id=1)] * (burst.MAX_BURST_FRAMES + 1))


def test_detect_available_configs_gives_the_default_channel():
    cfgs = BurstMulticastBus._detect_available_configs()
    assert cfgs == [{"interface": INTERFACE_NAME, "channel": DEFAULT_GROUP, "port": 43113}]


def test_module_never_imports_project_packages():
    code = ("import sys, drivers.burst; print(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('rover_hil', 'sim_backend')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=REPO_ROOT, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


# --- real sockets, inside the namespace -------------------------------------------------------
@requires_netns
def test_two_processes_exchange_bursts_in_order(tmp_path):
    """ping sends 300 bursts of 18 frames (all id kinds, RTR, error frames, DLC 0..8); echo
    sends each burst back as one burst. Order, content and datagram counts are exact."""
    cycles = 300
    r = netns_shell(
        f'$PYTHON {PEER} echo --port 43201 --cycles {cycles} > "$OUT/echo" 2>&1 & E=$!\n'
        f'$PYTHON {PEER} ping --port 43201 --cycles {cycles} > "$OUT/ping" 2>&1 & P=$!\n'
        'wait $E; e=$?; wait $P; p=$?\n'
        'cat "$OUT/echo"; echo; cat "$OUT/ping"; exit $((e + p))\n',
        timeout_s=180, env={"OUT": str(tmp_path)})
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    echo, ping = (next(x for x in lines if x["role"] == role) for role in ("echo", "ping"))
    assert ping["mismatches"] == 0, ping["first_bad"]
    assert ping["received"] == cycles * BURST
    assert ping["stats"]["datagrams_sent"] == cycles  # one datagram per burst
    assert ping["stats"]["frames_sent"] == cycles * BURST
    # its own bursts: dropped by the kernel's socket filter, never read
    assert ping["stats"]["own_filter"] and ping["stats"]["own_dropped"] == 0
    assert echo["stats"]["datagrams_received"] == cycles
    assert echo["stats"]["frames_received"] == cycles * BURST
    # echo: its READY announcements plus exactly one datagram per echoed burst
    assert echo["stats"]["datagrams_sent"] == echo["readies"] + cycles
    assert ping["stats"]["datagrams_lost"] == echo["stats"]["datagrams_lost"] == 0
    assert ping["stats"]["malformed_dropped"] == echo["stats"]["malformed_dropped"] == 0


@requires_netns
def test_own_frames_dropped_unless_receive_own_messages():
    out = _scenario("own", "--port", "43202")
    sent = [x[:6] for x in out["sent"]]
    assert [x[:6] for x in out["own_got"]] == sent  # own frames, in order ...
    assert all(x[7] is False for x in out["own_got"])  # ... marked is_rx=False
    assert [x[:6] for x in out["other_got"]] == sent
    assert all(x[7] is True and x[8] == DEFAULT_GROUP for x in out["other_got"])
    assert [x[0] for x in out["mine_got"]] == [0x281, 0x282, 0x283]
    assert out["other_echo"] is None
    assert out["other"]["own_dropped"] == 3 and out["other"]["datagrams_sent"] == 3
    assert not out["other"]["own_filter"]
    # own_filter (the default): the others' frames arrive, its own never do, none is read
    assert [x[0] for x in out["filtered_got"]] == [*range(0x181, 0x186), 0x281, 0x282, 0x283]
    assert [x[0] for x in out["mine_got_filtered"]] == [0x381, 0x382]
    assert out["filtered_echo"] is None
    assert out["filtered"]["own_filter"] and out["filtered"]["own_dropped"] == 0
    assert out["filtered"]["datagrams_sent"] == 2
    assert out["mine"]["own_dropped"] == 0 and out["mine"]["datagrams_received"] == 6
    assert not out["mine"]["own_filter"]  # (receive_own_messages: nothing to filter)


@requires_netns
def test_roundtrip_of_ids_flags_dlc_and_error_frames():
    out = _scenario("roundtrip", "--port", "43203")
    assert [x[:6] for x in out["got"]] == [x[:6] for x in out["sent"]]
    assert all(x[6] is False and x[8] == DEFAULT_GROUP for x in out["got"])
    assert out["timestamps_ok"] and out["data_types"] == ["bytearray"]
    kinds = {(x[1], x[2], x[3]) for x in out["got"]}
    assert {(False, False, False), (True, False, False), (False, True, False),
            (True, True, False), (True, False, True), (False, False, True)} <= kinds
    assert sorted({x[4] for x in out["got"] if not x[2]}) == list(range(9))
    refused = out["refused"]
    assert refused["fd"][0] == "CanOperationError"
    assert all(refused[k][0] == "ValueError"
               for k in ("nine_bytes", "sff_too_big", "eff_too_big", "rtr_dlc_9"))
    assert out["tx"]["datagrams_sent"] == len(out["sent"])  # refused frames sent nothing
    assert out["nothing_more"]


@requires_netns
def test_recv_frames_hands_out_what_recv_would_without_messages():
    """The hook rover_hil_burst gives DriveCanBus: the same frames, order, flags and data as
    recv; through DriveCanBus 11-bit and other data frames as (id, bytes) pairs, the error
    frame as an event, and frames put back first (recv and recv_frames alike)."""
    out = _scenario("frames", "--port", "43209")
    assert [f[:6] for f in out["records"]] == [f[:6] for f in out["sent"]]  # (channel, is_rx: the receiver's)
    assert out["record_of_inverts"] and out["rx_flags"] == [True] and out["nothing_more"]
    data_frames = [f for f in out["sent"] if not f[3]]  # (error frames: events, not frames)
    assert [[p[0], p[1]] for p in out["pairs"]] == [[f[0], f[5]] for f in data_frames]
    assert {p[2] for p in out["pairs"]} == {"bytes"}
    assert out["events"] == ["bus_off"]  # (its class 0x40 is CAN_ERR_BUSOFF)
    assert out["first_after_put_back"] == [data_frames[3][0], data_frames[3][5]]
    assert out["rest_after_put_back"] == [[f[0], f[5]] for f in data_frames[4:]]
    assert out["received"] == len(data_frames)


def test_error_frame_as_the_emulator_injects_it_keeps_its_fields():
    """Message(is_error_frame=True, arbitration_id=0x40, data=8 bytes): bus-off injection."""
    m = can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes(8))
    rec = encode_record(m)
    recs = burst._decode_records(memoryview(rec), 1.0, True)
    assert recs is not None
    got = burst.message_of(recs[0], DEFAULT_GROUP)
    assert _f(got) == _f(m) and got.is_error_frame
    assert burst.record_of(got) == recs[0]


@requires_netns
def test_burst_mode_sends_one_datagram_per_burst():
    out = _scenario("burst", "--port", "43204")
    # nothing leaves before the burst is flushed
    assert out["pending_before"] == 10 and out["sent_before"] == 0 and out["rx_before"]
    # (a) turning to receive flushes: one datagram with all 10 frames, in order
    assert out["after_recv"]["datagrams_sent"] == 1 and out["after_recv"]["frames_sent"] == 10
    assert out["after_recv"]["flushes"] == 1
    assert out["got1"] == [0x300 + i for i in range(10)]
    assert out["rx1"]["datagrams_received"] == 1 and out["rx1"]["frames_received"] == 10
    # (b) explicit flush(); an empty flush sends nothing
    assert out["flush_n"] == 5 and out["flush_empty"] == 0
    assert out["got2"] == [0x400 + i for i in range(5)]
    assert out["rx2"]["datagrams_received"] == 2
    # (c) max_burst_frames=4: 10 sends -> 2 datagrams + 2 pending; flush_tx_buffer discards;
    # (d) shutdown() flushes what is pending
    assert out["small_sent"] == 2 and out["small_pending"] == 2
    assert out["small_after_discard"] == 0
    assert out["small_stats"]["datagrams_sent"] == 3 and out["small_stats"]["frames_sent"] == 9
    assert out["got3"] == [0x500 + i for i in range(8)] + [0x50A]
    assert out["rx3"]["datagrams_received"] == 5
    # burst=False: one datagram per send, at once
    assert out["imm_stats"]["datagrams_sent"] == 3 and out["imm_stats"]["flushes"] == 0
    assert out["got4"] == [0x600, 0x601, 0x602]


@requires_netns
def test_send_while_another_thread_is_blocked_in_recv_goes_out_at_once():
    out = _scenario("blocked", "--port", "43205")
    assert out["pending_after_send"] == 0
    assert out["peer_got"][:6] == [0x601, False, False, False, 8, "4000100000000000"]
    assert out["still_blocked"]  # the peer had the frame while the receiver still waited
    assert out["thread_got"][0] == 0x581  # ... and the receiver then got the reply
    assert out["stats"]["datagrams_sent"] == 1 and out["stats"]["flushes"] == 1


@requires_netns
def test_malformed_datagrams_are_counted_and_dropped():
    out = _scenario("malformed", "--port", "43206")
    assert out["got"][:6] == [0x123, False, False, False, 2, "aabb"]
    assert out["stats"]["malformed_dropped"] == out["bad_sent"] == 8
    assert out["stats"]["datagrams_received"] == 1
    assert out["then"]


@requires_netns
def test_recv_0_finds_a_frame_queued_behind_dropped_datagrams():
    out = _scenario("nonblocking", "--port", "43212")
    assert out["witness_got"] == [0x111, 0x222]
    assert out["got"] == 0x222
    assert out["stats"]["own_dropped"] == 1 and out["stats"]["malformed_dropped"] == 1


@requires_netns
def test_sequence_gaps_are_counted_per_sender():
    out = _scenario("gap", "--port", "43207")
    assert out["got"] == list(range(10))  # every datagram delivered, the late one too
    assert out["lost1"] == 7 and out["lost2"] == 0  # 3 + 3 (sender A) + 1 (C after a wrap)
    st = out["stats"]
    assert st["datagrams_lost"] == 7 and st["out_of_order"] == 1 and st["senders"] == 3
    assert out["lost3"] == 2 and out["stats_after"]["datagrams_lost"] == 9
    assert st["malformed_dropped"] == 0


@requires_netns
def test_notifier_with_buffered_reader_and_asyncio_get_every_frame():
    out = _scenario("notifier", "--port", "43208")
    assert out["thread_got"] == out["expected"]
    # asyncio: the Notifier selects on fileno(); 20 frames arrive in ONE datagram and
    # must all be handed out although the socket itself is readable only once
    assert out["async_got"] == [0x700 + i for i in range(20)]


@requires_netns
def test_shutdown_is_idempotent_and_wakes_a_blocked_receiver():
    out = _scenario("shutdown", "--port", "43209")
    assert out["woken"]
    assert out["result"] == ["error", "'CanOperationError'"]
    assert out["send"] == out["recv"] == out["fileno"] == "CanOperationError"
    assert out["ctx_shut"] and out["ctx_stats"]["datagrams_sent"] == 1


def _check_canbus(out: dict) -> None:
    assert out["registered"] and out["backend"] == ["drivers.burst", "BurstMulticastBus"]
    assert out["classes"] == ["BurstMulticastBus", "BurstMulticastBus"]
    assert out["protocol"] == "CAN_20" and out["state"] == "ACTIVE"
    assert out["channel_info"] == f"{INTERFACE_NAME} {DEFAULT_GROUP}:43210"
    assert out["filtered_got"] == [0x181, 0x182]  # can_filters applied
    assert {"interface": INTERFACE_NAME, "channel": DEFAULT_GROUP, "port": 43113} in \
        out["configs"]


@requires_netns
def test_can_bus_through_the_can_interface_entry_point(entry_point_path):
    """can.Bus(interface="rover_hil_burst", ...) via an importlib.metadata entry point (a
    throw-away dist-info on PYTHONPATH, until pyproject.toml registers it)."""
    _check_canbus(_scenario("canbus", "--port", "43210",
                            env={"PYTHONPATH": entry_point_path}))


@requires_netns
@pytest.mark.skipif(INTERFACE_NAME not in can.interfaces.BACKENDS,
                    reason=f"entry point can.interface:{INTERFACE_NAME} not registered in "
                    "this environment (add it to pyproject.toml and reinstall)")
def test_can_bus_through_the_installed_entry_point():
    _check_canbus(_scenario("canbus", "--port", "43210"))


@requires_netns
def test_can_logger_joins_as_a_foreign_tool(entry_point_path, tmp_path):
    """python -m can.logger hears our frames (bus keywords go through --bus-kwargs)."""
    r = netns_shell(
        'PYTHONUNBUFFERED=1 $PYTHON -m can.logger -i rover_hil_burst -c 239.74.163.2 '
        '--bus-kwargs port=43211 > "$OUT/log" 2>&1 &\n'
        'LP=$!\n'
        f'$PYTHON {PEER} send-until --port 43211 --file "$OUT/log" --needle "de ad be ef"\n'
        'kill -TERM $LP; wait $LP; cat "$OUT/log"\n',
        timeout_s=120, env={"OUT": str(tmp_path), "PYTHONPATH": entry_point_path})
    assert r.returncode == 0, r.stdout + r.stderr
    sent = next(json.loads(x) for x in r.stdout.splitlines() if x.startswith("{"))
    assert sent["seen"], r.stdout + r.stderr
    assert "Connected to BurstMulticastBus: rover_hil_burst 239.74.163.2:43211" in r.stdout


def _run_bpf(prog: list[tuple[int, int, int, int]], packet: bytes) -> int:
    """A classic BPF interpreter for the opcodes of own_filter_program (ld len / abs w, h, b;
    jge, jeq with k; ret k); an out-of-bounds load returns 0, as the kernel does."""
    a, pc = 0, 0
    while True:
        code, jt, jf, k = prog[pc]
        pc += 1
        if code == 0x80:
            a = len(packet)
        elif code in (0x20, 0x28, 0x30):
            n = {0x20: 4, 0x28: 2, 0x30: 1}[code]
            if k + n > len(packet):
                return 0
            a = int.from_bytes(packet[k:k + n], "big")
        elif code in (0x35, 0x15):
            pc += jt if (a >= k if code == 0x35 else a == k) else jf
        elif code == 0x06:
            return k
        else:
            raise AssertionError(f"opcode 0x{code:02X}")


def test_own_filter_drops_only_own_datagrams_of_this_interface():
    """The kernel filter's program: a datagram of ours (magic, version 1, our sender id) is
    dropped; another sender, another magic or version, or anything shorter than a header (the
    receiver counts those as malformed) is accepted. The packet starts with the UDP header."""
    me = 0x0123456789ABCDEF
    prog = burst.own_filter_program(me)
    udp = bytes(8)
    ours = build_datagram(me, 7, [can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)])
    assert _run_bpf(prog, udp + ours) == 0
    assert _run_bpf(prog, udp + build_datagram(me, 0, [])) == 0  # (a header alone: ours)
    assert _run_bpf(prog, udp + build_datagram(me ^ 1, 7, [])) != 0
    assert _run_bpf(prog, udp + build_datagram(me ^ (1 << 63), 7, [])) != 0
    assert _run_bpf(prog, udp + b"XB" + ours[2:]) != 0  # another magic
    assert _run_bpf(prog, udp + ours[:2] + b"\x02" + ours[3:]) != 0  # another version
    assert _run_bpf(prog, udp + ours[:HEADER_SIZE - 1]) != 0  # short: the receiver counts it
    assert _run_bpf(prog, udp + b"garbage") != 0 and _run_bpf(prog, udp) != 0
