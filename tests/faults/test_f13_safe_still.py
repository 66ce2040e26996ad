"""Item 13: safe means still, judged from the emulator's ground truth.

Every way into ``safe`` must end with the arm held and the base stopped: after the trigger the
TCP drops at most 10 mm and the base travels at most 20 mm (``/rover/<id>/sim/truth``, not the
commands we meant to send). In process (lock-step) for the triggers a scenario or the operator
makes; in a loopback-only namespace, on the wall clock, for the ones that stop a process. When
a process stops or dies nothing can act before the drives' watchdog
(``safety.master_heartbeat_ms``) or, for a stopped emulator, before the daemon's quick stop
reaches the resumed drives: they keep their last torque meanwhile (CiA 301), so a TCP in motion
may coast its speed for ``COAST_S`` on top of the 10 mm, and must be held from ``HELD_AFTER_S``
after the trigger on (watchdog, then the drives' quick-stop ramp).

Also pinned here: a late TPDO1 never zeroes an enabled drive's command; a command the bus withholds
while running is counted, recorded and trips ``command_withheld``; what the log says went to a
drive (``u_sent``) is what its RPDO carried.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from daemonkit import first_safe, open_command_channel, reasons, run, scenario
from mcap.reader import make_reader
from netns import popen_in_netns, requires_netns

from drivers import codec
from rover_hil.recorder.logtools import read_messages
from rover_hil.recorder.reading import LogError, open_log_prefix
from rover_hil.telemetry.commands import CommandValidator
from rover_hil.telemetry.link import TelemetryPublisher

REPO = Path(__file__).resolve().parents[2]
TCP_DROP_MAX_M = 0.010
BASE_TRAVEL_MAX_M = 0.020
COAST_S = 0.100  # the longest a dead master may leave the drives on their last torque
HELD_AFTER_S = 0.250  # by then the arm is at rest and held (100 ms watchdog + the ramp + slack)
HELD_MAX_M = 0.002


def still_after(truth: list[dict], k0: int) -> tuple[float, float]:
    """(TCP drop [m], base travel [m]) from the truth of cycle ``k0`` (the trigger) on."""
    ref = next(t for t in truth if t["cycle"] >= k0 and not t.get("free_run"))
    z0, xy0 = ref["tcp_pos"][2], np.array(ref["base_xytheta"][:2])
    after = [t for t in truth if t["cycle"] >= ref["cycle"]]
    drop = max(z0 - t["tcp_pos"][2] for t in after)
    travel = max(float(np.linalg.norm(np.array(t["base_xytheta"][:2]) - xy0)) for t in after)
    return max(drop, 0.0), travel


def _row(figures: Any, trigger: str, k: int, drop: float, travel: float, why: list[str], how: str,
         coast_m: float = 0.0) -> None:
    allowed = f"max {TCP_DROP_MAX_M * 1000:.0f}" + (f" + {coast_m * 1000:.1f} coasting" if coast_m else "")
    figures("13", {
        "title": f"Safe stop: {trigger}",
        "injected": how,
        "daemon": f"safe in cycle {k} ({', '.join(sorted(set(why)))}); TCP drop {drop * 1000:.2f} mm "
                  f"({allowed}), base travel {travel * 1000:.2f} mm (max "
                  f"{BASE_TRAVEL_MAX_M * 1000:.0f}), from the emulator's ground truth",
        "lost": "nothing: arm held, base stopped",
        "trigger": trigger, "tcp_drop_mm": round(drop * 1000, 2), "base_travel_mm": round(travel * 1000, 2),
    })


def _judge(figures: Any, trigger: str, res: Any, rec: Any, how: str, expect: str) -> None:
    k = first_safe(rec.cycles())
    assert k is not None, trigger
    assert expect in reasons(res), reasons(res)
    drop, travel = still_after(res.truth, k)
    _row(figures, trigger, k, drop, travel, reasons(res), how)
    assert drop <= TCP_DROP_MAX_M and travel <= BASE_TRAVEL_MAX_M, (trigger, drop, travel)


def _at(k0: int, action: Any) -> tuple[Any, Any]:
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["d"] = d

    def progress(k: int) -> None:
        if k == k0:
            action(st["d"])

    return hook, progress


# --- in process, lock-step ---------------------------------------------------------------------
@pytest.mark.parametrize("trigger, faults, expect", [
    ("stale node (arm drive 2 silent)", [{"kind": "node_silent", "bus": "arm", "node": 2, "t_s": 1.0}],
     "stale_feedback"),
    ("drive fault + EMCY (arm drive 2, 0x2310)",
     [{"kind": "drive_fault", "bus": "arm", "node": 2, "t_s": 1.0, "error_code": 0x2310}], "emcy"),
    ("bus-off (arm bus)", [{"kind": "bus_off", "bus": "arm", "t_s": 1.0}], "bus_error"),
    ("stale node (wheel drive 1 silent)", [{"kind": "node_silent", "bus": "wheels", "node": 1, "t_s": 1.0}],
     "stale_feedback"),
])
def test_scenario_faults_end_still(trigger: str, faults: list, expect: str, figures: Any) -> None:
    """The arm is moving (tcp-regulation's step) when the fault comes at t = 1 s."""
    res, rec = run(scenario(faults=faults), 1.8, overrides=None)
    _judge(figures, trigger, res, rec, f"scenario fault {faults[0]['kind']} at t = 1 s, arm in motion", expect)


def test_estop_ends_still(figures: Any) -> None:
    hook, progress = _at(250, lambda d: d.estop())
    res, rec = run(scenario(), 1.8, daemon_hook=hook, progress=progress, overrides=None)
    _judge(figures, "E-stop", res, rec, "E-stop at t = 1 s, arm in motion (gravity hold, then quick stop)", "estop")


def test_deadline_misses_end_still(figures: Any) -> None:
    """The supervisor's deadline-miss trigger with fresh feedback: gravity hold, then quick stop.
    A lock-step run has no deadlines to miss, so the loop's timing is told that cycles 245..260
    missed theirs (the real counting and trigger do the rest)."""
    def hook(d: Any) -> None:
        end = d.timing.end_cycle

        def end_cycle(*, missed_deadline: bool) -> None:
            end(missed_deadline=missed_deadline or 245 <= d.cycle_no <= 260)

        d.timing.end_cycle = end_cycle

    res, rec = run(scenario(), 1.8, daemon_hook=hook, overrides=None)
    _judge(figures, "deadline misses", res, rec, f"{scenario_limit()} consecutive misses reported at t = 1 s",
           "deadline_misses")


def scenario_limit() -> int:
    from daemonkit import config

    return config(scenario()).safety.deadline_miss_limit


def test_setpoint_ttl_ends_still(figures: Any) -> None:
    """The operator streams TCP setpoints (TTL 0.2 s) and stops: safe by setpoint_stale."""
    st: dict[str, Any] = {"seq": 0}

    def hook(d: Any) -> None:
        open_command_channel(d)
        st["d"] = d

    def progress(k: int) -> None:
        d = st["d"]
        if 20 <= k <= 200 and k % 5 == 0:
            st["seq"] += 1
            q = d.setpoints.anchor_R
            import pinocchio as pin

            qq = pin.Quaternion(q)
            payload = {"seq": st["seq"], "issued_ns": time.time_ns(), "ttl_s": 0.2, "kind": "tcp",
                       "pos_m": [float(v) for v in d.setpoints.anchor_pos], "quat_wxyz": [qq.w, qq.x, qq.y, qq.z]}
            d.operator.inbox.put("rover/lru/cmd/setpoint", json.dumps(payload).encode(), None, time.time_ns())

    res, rec = run(scenario(), 1.8, daemon_hook=hook, progress=progress, overrides=None)
    _judge(figures, "setpoint TTL", res, rec, "setpoint stream (TTL 0.2 s) stops after cycle 200", "setpoint_stale")


def test_estop_on_a_slope_keeps_the_rover_where_it_is(figures: Any) -> None:
    """slope-hold: 0.1 rad downhill; the platform impedance holds the base, the E-stop brakes it."""
    hook, progress = _at(500, lambda d: d.estop())
    res, rec = run(scenario("slope-hold"), 3.0, daemon_hook=hook, progress=progress, overrides=None)
    _judge(figures, "E-stop on a 0.1 rad slope", res, rec, "E-stop at t = 2 s on the slope-hold scenario", "estop")


# --- zenoh: the E-stop always wins -------------------------------------------------------------
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_estop_then_flood_then_fault_reset_keeps_it_latched(figures: Any) -> None:
    """Over a real zenoh session: an E-stop, then 300 junk setpoints, then a fault reset, in one
    burst. The E-stop is latched (its own path; the 64-slot inbox overflows and says so) and the
    fault reset that came with it does not clear it."""
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        d.telemetry = TelemetryPublisher("lru", listen=[ep], decimation=10)
        d.operator.inbox = d.telemetry.subscribe_commands(64)
        d.operator.estop_latch = d.telemetry.subscribe_estop()
        d.operator.validator = CommandValidator(rover_id="lru", ttl_max_s=1.0, workspace_center_m=(0, 0, 0.6),
                                                workspace_radius_m=1.2)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        st["s"] = zenoh.open(conf)
        st["d"] = d

    def progress(k: int) -> None:
        s = st["s"]
        if k == 30:  # make sure the routes exist: a probe that must arrive first
            deadline = time.monotonic() + 10
            while st["d"].telemetry.stats["commands_received"] == 0 and time.monotonic() < deadline:
                s.put("rover/lru/cmd/mode", b"probe")
                time.sleep(0.05)
        if k == 60:
            now = time.time_ns()
            s.put("rover/lru/cmd/estop", json.dumps({"seq": 2**63 - 1, "issued_ns": now}).encode())
            for i in range(300):
                s.put("rover/lru/cmd/setpoint", json.dumps({"junk": i}).encode())
            s.put("rover/lru/cmd/fault_reset", json.dumps({"seq": 1, "issued_ns": now}).encode())
            time.sleep(0.5)  # all of it arrives before the next cycle reads it

    try:
        res, rec = run(scenario(), 0.6, daemon_hook=hook, progress=progress, overrides=None)
    finally:
        if "s" in st:
            st["s"].close()
        if "d" in st and st["d"].telemetry is not None:
            st["d"].telemetry.close()
    cyc = {c["cycle"]: c["mode"] for c in rec.cycles()}
    k = first_safe(rec.cycles())
    assert k == 61 and all(cyc[i] == "safe" for i in cyc if i >= 61), k
    assert "estop" in reasons(res)
    c = res.summary.counters
    assert c["commands_dropped"] > 0  # the flood overflowed the inbox, counted ...
    assert any("dropped" in e for e in rec.events("command"))  # ... and said
    drop, travel = still_after(res.truth, k)
    _row(figures, "E-stop, then 300 junk commands and a fault reset in one burst (zenoh)", k, drop, travel,
         reasons(res), f"{c['commands_dropped']} commands dropped by the inbox; fault reset refused")
    assert drop <= TCP_DROP_MAX_M and travel <= BASE_TRAVEL_MAX_M


# --- withheld commands, the log's truth ----------------------------------------------------------
def test_late_tpdo1_never_zeroes_an_enabled_drive() -> None:
    """Half of arm drive 2's frames lost for 0.4 s (seeded): in the cycles without its TPDO1 its
    command keeps going out (no withheld, u_sent = u within one quantisation step)."""
    sc = scenario(faults=[{"kind": "drop_frames", "bus": "arm", "node": 2, "t_s": [0.4, 0.8],
                           "probability": 0.5, "seed": 3}])
    res, rec = run(sc, 1.0, overrides={"safety.stale_cycles": 10})
    cyc = rec.cycles()
    late = [c for c in cyc if not c["drives"]["arm_2"]["fresh"] and c["mode"] == "running"]
    assert len(late) > 10
    assert all(c["withheld"] == {} for c in cyc if c["mode"] == "running")
    step = 0.018  # Nm per ‰ of arm joint 2
    assert all(abs(c["u_sent"][5] - c["u"][5]) <= step for c in late)


def test_withheld_command_is_counted_recorded_and_trips() -> None:
    """The bus withholds arm drive 3's command (its arming dropped, white-box) from cycle 100:
    counted per actuator and reason, in every cycle record, and ``command_withheld`` after
    ``safety.withheld_cycles_max`` cycles."""
    def drop(d: Any) -> None:  # the master's arming of the node gone, and kept gone
        st3 = d.buses["arm"]._nodes[3]
        st3.armed, st3.oe_streak = False, -10**6

    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        st["d"] = d

    def progress(k: int) -> None:
        if 100 <= k:
            drop(st["d"])

    res, rec = run(scenario(), 0.6, daemon_hook=hook, progress=progress, overrides=None)
    cyc = {c["cycle"]: c for c in rec.cycles()}
    k = first_safe(rec.cycles())
    limit = 3
    assert reasons(res)[0] == "command_withheld"
    assert cyc[101]["withheld"] == {"arm_3": "not_armed"}  # the write after the hook
    assert k == 100 + limit + 1
    assert res.summary.counters["withheld.arm_3.not_armed"] == limit
    assert cyc[101]["u_sent"][6] == 0.0 and cyc[101]["u"][6] != 0.0


def test_u_sent_is_what_the_rpdos_carried() -> None:
    """Every cycle record's u_sent equals the decoded RPDO1 torques of the frames that carried
    that write (the next cycle's tx), in the units of u."""
    res, rec = run(scenario(), 0.4, overrides=None)
    tx: dict[int, dict[str, dict[int, int]]] = {}
    for bus in ("wheels", "arm"):
        for m in rec.raw(bus):
            for f in m["frames"]:
                if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x27F:
                    data = bytes.fromhex(f["data"])
                    if len(data) == 4:
                        tx.setdefault(m["cycle"], {}).setdefault(bus, {})[f["id"] - 0x200] = \
                            codec.decode_rpdo1_cst(data).target_torque_permille
    r = 0.1  # wheel radius [m]
    for c in rec.cycles()[:-1]:
        nxt = tx[c["cycle"] + 1]
        wheels = [nxt["wheels"][n] * 0.01 / r for n in (1, 2, 3, 4)]  # 10 mNm/‰ at the wheel
        arm = [nxt["arm"][n] * s for n, s in zip(range(1, 7), (0.018, 0.018, 0.018, 0.0068, 0.0068, 0.0068),
                                                  strict=True)]
        assert np.allclose(c["u_sent"], wheels + arm, atol=1e-9), c["cycle"]


# --- processes stopped and killed, on the wall clock ---------------------------------------------
def _rt_config(tmp_path: Path) -> Path:
    data = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    data["safety"]["deadline_miss_limit"] = 100_000  # a shared machine's misses are not the test
    data["urdf"] = str(REPO / "configs" / "urdf" / "lru.urdf")
    data["eds"] = {m: str(REPO / "configs" / "eds" / f"cia402_{m}.eds") for m in ("cst", "csp")}
    p = tmp_path / "sim.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _moving_scenario(tmp_path: Path) -> Path:
    """tcp-regulation whose TCP setpoint circles in the x-z plane from the first cycle to 60 s
    (radius 0.06 m, one turn per 2 s: 0.19 m/s, the speed of the shipped step's steepest part;
    the paper's gains): wherever a signal lands, the arm is moving, against gravity or with it."""
    data = yaml.safe_load((REPO / "configs" / "scenarios" / "tcp-regulation.yaml").read_text())
    data["name"] = "tcp-circle"
    data["duration_s"] = 60.0
    r, turn_s = 0.06, 2.0
    points: list[dict[str, Any]] = [{"t_s": 0.0, "pos_m": [0.0, 0.0, 0.0], "rot_rad": [0.0, 0.0, 0.0]}]
    for i in range(1, 600):
        phi = 2.0 * math.pi * 0.1 * i / turn_s
        points.append({"t_s": round(0.1 * i, 2),
                       "pos_m": [round(r * (1.0 - math.cos(phi)), 6), 0.0, round(r * math.sin(phi), 6)]})
    data["setpoint"]["waypoints"] = points
    out = tmp_path / "tcp-circle.yaml"
    out.write_text(yaml.safe_dump(data))
    return out


def tcp_speed_before(truth: list[dict], k: int, cycles: int = 25) -> float:
    """The TCP's mean speed [m/s] over the ``cycles`` control cycles up to cycle ``k`` (ground
    truth; 25 cycles = 0.1 s at 250 Hz)."""
    recs = sorted((t for t in truth if not t.get("free_run") and k - cycles <= t["cycle"] <= k),
                  key=lambda t: t["cycle"])
    if len(recs) < 2:
        return 0.0
    path = sum(float(np.linalg.norm(np.subtract(b["tcp_pos"], a["tcp_pos"]))) for a, b in zip(recs, recs[1:], strict=False))
    return path / (recs[-1]["t"] - recs[0]["t"])


def tcp_motion_after(truth: list[dict], t0_s: float) -> float:
    """How far [m] the TCP moves away from where it is at time ``t0_s`` from then on (held: ~0)."""
    later = [t["tcp_pos"] for t in sorted(truth, key=lambda t: t["t"]) if t["t"] >= t0_s]
    return max(float(np.linalg.norm(np.subtract(p, later[0]))) for p in later)


RUNNING_BEFORE_SIGNAL_S = 1.0  # control time the loop runs (the TCP circling) before the signal


def _running_for(log: Path, seconds: float) -> bool:
    """Whether the growing daemon log ``log`` already holds a ``running`` cycle at control time
    ``seconds`` or later (what its complete chunks show; False while there is no file)."""
    try:  # (a chunk being written is no record yet; a read racing the writer may see it torn)
        return any(m["mode"] == "running" and m["t"] >= seconds
                   for _, _, m in read_messages(open_log_prefix(log), topics=["/rover/lru/tlm/cycle"]))
    except LogError:
        return False


def _truth_of(path: Path) -> list[dict]:
    with path.open("rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/sim/truth")]


@requires_netns
@pytest.mark.parametrize("victim, signal_, pause_s", [("daemon", "STOP", 1.5), ("emulator", "STOP", 1.0),
                                                       ("daemon", "KILL", 0.0)])
def test_stopped_or_killed_process_ends_still(tmp_path: Path, victim: str, signal_: str, pause_s: float,
                                              figures: Any) -> None:
    """`rover-hil sim --realtime` (daemon and emulator in their own processes) in a loopback-only
    namespace, the TCP circling (:func:`_moving_scenario`); once the log shows the loop running
    for 1 s, the victim gets SIGSTOP (then SIGCONT) or SIGKILL. A stopped or dead daemon: every drive's watchdog quick-stops it after
    ``safety.master_heartbeat_ms`` (the world runs on meanwhile, the drives on their last torque);
    a stopped emulator: the daemon's feedback goes stale and it quick-stops everything."""
    log = tmp_path / "run.mcap"
    cfg = _rt_config(tmp_path)
    scen = _moving_scenario(tmp_path)
    pid = "$PID" if victim == "daemon" else "$EMU"  # the emulator is the sim process's child
    after = f"sleep {pause_s}; kill -CONT {pid}" if signal_ == "STOP" else "sleep 3"
    go = tmp_path / "go"
    script = f"""
        $PYTHON -m rover_hil.cli sim --no-isolate --config {cfg} --scenario {scen} --realtime --duration 60 --log {log} &
        PID=$!
        for i in $(seq 1 3000); do [ -e {go} ] && break; kill -0 $PID 2>/dev/null || break; sleep 0.05; done
        EMU=$(pgrep -P $PID | head -1)
        kill -{signal_} {pid}; {after}
        sleep 2
        kill -TERM $PID 2>/dev/null; wait $PID
        [ -n "$EMU" ] && kill -TERM $EMU 2>/dev/null
        for i in $(seq 1 100); do kill -0 $EMU 2>/dev/null || break; sleep 0.1; done
        [ -n "$EMU" ] && kill -KILL $EMU 2>/dev/null
        echo done
    """
    proc = popen_in_netns(["bash", "-c", script], env={"PYTHON": sys.executable},
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # the signal lands once the log shows the loop running for RUNNING_BEFORE_SIGNAL_S (the
        # circle under way), however long a loaded machine takes to start (no fixed sleep)
        t_end = time.monotonic() + 150.0
        while time.monotonic() < t_end and proc.poll() is None and not _running_for(log, RUNNING_BEFORE_SIGNAL_S):
            time.sleep(0.1)
        go.touch()
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert "done" in out, out[-3000:]
    truth_path = log if log.exists() and signal_ != "KILL" else log.with_name(log.name + ".truth.part")
    truth = _truth_of(truth_path)
    assert truth, out[-2000:]
    if victim == "daemon" and signal_ == "KILL":
        # the daemon is gone: judge from the last truth the daemon's SYNC answered
        k0 = max(t["cycle"] for t in truth if not t.get("free_run"))
        drop, travel = still_after(truth, k0)
        speed = tcp_speed_before(truth, k0)
        freerun = sum(1 for t in truth if t.get("free_run"))
        assert freerun > 100  # the world ran on without the master ...
        coast, t_trig = speed * COAST_S, next(t["t"] for t in truth if t["cycle"] == k0 and not t.get("free_run"))
        _row(figures, "SIGKILL of the daemon (sim process)", k0, drop, travel, ["drives' watchdog"],
             f"kill -KILL after {RUNNING_BEFORE_SIGNAL_S:.0f} s running, TCP at {speed:.2f} m/s; the emulator ran {freerun} periods on its own", coast)
    else:
        cycles = [m for _, _, m in read_messages(log, topics=["/rover/lru/tlm/cycle"])]
        k0 = first_safe(cycles)
        assert k0 is not None, out[-2000:]
        why = [m["message"] for _, _, m in read_messages(log, topics=["/rover/lru/evt/safety"])
               if m["message"].startswith("safe:")]
        # the trigger: the last cycle before the pause (the freeze) or the safe entry, whichever first
        k_trig = min(k0, max(c["cycle"] for c in cycles if c["mode"] == "running"))
        drop, travel = still_after(truth, k_trig)
        speed = tcp_speed_before(truth, k_trig)
        coast = speed * COAST_S  # (a stopped emulator resumes with the drives on their last torque)
        t_trig = next(t["t"] for t in truth if t["cycle"] >= k_trig and not t.get("free_run"))
        _row(figures, f"SIG{signal_} of the {victim} for {pause_s} s", k0, drop, travel,
             [w.split(":")[1].strip() for w in why],
             f"kill -{signal_} after {RUNNING_BEFORE_SIGNAL_S:.0f} s running, TCP at {speed:.2f} m/s, SIGCONT after {pause_s} s", coast)
    assert speed >= 0.05, speed  # the arm was moving when the signal came
    assert drop <= TCP_DROP_MAX_M + coast and travel <= BASE_TRAVEL_MAX_M, (drop, coast, travel, speed)
    held = tcp_motion_after(truth, t_trig + HELD_AFTER_S)
    assert held <= HELD_MAX_M, (held, speed)  # at rest and held from HELD_AFTER_S on
