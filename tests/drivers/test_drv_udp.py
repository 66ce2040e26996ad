"""udp_multicast between processes, inside a loopback-only network namespace."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest
from netns import requires_netns, run_in_netns, vcan_available

from drivers.bus import open_bus
from drivers.errors import BusOpenError
from drivers.spec import BusSpec

SCRIPT = str(Path(__file__).with_name("netns_udp_exchange.py"))


def _run_exchange(cycles: int, rate: float, timeout_s: float, *extra: str) -> dict:
    # These tests are about the transport. On a shared 2-core CI machine the master process
    # can be descheduled for > 50 ms, which rightly trips the drives' heartbeat watchdog; that
    # reaction is tested in test_drv_master.py / test_drv_drive.py, so it is off here.
    args = ["--watchdog", "off", *extra] if "--watchdog" not in extra else list(extra)
    r = run_in_netns([sys.executable, SCRIPT, "--cycles", str(cycles), "--rate", str(rate),
                      *args], timeout_s=timeout_s)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _check(result: dict, cycles: int) -> None:
    nodes = {"wheels": 8, "arm": 6}
    for name, st in result["buses"].items():
        assert st["snapshots"] == cycles
        assert st["misordered"] == 0
        assert st["gaps"] == 0, "udp frames lost"
        assert st["dropped"] == 0 and st["send_failed"] == 0
        assert st["stale"] == 0
        # a TPDO1 that missed its deadline must turn up (late) in the next exchange: none lost
        assert st["not_fresh"] - st["late_tpdo1"] <= nodes[name]
        assert st["echoes_dropped"] >= (nodes[name] + 2) * cycles  # own frames filtered
        assert set(st["events"]) <= {"late_frame"}


@requires_netns
def test_udp_two_buses_two_processes():
    res = _run_exchange(1000, 250.0, timeout_s=120)
    _check(res, 1000)


@requires_netns
def test_udp_master_hang_faults_drives_then_fault_reset():
    """Across processes: the master stalls 150 ms -> every drive's watchdog trips (EMCY 0x8130,
    FAULT) -> the master sees the EMCYs, resets the faults, re-enables, and cycling goes on."""
    res = _run_exchange(300, 250.0, 120, "--watchdog", "quick_stop", "--hang-at", "100")
    for name, n_nodes in (("wheels", 8), ("arm", 6)):
        rec = res["recovery"][name]
        assert [list(x) for x in rec["emcy"]] == [[i, 0x8130] for i in range(1, n_nodes + 1)]
        assert rec["fault_nodes"] == list(range(1, n_nodes + 1))
        assert res["buses"][name]["misordered"] == 0 and res["buses"][name]["gaps"] == 0
    assert res["final_all_enabled"]


@pytest.mark.long
@requires_netns
def test_udp_two_buses_10000_cycles(request):
    # the repo's plain `pytest -q` does not deselect `long`: only run when asked for (-m long)
    if "long" not in (request.config.getoption("markexpr") or "") or "not long" in (
            request.config.getoption("markexpr") or ""):
        pytest.skip("soak test (~50 s): run with -m long")
    res = _run_exchange(10_000, 250.0, timeout_s=600)
    _check(res, 10_000)


ECHO_GAP = textwrap.dedent("""
    import json, can
    from drivers.bus import open_bus
    from drivers.spec import BusSpec
    from can.interfaces.udp_multicast import UdpMulticastBus
    spec = BusSpec("t", "udp_multicast", "239.74.163.2", port=43190)
    a, b = open_bus(spec), open_bus(spec)
    out = {"hop_limit": a.raw._multicast.hop_limit}
    for i in range(5):
        a.send_frame(0x181, bytes([i] * 8))
    got_b = [b.recv(1.0) for _ in range(5)]
    out["b_data"] = [bytes(m.data)[0] for m in got_b]
    out["a_got"] = a.recv(0.1)
    out["a_echoes"] = a.stats.echoes_dropped
    # a foreign sender that skips sequence numbers 1..3: b counts 3 lost frames
    raw = UdpMulticastBus(channel="239.74.163.2", port=43190, hop_limit=0, fd=False)
    for seq in (0, 4):
        raw.send(can.Message(arbitration_id=0x182, data=b"x", is_extended_id=False,
                             channel=f"other:{seq}"))
    # garbage datagram on the port: a receive failure event, not a crash
    raw._multicast.send(b"not msgpack")
    b.recv(1.0); b.recv(1.0); b.recv(0.2)
    out["b_gaps"] = b.stats.gaps
    out["b_events"] = sorted({e.kind for e in b.drain_events()})
    raw.shutdown(); a.shutdown(); a.shutdown(); b.shutdown()
    out["a_got"] = repr(out["a_got"])
    print(json.dumps(out))
""")


@requires_netns
def test_udp_echo_filter_gap_count_and_garbage():
    r = run_in_netns([sys.executable, "-c", ECHO_GAP], timeout_s=60)
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["hop_limit"] == 0
    assert out["b_data"] == [0, 1, 2, 3, 4]
    assert out["a_got"] == "None" and out["a_echoes"] == 5
    assert out["b_gaps"] == 3
    assert out["b_events"] == ["gap", "recv_failed"]


def test_socketcan_without_kernel_support_is_a_typed_error():
    if vcan_available():
        pytest.skip("this kernel has vcan0; the missing-SocketCAN path cannot be exercised")
    with pytest.raises(BusOpenError, match="socketcan"):
        open_bus(BusSpec("wheels", "socketcan", "vcan0"))
