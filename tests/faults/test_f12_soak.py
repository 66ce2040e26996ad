"""Item 12: soak, 10 minutes at 250 Hz against the emulator (``-m long``; not in the default run).

The real two-process chain (``rover-hil sim --no-isolate --realtime``: emulator child process +
daemon over udp_multicast) in a loopback-only network namespace. The daemon process's RSS and open
file descriptors are sampled every 5 s from /proc. Pass: the run ends normally (exit 0, mode
running: no ``deadline_misses`` trigger, i.e. zero bursts of ``safety.deadline_miss_limit``
consecutive misses), every cycle is in the log, RSS and file handles flat (last sample within 10 %
/ equal to the first sample after warm-up). ``ROVER_HIL_SOAK_S`` shortens the run (e.g. 60).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest
from netns import popen_in_netns, requires_netns

from rover_hil.recorder.logtools import info, read_messages

SOAK_S = float(os.environ.get("ROVER_HIL_SOAK_S", "600"))


def _proc(pid: int) -> tuple[int, int] | None:
    try:
        rss = next(int(x.split()[1]) for x in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if x.startswith("VmRSS:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration):
        return None


@pytest.mark.long
@requires_netns
@pytest.mark.xfail(strict=True, reason="needs: the two-process chain to hold 250 Hz realtime on this 2-core machine - "
                   "`rover-hil sim --realtime` misses the 3 ms receive window on most cycles (1143 overruns and "
                   "stale_feedback -> safe in a 5 s run, or 'no complete feedback snapshot' at start-up): a faster "
                   "emulator answer path or a receive window / rate fitted to this machine")
def test_soak_realtime_against_the_emulator(tmp_path: Path, figures: Any) -> None:
    log, pidf = tmp_path / "soak.mcap", tmp_path / "pid"
    script = (f"$PYTHON -m rover_hil.cli sim --no-isolate --scenario tcp-regulation --realtime "
              f"--duration {SOAK_S} --log {log} & echo $! > {pidf}; wait $!")
    import sys

    p = popen_in_netns(["bash", "-c", script], env={"PYTHON": sys.executable},
                       stdout=(tmp_path / "out.txt").open("w"), stderr=(tmp_path / "err.txt").open("w"))
    samples: list[tuple[float, int, int]] = []
    try:
        end = time.monotonic() + 60
        while not pidf.exists() and time.monotonic() < end:
            time.sleep(0.1)
        pid = int(pidf.read_text())
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < SOAK_S + 120:
            s = _proc(pid)
            if s:
                samples.append((time.monotonic() - t0, *s))
            time.sleep(5)
        code = p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    err = (tmp_path / "err.txt").read_text()[-3000:]
    cycles = [m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])] if log.exists() else []
    n = int(round(SOAK_S * 250))
    modes = sorted({c["mode"] for c in cycles})
    overruns = cycles[-1].get("overruns", 0) if cycles else 0
    warm = [s for s in samples if s[0] >= min(30.0, SOAK_S / 4)] or samples
    rss0, fd0 = (warm[0][1], warm[0][2]) if warm else (0, 0)
    rss1, fd1 = (warm[-1][1], warm[-1][2]) if warm else (0, 0)
    figures("12", {  # recorded before the asserts: the figures matter most when it fails
        "title": f"Soak: {SOAK_S:.0f} s realtime at 250 Hz, rover-hil sim (emulator process + daemon, udp_multicast, netns)",
        "injected": "nothing (tcp-regulation, then holding)",
        "daemon": f"exit code {code}; {len(cycles)} of {n} cycles logged, modes {modes}; {overruns} deadline overruns"
                  + ("" if code == 0 else f"; {err.strip().splitlines()[-1][:200] if err.strip() else ''}"),
        "lost": f"RSS {rss0 / 1024:.1f} -> {rss1 / 1024:.1f} MiB, open fds {fd0} -> {fd1} ({len(samples)} samples)",
    })
    assert code == 0, err
    assert info(log).complete
    assert [c["cycle"] for c in cycles] == list(range(1, n + 1))
    assert all(c["mode"] == "running" for c in cycles)  # zero deadline-miss bursts (no safe trip)
    assert len(warm) >= 3
    assert rss1 <= 1.10 * rss0, (rss0, rss1)
    assert fd1 <= fd0, (fd0, fd1)
