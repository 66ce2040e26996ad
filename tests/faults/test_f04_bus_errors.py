"""Item 4: bus-off, error-passive error frames, ``send`` raising (ENOBUFS).

Pass: bus-off -> ``safe`` (``bus_error``) in the cycle that reads it; error-passive -> a warning event,
the rover keeps running; ``send`` failing -> no exception escapes the loop, every failure counted.
"""

from __future__ import annotations

import errno
from typing import Any

import can
from daemonkit import Peer, first_safe, reasons, run, scenario, wheel_rpdos

_CAN_ERR_CRTL = 0x004
_CAN_ERR_BUSOFF = 0x040
_CAN_ERR_CRTL_TX_PASSIVE = 0x20


def test_bus_off_scenario_enters_safe(figures: Any) -> None:
    sc = scenario(faults=[{"kind": "bus_off", "bus": "arm", "t_s": 0.4}])
    res, rec = run(sc, 0.43)  # silent cycles wait out the window: stop soon after
    first = first_safe(rec.cycles())
    err_cycle = min((m["cycle"] for m in rec.raw("arm") if not any(f["dir"] == "rx" for f in m["frames"])
                     and m["cycle"] > 50), default=None)
    off = [m["cycle"] for _, m in rec.of("/rover/lru/evt/bus") if "bus off" in m["message"]]
    assert off and first == off[0]  # safe in the cycle that reads the bus-off
    assert "bus_error" in reasons(res)
    after = wheel_rpdos(rec, first + 1)
    assert after and all(t == 0 for *_, t in after)
    figures("4", {
        "title": "Bus-off (arm bus at t = 0.4 s: error frame, then silence)",
        "injected": "scenario fault bus_off",
        "daemon": f"bus-off read in cycle {off[0]}, safe in cycle {first}, reasons {sorted(set(reasons(res)))}; "
                  f"wheels quick-stopped (torque 0 in {len(after)} RPDOs)",
        "lost": f"arm feedback from cycle {err_cycle} on (the bus is silent); no exception",
    })


def _error_frame(peer: Peer, can_id: int, data: bytes) -> None:
    peer.bus.send(can.Message(arbitration_id=can_id, data=data, is_error_frame=True, is_extended_id=False))
    peer.sent += 1


def test_error_passive_is_a_warning_and_bus_off_frame_is_safe(figures: Any) -> None:
    """Error frames as SocketCAN delivers them, from a third participant: 20 error-passive frames
    (controller problem, TX passive) from cycle 50, then one bus-off frame in cycle 200."""
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["peer"] = Peer.on(d, "wheels", listen=False)

    def progress(k: int) -> None:
        if 50 <= k < 70:
            _error_frame(st["peer"], _CAN_ERR_CRTL, bytes([0, _CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]))
        if k == 200:
            _error_frame(st["peer"], _CAN_ERR_BUSOFF, bytes(8))

    try:
        res, rec = run(scenario(), 0.9, daemon_hook=hook, progress=progress)
    finally:
        st["peer"].close()
    c = res.summary.counters
    modes = {x["cycle"]: x["mode"] for x in rec.cycles()}
    warnings = [e for e in rec.events("bus") if "error_passive" in e]
    assert c.get("ev_error_passive", 0) == 20 and len(warnings) == 20
    assert all(modes[k] == "running" for k in range(1, 201))  # degraded warning only
    assert modes[201] == "safe"  # the bus-off frame read in cycle 201
    assert reasons(res) == ["bus_error"]
    figures("4", {
        "title": "Error frames: 20 error-passive (cycles 50-69), then one bus-off (cycle 200), wheels bus",
        "injected": "SocketCAN-style error frames (CAN_ERR_CRTL/TX_PASSIVE, CAN_ERR_BUSOFF) from a third participant",
        "daemon": f"{c.get('ev_error_passive', 0)} error_passive counted, {len(warnings)} warning events, mode "
                  f"running; bus-off read in cycle 201 -> safe ({', '.join(reasons(res))})",
        "lost": "nothing while error-passive",
    })


def test_a_second_master_on_the_bus_is_safe_and_named(figures: Any) -> None:
    """Another master (say a second rover-hil on the same CAN channels) starts sending RPDOs on
    the wheels bus at cycle 100: the daemon reads the foreign RPDO in the next cycle, goes
    ``safe`` (bus_error) and its event names the bus, the channel and what the other master sent.
    (RPDOs to a node we do not drive: a foreign SYNC would also step the lock-step emulator out
    of count with us, which ends a lock-step run in peer_lost after the hang guard.)"""
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["peer"] = Peer.on(d, "wheels", listen=False)

    def progress(k: int) -> None:
        if k >= 100:
            st["peer"].send(0x264, bytes(8))  # RPDO1 of node 100

    try:
        res, rec = run(scenario(), 0.6, daemon_hook=hook, progress=progress)
    finally:
        st["peer"].close()
    modes = {x["cycle"]: x["mode"] for x in rec.cycles()}
    named = [e for e in rec.events("bus") if "another CANopen master is on bus wheels" in e]
    assert all(modes[k] == "running" for k in range(1, 101))
    assert modes[101] == "safe"
    assert reasons(res) == ["bus_error"]
    assert named and "it sent RPDO1 (0x264)" in named[0]
    figures("4", {
        "title": "A second master: RPDOs from another participant on the wheels bus from cycle 100",
        "injected": "one RPDO1 (0x264, node 100) per cycle from a third participant",
        "daemon": f"second_master read in cycle 101 -> safe ({', '.join(reasons(res))}); event: {named[0][:90]}...",
        "lost": "nothing: the other master is named, the rover held",
    })


class _EnobufsRaw:
    """The daemon's python-can bus with ENOBUFS on a seeded pattern of sends (every ``every``-th
    send in the window), as the kernel reports a full transmit queue."""

    def __init__(self, raw: can.BusABC, every: int) -> None:
        self._raw = raw
        self.every = every
        self.window = False
        self.n = 0
        self.failed = 0
        self.failed_ids: list[int] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.window:
            self.n += 1
            if self.n % self.every == 0:
                self.failed += 1
                self.failed_ids.append(msg.arbitration_id)
                raise can.CanOperationError("Transmit buffer full", error_code=errno.ENOBUFS)
        self._raw.send(msg, timeout=timeout)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._raw, name)


def test_send_enobufs_never_escapes_the_loop(figures: Any) -> None:
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        bus = d.buses["arm"].bus
        st["raw"] = bus.raw = _EnobufsRaw(bus.raw, every=13)

    def progress(k: int) -> None:
        st["raw"].window = 50 <= k < 150

    res, rec = run(scenario(), 0.8, daemon_hook=hook, progress=progress)
    raw = st["raw"]
    c = res.summary.counters
    assert raw.failed > 50
    assert c.get("ev_send_failed", 0) == raw.failed  # every failure counted ...
    assert len([e for e in rec.events("bus") if "send_failed" in e]) == raw.failed  # ... and reported
    assert res.summary.cycles == 200  # the loop ran to the end
    lost_sync = sum(1 for i in raw.failed_ids if i == 0x080)
    lost_hb = sum(1 for i in raw.failed_ids if i == 0x77F)
    first = first_safe(rec.cycles())
    figures("4", {
        "title": "send() raising ENOBUFS (arm bus, every 13th send in cycles 50-149)",
        "injected": f"{raw.failed} failed sends ({lost_sync} SYNC, {lost_hb} master heartbeat, "
                    f"{raw.failed - lost_sync - lost_hb} RPDO)",
        "daemon": f"no exception; {c.get('ev_send_failed', 0)} send_failed counted and reported; "
                  + (f"safe in cycle {first} ({', '.join(reasons(res))})" if first else "mode running throughout"),
        "lost": f"{raw.failed} frames not sent; {c['incomplete_snapshots']} incomplete snapshots",
    })
