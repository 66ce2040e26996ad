"""Item 3: a drive faults with EMCY; a drive starts in fault and pre-operational.

Pass: ``safe`` in the cycle that reads the EMCY; no torque reaches a drive until it is enabled (two
consecutive "operation enabled" statuswords) and the daemon armed; a fault reset walks the CiA 402
state machine again (0x0080 -> 0x0006 -> 0x0007 -> 0x000F) before any torque flows.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from daemonkit import FakeRun, Peer, first_safe, run, scenario, wait_until

from drivers import codec
from drivers.cia402 import Cia402State, state_from_statusword

ENABLE_CWS = [0x0080, 0x0006, 0x0007, 0x000F]


def _dedup(xs: list[int]) -> list[int]:
    return [x for i, x in enumerate(xs) if i == 0 or x != xs[i - 1]]


def _torque_only_after_two_oe(frames: list[tuple[float, int, bytes, bool]], node: int) -> tuple[int, int]:
    """Check on the wire: every non-zero torque RPDO to ``node`` follows two consecutive
    operation-enabled TPDO1 of that node since its last non-enabled one. Returns (torque RPDOs, OE)."""
    oe_streak = 0
    n_torque = 0
    hist: list[str] = []
    for _, cob, data, _ in frames:
        if cob == codec.COB_TPDO1 + node and len(data) == 8:
            st = state_from_statusword(codec.decode_tpdo1(data).statusword)
            oe_streak = oe_streak + 1 if st is Cia402State.OPERATION_ENABLED else 0
            hist.append(f"T:{st.value}")
        elif cob == codec.COB_SYNC:
            hist.append("S")
        elif cob == codec.COB_RPDO1 + node and len(data) == 4:
            r = codec.decode_rpdo1_cst(data)
            hist.append(f"R:{r.controlword:x}/{r.target_torque_permille}")
            if r.target_torque_permille != 0:
                n_torque += 1
                assert oe_streak >= 2 and r.controlword == 0x000F, (oe_streak, r, " ".join(hist[-40:]))
    return n_torque, oe_streak


def test_drive_starting_in_fault_and_pre_operational(figures: Any) -> None:
    with FakeRun() as fr:
        fr.start_drives()
        time.sleep(0.2)
        fr.fakes["arm"].inject_fault(3, 0x5530)  # arm drive 3 is in fault before the daemon starts
        time.sleep(0.2)
        assert fr.node("arm", 3).state is Cia402State.FAULT
        assert all(n.nmt_state == codec.HB_PRE_OPERATIONAL for n in fr.fakes["wheels"].nodes)
        fr.daemon.start()
        summary = fr.daemon.run(max_cycles=60)
        frames = list(fr.peers["arm"].frames)
        wframes = list(fr.peers["wheels"].frames)
    cws = _dedup([codec.decode_rpdo1_cst(d).controlword for _, i, d, _ in frames if i == 0x203 and len(d) == 4])
    assert cws[:5] == [0x0000, *ENABLE_CWS], [hex(c) for c in cws]
    states = _dedup([state_from_statusword(codec.decode_tpdo1(d).statusword).value
                     for _, i, d, _ in frames if i == 0x183 and len(d) == 8])
    assert states[:5] == ["fault", "switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled"]
    n3, _ = _torque_only_after_two_oe(frames, 3)
    assert n3 > 10  # torque did flow once enabled and armed
    # pre-operational: no TPDO and no torque before the NMT start
    t_start = min(t for t, i, d, _ in wframes if i == 0 and d[:1] == b"\x01")
    assert not [1 for t, i, _, _ in wframes if 0x181 <= i <= 0x188 and t < t_start]
    pre = [t for t, i, d, _ in wframes if 0x701 <= i <= 0x708 and d == b"\x7f"]
    assert pre and min(pre) < t_start
    for n in range(1, 5):
        _torque_only_after_two_oe(wframes, n)
    assert summary.final_mode == "running"
    figures("3", {
        "title": "Drive starts in fault (arm 3, 0x5530) and all drives pre-operational (drivers.fake)",
        "injected": "fault before start-up; NMT state pre-operational until the daemon's NMT start",
        "daemon": "controlwords to arm 3: " + " -> ".join(f"0x{c:04X}" for c in cws[:5])
                  + "; statusword states: " + " -> ".join(states[:5]) + "; no TPDO before NMT start",
        "lost": f"nothing: {n3} torque RPDOs to arm 3, every one after two consecutive operation-enabled "
                "statuswords",
    })


def test_emcy_fault_safe_and_fault_reset_walks_state_machine(figures: Any) -> None:
    sc = scenario(faults=[{"kind": "drive_fault", "bus": "arm", "node": 2, "t_s": 0.4, "error_code": 0x2310}])
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["d"], st["peer"] = d, Peer.on(d, "arm")

    def progress(k: int) -> None:
        if k == 150:
            st["t_reset"] = time.time()
            st["reset"] = st["d"].fault_reset()

    try:
        res, rec = run(sc, 0.9, daemon_hook=hook, progress=progress)
    finally:
        st["peer"].close()
    frames = st["peer"].frames
    cycles = rec.cycles()
    first = first_safe(cycles)
    emcy_cycle = min(m["cycle"] for m in rec.raw("arm")
                     if any(f["dir"] == "rx" and f["id"] == 0x82 for f in m["frames"]))
    assert first == emcy_cycle
    del res  # the reasons were cleared by the reset; the safety events keep them
    why = [e for e in rec.events("safety") if e.startswith("safe:")]
    assert any("emcy" in e and "0x2310" in e for e in why), why
    assert st["reset"] is True
    modes = {c["cycle"]: c["mode"] for c in cycles}
    assert all(modes[k] == "safe" for k in range(first, 151))  # latched until the reset
    assert all(modes[k] == "running" for k in range(151, len(cycles) + 1))
    after = [f for f in frames if f[0] >= st["t_reset"]]
    cws = _dedup([codec.decode_rpdo1_cst(d).controlword for _, i, d, _ in after if i == 0x202 and len(d) == 4])
    assert cws[1:5] == ENABLE_CWS, [hex(c) for c in cws]
    t_emcy = min(t for t, i, _, _ in frames if i == 0x82)  # the sniffer joined after start-up
    n2, _ = _torque_only_after_two_oe([f for f in frames if f[0] >= t_emcy], 2)
    assert n2 > 0
    faulted = [d for t, i, d, _ in frames if i == 0x202 and len(d) == 4 and t >= t_emcy]
    figures("3", {
        "title": "Drive fault with EMCY (arm 2, 0x2310 at t = 0.4 s), fault reset in cycle 150",
        "injected": "drive_fault: FAULT state, 0x603F, EMCY",
        "daemon": f"EMCY read in cycle {emcy_cycle}, safe in cycle {first} ({'; '.join(why)}); latched to cycle 150; reset walks "
                  + " -> ".join(f"0x{c:04X}" for c in cws[1:5]) + "; running from cycle 151",
        "lost": f"no torque to arm 2 between the fault and two operation-enabled statuswords "
                f"({len(faulted)} RPDOs checked)",
    })


def test_drive_in_fault_with_a_late_first_tpdo_is_still_reset() -> None:
    """Arm drive 3 is in fault and misses the first SYNC of the enable sequence (it answers from the
    second SYNC on): the enable must still reset it."""
    with FakeRun() as fr:
        fake = fr.fakes["arm"]
        fake.silent.add(3)
        fr.start_drives()
        time.sleep(0.2)
        fake.inject_fault(3, 0x5530)
        time.sleep(0.2)
        seen = {"syncs": 0}

        def unsilence() -> None:  # after the first SYNC was answered without node 3
            while seen["syncs"] < 2:
                seen["syncs"] = sum(1 for _, i, _, _ in list(fr.peers["arm"].frames) if i == codec.COB_SYNC)
                time.sleep(0.0005)
            fake.silent.discard(3)

        th = threading.Thread(target=unsilence, daemon=True)
        th.start()
        fr.daemon.start()  # raises StartupError today
        th.join(5)
        assert fr.node("arm", 3).state is Cia402State.OPERATION_ENABLED


def test_a_start_up_that_fails_half_way_leaves_no_drive_enabled() -> None:
    """Arm drive 6 never takes "enable operation" (it stays switched on) while the other 13 drives
    are enabled: start-up fails, and when ``start()`` returns -- not 500 ms later by the
    master-heartbeat watchdog -- every drive side is out of operation enabled (its own state
    machine is the judge), the stop walked quick stop -> disable on the wire, and the log says why."""
    import pytest

    from rover_hil.errors import StartupError

    with FakeRun() as fr:
        enabled: set[tuple[str, int]] = set()  # every drive the enable sequence really enabled

        def record(bus: str, node: Any, original: Any) -> Any:
            def apply(now_ns: int) -> None:
                if node.node_id == 6 and bus == "arm" and node._pending is not None \
                        and node._pending[0] & 0x000F == 0x000F:
                    node._pending = (0x0007, node._pending[1])  # keeps "switch on", drops "enable"
                original(now_ns)
                if node.state is Cia402State.OPERATION_ENABLED:
                    enabled.add((bus, node.node_id))
            return apply

        for bus, fake in fr.fakes.items():
            for node in fake.server.nodes.values():
                node._apply_latched = record(bus, node, node._apply_latched)
        fr.start_drives()
        with pytest.raises(StartupError, match=r"node\(s\) \[6\] did not reach operation_enabled"):
            fr.daemon.start()
        states = {(bus, n): node.state for bus, fake in fr.fakes.items() for n, node in fake.server.nodes.items()}
        assert len(enabled) == 13 and ("arm", 6) not in enabled  # the half-way point was real
        assert all(s is not Cia402State.OPERATION_ENABLED for s in states.values()), states
        def cws() -> dict[int, list[int]]:  # (the sniffer reads the bus in its own thread)
            return {n: _dedup([codec.decode_rpdo1_cst(d).controlword for _, i, d, _ in list(fr.peers["arm"].frames)
                               if i == codec.COB_RPDO1 + n and len(d) == 4]) for n in (1, 6)}

        wait_until(lambda: cws()[1][-3:] == [0x000F, 0x0002, 0x0006], 10.0)
        assert cws()[1][-3:] == [0x000F, 0x0002, 0x0006], cws()  # enabled, quick stop, disable (shutdown)
        msgs = fr.rec.events("lifecycle")
        assert any("start-up failed" in m and "stopping the drives" in m for m in msgs), msgs
        assert any("orderly stop: disable" in m for m in msgs), msgs
