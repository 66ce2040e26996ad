"""Item 7: the operator's zenoh link is cut for 2 s (the commanding peer's process is killed) and comes
back; a stale command is replayed after reconnection.

The daemon (realtime loop, in process) publishes telemetry and listens for commands on
``tcp/127.0.0.1:<free port>`` (loopback only). An operator process streams TCP setpoints (TTL 0.3 s,
50 Hz) and subscribes to the telemetry. Pass: the setpoint TTL stops the motion (``safe`` by
``setpoint_stale`` within TTL + a few cycles of the last command); after reconnection the replayed
old command is rejected and never executed (no cycle's setpoint shows it), ``safe`` stays latched;
the telemetry publisher never blocks the loop (the loop keeps cycling through the partition and its
record/publish stage stays short).
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from daemonkit import RealtimeDaemon, run, scenario

from rover_hil.telemetry.commands import CommandValidator
from rover_hil.telemetry.link import TelemetryPublisher

COMMANDER = Path(__file__).resolve().parent / "commander.py"
RT_OVERRIDES = {"safety.heartbeat_timeout_ms": 60_000, "safety.master_heartbeat_ms": 4000,
                "safety.deadline_miss_limit": 100_000, "safety.stale_cycles": 100_000}
TTL_S = 0.3


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lines(p: Path) -> list[dict]:
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def test_link_cut_ttl_stops_motion_and_no_stale_command_after_reconnect(tmp_path: Path, figures: Any) -> None:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    log1, log2 = tmp_path / "cmd1.jsonl", tmp_path / "cmd2.jsonl"
    st: dict[str, Any] = {"procs": [], "cycles_at": {}}

    def hook(d: Any) -> None:
        d.telemetry = TelemetryPublisher("lru", listen=[ep], decimation=1)
        d.operator.inbox = d.telemetry.subscribe_commands(64)
        d.operator.validator = CommandValidator(rover_id="lru", ttl_max_s=1.0, workspace_center_m=(0, 0, 0.6),
                                       workspace_radius_m=1.2)
        st["d"] = d

    def commander(log: Path, seq0: int, replay: tuple[int, int] | None = None) -> subprocess.Popen:
        d = st["d"]
        q = pin.Quaternion(d.setpoints.anchor_R)
        argv = [sys.executable, str(COMMANDER), ep, *map(str, d.setpoints.anchor_pos), *map(str, [q.w, q.x, q.y, q.z]),
                str(seq0), "50", str(log)]
        if replay:
            argv += [str(replay[0]), str(replay[1])]
        p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        st["procs"].append(p)
        return p

    def progress(k: int) -> None:
        d = st["d"]
        now = time.monotonic()
        if k == 2:
            st["p1"] = commander(log1, 1)
        if "t_cut" not in st and d.counters["commands_accepted"] >= 40:  # streaming for ~0.8 s
            st["p1"].send_signal(signal.SIGKILL)  # the link is gone, no goodbye
            st["p1"].wait(5)
            st["t_cut"], st["k_cut"] = now, k
        if "t_cut" in st and "k_safe" not in st and d.supervisor.mode.value == "safe":
            st["k_safe"], st["t_safe"] = k, now
        if "t_cut" in st and "t_back" not in st and now - st["t_cut"] >= 2.0:
            last = [x for x in _lines(log1) if "replay" not in x][-1]
            st["replay"] = (last["seq"], last["issued_ns"])
            st["p2"] = commander(log2, last["seq"] + 1, replay=st["replay"])
            st["t_back"], st["k_back"] = now, k
        if "t_back" in st and now - st["t_back"] >= 1.5 and "k_end" not in st:
            st["k_end"] = k
        if "t_cut" in st:
            st["cycles_at"][k] = now

    class StopAfter(RealtimeDaemon):
        def run(self, **kw: Any) -> Any:
            kw["should_stop"] = lambda: "k_end" in st
            return super().run(**kw)

    try:
        res, rec = run(scenario(), 30.0, daemon_hook=hook, progress=progress, daemon_cls=StopAfter,
                       overrides=RT_OVERRIDES)
    finally:
        for p in st["procs"]:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait(5)
        if "d" in st and st["d"].telemetry is not None:
            st["d"].telemetry.close()
    d = st["d"]
    cyc = {c["cycle"]: c for c in rec.cycles()}
    assert "t_cut" in st and "k_safe" in st, res.summary.safety_reasons
    # 1. the TTL stopped the motion
    sent1 = [x for x in _lines(log1) if "replay" not in x]
    last_ns = sent1[-1]["issued_ns"]
    assert [t for t, _ in res.summary.safety_reasons][0] == "setpoint_stale"
    dt_safe = st["t_safe"] - st["t_cut"]
    assert dt_safe <= TTL_S + 0.25, dt_safe
    # 2. after reconnection: the replay is rejected, nothing stale executes, safe stays latched
    assert "t_back" in st and "k_end" in st
    sent2 = _lines(log2)
    assert sent2 and sent2[0].get("replay") and len(sent2) > 10  # the new link carried commands
    rej = [m["message"] for _, m in rec.of("/rover/lru/evt/command") if m["message"].startswith("rejected")]
    assert any("expired" in r or "duplicate" in r or "regressing" in r for r in rej)
    replay_pos = np.asarray(d.setpoints.anchor_pos) + np.array([0.0, 0.05, 0.0])
    des = np.array([c["tcp_des_pos"] for c in cyc.values()])
    assert float(np.min(np.linalg.norm(des - replay_pos, axis=1))) > 0.01  # never the replayed target
    assert all(c["mode"] == "safe" for k, c in cyc.items() if k >= st["k_safe"])
    # 3. the telemetry publisher never blocked the loop: it kept cycling through the partition
    part = [k for k, t in st["cycles_at"].items() if st["t_cut"] <= t <= st["t_cut"] + 2.0]
    rec_stage = res.summary.timing["stages"].get("record", {})
    # (how many of the 500 periods a loaded machine gives the loop is not the test: a publisher
    # that blocked would stop the loop for zenoh's timeouts, seconds; no gap comes near that)
    # (the window's ends count: a block running past t_cut + 2 s is a gap up to the next cycle)
    t_end = st["t_cut"] + 2.0
    inside = sorted(t for t in st["cycles_at"].values() if st["t_cut"] <= t <= t_end)
    after = [t for t in st["cycles_at"].values() if t > t_end]
    times = [st["t_cut"], *inside, min(after, default=t_end)]
    gap_s = max(b - a for a, b in zip(times, times[1:], strict=False))
    assert len(part) >= 20 and gap_s < 0.5, (len(part), gap_s)
    assert rec_stage.get("max_us", 0) < 100_000, rec_stage
    tlm = res.summary.telemetry
    figures("7", {
        "title": "Zenoh: operator link cut 2 s (peer process SIGKILLed), reconnect with a stale replay",
        "injected": f"{len(sent1)} setpoints (TTL {TTL_S} s, 50 Hz) before the cut; after 2 s a new peer replays "
                    f"seq {st['replay'][0]} (issued {(time.time_ns() - last_ns) / 1e9:.1f} s before the end) and streams "
                    f"{len(sent2) - 1} fresh ones",
        "daemon": f"safe ({res.summary.safety_reasons[0][0]}) {dt_safe * 1000:.0f} ms after the cut (TTL {TTL_S * 1000:.0f} ms); "
                  f"replay rejected; safe stayed latched; {len(part)} cycles ran during the 2 s partition "
                  f"(longest gap {gap_s * 1000:.0f} ms); "
                  f"record+publish stage max {rec_stage.get('max_us', 0) / 1000:.1f} ms; telemetry published "
                  f"{tlm.get('published', 0)}, errors {tlm.get('errors', 0)}",
        "lost": "the motion stopped by design; no stale command executed",
    })
