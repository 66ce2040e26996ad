"""Issue 13: the log `rover-hil sim --log LOG` names exists after any ending, and says what it holds.

Real processes where the ending is a process's (the emulator child killed, `sim` SIGKILLed, a full
disk, a second sim on the same buses), judged from the files with the official mcap reader;
the merge's own endings (a truncated or corrupt truth part, a failed merge) as unit tests.
Kills happen at a defined point: once the file shows progress (cycles readable in it), never
after a sleep.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from badinput import run_cli
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from netns import netns_shell, requires_netns

from rover_hil.recorder.logtools import info, read_messages, recover
from rover_hil.recorder.merge import merge_logs
from rover_hil.recorder.writer import Recorder
from rover_hil.sim.emulator_process import TruthLog
from rover_hil.sim.launch import finish_log, truth_part_path
from rover_hil.sim.netns import SETUP
from rover_hil.telemetry.records import TruthRecord

REPO = Path(__file__).resolve().parents[2]
CYCLE, TRUTH = "/rover/lru/tlm/cycle", "/rover/lru/sim/truth"
TIMEOUT_S = 180.0  # generous: a shared 2-core machine; every wait below ends on progress

#: waits until the MCAP file argv[1] holds >= argv[2] messages of topic argv[3]; prints the count
POLL = """
import sys, time
from rover_hil.recorder.logtools import info
path, n, tp = sys.argv[1], int(sys.argv[2]), sys.argv[3]
t_end = time.monotonic() + float(sys.argv[4])
while time.monotonic() < t_end:
    try:
        got = info(path).topics.get(tp, 0)
    except Exception:
        got = 0
    if got >= n:
        print(got)
        sys.exit(0)
    time.sleep(0.2)
sys.exit(1)
"""


def _config(tmp: Path, **loop: Any) -> Path:
    data = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    data["urdf"] = str(REPO / "configs" / "urdf" / "lru.urdf")
    data["eds"] = {m: str(REPO / "configs" / "eds" / f"cia402_{m}.eds") for m in ("cst", "csp")}
    data["loop"].update(loop)
    p = tmp / "sim.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _count(path: Path, topic: str) -> int:
    try:
        return info(path).topics.get(topic, 0)
    except Exception:  # noqa: BLE001 - not an MCAP file yet
        return 0


def _wait(what: str, cond: Callable[[], bool], proc: subprocess.Popen, timeout_s: float = TIMEOUT_S) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return
        if proc.poll() is not None:
            raise AssertionError(f"sim ended (exit {proc.returncode}) before {what}")
        time.sleep(0.2)
    raise AssertionError(f"no progress in {timeout_s:g} s: {what}")


def _child(pid: int, needle: str) -> int | None:
    for st in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = st.read_text().rpartition(")")[2].split()
            cmd = (st.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[1]) == pid and needle in cmd:
            return int(st.parent.name)
    return None


def _dead(pid: int) -> bool:
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]) in ("Z", "X")
    except OSError:
        return True


def _messages(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Every message by topic, read with the official reader (the file must be complete)."""
    out: dict[str, list[dict[str, Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, f"{path} has no summary"
        for _, ch, m in reader.iter_messages(log_time_order=True):
            out.setdefault(ch.topic, []).append(json.loads(m.data))
    return out


# ----------------------------------------------------------------------------- real endings
@requires_netns
def test_killed_emulator_leaves_the_daemon_log_and_the_truth_read_before_the_kill(tmp_path: Path) -> None:
    """(a) `sim` (isolated, lock-step) whose emulator child gets SIGKILL once its truth part holds
    100 cycles: the daemon's hang guard ends the run in safe (exit 3); LOG is complete, holds every
    cycle the daemon ran and exactly the truth readable in the part at the kill (relabelled onto
    the daemon's cycles), and one stderr line says what was kept."""
    log = tmp_path / "run.mcap"
    part = truth_part_path(log)
    cfg = _config(tmp_path, lockstep_hang_guard_s=2.0)
    with (tmp_path / "err.txt").open("w") as err, (tmp_path / "out.txt").open("w") as out:
        p = subprocess.Popen([sys.executable, "-m", "rover_hil.cli", "sim", "--config", str(cfg), "--fast",
                              "--duration", "120", "--log", str(log)], cwd=tmp_path, stdin=subprocess.DEVNULL,
                             stdout=out, stderr=err)
    try:
        _wait("the emulator's truth holds 100 cycles", lambda: _count(part, TRUTH) >= 100, p)
        emu = _child(p.pid, "--truth-log")
        assert emu is not None
        with part.open("rb") as held:  # (the sim removes the part after its merge: keep its inode)
            os.kill(emu, signal.SIGKILL)
            _wait("the emulator is dead", lambda: _dead(emu), p)
            (tmp_path / "at_kill.part").write_bytes(held.read())
        p.wait(TIMEOUT_S)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    stderr = (tmp_path / "err.txt").read_text()
    assert p.returncode == 3, stderr[-3000:]  # the drive side was gone: safe
    lines = [ln for ln in stderr.splitlines() if "daemon log complete; truth kept up to cycle" in ln]
    assert len(lines) == 1, stderr[-3000:]
    m = re.search(r"log (\S+): daemon log complete; truth kept up to cycle (\d+) of (\d+) "
                  r"\(truth part truncated: emulator killed by SIGKILL\)", lines[0])
    assert m is not None and m.group(1) == str(log), lines[0]
    n_truth, n_cycles = int(m.group(2)), int(m.group(3))
    assert not part.exists()  # merged: everything readable in it is in LOG
    msgs = _messages(log)
    cycles = [c["cycle"] for c in msgs[CYCLE]]
    assert cycles == list(range(1, n_cycles + 1))
    with log.open("rb") as f:
        meta = {md.name: md.metadata for md in make_reader(f).iter_metadata()}
    assert meta["rover_hil.run"]["cycles"] == str(n_cycles) and meta["rover_hil.run"]["final_mode"] == "safe"
    # the truth: what the killed emulator's file held, read by the log tools (not the merge)
    rep = recover(tmp_path / "at_kill.part", tmp_path / "at_kill.mcap")
    assert rep.status == "recovered" and rep.messages_kept >= 100
    emu_truth = [t for _, _, t in read_messages(tmp_path / "at_kill.mcap", topics=[TRUTH])]
    merged = msgs[TRUTH]
    assert [t["cycle"] for t in merged] == list(range(0, n_truth + 1))
    shift = len(emu_truth) - len(merged)  # the emulator's start-up SYNCs, dropped by the relabel
    assert 0 < shift < 200
    for ours, theirs in zip(merged, emu_truth[shift:], strict=True):
        assert ours["cycle"] == theirs["cycle"] - shift
        assert {k: v for k, v in ours.items() if k not in ("cycle", "t")} == \
               {k: v for k, v in theirs.items() if k not in ("cycle", "t")}


@requires_netns
def test_sigkilled_sim_leaves_a_recoverable_log_and_a_second_sim_on_its_buses_is_refused(tmp_path: Path) -> None:
    """(b) `sim --no-isolate` SIGKILLed once LOG holds 100 cycles: LOG exists and
    `rover-hil log recover` makes a complete log of at least those cycles, in order. Meanwhile
    a second `sim --no-isolate` in the same network namespace is refused in one line (the
    first's buses are claimed), exit 1, without touching its own --log path."""
    log = tmp_path / "run.mcap"
    second = tmp_path / "second.mcap"
    second.write_bytes(b"an older log")
    (tmp_path / "poll.py").write_text(POLL)
    # (no namespace marker: the sims claim their endpoints, in this test's TMPDIR)
    sim = f"env -u ROVER_HIL_NETNS TMPDIR={tmp_path} $PYTHON -m rover_hil.cli sim --no-isolate --fast"
    script = f"""
        {sim} --duration 120 --log {log} > {tmp_path}/first.out 2> {tmp_path}/first.err &
        PID=$!
        $PYTHON {tmp_path}/poll.py {log} 100 {CYCLE} {TIMEOUT_S:g} > {tmp_path}/seen.txt || {{ kill -9 $PID; exit 7; }}
        EMU=$(pgrep -P $PID -f "truth-log")
        {sim} --duration 1 --log {second} > {tmp_path}/second.out 2> {tmp_path}/second.err
        echo "second=$?"
        kill -KILL $PID; wait $PID; echo "first=$?"
        [ -n "$EMU" ] && kill -KILL $EMU
        echo done
    """
    r = netns_shell(script, timeout_s=2 * TIMEOUT_S)
    out = r.stdout + r.stderr
    assert "done" in out, out[-3000:]
    assert "first=137" in out, out[-3000:]  # (128 + SIGKILL)
    seen = int((tmp_path / "seen.txt").read_text())
    assert log.exists() and not info(log).complete
    rec = tmp_path / "recovered.mcap"
    p = run_cli(["log", "recover", str(log), str(rec)], tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    cycles = [c["cycle"] for c in _messages(rec)[CYCLE]]
    assert len(cycles) >= seen and cycles == list(range(1, len(cycles) + 1))
    # the second sim: refused before it wrote anything
    assert "second=1" in out, out[-3000:]
    err = [ln for ln in (tmp_path / "second.err").read_text().splitlines() if "is in use by another" in ln]
    assert len(err) == 1 and "bus wheels (239.74.163.2:43113)" in err[0], (tmp_path / "second.err").read_text()
    assert second.read_bytes() == b"an older log"


def _mount_ns_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
                       capture_output=True, timeout=30)
    return r.returncode == 0


@requires_netns
@pytest.mark.skipif(not _mount_ns_available(), reason="needs a user + mount namespace (unshare -rm) for a small tmpfs")
def test_full_disk_leaves_what_the_daemon_wrote_never_an_empty_log(tmp_path: Path) -> None:
    """A 1-s `sim` logging to a 96 KiB tmpfs (the disk fills during the run): the run goes on
    to its end (the daemon's and the emulator's recorders stop writing, nothing waits for them),
    the merge fails for want of space, LOG is the daemon's file as far as it got, never empty,
    `log recover` makes it readable, and one line says so."""
    full = tmp_path / "full"
    full.mkdir()
    log = full / "run.mcap"
    script = f"""
        mount -t tmpfs -o size=96k tmpfs {full} || exit 9
        $PYTHON -m rover_hil.cli sim --no-isolate --fast --duration 1 --log {log} > {tmp_path}/sim.out 2> {tmp_path}/sim.err
        echo "sim=$?"
        ls -la {full} > {tmp_path}/ls.txt
        cp {log} {tmp_path}/run.mcap
        [ -e {log}.truth.part ] && echo "part kept"
    """
    wrapped = ["unshare", "-rmn", "sh", "-c", f'{SETUP} && exec "$@"', "sh", "bash", "-c", script]
    r = subprocess.run(wrapped, capture_output=True, text=True, timeout=TIMEOUT_S, cwd=REPO,
                       env={**os.environ, "ROVER_HIL_NETNS": "1", "PYTHON": sys.executable})
    out = r.stdout + r.stderr
    err = (tmp_path / "sim.err").read_text() if (tmp_path / "sim.err").exists() else ""
    assert "sim=0" in out, out[-2000:] + err[-3000:]
    assert "part kept" in out, out + (tmp_path / "ls.txt").read_text()
    assert "│ cycles            │ 250 " in (tmp_path / "sim.out").read_text()  # the whole run ran
    line = [ln for ln in err.splitlines() if f"log {log}:" in ln]
    assert len(line) == 1, err[-3000:]
    assert re.search(r"daemon log truncated \(its recorder stopped after \d+ write error\(s\)(, \d+ messages dropped "
                     r"by its recorder)?; "
                     r"`rover-hil log recover` makes it readable\); truth not merged \(merge failed: "
                     r".*No space left on device\); truth part kept at ", line[0]), line[0]
    copy = tmp_path / "run.mcap"
    assert copy.stat().st_size > 30_000  # header, metadata, attachments at least: never 0 bytes
    rep = recover(copy, tmp_path / "recovered.mcap")
    assert rep.status == "recovered" and rep.attachments_kept >= 1
    cycles = [c["cycle"] for c in _messages(tmp_path / "recovered.mcap").get(CYCLE, [])]
    assert cycles == list(range(1, len(cycles) + 1))


# ----------------------------------------------------------------------------- the merge's endings
def _truth_file(path: Path, n_chunks: int, per_chunk: int) -> list[int]:
    """A truth-like MCAP file, ``per_chunk`` messages a chunk; returns each chunk's end offset."""
    ends = []
    with path.open("wb") as f:
        w = Writer(f, chunk_size=1 << 40, compression=CompressionType.ZSTD)
        w.start("", "test")
        w.add_metadata("rover_hil", {"source": "emulator"})
        sid = w.register_schema("rover_hil.Truth", "jsonschema", b"{}")
        cid = w.register_channel(TRUTH, "json", sid)
        for c in range(n_chunks):
            for i in range(per_chunk):
                k = c * per_chunk + i
                w.add_message(cid, k * 4_000_000, json.dumps({"cycle": k, "x": [k] * 20}).encode(), k * 4_000_000, k)
            w.flush()  # (closes the chunk)
            f.flush()
            ends.append(f.tell())
        w.finish()
    return ends


def _daemon_file(path: Path, n: int) -> None:
    with Recorder(path, metadata={"rover_hil": {"source": "daemon"}}, attachments={"config.yaml": b"a: 1\n"}) as r:
        r.register(CYCLE, "rover_hil.Cycle", {"type": "object"})
        for k in range(n):
            r.record(CYCLE, k * 4_000_000, {"cycle": k})


@pytest.mark.parametrize("damage", ["truncated", "corrupt", "empty", "magic only"])
def test_merge_keeps_the_readable_prefix_of_a_damaged_truth_part(tmp_path: Path, damage: str) -> None:
    """(c) merge_logs over a truth part cut inside its 7th chunk (or cut after its 6th with a byte
    of its 4th flipped, or empty, or the magic only): the output is complete and indexed, holds every daemon message and
    exactly the truth of the chunks before the damage, in log-time order; the report says so."""
    daemon, truth, dst = tmp_path / "daemon.mcap", tmp_path / "truth.part", tmp_path / "run.mcap"
    _daemon_file(daemon, 300)
    ends = _truth_file(truth, 10, 20)
    data = truth.read_bytes()
    if damage == "truncated":
        truth.write_bytes(data[: (ends[5] + ends[6]) // 2])
        kept = 120
    elif damage == "corrupt":  # (a torn write: cut after the 6th chunk, a byte of the 4th flipped)
        mid = (ends[2] + ends[3]) // 2
        truth.write_bytes(data[:mid] + bytes([data[mid] ^ 0xFF]) + data[mid + 1:ends[5]])
        kept = 60
    elif damage == "empty":
        truth.write_bytes(b"")
        kept = 0
    else:
        truth.write_bytes(data[:8])
        kept = 0
    rep = merge_logs(dst, [daemon, truth])
    d, t = rep.sources
    assert d.complete and d.messages == 300 and not t.complete and t.messages == kept
    assert rep.messages == 300 + kept and not rep.complete
    with dst.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        got = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
        names = {md.name for md in reader.iter_metadata()}
    assert [x["cycle"] for tp, _, x in got if tp == CYCLE] == list(range(300))
    assert [x for tp, _, x in got if tp == TRUTH] == [{"cycle": k, "x": [k] * 20} for k in range(kept)]
    assert [lt for _, lt, _ in got] == sorted(lt for _, lt, _ in got)  # merged in log-time order
    assert "rover_hil" in names and "rover_hil.recorder" in names


def test_merge_in_place_replaces_the_log_only_when_it_succeeds(tmp_path: Path) -> None:
    """(d) finish_log (the end of `sim`): a merge that fails half-way with ENOSPC leaves the
    daemon's log byte for byte, keeps the truth part, leaves no temporary file and says so in
    one line; the same merge that succeeds replaces the log (keeping its permissions) and
    removes the part."""
    log = tmp_path / "run.mcap"
    _daemon_file(log, 300)
    os.chmod(log, 0o640)
    part = truth_part_path(log)
    _truth_file(part, 10, 20)
    before = log.read_bytes()

    class Summary:
        cycles = 300
        sync_offset = 3
        recorder = {"dropped": 0, "write_errors": 0}

    def failing(dst: Any, srcs: Any, *, rewrite: Any) -> Any:
        seen = [0]

        def boom(t: int, data: bytes) -> Any:
            seen[0] += 1
            if seen[0] == 50:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return fn(t, data)

        (tp, fn), = rewrite.items()
        return merge_logs(dst, srcs, rewrite={tp: boom})

    kw: dict[str, Any] = {"summary": Summary(), "truth_topic": TRUTH, "period_ns": 4_000_000, "period_s": 0.004}
    out = finish_log(log, part, merge=failing, emulator_note="", **kw)
    assert log.read_bytes() == before and part.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap", "run.mcap.truth.part"]
    assert not out.merged and out.daemon_complete and out.truth_kept_at == part
    assert out.line == (f"log {log}: daemon log complete; truth not merged (merge failed: [Errno 28] No space left "
                        f"on device); truth part kept at {part}")
    out = finish_log(log, part, **kw)  # the same, succeeding
    assert out.merged and out.all_kept and not part.exists()
    assert out.line == f"log {log}: daemon log complete; truth complete to cycle 195 (the daemon ran 300)"
    assert oct(log.stat().st_mode & 0o777) == "0o640"
    truth = [t["cycle"] for t in _messages(log)[TRUTH]]
    assert truth == list(range(196))  # emulator cycles 4.. on the daemon's 0..


def test_truth_sink_drops_and_counts_on_a_full_disk(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The emulator's truth sink on a disk that is full from the first byte (/dev/full): every
    record is dropped and counted, never waited for (no retry on the drive side's thread); one
    warning when the first is dropped, one with the count at close."""
    from rover_hil.config.rover import load_config

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    cfg = load_config(REPO / "configs" / "sim.yaml")
    truth: dict[str, Any] = {k: [0.0] for k in TruthRecord.__dataclass_fields__}
    truth.update(t=0.0, base_z=0.0, free_run=False)
    with caplog.at_level(logging.WARNING):
        tl = TruthLog("/dev/full", cfg, "test")
        for k in range(1000):
            tl.sink(k, k * cfg.period_ns, {**truth, "cycle": k})
        tl.close()
    assert tl.offered == 1000 and tl.dropped == 1000 and tl.rec.stats.write_errors >= 1
    ours = [r.getMessage() for r in caplog.records if r.name == "rover_hil.sim.emulator_process"]
    assert len(ours) == 2, ours
    assert ours[0].startswith("truth: dropping records from cycle 0 on (its recorder stopped writing)")
    assert ours[1].startswith("truth: 1000 of 1000 records dropped")


def test_sigterm_during_the_merge_leaves_the_daemon_log(tmp_path: Path) -> None:
    """SIGTERM arriving while finish_log merges (sent by the merge itself, half-way): the merge
    stops, its temporary file is removed, the log stays the daemon's, the truth part is kept and
    the outcome says it was interrupted (`sim` then exits 130)."""
    log = tmp_path / "run.mcap"
    _daemon_file(log, 300)
    part = truth_part_path(log)
    _truth_file(part, 10, 20)
    before = log.read_bytes()

    class Summary:
        cycles = 300
        sync_offset = 3
        recorder: dict[str, int] = {}

    def terminated(dst: Any, srcs: Any, *, rewrite: Any) -> Any:
        (tp, fn), = rewrite.items()

        def sig(t: int, data: bytes) -> Any:
            if json.loads(data)["cycle"] == 50:
                os.kill(os.getpid(), signal.SIGTERM)
            return fn(t, data)

        return merge_logs(dst, srcs, rewrite={tp: sig})

    old = signal.getsignal(signal.SIGTERM)
    out = finish_log(log, part, summary=Summary(), truth_topic=TRUTH, period_ns=4_000_000, period_s=0.004,
                     merge=terminated)
    assert signal.getsignal(signal.SIGTERM) is old  # (the handler is the merge's only)
    assert out.interrupted and not out.merged and log.read_bytes() == before and part.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap", "run.mcap.truth.part"]
    assert out.line.endswith(f"truth not merged (merge interrupted by SIGTERM); truth part kept at {part}")
