"""`rover-hil sim` on SocketCAN vcan0/vcan1 (marker ``vcan``).

``rover-hil sim --config configs/vcan.yaml --fast --duration 1``: the emulator child and the
daemon, the rover of configs/lru.yaml on vcan0 (wheels) and vcan1 (arm), 250 lock-step cycles of
``tcp-regulation``. While it runs, ``candump -L vcan0`` records the wheels bus as the kernel
carries it. Checked:

* the daemon and all 14 drives talk: every cycle an RPDO1 to each node and a TPDO1 from each;
* the log's raw frames are the wire's, side by side: the master's frames (``tx``) in the order
  candump saw the master's COB-IDs, the drives' (``rx``) in the order it saw theirs, the running
  phase of each as one unbroken stretch of the wire (nothing on vcan0 that the log does not hold).
  How the two sides interleave the log cannot know: the master writes its burst (RPDOs, SYNC,
  heartbeat) frame by frame, and a drive's answer to the SYNC may reach the wire before the
  heartbeat that follows it (seen in CI);
* the same frames as on the emulated buses: per cycle, the daemon's frames and the drives'
  answers equal those of the golden log ``logs/tcp-regulation.mcap`` (recorded over
  ``virtual`` buses), and so does the TCP, cycle by cycle.
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from vcankit import REPO, VCAN_CONFIG, cli_env, rover_hil_argv, tool

from rover_hil.recorder.logtools import read_messages

pytestmark = pytest.mark.vcan

GOLDEN = REPO / "logs" / "tcp-regulation.mcap"
CYCLES = 250  # --duration 1 at 250 Hz
NODES = {"wheels": range(1, 9), "arm": range(1, 7)}
COB_TIME = 0x100
PROBE = (0x7E4, "5643414E")  # "VCAN": tells when candump listens (sent before the sim starts)
DUMP_LINE = re.compile(r"^\(\d+\.\d+\) (\S+) ([0-9A-F]{3,8})#([0-9A-F]*)$")


def raw_rows(log: Path, bus: str) -> list[dict]:
    """The raw-frame records of ``bus`` of the last start-up (a failed start-up attempt before
    it, retried, leaves records that start again at a lower cycle)."""
    rows: list[dict] = []
    for _, _, m in read_messages(log, topics=[f"/rover/lru/raw/can/{bus}"]):
        if rows and m["cycle"] < rows[-1]["cycle"]:
            rows = []
        rows.append(m)
    return rows


def side_frames(rows: list[dict], side: str) -> list[tuple[int, str]]:
    """(COB-ID, data) of the ``side`` ("tx": the master's, "rx": the drives') frames, log order."""
    return [(f["id"], f["data"].upper()) for m in rows for f in m["frames"] if f["dir"] == side]


def is_master_cob(cob: int) -> bool:
    """A COB-ID only the master sends: NMT, SYNC, RPDO1/2, SDO request, its heartbeat (0x77F)."""
    return cob in (0x000, 0x080, 0x77F) or 0x200 <= cob < 0x280 or 0x300 <= cob < 0x380 or 0x600 <= cob < 0x680


def by_cycle(rows: list[dict]) -> dict[int, tuple[list, list]]:
    """cycle -> (tx frames in order, rx frames without TIME, sorted) of the running phase."""
    out: dict[int, tuple[list, list]] = {}
    for m in rows:
        tx = [(f["id"], f["data"]) for f in m["frames"] if f["dir"] == "tx"]
        rx = sorted((f["id"], f["data"]) for f in m["frames"] if f["dir"] == "rx" and f["id"] != COB_TIME)
        prev = out.get(m["cycle"], ([], []))
        out[m["cycle"]] = (prev[0] + tx, sorted(prev[1] + rx))
    return out


def read_dump(path: Path) -> list[tuple[int, str]]:
    out = []
    for line in path.read_text().splitlines():
        m = DUMP_LINE.match(line.strip())
        assert m is not None, f"candump line not understood: {line!r}"
        assert m.group(1) == "vcan0"
        out.append((int(m.group(2), 16), m.group(3)))
    return out


def find_slice(haystack: list, needle: list) -> int:
    """Index where ``needle`` is a contiguous slice of ``haystack``, -1 if nowhere."""
    n = len(needle)
    for i in (i for i, x in enumerate(haystack) if x == needle[0]):
        if haystack[i:i + n] == needle:
            return i
    return -1


def is_subsequence(seq: list, of: list) -> bool:
    it = iter(of)
    return all(x in it for x in seq)


def start_candump(dump: Path) -> subprocess.Popen:
    """``candump -L vcan0`` line-buffered into ``dump``; returns once it has seen PROBE."""
    argv = [tool("candump"), "-L", "vcan0"]
    if shutil.which("stdbuf"):
        argv = ["stdbuf", "-oL", *argv]
    proc = subprocess.Popen(argv, stdout=dump.open("w"), stderr=subprocess.PIPE)
    cansend = tool("cansend")
    deadline = time.monotonic() + 120
    while PROBE[1] not in dump.read_text():
        assert proc.poll() is None, f"candump ended: {proc.stderr.read() if proc.stderr else ''}"
        assert time.monotonic() < deadline, "candump -L vcan0 saw no frame within 120 s"
        subprocess.run([cansend, "vcan0", f"{PROBE[0]:03X}#{PROBE[1]}"], check=True, timeout=60)
        time.sleep(0.5)
    return proc


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def run_cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(rover_hil_argv(*args), capture_output=True, text=True, timeout=900,
                          env=cli_env(), cwd=tmp_path, stdin=subprocess.DEVNULL, check=False)


def test_sim_over_vcan_the_wire_equals_the_log_and_the_golden_run(tmp_path: Path) -> None:
    log, dump = tmp_path / "vcan.mcap", tmp_path / "vcan0.candump"
    cd = start_candump(dump)
    try:
        r = run_cli(tmp_path, "sim", "--config", str(VCAN_CONFIG), "--scenario", "tcp-regulation",
                    "--fast", "--duration", "1", "--log", str(log))
    finally:
        stop(cd)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

    # the daemon and all 14 drives talk, every cycle of the run
    for bus, nodes in NODES.items():
        run = by_cycle(raw_rows(log, bus))
        assert set(range(1, CYCLES + 1)) <= set(run), f"{bus}: cycles missing"
        for c in range(1, CYCLES + 1):
            tx_ids = {cob for cob, _ in run[c][0]}
            rx_ids = {cob for cob, _ in run[c][1]}
            assert {0x200 + n for n in nodes} | {0x080, 0x77F} <= tx_ids, (bus, c, "RPDO1/SYNC/heartbeat")
            assert {0x180 + n for n in nodes} <= rx_ids, (bus, c, "TPDO1 of every node")

    # the log's raw frames are the wire's (vcan0: the wheels bus), each side in its own order
    wire = read_dump(dump)
    rows = raw_rows(log, "wheels")
    for side in ("tx", "rx"):
        on_wire = [f for f in wire if is_master_cob(f[0]) == (side == "tx")]
        logged = side_frames(rows, side)
        assert is_subsequence(logged, on_wire), f"{side}: the log holds frames candump did not see (or in another order)"
        running = side_frames([m for m in rows if 1 <= m["cycle"] <= CYCLES], side)
        assert find_slice(on_wire, running) >= 0, \
            f"{side}, cycles 1-250: the wire carried frames the log does not hold, or another order"

    # the same frames as on the emulated buses (golden log over `virtual` buses), the same TCP
    for bus in NODES:
        got, want = by_cycle(raw_rows(log, bus)), by_cycle(raw_rows(GOLDEN, bus))
        differ = [c for c in range(1, CYCLES + 1) if got[c] != want[c]]
        assert not differ, f"{bus}: cycles {differ[:10]}... differ from {GOLDEN.name}"
    tcp = {m["cycle"]: m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])}
    ref = {m["cycle"]: m for _, _, m in read_messages(GOLDEN, topics=["/rover/lru/tlm/cycle"])}
    assert sorted(tcp) == list(range(1, CYCLES + 1))
    for c in range(1, CYCLES + 1):
        assert tcp[c]["tcp_pos"] == pytest.approx(ref[c]["tcp_pos"], abs=1e-9), c
        assert tcp[c]["u"] == pytest.approx(ref[c]["u"], abs=1e-9), c
