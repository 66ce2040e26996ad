"""Multi-process udp_multicast exchange: fake drives in child processes, the master here.

Run INSIDE a loopback-only network namespace (tests/netns.py does that), e.g.::

    python tests/drivers/netns_udp_exchange.py --cycles 2000 --rate 1000 --buses wheels,arm

Prints one JSON object: per bus the number of snapshots, incomplete ones, misordered cycle
numbers, non-fresh node samples, udp gaps and dropped echoes, plus the per-cycle I/O time of
all buses together (median / p99 / max, microseconds).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drivers.bus import open_bus
from drivers.demo import arm_actuators, udp_buses, wheels_actuators
from drivers.fake import EDS_DIR
from drivers.master import DriveBus, NodeCommand, exchange_all


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cycles", type=int, default=2000)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--buses", default="wheels,arm")
    p.add_argument("--receive-timeout", type=float, default=0.010)
    p.add_argument("--hang-at", type=int, default=-1,
                   help="before this cycle the master stops for --hang-s (no SYNC, no heartbeat),"
                        " then resets the resulting faults and re-enables")
    p.add_argument("--hang-s", type=float, default=0.15)
    p.add_argument("--watchdog", choices=("off", "quick_stop", "brake"), default="quick_stop",
                   help="drive-side reaction to a lost master heartbeat")
    args = p.parse_args()
    if os.environ.get("ROVER_HIL_NETNS") != "1":
        sys.stderr.write("refusing to run outside a loopback-only namespace (tests/netns.py)\n")
        return 2
    names = args.buses.split(",")
    specs = {s.name: s for s in udp_buses() if s.name in names}
    acts = {"wheels": wheels_actuators(), "arm": arm_actuators()}
    tmp = Path(tempfile.mkdtemp())
    duration = 30 + args.cycles / args.rate * 3
    children = []
    for name in names:
        ready = tmp / f"{name}.ready"
        children.append(subprocess.Popen(
            [sys.executable, "-m", "drivers.fake", "--bus", name, "--port",
             str(specs[name].port), "--duration", str(duration), "--ready-file", str(ready),
             "--watchdog", args.watchdog],
            stderr=subprocess.DEVNULL))
    t0 = time.monotonic()
    while not all((tmp / f"{n}.ready").exists() for n in names):
        if time.monotonic() - t0 > 20:
            raise SystemExit("fake drives did not start")
        time.sleep(0.01)
    masters = {n: DriveBus(specs[n], acts[n], EDS_DIR, bus=open_bus(specs[n]),
                           receive_timeout_s=args.receive_timeout, heartbeat_timeout_ms=100)
               for n in names}
    result: dict = {"buses": {}, "cycles": args.cycles, "rate_hz": args.rate}
    try:
        for m in masters.values():
            m.configure()
        for m in masters.values():
            m.enable()
        stats = {n: {"snapshots": 0, "incomplete": 0, "misordered": 0, "not_fresh": 0,
                     "late_tpdo1": 0, "stale": 0, "dropped": 0, "events": {},
                     "sync_to_last_rx_us": []} for n in names}
        last = {n: None for n in names}
        io_us = []
        period = 1.0 / args.rate
        t_next = time.monotonic()
        recovery: dict = {}
        for k in range(args.cycles):
            if k == args.hang_at:
                time.sleep(args.hang_s)
                snaps = exchange_all([masters[n] for n in names if masters[n].write({}) is not None])
                time.sleep(0.02)
                snaps2 = exchange_all([masters[n] for n in names if masters[n].write({}) is not None])
                for n, s1, s2 in zip(names, snaps, snaps2, strict=True):
                    recovery[n] = {
                        "emcy": sorted({(e.node_id, e.emcy.error_code) for e in s1.events + s2.events
                                        if e.kind == "emcy"}),
                        "fault_nodes": sorted(i for i, fb in s2.nodes.items()
                                              if fb.state.value == "fault")}
                for n in names:
                    masters[n].fault_reset()
                exchange_all([masters[n] for n in names if masters[n].write({}) is not None])
                for n in names:
                    masters[n].enable()
                    last[n] = masters[n].cycle - 1  # the recovery exchanges are not counted
                t_next = time.monotonic()
            cmd = {5: NodeCommand(position_rad=0.001 * (k % 100))}
            t_a = time.perf_counter_ns()
            snaps = exchange_all([masters[n] for n in names if masters[n].write(cmd) is not None])
            io_us.append((time.perf_counter_ns() - t_a) / 1e3)
            for n, s in zip(names, snaps, strict=True):
                st = stats[n]
                st["snapshots"] += 1
                st["incomplete"] += not s.complete
                st["misordered"] += last[n] is not None and s.cycle != last[n] + 1
                last[n] = s.cycle
                st["not_fresh"] += sum(not fb.fresh for fb in s.nodes.values())
                st["stale"] += sum(fb.stale for fb in s.nodes.values())
                st["dropped"] += s.dropped_frames
                for e in s.events:
                    st["events"][e.kind] = st["events"].get(e.kind, 0) + 1
                    if e.kind == "late_frame" and 0x181 <= (e.arbitration_id or 0) <= 0x1FF:
                        st["late_tpdo1"] += 1
                t_sync = next(f.t_ns for f in s.frames if f.id == 0x080)
                rx = [f.t_ns for f in s.frames if f.dir == "rx" and f.t_ns > t_sync]
                if rx:
                    st["sync_to_last_rx_us"].append((rx[-1] - t_sync) / 1e3)
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()
        for n in names:
            lat = sorted(stats[n].pop("sync_to_last_rx_us")) or [0.0]
            stats[n]["sync_to_last_rx_us"] = {"median": lat[len(lat) // 2],
                                              "p99": lat[int(0.99 * (len(lat) - 1))]}
            bs = masters[n].bus.stats
            stats[n]["gaps"] = bs.gaps
            stats[n]["echoes_dropped"] = bs.echoes_dropped
            stats[n]["send_failed"] = bs.send_failed
        io_sorted = sorted(io_us)
        result["buses"] = stats
        result["recovery"] = recovery
        final = exchange_all([masters[n] for n in names if masters[n].write({}) is not None])
        result["final_all_enabled"] = all(fb.state.value == "operation_enabled"
                                          for s in final for fb in s.nodes.values())
        result["io_us"] = {"median": statistics.median(io_us),
                           "p99": io_sorted[int(0.99 * (len(io_sorted) - 1))],
                           "max": io_sorted[-1]}
    finally:
        for m in masters.values():
            m.bus.shutdown()
            m.close()
        for c in children:
            c.terminate()
            c.wait(10)
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
