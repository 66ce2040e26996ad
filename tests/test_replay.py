"""Log-driven regression: every golden log replays equal; a changed config diverges; replay is
deterministic; the comparison names the first divergent cycle, node and field.

Real parts throughout: the daemon, pinocchio, daqp/piqp, python-can ``virtual`` buses, real
``DriveNode`` state machines in the player, the MCAP reader.
"""

from __future__ import annotations

import copy
import json
import re
import struct
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from netns import requires_netns, run_in_netns

from rover_hil.cli.app import main
from rover_hil.config.scenario import list_scenarios
from rover_hil.errors import ReplayError
from rover_hil.recorder.memory import MemoryRecorder, as_dict
from rover_hil.replay.compare import ReplayRun, ReplayStatus, compare, rpdo_stream
from rover_hil.replay.input import load_replay_input
from rover_hil.replay.run import replay_log, run_replay

ROOT = Path(__file__).resolve().parent.parent
LOGS = ROOT / "logs"
GOLDEN = sorted(LOGS.glob("*.mcap"))
SHORT_LOG = LOGS / "qr-sweep-1.mcap"  # 2 s, 500 cycles


def test_every_shipped_scenario_has_a_golden_log_and_sidecar() -> None:
    names = {p.stem for p in GOLDEN}
    assert names == set(list_scenarios())
    for p in GOLDEN:
        assert p.stat().st_size < 2 * 1024 * 1024, p
        side = json.loads(p.with_suffix(".json").read_text())
        assert side["scenario"] == p.stem
        assert 2.0 <= side["duration_s"] <= 5.0
        assert side["cycles"] == round(side["duration_s"] * side["rate_hz"])
        assert "rover-hil golden" in side["regenerate"]


@pytest.mark.parametrize("log", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_golden_log_replays_equal(log: Path) -> None:
    inp = load_replay_input(log)
    assert inp.incomplete_cycles == []  # lock-step recording: every snapshot complete, replay exact
    side = json.loads(log.with_suffix(".json").read_text())
    assert inp.cfg.config_hash == side["config_hash"]
    assert inp.cycles == side["cycles"]
    report, _run = replay_log(log, inp=inp)
    assert report.status is ReplayStatus.EQUAL, (report.as_dict()["first_divergence"], report.notes)
    assert report.exit_code == 0
    assert report.cycles_replayed == inp.cycles
    assert report.modes_compared == inp.cycles
    n_nodes = len(inp.cfg.actuators)
    # every node: controlword + one target field, every cycle 0..N and the orderly stop's 4
    # exchanges (quick stop, disable: two SYNCs each)
    assert len(report.channels) == 2 * n_nodes
    assert all(ch.cycles_compared == inp.cycles + 1 + 4 for ch in report.channels.values())
    assert report.events_compared >= 4  # configured, enabled, running, stopped


def _changed_config(tmp_path: Path, old: str, new: str) -> Path:
    """configs/sim.yaml with one line changed and absolute model paths (it lives in tmp_path)."""
    text = (ROOT / "configs" / "sim.yaml").read_text()
    assert old in text
    text = text.replace(old, new)
    text = text.replace("urdf: urdf/lru.urdf", f"urdf: {ROOT / 'configs/urdf/lru.urdf'}")
    text = text.replace("cst: eds/cia402_cst.eds", f"cst: {ROOT / 'configs/eds/cia402_cst.eds'}")
    text = text.replace("csp: eds/cia402_csp.eds", f"csp: {ROOT / 'configs/eds/cia402_csp.eds'}")
    p = tmp_path / "changed.yaml"
    p.write_text(text)
    return p


def test_changed_gain_fails_check_and_names_first_divergent_cycle(tmp_path: Path) -> None:
    log = LOGS / "torque-limit.mcap"  # its scenario does not override the TCP stiffness
    cfg = _changed_config(tmp_path, "stiffness_trans_n_m: 450.0", "stiffness_trans_n_m: 600.0")
    report_path = tmp_path / "report.json"
    res = CliRunner().invoke(main, ["replay", str(log), "--check", "--config", str(cfg),
                                    "--report", str(report_path)])
    assert res.exit_code == 1, res.output
    rep = json.loads(report_path.read_text())
    assert rep["status"] == "diverged" and rep["config_replaced"] is True
    fd = rep["first_divergence"]
    assert fd["kind"] == "rpdo" and fd["bus"] == "arm" and fd["field"] == "torque_permille"
    assert abs(fd["recorded"] - fd["replayed"]) > 1
    assert 1 <= fd["cycle"] <= 750
    flat = " ".join(res.output.split())
    assert f"first divergence: cycle {fd['cycle']}: arm:{fd['node']}" in flat
    # channels that diverged are summarised with their max deviation
    bad = {k: v for k, v in rep["channels"].items() if v["mismatches"]}
    assert bad and all(v["max_abs_dev"] > 1 for v in bad.values())


def test_unchanged_copied_config_passes(tmp_path: Path) -> None:
    """Control for the test above: the same copy without the change replays equal."""
    cfg = _changed_config(tmp_path, "stiffness_trans_n_m: 450.0", "stiffness_trans_n_m: 450.0")
    out = tmp_path / "replayed.mcap"
    res = CliRunner().invoke(main, ["replay", str(SHORT_LOG), "--check", "--config", str(cfg),
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "equal" in res.output
    # --out: the replay as a complete MCAP log of its own
    from rover_hil.recorder.logtools import info

    li = info(out)
    assert li.complete and li.cycles == 500 and li.cycles_missing == 0


@pytest.fixture(scope="module")
def short_replay() -> tuple[object, ReplayRun]:
    inp = load_replay_input(SHORT_LOG)
    return inp, run_replay(inp)


def _recorded_stream(inp: object) -> bytes:
    out = bytearray()
    buses = inp.buses  # type: ignore[attr-defined]
    for k in sorted({k for b in buses.values() for k in b.rpdo}):
        for bus in sorted(buses):
            for node, data in sorted(buses[bus].rpdo.get(k, {}).items()):
                out += struct.pack("<I", k) + bus.encode() + b"\0"
                out += struct.pack("<HB", 0x200 + node, len(data)) + data
    return bytes(out)


def test_two_replays_give_byte_identical_rpdo_streams(short_replay: tuple[object, ReplayRun]) -> None:
    inp, run1 = short_replay
    run2 = run_replay(inp)  # type: ignore[arg-type]
    s1, s2 = rpdo_stream(run1), rpdo_stream(run2)
    assert len(s1) > 500 * 14 * 8
    assert s1 == s2
    # and (same code, same inputs) byte-identical to what the recording daemon sent
    assert s1 == _recorded_stream(inp)


def _mutated(run: ReplayRun, bus: str, cycle: int, node: int, delta_permille: int) -> ReplayRun:
    """A copy of ``run`` whose RPDO1 (CST) of ``node`` in ``cycle`` has ``delta`` ‰ more torque."""
    rec = MemoryRecorder()
    for topic, lt, m in run.recorder.messages:
        if topic.endswith(f"/raw/can/{bus}"):
            msg = copy.deepcopy(as_dict(m))
            if msg["cycle"] == cycle:
                for fr in msg["frames"]:
                    if fr["dir"] == "tx" and fr["id"] == 0x200 + node:
                        data = bytearray.fromhex(fr["data"])
                        cw, tq = struct.unpack("<Hh", bytes(data))
                        fr["data"] = struct.pack("<Hh", cw, tq + delta_permille).hex()
            m = msg
        rec.messages.append((topic, lt, m))
    return ReplayRun(rec, run.summary, run.wall_s, run.cycles, [], 0)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cycle=st.integers(1, 500), node=st.integers(1, 6), delta=st.integers(-4, 4))
def test_compare_tolerance_is_one_quantisation_step(short_replay: tuple[object, ReplayRun], cycle: int,
                                                     node: int, delta: int) -> None:
    inp, run = short_replay
    tq = struct.unpack("<h", inp.buses["arm"].rpdo[cycle][node][2:4])[0]  # type: ignore[attr-defined]
    if not -32768 <= tq + delta <= 32767:
        return
    rep = compare(inp, _mutated(run, "arm", cycle, node, delta))  # type: ignore[arg-type]
    if abs(delta) <= 1:
        assert rep.status is ReplayStatus.EQUAL
        assert rep.channels[f"arm:{node} arm_{node}.torque_permille"].max_abs_dev == abs(delta)
    else:
        assert rep.status is ReplayStatus.DIVERGED and rep.exit_code == 1
        fd = rep.first_divergence
        assert fd is not None
        assert (fd.cycle, fd.bus, fd.node, fd.field) == (cycle, "arm", node, "torque_permille")
        assert (fd.recorded, fd.replayed) == (tq, tq + delta)
        assert rep.divergences == 1


def test_compare_reports_mode_and_event_differences(short_replay: tuple[object, ReplayRun]) -> None:
    inp, run = short_replay
    rec = MemoryRecorder()
    for topic, lt, m in run.recorder.messages:
        msg = as_dict(m)
        if topic.endswith("/tlm/cycle") and msg["cycle"] == 321:
            msg = {**msg, "mode": "safe"}
        rec.messages.append((topic, lt, msg))
    rep = compare(inp, ReplayRun(rec, run.summary, run.wall_s, run.cycles, [], 0))  # type: ignore[arg-type]
    assert rep.status is ReplayStatus.DIVERGED
    fd = rep.first_divergence
    assert fd is not None and (fd.cycle, fd.kind, fd.recorded, fd.replayed) == (321, "mode", "running", "safe")
    # dropping the "stopped" lifecycle event is an event divergence
    rec2 = MemoryRecorder()
    rec2.messages = [x for x in run.recorder.messages
                     if not (x[0].endswith("/evt/lifecycle") and "stopped" in json.dumps(x[2], default=str))]
    rep2 = compare(inp, ReplayRun(rec2, run.summary, run.wall_s, run.cycles, [], 0))  # type: ignore[arg-type]
    assert rep2.first_divergence is not None and rep2.first_divergence.kind == "event"
    assert "stopped" in str(rep2.first_divergence.recorded) and rep2.first_divergence.replayed is None


def test_misuse_raises_replay_error(tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="no such log file"):
        load_replay_input(tmp_path / "missing.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ReplayError):
        load_replay_input(bad)


def test_golden_command_regenerates_a_log_that_replays_equal(tmp_path: Path) -> None:
    """`rover-hil golden`, then `rover-hil replay --check` on its log, each in its own process as
    a user runs them. (In this test process, after the rest of the suite, the replay diverged by
    a few permille from cycle 2 in about 1 of 3 full runs; the recording and the log were
    byte-identical to good ones. The cause -- process state the suite leaves -- is not found.)"""
    import subprocess
    import sys

    out = tmp_path / "golden"
    res = subprocess.run([sys.executable, "-m", "rover_hil.cli", "golden", "--out", str(out), "--scenario",
                          "tcp-regulation", "--duration", "0.4"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    log = out / "tcp-regulation.mcap"
    side = json.loads((out / "tcp-regulation.json").read_text())
    assert side["cycles"] == 100 and side["size_bytes"] == log.stat().st_size
    assert re.search(r"--duration 0\.4\b", side["regenerate"])
    assert side["measured"]["final_mode"] == "running" and "final_tcp_error_m" in side["measured"]
    res2 = subprocess.run([sys.executable, "-m", "rover_hil.cli", "replay", str(log), "--check"],
                          capture_output=True, text=True, timeout=300)
    assert res2.returncode == 0, res2.stdout + res2.stderr


@pytest.mark.long
@requires_netns
def test_replay_over_udp_multicast_in_loopback_namespace() -> None:
    """The same check with player and daemon on the log's own udp_multicast buses (hop limit 0),
    inside a loopback-only network namespace. Long (not in the default run): on a heavily loaded
    machine udp_multicast may drop or delay a frame past the lock-step window, which replay then
    rightly reports as a divergence (the daemon saw different input)."""
    r = run_in_netns([sys.executable, "-m", "rover_hil.cli", "replay", str(SHORT_LOG), "--check",
                      "--transport", "udp_multicast"], timeout_s=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "equal" in r.stdout


def test_realtime_log_periods_drive_the_replayed_estimator(short_replay: tuple[object, ReplayRun]) -> None:
    """For a log recorded in real time, the recorded period of each cycle is the daemon's dt:
    the golden periods replay equal through that path, 25 % longer periods diverge."""
    import dataclasses

    inp, _run = short_replay
    same = dataclasses.replace(inp, clock="realtime")  # type: ignore[type-var]
    assert set(same.period_ns.values()) == {4_000_000}
    assert compare(same, run_replay(same)).status is ReplayStatus.EQUAL
    longer = dataclasses.replace(same, period_ns={k: 5_000_000 for k in same.period_ns})
    rep = compare(longer, run_replay(longer))
    assert rep.status is ReplayStatus.DIVERGED
    assert rep.first_divergence is not None and rep.first_divergence.kind == "rpdo"
