"""The real chain: `rover-hil sim` = emulator process + daemon over udp_multicast, in a loopback-only
network namespace, watched by an independent zenoh subscriber in a third process."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
from mcap.reader import make_reader
from netns import netns_shell, requires_netns

from rover_hil.recorder.logtools import info, read_messages

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps(["tcp/127.0.0.1:7447"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    got = []
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("rover/lru/tlm/cycle", lambda smp: got.append(json.loads(bytes(smp.payload.to_bytes()))["cycle"]))
        t_end = time.time() + float(sys.argv[2])
        while time.time() < t_end:
            time.sleep(0.2)
            open(sys.argv[1] + ".tmp", "w").write(json.dumps(got))
            import os; os.replace(sys.argv[1] + ".tmp", sys.argv[1])
""")


@requires_netns
def test_sim_fast_end_to_end_with_independent_subscriber(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    sub = tmp_path / "sub.py"
    sub.write_text(SUBSCRIBER)
    got = tmp_path / "got.json"
    script = f"""
        $PYTHON {sub} {got} 40 &
        SUB=$!
        $PYTHON -m rover_hil.cli sim --no-isolate --scenario tcp-regulation --fast --duration 5 --log {log}
        CODE=$?
        kill $SUB 2>/dev/null; wait $SUB
        exit $CODE
    """
    r = netns_shell(script, timeout_s=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    li = info(log)
    assert li.complete
    cycles = [m["cycle"] for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])]
    assert cycles == list(range(1, 1251))  # every cycle, no gap
    last = [m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])][-50:]
    err = [sum((a - b) ** 2 for a, b in zip(m["tcp_pos"], m["tcp_des_pos"], strict=True)) ** 0.5 for m in last]
    assert max(err) < 0.01 and all(m["mode"] == "running" for m in last)
    truth = [m["cycle"] for _, _, m in read_messages(log, topics=["/rover/lru/sim/truth"])]
    assert set(range(1, 1251)) <= set(truth)  # ground truth of every cycle, on the daemon's numbers
    with log.open("rb") as f:  # the run's outcome and its timing are in the log itself
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    run = meta["rover_hil.run"]
    assert run["cycles"] == "1250" and run["final_mode"] == "running" and run["late_periods"] == "0"
    assert meta["rover_hil"]["git_revision"] and meta["rover_hil"]["config_hash"]
    seen = json.loads(got.read_text())
    assert len(seen) >= 20 and all(c % 10 == 0 for c in seen)  # decimated telemetry arrived


#: waits until the MCAP file argv[1] holds >= argv[2] cycle records (exit 1 after argv[3] s)
POLL = """
import sys, time
from rover_hil.recorder.logtools import info
t_end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < t_end:
    try:
        if info(sys.argv[1]).topics.get("/rover/lru/tlm/cycle", 0) >= int(sys.argv[2]):
            sys.exit(0)
    except Exception:
        pass
    time.sleep(0.2)
sys.exit(1)
"""


@requires_netns
def test_sim_sigterm_stops_in_order_and_merges(tmp_path: Path) -> None:
    """SIGTERM once the named log (written from the first cycle) holds 150 cycles: the orderly
    stop, exit 0, the truth merged in and the log replaced by the complete merged file. (SIGKILL,
    a killed emulator, a full disk: tests/cli/test_sim_endings.py.)"""
    log = tmp_path / "run.mcap"
    (tmp_path / "poll.py").write_text(POLL)
    script = f"""
        $PYTHON -m rover_hil.cli sim --no-isolate --scenario tcp-regulation --fast --duration 120 --log {log} &
        PID=$!
        $PYTHON {tmp_path}/poll.py {log} 150 180 || echo "no progress"
        kill -TERM $PID
        wait $PID
        echo "exit=$?"
    """
    r = netns_shell(script, timeout_s=240)
    out = r.stdout + r.stderr
    assert "exit=0" in out and "no progress" not in out, out[-3000:]
    li = info(log)  # the orderly stop closed and merged the file
    assert li.complete and li.topics["/rover/lru/tlm/cycle"] >= 150
    cycles = [m["cycle"] for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])]
    assert cycles == list(range(1, len(cycles) + 1))
    truth = {m["cycle"] for _, _, m in read_messages(log, topics=["/rover/lru/sim/truth"])}
    assert set(cycles) <= truth
    assert not (tmp_path / "run.mcap.truth.part").exists()


@requires_netns
def test_sim_runs_a_scenario_file_given_by_a_relative_path(tmp_path: Path) -> None:
    """A scenario that is not shipped, named by a path relative to the working directory: the
    emulator process loads the same file (it once got the bare name and failed: "unknown
    scenario"), with the file's initial arm pose, so the daemon's first TCP is the truth's."""
    src = (Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "tcp-regulation.yaml").read_text()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "bent-arm.yaml").write_text(
        src.replace("name: tcp-regulation", "name: bent-arm")
           .replace("q_arm_rad: [0.0, -0.35, 1.9, 0.0, 1.0, 0.0]", "q_arm_rad: [0.3, -0.5, 1.7, 0.2, 1.1, -0.1]"))
    log = tmp_path / "run.mcap"
    r = netns_shell(f"cd {tmp_path} && $PYTHON -m rover_hil.cli sim --no-isolate --scenario mine/bent-arm.yaml "
                    f"--fast --duration 1 --log {log}", timeout_s=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    cycles = [m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])]
    truth = {m["cycle"]: m for _, _, m in read_messages(log, topics=["/rover/lru/sim/truth"])}
    assert [c["cycle"] for c in cycles] == list(range(1, 251))
    first = cycles[0]
    assert first["q_arm"][0] == pytest.approx(0.3, abs=1e-3)
    assert first["tcp_pos"] == pytest.approx(truth[1]["tcp_pos"], abs=2e-3)


@requires_netns
def test_sim_without_log_writes_to_runs_and_ends_with_the_next_commands(tmp_path: Path) -> None:
    """The first run as a user makes it: no --log. The log lands in runs/ of the working directory
    (created), the path is printed, the summary ends with the commands to look at it, and the
    emulator's pybullet banner is nowhere in the output (it printed over the progress bar)."""
    r = netns_shell(f"cd {tmp_path} && $PYTHON -m rover_hil.cli sim --no-isolate --fast --duration 1",
                    timeout_s=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    logs = sorted((tmp_path / "runs").glob("*.mcap"))
    assert len(logs) == 1 and logs[0].name.startswith("rover-hil-tcp-regulation-")
    assert not list(tmp_path.glob("*.mcap"))  # nothing in the working directory itself
    rel = f"runs/{logs[0].name}"
    assert f"log: {rel}" in r.stdout
    tail = r.stdout[r.stdout.index("next"):].splitlines()
    assert tail[1].strip() == f"rover-hil log info {rel}"
    assert tail[2].strip() == f"rover-hil plot {rel} -o runs/{logs[0].stem}-plots"
    assert "Foxglove" in tail[3] and rel in tail[3]
    assert "pybullet build time" not in r.stdout + r.stderr
    assert "ev_late_frame" not in r.stdout  # lock-step: none (the window closes on TIME)


def test_late_frame_note_says_what_the_count_means() -> None:
    from rover_hil.cli.sim import late_frame_note

    assert late_frame_note({"ev_late_frame": 0, "events": 3}, realtime=True, receive_timeout_ms=3.0,
                           drive_side="the emulator") == ""
    rt = late_frame_note({"ev_late_frame": 109}, realtime=True, receive_timeout_ms=3.0,
                         drive_side="the emulator", hint="Lock-step (--fast, the default) has none.")
    assert rt.startswith("ev_late_frame=109: ") and "3 ms receive window" in rt and "stale_node_cycles" in rt
    assert rt.endswith("has none.") and "\n" not in rt
    ls = late_frame_note({"ev_late_frame": 2}, realtime=False, receive_timeout_ms=3.0, drive_side="the emulator")
    assert "none is expected in lock-step" in ls and "hung" in ls
