"""Benchmark (not a test): wire-time load of the default actuator set and per-cycle bus I/O
time of 14 nodes on two udp_multicast buses (fake drives in two child processes, the master
here), inside a loopback-only network namespace.

    python tests/drivers/bench_bus.py [--cycles 2500] [--rate 250]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from netns import netns_available, run_in_netns  # noqa: E402

from drivers.demo import arm_actuators, wheels_actuators  # noqa: E402
from drivers.load import load_report  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cycles", type=int, default=2500)
    p.add_argument("--rate", type=float, default=250.0)
    args = p.parse_args()
    out: dict = {"load": {}}
    for name, acts in (("wheels", wheels_actuators()), ("arm", arm_actuators())):
        r = load_report(acts, args.rate, 1_000_000)
        out["load"][name] = {"rate_hz": args.rate, "load_pct": round(100 * r.load, 2),
                             "budget_pct": 100 * r.budget, "max_rate_hz": round(r.max_rate_hz, 1),
                             "frames_per_cycle": r.frames_per_cycle,
                             "bits_per_cycle": r.bits_per_cycle,
                             "peak_bits_per_cycle": r.peak_bits_per_cycle}
    if netns_available():
        script = str(Path(__file__).with_name("netns_udp_exchange.py"))
        res = run_in_netns([sys.executable, script, "--cycles", str(args.cycles), "--rate",
                            str(args.rate)], timeout_s=60 + 4 * args.cycles / args.rate)
        if res.returncode != 0:
            sys.stderr.write(res.stdout + res.stderr)
            return 1
        out["udp_multicast"] = json.loads(res.stdout.strip().splitlines()[-1])
    print(json.dumps(out, indent=2))  # CLI output
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
