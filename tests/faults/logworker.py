"""Subprocess of the log tests: the daemon + emulator in process (lock-step), recording to a real
MCAP file with the real Recorder. ``python logworker.py LOG DURATION_S PROGRESS_FILE``.

After every cycle the cycle number is written (8 bytes, little-endian, at offset 0) to PROGRESS_FILE,
so a parent that SIGKILLs this process knows the last cycle the daemon finished. At the end a JSON
summary goes to PROGRESS_FILE + ".json".
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: daemonkit

from daemonkit import ROBUST, config, scenario  # noqa: E402

from rover_hil.daemon.session import open_recorder  # noqa: E402
from rover_hil.sim.inproc import run_inprocess  # noqa: E402


def main() -> int:
    log, duration_s, progress = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    sc = scenario()
    cfg = config(sc, ROBUST)
    rec = open_recorder(cfg, log, sc, "fast", (Path(__file__).resolve().parents[2] / "configs" / "sim.yaml").read_text())
    fd = os.open(progress, os.O_RDWR | os.O_CREAT, 0o644)
    worst = [0.0]
    last = [time.monotonic()]

    def prog(k: int) -> None:
        os.pwrite(fd, k.to_bytes(8, "little"), 0)
        now = time.monotonic()
        if k > 1:  # from cycle 1 on (start-up excluded)
            worst[0] = max(worst[0], now - last[0])
        last[0] = now

    try:
        res = run_inprocess(cfg, sc, duration_s=duration_s, recorder=rec, progress=prog)
    finally:
        rec.close()
    st = rec.stats
    Path(progress + ".json").write_text(json.dumps({
        "cycles": res.summary.cycles, "final_mode": res.summary.final_mode,
        "worst_cycle_gap_s": worst[0], "recorder": {k: getattr(st, k) for k in
                                                   ("recorded", "written", "dropped", "write_errors", "chunks")}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
