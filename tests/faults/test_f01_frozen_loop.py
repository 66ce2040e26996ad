"""Item 1: the daemon's loop freezes while its process lives; nothing keeps the drives fed.

The loop thread is stopped for 1.5 s between two cycles (the emulator, the recorder and everything
else of the process keep running). A third participant on both buses hears every frame.

* Drives on the wall clock (the rover's; here a lock-step master against the emulator's drives on
  the wall clock, so only the freeze matters): no master heartbeat and no SYNC during the freeze (no background sender
  keeps the drives' watchdogs fed); every drive's watchdog trips (EMCY 0x8130) within
  ``safety.master_heartbeat_ms`` of the last master heartbeat plus scheduling slack; the wheels'
  torque is zero afterwards (quick stop); the daemon, resumed, enters ``safe``.
* Lock-step: time is the SYNC count, so a frozen master freezes the simulated world too: no drive
  trips, and the run's frames are byte-identical to the same run without the freeze.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import yaml
from daemonkit import Peer, config, first_safe, run, scenario
from netns import netns_shell, requires_netns

from rover_hil.recorder.logtools import read_messages

FREEZE_S = 1.5
SLACK_MS = 200  # the drive side checks its watchdog every few ms; the machine is shared
# The drives' watchdog in these tests: well inside the freeze, and well above the 100-ms stalls a
# shared machine gives a thread now and then (configs/sim.yaml's 100 ms is judged by item 13).
WATCHDOG = {"safety.master_heartbeat_ms": 500}


def test_frozen_loop_starves_the_drive_watchdogs(figures: Any) -> None:
    sc = scenario()
    hb_ms = config(sc, WATCHDOG).safety.master_heartbeat_ms
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["peers"] = {b: Peer.on(d, b) for b in ("wheels", "arm")}

    def progress(k: int) -> None:
        if k == 100:
            st["t0"] = time.time()
            time.sleep(FREEZE_S)  # the loop thread is frozen; the process lives
            st["t1"] = time.time()

    try:  # the drives on the wall clock (master_heartbeat_ms as configured), the master lock-step
        res, rec = run(sc, 0.6, daemon_hook=hook, progress=progress, emulator_clock="wall",
                       overrides={"safety.heartbeat_timeout_ms": 2000, **WATCHDOG})
    finally:
        for p in st.get("peers", {}).values():
            p.close()
    t0, t1 = st["t0"], st["t1"]
    delays: dict[str, float] = {}
    for bus, peer in st["peers"].items():
        fr = peer.frames
        last_hb = max(t for t, i, _, _ in fr if i == 0x77F and t <= t0 + 0.001)
        fed = [i for t, i, _, _ in fr if t0 + 0.001 < t < t1 and i in (0x77F, 0x080)]
        assert fed == [], f"{bus}: something fed the drives during the freeze"
        nodes = range(1, 9) if bus == "wheels" else range(1, 7)
        for n in nodes:
            emcy = [t for t, i, d, _ in fr if i == 0x80 + n and d[:2] == b"\x30\x81" and t > t0]
            assert emcy, f"{bus}:{n} never reported the heartbeat loss"
            delays[f"{bus}:{n}"] = (emcy[0] - last_hb) * 1000
    assert all(hb_ms <= v <= hb_ms + SLACK_MS for v in delays.values()), delays
    assert all(t1 - t0 > (v / 1000) for v in delays.values())  # they tripped during the freeze
    first = first_safe(rec.cycles())
    assert first == 101  # the cycle after the freeze reads the EMCYs
    truth = [t for t in res.truth if t["cycle"] > first + 1]
    assert truth and all(max(abs(x) for x in t["wheel_torque"]) == 0.0 for t in truth)
    reasons = sorted({t for t, _ in res.summary.safety_reasons})
    figures("1", {
        "title": f"Loop frozen {FREEZE_S} s between cycles 100 and 101 (process alive)",
        "injected": "the loop thread sleeps; emulator, recorder and all other threads run",
        "daemon": f"no SYNC / master heartbeat during the freeze; all 14 drives quick-stopped with EMCY 0x8130 "
                  f"{min(delays.values()):.0f}-{max(delays.values()):.0f} ms after the last master heartbeat "
                  f"(master_heartbeat_ms {hb_ms}); resumed: safe in cycle {first} ({', '.join(reasons)})",
        "lost": f"wheel torque 0 (emulator truth) in all {len(truth)} later cycles",
    })


def _pdo_frames(rec: Any) -> dict[tuple[str, int], list[tuple[int, str]]]:
    return {(bus, m["cycle"]): [(f["id"], f["data"]) for f in m["frames"] if f["id"] < 0x700]
            for bus in ("wheels", "arm") for m in rec.raw(bus)}


def test_frozen_lockstep_loop_freezes_the_simulated_world(figures: Any) -> None:
    """Lock-step: the loop sleeps 1.5 s after cycle 100; nothing trips, the frames are the same as
    without the freeze, and the run ends running."""
    sc = scenario()

    def progress(k: int) -> None:
        if k == 100:
            time.sleep(FREEZE_S)

    res_f, rec_f = run(sc, 0.6, progress=progress, overrides=None)  # the shipped supervision
    res_n, rec_n = run(sc, 0.6, overrides=None)
    frozen, plain = _pdo_frames(rec_f), _pdo_frames(rec_n)
    assert frozen.keys() == plain.keys() and len(frozen) > 2 * 150
    assert [k for k in frozen if frozen[k] != plain[k]] == []
    emcy = [f for fr in frozen.values() for i, f in fr if 0x81 <= i <= 0x8E]
    assert emcy == [] and res_f.summary.final_mode == "running"
    figures("1", {
        "title": f"Lock-step loop frozen {FREEZE_S} s between cycles 100 and 101",
        "injected": "the loop thread sleeps (wall clock); simulated time only advances with SYNC",
        "daemon": f"no drive tripped; PDO/SYNC/EMCY frames of all {len(frozen)} bus-cycles identical to the "
                  f"run without the freeze; mode running",
        "lost": "nothing",
    })


@requires_netns
def test_sigstop_of_the_daemon_process_trips_the_drives(tmp_path: Path, figures: Any) -> None:
    """The real chain (`rover-hil sim`: daemon in the sim process, emulator in its child) in a
    loopback-only namespace, in real time; the sim process alone gets SIGSTOP for 1.5 s, then
    SIGCONT, then SIGTERM. Deadline misses are not a safe trigger here (a shared machine's)."""
    log = tmp_path / "run.mcap"
    cfg = tmp_path / "sim.yaml"
    data = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "sim.yaml").read_text())
    data["safety"]["deadline_miss_limit"] = 100_000
    data["safety"]["master_heartbeat_ms"] = WATCHDOG["safety.master_heartbeat_ms"]
    data["urdf"] = str(Path(__file__).resolve().parents[2] / "configs" / "urdf" / "lru.urdf")
    data["eds"] = {m: str(Path(__file__).resolve().parents[2] / "configs" / "eds" / f"cia402_{m}.eds")
                   for m in ("cst", "csp")}
    cfg.write_text(yaml.safe_dump(data))
    script = f"""
        $PYTHON -m rover_hil.cli sim --no-isolate --config {cfg} --scenario tcp-regulation --realtime --duration 120 --log {log} &
        PID=$!
        for i in $(seq 1 300); do [ -e {log} ] && break; sleep 0.1; done
        sleep 3
        kill -STOP $PID; sleep {FREEZE_S}; kill -CONT $PID
        sleep 2
        kill -TERM $PID
        wait $PID
        echo "exit=$?"
    """
    r = netns_shell(script, timeout_s=180)
    out = r.stdout + r.stderr
    assert "exit=" in out, out[-3000:]
    assert log.exists(), out[-3000:]
    cycles = [m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])]
    # the first cycle after SIGCONT is the one whose period spans the freeze (the Pacer skips the
    # slots that went by); a shared machine may already have gone safe before it (stale feedback
    # in real time), which this test does not judge
    resume = next((c["cycle"] for c in cycles if c["period_us"] > 0.5e6 * FREEZE_S), None)
    assert resume is not None, out[-2000:]
    first = first_safe(cycles)
    assert first is not None and first <= resume + 2, (first, resume, out[-2000:])
    emcy: dict[str, int] = {}
    for bus in ("wheels", "arm"):
        for _, _, m in read_messages(log, topics=[f"/rover/lru/raw/can/{bus}"]):
            for f in m["frames"]:
                if f["dir"] == "rx" and 0x81 <= f["id"] <= 0x88 and f["data"].startswith("3081"):
                    emcy.setdefault(f"{bus}:{f['id'] - 0x80}", m["cycle"])
    assert len(emcy) == 14, emcy  # every drive's watchdog tripped (EMCY 0x8130) ...
    # ... and the daemon read them right after it resumed: in the cycle the stop interrupted (its
    # receive goes on after SIGCONT; the next cycle is the one whose period spans the freeze) or
    # the two after it (the first resumed cycle may already trip on the drives' stale heartbeats)
    assert all(resume - 1 <= k <= resume + 2 for k in emcy.values()), (resume, emcy)
    modes_after = {c["mode"] for c in cycles if c["cycle"] >= resume + 2}
    assert modes_after == {"safe"}
    truth = [m for _, _, m in read_messages(log, topics=["/rover/lru/sim/truth"]) if m["cycle"] > resume + 2]
    assert truth and all(max(abs(x) for x in t["wheel_torque"]) == 0.0 for t in truth)
    figures("1", {
        "title": f"SIGSTOP of the daemon process for {FREEZE_S} s (rover-hil sim, emulator in its own process, netns)",
        "injected": "kill -STOP on the sim process only, kill -CONT, then SIGTERM",
        "daemon": f"all 14 drives reported EMCY 0x8130 (master heartbeat lost), read by the daemon in cycle(s) "
                  f"{sorted(set(emcy.values()))} after SIGCONT; safe from cycle {first} "
                  f"({', '.join(sorted({m['message'].split(':')[1].strip() for _, _, m in read_messages(log, topics=['/rover/lru/evt/safety']) if m['message'].startswith('safe:')}))}); "
                  f"sim {next(x for x in out.splitlines() if x.startswith('exit='))} after SIGTERM",
        "lost": f"wheel torque 0 (emulator truth) in all {len(truth)} later cycles",
    })
