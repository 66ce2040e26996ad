"""Item 9: the log under SIGKILL mid-chunk, a full disk, and random truncation.

Pass: the control loop never stalls (all cycles run, the recorder's write errors counted, not
raised); ``rover-hil log recover`` keeps everything up to the last complete chunk, i.e. at most one
chunk (``recorder.max_chunk_duration_s`` = 0.5 s of log time) plus the queue is lost: <= 1 s.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from rover_hil.cli import app as cli
from rover_hil.recorder.logtools import info, read_messages, recover

WORKER = Path(__file__).resolve().parent / "logworker.py"
CYCLE = "/rover/lru/tlm/cycle"
PERIOD_S = 0.004


def _cycles(path: Path) -> list[int]:
    return [m["cycle"] for _, _, m in read_messages(path, topics=[CYCLE])]


def _official_reader_count(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def test_sigkill_mid_chunk_loses_at_most_one_second(tmp_path: Path, figures: Any) -> None:
    log, prog = tmp_path / "run.mcap", tmp_path / "progress"
    p = subprocess.Popen([sys.executable, str(WORKER), str(log), "120", str(prog)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 90
        while time.monotonic() < end:  # kill once ~1000 cycles are done, at an arbitrary point of a chunk
            if prog.exists() and prog.stat().st_size == 8 and int.from_bytes(prog.read_bytes(), "little") > 1000:
                break
            time.sleep(0.05)
        time.sleep(random.Random(9).uniform(0.0, 0.5))
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    last_done = int.from_bytes(prog.read_bytes(), "little")
    assert last_done > 1000
    out = tmp_path / "rec.mcap"
    r = CliRunner().invoke(cli.main, ["log", "recover", str(log), str(out)])  # the user's command
    assert r.exit_code == 0, r.output
    kept = _cycles(out)
    assert kept == list(range(1, len(kept) + 1))  # a gap-free prefix
    lost_s = (last_done - kept[-1]) * PERIOD_S
    assert 0 <= lost_s <= 1.0, (last_done, kept[-1])
    assert _official_reader_count(out) > 0 and info(out).complete
    figures("9", {
        "title": "SIGKILL mid-chunk (daemon + emulator + Recorder in a subprocess, lock-step)",
        "injected": f"SIGKILL after cycle {last_done}",
        "daemon": f"`rover-hil log recover` kept cycles 1-{kept[-1]} gap-free; the official mcap reader "
                  "reads the result",
        "lost": f"{last_done - kept[-1]} cycles = {lost_s:.3f} s of control time (bound 1 s)",
    })


@pytest.mark.skipif(shutil.which("unshare") is None, reason="needs unshare (user + mount namespace) for a small tmpfs")
def test_disk_full_never_stalls_the_loop(tmp_path: Path, figures: Any) -> None:
    """The log directory is a 160 KiB tmpfs (private mount namespace): writes fail with ENOSPC
    after about a second of recording; the run goes on to its end."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    prog = tmp_path / "progress"
    script = (f"mount -t tmpfs -o size=160k tmpfs {mnt} && {sys.executable} {WORKER} {mnt}/run.mcap 3.0 {prog}; "
              f"code=$?; cp {mnt}/run.mcap {tmp_path}/full.mcap; exit $code")
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=180,
                       check=False)
    if "mount" in r.stderr and "ermission" in r.stderr:
        pytest.skip(f"tmpfs in a user namespace not permitted here: {r.stderr[-200:]}")
    assert r.returncode == 0, r.stderr[-3000:]
    summ = json.loads(Path(str(prog) + ".json").read_text())
    assert summ["cycles"] == 750 and summ["final_mode"] == "running"  # all cycles, nothing stalled
    rs = summ["recorder"]
    assert rs["write_errors"] >= 1 and rs["dropped"] > 0
    assert "No space left" in r.stderr or rs["write_errors"] >= 1
    full = tmp_path / "full.mcap"
    rep = recover(full, tmp_path / "rec.mcap")
    kept = _cycles(tmp_path / "rec.mcap")
    assert kept == list(range(1, len(kept) + 1)) and len(kept) > 50
    figures("9", {
        "title": "Disk full while recording (160 KiB tmpfs, ENOSPC)",
        "injected": f"3 s run; the file system filled after cycle ~{kept[-1]}",
        "daemon": f"all {summ['cycles']} cycles run, mode {summ['final_mode']}; recorder: {rs['write_errors']} write "
                  f"error(s) counted, {rs['dropped']} messages dropped, {rs['written']} written; longest gap between "
                  f"two cycles {summ['worst_cycle_gap_s'] * 1000:.0f} ms (lock-step, wall clock)",
        "lost": f"everything after the disk filled; recover kept cycles 1-{kept[-1]} ({rep.chunks_kept} chunks)",
    })


def test_random_truncation_recovers_up_to_the_last_complete_chunk(tmp_path: Path, figures: Any) -> None:
    log, prog = tmp_path / "run.mcap", tmp_path / "progress"
    subprocess.run([sys.executable, str(WORKER), str(log), "2.0", str(prog)], check=True, timeout=180,
                   capture_output=True)
    data = log.read_bytes()
    with open(log, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    full = _cycles(log)
    rng = random.Random(12)
    worst = 0.0
    cuts = sorted(rng.randrange(64, len(data)) for _ in range(25))
    for i, cut in enumerate(cuts):
        part = tmp_path / f"cut{i}.mcap"
        part.write_bytes(data[:cut])
        out = tmp_path / f"rec{i}.mcap"
        rep = recover(part, out)
        kept = _cycles(out) if rep.messages_kept else []
        assert kept == full[:len(kept)]  # a prefix, in order, nothing invented
        done = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        assert rep.chunks_kept >= len(done)  # every complete chunk before the cut is kept
        straddle = [c for c in chunks if c.chunk_start_offset < cut < c.chunk_start_offset + c.chunk_length]
        if straddle and kept:
            lost = (straddle[0].message_end_time - rep.last_time_ns) / 1e9
            worst = max(worst, lost)
            assert lost <= 1.0
        os.remove(part)
    figures("9", {
        "title": "Random truncation of a complete 2 s log (25 seeded cut points)",
        "injected": f"cuts at 25 offsets in {len(data)} bytes ({len(chunks)} chunks)",
        "daemon": "recover: every complete chunk before the cut kept; the kept cycles a gap-free prefix",
        "lost": f"at most {worst:.3f} s of log time (the torn chunk; bound 1 s)",
    })
