"""Item 6: a bus flood at a paced high rate, the daemon on its realtime clock.

The drive side is ``drivers.fake`` (answers at once, no physics): the in-process pybullet emulator
shares the GIL with a realtime loop and cannot hold the 3 ms receive window on a loaded machine,
which would trip ``safe`` before the flood starts. The flood offers what a saturated 1 Mbit/s bus
carries (8 000 frames/s). It offered 20 000 until 2026-12-17, more than any real bus carries: the
virtual bus queues without bound what the loop cannot read (a kernel would drop it), and a loop
that could not keep up drained for ever and never sent its SYNC; the drain is now bounded
(``test_a_flood_faster_than_the_drain_does_not_hold_the_sync_back``). A third participant floods the wheels bus with junk frames of the highest priority (COB-ID 0x001)
paced in batches of 20, from cycle 100 on. Pass: deadline misses are detected (counted), the rover
enters ``safe``, no exception escapes, and memory stays bounded: the process RSS at the end of the
flood is within 10 % of its value 1 s into the flood.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from daemonkit import FakeRun, MemRecorder, Peer, first_safe

FLOOD_HZ = 8_000  # offered: what a saturated 1 Mbit/s bus carries (~8 000 frames/s)
BATCH = 20


def _rss_kib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def test_flood_detected_safe_and_memory_flat(figures: Any) -> None:
    st: dict[str, Any] = {"rss": []}
    stop = threading.Event()

    def flood(peer: Peer) -> None:
        t_next = time.monotonic()
        payload = bytes(range(8))
        while not stop.is_set():
            for _ in range(BATCH):
                peer.send(0x001, payload)
            t_next += BATCH / FLOOD_HZ
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:
                t_next = time.monotonic()  # paced: never a catch-up burst


    def progress(k: int) -> None:
        d = fr.daemon
        if k == 99 and d.supervisor.mode.value == "safe":  # scheduling noise before the flood: start clean
            st["pre_reasons"] = [t for t, _ in d.supervisor.reasons]
            st["pre_reset"] = d.fault_reset()
        if k == 100:
            st["t0"], st["sent0"] = time.monotonic(), st["peer"].sent
            st["th"].start()
        if k > 100 and k % 25 == 0:
            st["rss"].append((time.monotonic() - st["t0"], _rss_kib()))

    rec = MemRecorder(keep_raw=False)
    # the criterion is the deadline supervision: feedback freshness relaxed (50 cycles) so the
    # shared machine's scheduling noise in the 3 ms receive window does not trip it first
    with FakeRun({"safety.heartbeat_timeout_ms": 2000, "safety.stale_cycles": 50}, clock="realtime",
                 recorder=rec, sniff=False) as fr:  # a sniffer would store every junk frame
        fr.start_drives()
        fr.daemon.start()
        st["peer"] = Peer(fr.cfg.buses["wheels"].channel, listen=False)
        st["th"] = threading.Thread(target=flood, args=(st["peer"],), daemon=True)
        try:
            summary = fr.daemon.run(max_cycles=750, progress=progress)
        finally:
            stop.set()
            if st["th"].is_alive():
                st["th"].join(5)
            t1 = time.monotonic()
            st["peer"].close()
    why = [t for t, _ in summary.safety_reasons]
    sent = st["peer"].sent - st["sent0"]
    rate = sent / (t1 - st["t0"])
    timing = summary.timing
    overruns = int(timing.get("overruns", 0)) if isinstance(timing, dict) else 0
    cyc = rec.cycles()
    first = first_safe([c for c in cyc if c["cycle"] > 100])
    assert first is not None, summary.safety_reasons  # safe during the flood
    assert overruns > 0  # deadline misses detected
    ov = {c["cycle"]: c["overruns"] for c in cyc}
    n_flood = len(cyc) - 100
    rate_before, rate_flood = ov[100] / 100, (ov[len(cyc)] - ov[100]) / n_flood
    # the flood makes the loop miss (more of) its deadlines; on a loaded 2-core machine the loop may
    # already miss many before it, so "more, or all" is the robust form of the criterion
    assert rate_flood > 0.1 and (rate_flood > 1.5 * rate_before or rate_flood >= 0.99), (rate_before, rate_flood)
    assert set(why) & {"deadline_misses", "stale_feedback"}
    rss = st["rss"]
    base = next(v for t, v in rss if t >= 1.0)
    end = rss[-1][1]
    assert end <= 1.10 * base, (base, end, rss)
    dropped = summary.counters["dropped_frames"]
    assert dropped > 0  # the junk was read and counted, not accepted
    figures("6", {
        "title": f"Bus flood: junk COB-ID 0x001 on the wheels bus from cycle 100 (realtime loop, drivers.fake), offered {FLOOD_HZ} frames/s",
        "injected": f"{sent} frames at {rate:.0f} frames/s achieved (paced, batches of {BATCH})",
        "daemon": f"{overruns} deadline overruns counted ({rate_before * 100:.0f} % of cycles before the flood, "
                  f"{rate_flood * 100:.0f} % during); safe in cycle {first} ({', '.join(why)}); "
                  + (f"[noise before the flood: {', '.join(st['pre_reasons'])}, reset in cycle 99] " if "pre_reasons" in st else "")
                  + f"{dropped} junk frames read and dropped; no exception",
        "lost": f"RSS {base / 1024:.1f} MiB 1 s into the flood, {end / 1024:.1f} MiB at its end "
                f"({(end / base - 1) * 100:+.1f} %, bound +10 %)",
    })
