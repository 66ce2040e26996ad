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

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from netns import requires_netns, run_in_netns

from rover_hil.cli.app import main
from rover_hil.config.scenario import list_scenarios, load_scenario
from rover_hil.errors import ReplayError
from rover_hil.recorder.memory import MemoryRecorder, as_dict
from rover_hil.replay.compare import ReplayRun, ReplayStatus, compare, rpdo_stream
from rover_hil.replay.golden import MAX_LOG_BYTES
from rover_hil.replay.input import load_replay_input
from rover_hil.replay.run import replay_log, run_replay

ROOT = Path(__file__).resolve().parent.parent
LOGS = ROOT / "logs"
GOLDEN = sorted(LOGS.glob("*.mcap"))
SHORT_LOG = LOGS / "slope-hold.mcap"  # the shortest golden log: 3 s, 750 cycles
SHORT_CYCLES = 750
#: |TCP estimate - truth| bound [m] for the TCP relative to the base, in the base frame: forward
#: kinematics of the measured arm joints against pybullet's TCP (0.018 mm in the runs that
#: converge; 0.11 mm on two cycles of torque-limit-paper-weights at 5.3 s, where its diverging
#: arm moves at 2 rad/s: the odometry's heading is 9e-5 rad off the truth there, and the estimate
#: takes the base's height and attitude as constant). In
#: W the estimate also carries the wheel odometry's drift (slip: up to 60 mm in the qr-sweep logs,
#: the sidecars' max_tcp_estimate_minus_truth_m).
TCP_IN_BASE_TOL_M = 2e-4
#: |measured - true wheel speed| bound [rad/s] with the right alignment (largest: 8e-6 rad/s, the
#: drives' velocity resolution and the truth's 1e-6 rounding; a cycle off: 2.6e-5 to 3 rad/s)
WHEEL_SPEED_TOL_RAD_S = 1e-4


def test_every_shipped_scenario_has_a_golden_log_and_sidecar() -> None:
    names = {p.stem for p in GOLDEN}
    assert names == set(list_scenarios())
    for p in GOLDEN:
        assert p.stat().st_size < MAX_LOG_BYTES, p
        side = json.loads(p.with_suffix(".json").read_text())
        assert side["scenario"] == p.stem
        # the whole scenario: every experiment's decisive phase is in its log
        assert side["duration_s"] == load_scenario(p.stem).duration_s == side["scenario_duration_s"]
        assert side["cycles"] == round(side["duration_s"] * side["rate_hz"])
        assert side["size_bytes"] == p.stat().st_size
        tr = side["truth"]
        assert tr["topic"] == "/rover/lru/sim/truth" and tr["every_n_cycles"] >= 1
        assert tr["rate_hz"] == side["rate_hz"] / tr["every_n_cycles"]
        assert "rover-hil golden" in side["regenerate"]


def _official_read(log: Path) -> tuple[dict[str, dict[str, str]], dict[str, list[dict]], dict[str, str]]:
    """The log read with the official mcap reader: metadata, decoded JSON messages per topic and
    the schema name of every topic."""
    from mcap.reader import make_reader

    msgs: dict[str, list[dict]] = {}
    schemas: dict[str, str] = {}
    with log.open("rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(
                topics=["/rover/lru/tlm/cycle", "/rover/lru/sim/truth"]):
            assert channel.message_encoding == "json" and schema is not None
            assert schema.encoding == "jsonschema"
            schemas[channel.topic] = schema.name
            msgs.setdefault(channel.topic, []).append(json.loads(message.data))
    return meta, msgs, schemas


@pytest.mark.parametrize("log", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_golden_log_ground_truth_is_consistent_with_its_cycle_records(log: Path) -> None:
    """The truth (read with the official mcap reader) is there at the documented rate, on the
    daemon's cycle numbers, and agrees with what the daemon measured: cycle record k saw the
    state of truth record k - 1 (wheel speeds to their resolution; the TCP relative to the base,
    forward kinematics of the measured joints, to TCP_IN_BASE_TOL_M), and no other alignment fits better."""
    side = json.loads(log.with_suffix(".json").read_text())
    meta, msgs, schemas = _official_read(log)
    assert schemas["/rover/lru/sim/truth"] == "rover_hil.Truth"
    every = side["truth"]["every_n_cycles"]
    assert meta["rover_hil.truth"]["every_n_cycles"] == str(every)
    assert float(meta["rover_hil.truth"]["rate_hz"]) == side["truth"]["rate_hz"]
    assert meta["rover_hil.truth"]["digits"] == str(side["truth"]["digits"])
    cyc = {int(m["cycle"]): m for m in msgs["/rover/lru/tlm/cycle"]}
    truth = {int(m["cycle"]): m for m in msgs["/rover/lru/sim/truth"]}
    n = side["cycles"]
    assert sorted(cyc) == list(range(1, n + 1))
    assert all(k % every == 0 for k in truth)
    assert set(range(0, n, every)) <= set(truth)  # the whole run, at the documented rate
    period = 1.0 / side["rate_hz"]
    assert all(abs(truth[k]["t"] - k * period) < 1e-9 for k in truth)

    def in_base(tcp: list[float], base: list[float]) -> np.ndarray:
        """TCP position [m] relative to the base origin's ground point, base-frame axes."""
        c, s = np.cos(base[2]), np.sin(base[2])
        d = np.subtract(tcp, [base[0], base[1], 0.0])
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def mismatch(lag: int) -> tuple[float, float, float]:
        pairs = [(cyc[k], truth[k + lag]) for k in cyc if k + lag in truth]
        w = max(float(np.max(np.abs(np.subtract(c["wheel_vel"], t["wheel_omega"])))) for c, t in pairs)
        p = max(float(np.linalg.norm(np.subtract(c["tcp_pos"], t["tcp_pos"]))) for c, t in pairs)
        r = max(float(np.linalg.norm(in_base(c["tcp_pos"], c["base_xytheta"])
                                     - in_base(t["tcp_pos"], t["base_xytheta"]))) for c, t in pairs)
        return w, p, r

    w1, p1, r1 = mismatch(-1)
    assert w1 <= WHEEL_SPEED_TOL_RAD_S, w1
    assert r1 <= TCP_IN_BASE_TOL_M, r1
    if every == 1:  # the sidecar's figure is this one
        assert p1 == pytest.approx(side["measured"]["max_tcp_estimate_minus_truth_m"], abs=1e-5)
    for lag in (0, -2):  # a cycle off: worse (or, on a still rover, no better)
        assert mismatch(lag)[0] >= w1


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
    log = LOGS / "joint-range.mcap"  # its scenario does not override the TCP stiffness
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
    assert 1 <= fd["cycle"] <= 1000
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
    assert li.complete and li.cycles == SHORT_CYCLES and li.cycles_missing == 0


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
    assert len(s1) > SHORT_CYCLES * 14 * 8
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
