"""Item 2: a drive falls silent, its TPDOs come late or intermittently, its heartbeat stops.

Pass: ``safe`` within ``safety.stale_cycles`` cycles of the last good TPDO (silent, late), within
``safety.heartbeat_timeout_ms`` of the last heartbeat (heartbeat lost); losses shorter than
``stale_cycles`` are counted and tolerated (the mode stays running).
"""

from __future__ import annotations

import time
from typing import Any

from daemonkit import ROBUST, FakeRun, config, first_safe, reasons, run, scenario, wheel_rpdos

STALE = config(scenario()).safety.stale_cycles


def _rx_cycles(rec: Any, bus: str, cob: int) -> set[int]:
    return {m["cycle"] for m in rec.raw(bus) if any(f["dir"] == "rx" and f["id"] == cob for f in m["frames"])}


def test_silent_drive_safe_within_stale_cycles(figures: Any) -> None:
    sc = scenario(faults=[{"kind": "node_silent", "bus": "wheels", "node": 3, "t_s": 0.6}])
    res, rec = run(sc, 0.66)  # each cycle without the node waits out the window: stop soon after
    last = max(_rx_cycles(rec, "wheels", 0x183))
    first = first_safe(rec.cycles())
    assert first is not None and last < first <= last + STALE
    assert "stale_feedback" in reasons(res)
    after = wheel_rpdos(rec, first + 1)
    assert after and all(t == 0 for *_, t in after)
    figures("2", {
        "title": "Drive silent (wheels node 3 from t = 0.6 s)",
        "injected": "node_silent: no TPDO, no heartbeat",
        "daemon": f"last TPDO1 in cycle {last}, safe in cycle {first} ({first - last} cycles; bound "
                  f"{STALE}); reason stale_feedback; wheels quick-stopped, torque 0 in {len(after)} RPDOs",
        "lost": f"{first - last - 1} cycle(s) controlled on the last good value of the node",
    })


def test_late_tpdos_safe_within_stale_cycles(figures: Any) -> None:
    """Every frame of arm drive 2 delayed by 400 ms (100 cycles of simulated time): the node's
    feedback is stale for ``stale_cycles`` cycles, then safe."""
    sc = scenario(faults=[{"kind": "delay_frames", "bus": "arm", "node": 2, "t_s": [0.4, 2.0], "delay_ms": 400.0}])
    res, rec = run(sc, 0.45)
    got = _rx_cycles(rec, "arm", 0x182)
    first = first_safe(rec.cycles())
    on_time = [k for k in range(1, 101) if k in got]
    assert first is not None
    last_fresh = max(c["cycle"] for c in rec.cycles() if c["drives"]["arm_2"]["state"] == "operation_enabled" and c["drives"]["arm_2"]["fresh"])
    assert last_fresh < first <= last_fresh + STALE
    assert "stale_feedback" in reasons(res)
    late = res.summary.counters.get("ev_late_frame", 0)
    figures("2", {
        "title": "Drive TPDOs late (arm node 2, +400 ms from t = 0.4 s)",
        "injected": "delay_frames 400 ms on every frame of the node",
        "daemon": f"last fresh TPDO1 in cycle {last_fresh}, safe in cycle {first} (bound {STALE} cycles); "
                  f"{late} late frames counted; reason stale_feedback",
        "lost": f"{first - last_fresh - 1} cycle(s) on the last good value ({len(on_time)} of the first 100 cycles on time)",
    })


def _runs(missing: list[int]) -> list[tuple[int, int]]:
    """(first cycle, length) of every run of consecutive missing cycles."""
    out: list[tuple[int, int]] = []
    for k in missing:
        if out and k == out[-1][0] + out[-1][1]:
            out[-1] = (out[-1][0], out[-1][1] + 1)
        else:
            out.append((k, 1))
    return out


def test_intermittent_losses_below_threshold_are_tolerated(figures: Any) -> None:
    """10 % of arm drive 4's frames dropped (seeded) for 1 s: short losses are counted and ridden
    through; a run of ``stale_cycles`` losses in a row (if the draws make one) enters safe. Each
    miss waits out the lock-step window, so the window is shortened to 200 ms here."""
    sc = scenario(faults=[{"kind": "drop_frames", "bus": "arm", "node": 4, "t_s": [0.2, 1.2],
                           "probability": 0.1, "seed": 11}])
    res, rec = run(sc, 1.3, overrides={**ROBUST, "safety.master_heartbeat_ms": 800})
    cycles = rec.cycles()
    got = _rx_cycles(rec, "arm", 0x184)
    n = len(cycles)
    missing = [k for k in range(1, n + 1) if k not in got]
    runs = _runs(missing)
    long_runs = [r for r in runs if r[1] >= STALE]
    first = first_safe(cycles)
    assert len(missing) > 10  # the fault really bit
    if long_runs:
        k0 = long_runs[0][0]
        assert first is not None and k0 <= first <= k0 + STALE
    else:
        assert first is None, res.summary.safety_reasons
    before = [k for k in missing if first is None or k < first]
    assert res.summary.counters["stale_node_cycles"] >= len(before)  # every miss counted
    assert res.summary.counters["incomplete_snapshots"] >= len(before)
    figures("2", {
        "title": "Intermittent TPDO loss (arm node 4, 10 % of frames dropped, seed 11, 1 s)",
        "injected": f"{len(missing)} cycles without its TPDO1; longest run {max(r[1] for r in runs)} cycles "
                    f"(threshold {STALE})",
        "daemon": (f"tolerated {len(before)} single/short losses, all counted "
                   f"(stale_node_cycles {res.summary.counters['stale_node_cycles']}); "
                   + (f"safe in cycle {first} after the first run of {STALE}" if first else "mode running throughout")),
        "lost": "nothing beyond the missed samples (last good value used for the node)",
    })


def test_heartbeat_lost_safe_within_timeout(figures: Any) -> None:
    """Arm drive 5 stops its heartbeat (0x1017 = 0) while its TPDOs go on (drivers.fake drive side)."""
    hb_ms = 300
    # a wide receive window and a long TPDO staleness bound: on a loaded machine the drive side's
    # thread may answer late for a few cycles, which must not be what trips safe here
    with FakeRun({"safety.heartbeat_timeout_ms": hb_ms, "loop.receive_timeout_ms": 50.0,
                  "safety.stale_cycles": 50}) as fr:
        fr.start_drives()
        fr.daemon.start()
        st: dict[str, Any] = {}

        def progress(k: int) -> None:
            if k == 30:
                fr.node("arm", 5)._set(0x1017, 0, 0)
                st["t_off"] = time.time()
            if fr.daemon.supervisor.mode.value == "safe" and "t_safe" not in st:
                st["t_safe"], st["k_safe"] = time.time(), k

        fr.daemon.run(max_cycles=5000, progress=progress, should_stop=lambda: "t_safe" in st)
        hbs = [t for t, i, _, _ in fr.peers["arm"].frames if i == 0x705]
        reason = fr.daemon.supervisor.reasons
    assert "t_safe" in st
    last_hb = max(hbs)
    dt_ms = (st["t_safe"] - last_hb) * 1000
    assert [t for t, _ in reason] == ["stale_feedback"] and "arm:5" in reason[0][1]
    assert hb_ms <= dt_ms <= hb_ms + 250, dt_ms  # the timeout, plus a cycle and scheduling noise
    figures("2", {
        "title": "Drive heartbeat lost (arm node 5, TPDOs go on; drivers.fake drive side)",
        "injected": "heartbeat producer 0x1017 set to 0 in cycle 30",
        "daemon": f"safe in cycle {st['k_safe']}, {dt_ms:.0f} ms after the last heartbeat "
                  f"(heartbeat_timeout_ms {hb_ms}); reason stale_feedback arm:5",
        "lost": "nothing (the node's TPDOs were still fresh)",
    })

