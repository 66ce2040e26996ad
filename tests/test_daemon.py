"""The daemon against the pybullet emulator over python-can virtual buses (real frames, one process).

Behaviour, not structure: the TCP step converges, every cycle is recorded, E-stop and operator
commands behave. The other safety triggers of DESIGN.md section 7 (silent node, EMCY, bus errors,
flood, ...) are tested with their bounds in ``tests/faults/``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers import codec
from rover_hil.config.rover import load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.sim.inproc import run_inprocess

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

from daemonkit import MemRecorder, wheel_rpdos  # noqa: E402


def _run(sc, duration_s: float, **kw: Any) -> tuple[Any, MemRecorder]:
    cfg = sc.apply(load_config(CONFIGS / "sim.yaml"))
    rec = MemRecorder()
    res = run_inprocess(cfg, sc, duration_s=duration_s, recorder=rec, **kw)
    return res, rec


def _wheel_rpdos_after(rec: MemRecorder, cycle: int) -> list[tuple[int, int, int]]:
    """(cycle, controlword, torque permille) of every wheel-drive RPDO sent after ``cycle``."""
    return [(k, cw, t) for k, _node, cw, t in wheel_rpdos(rec, after=cycle)]


def _commands_hook(state: dict[str, Any], queue_size: int):
    """A daemon hook that gives the daemon an operator-command inbox and validator."""
    from rover_hil.telemetry.commands import CommandValidator
    from rover_hil.telemetry.link import CommandInbox

    def hook(d: Any) -> None:
        d.operator.validator = CommandValidator(rover_id="lru", ttl_max_s=1.0, workspace_center_m=(0, 0, 0.6),
                                       workspace_radius_m=1.2)
        d.operator.inbox = CommandInbox(queue_size)
        state["d"] = d

    return hook


def test_tcp_regulation_converges_and_records_every_cycle() -> None:
    res, rec = _run(load_scenario("tcp-regulation"), 3.0)
    cyc = rec.cycles()
    assert [c["cycle"] for c in cyc] == list(range(1, 751))
    assert all(c["mode"] == "running" for c in cyc), res.summary.safety_reasons
    err = [math.dist(c["tcp_pos"], c["tcp_des_pos"]) for c in cyc]
    moved = np.array(cyc[-1]["tcp_pos"]) - np.array(cyc[0]["tcp_pos"])
    assert moved[0] == pytest.approx(0.12, abs=0.01)  # the 0.12 m step in x is really done
    assert abs(moved[1]) < 0.005 and abs(moved[2]) < 0.01
    assert max(err[int(0.5 * 250):int(1.5 * 250)]) > 0.005  # it lags behind the ramp ...
    assert np.mean(err[-50:]) < 0.005  # ... and settles (impedance: a small static error remains)
    assert all(c["qp_status"].startswith("ok") for c in cyc)
    u = np.array([c["u"] for c in cyc])
    lo, hi = np.array([c["u_min"] for c in cyc]), np.array([c["u_max"] for c in cyc])
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    # the raw CAN input of replay is there for cycle 0 (unarmed) and every cycle, then the orderly
    # stop: 4 exchanges (quick stop, disable) and the NMT pre-operational
    assert [m["cycle"] for m in rec.raw("arm")] == list(range(0, 751 + 5))
    stop = rec.raw("arm")[-5:]
    cws = [{codec.decode_rpdo1_cst(bytes.fromhex(f["data"])).controlword for f in m["frames"]
            if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x206} for m in stop[:4]]
    assert cws == [{0x0002}, {0x0002}, {0x0006}, {0x0006}]
    assert [f["data"] for f in stop[4]["frames"]] == [f"80{n:02x}" for n in range(1, 7)]  # NMT pre-op
    assert [e for e in rec.events("lifecycle") if e.startswith("orderly stop")] == [
        "orderly stop: quick stop", "orderly stop: disable", "orderly stop: NMT pre-operational"]
    assert res.summary.final_mode == "running"


def test_estop_is_safe_next_cycle_and_latched_until_fault_reset() -> None:
    seen: dict[str, Any] = {}

    def hook(d: Any) -> None:
        seen["daemon"] = d

    def progress(k: int) -> None:
        d = seen["daemon"]
        if k == 100:
            d.estop()
        if k == 200:
            seen["reset"] = d.fault_reset()

    _, rec = _run(load_scenario("tcp-regulation"), 1.4, daemon_hook=hook, progress=progress)
    modes = {c["cycle"]: c["mode"] for c in rec.cycles()}
    assert modes[100] == "running" and modes[101] == "safe"
    assert all(modes[k] == "safe" for k in range(101, 201))  # latched: nothing resumes by itself
    assert seen["reset"] is True
    assert modes[201] == "running"
    wheels = [t for k, _, t in _wheel_rpdos_after(rec, 102) if k <= 200]
    assert wheels and all(t == 0 for t in wheels)


def test_rejected_commands_change_nothing_and_are_counted() -> None:
    """Operator commands through the daemon's inbox: bad ones are counted and move nothing."""
    state: dict[str, Any] = {}

    hook = _commands_hook(state, 64)

    def progress(k: int) -> None:
        import time

        d = state["d"]
        now = time.time_ns()
        key = "rover/lru/cmd/setpoint"
        good = {"seq": 5, "issued_ns": now, "ttl_s": 0.5, "kind": "tcp", "pos_m": [0.5, 0.0, 0.75],
                "quat_wxyz": [1, 0, 0, 0]}
        if k == 50:
            for payload in (
                {**good, "pos_m": [float("nan"), 0, 0]},          # non-finite
                {**good, "issued_ns": now - 5_000_000_000},        # expired
                {**good, "pos_m": [9.0, 0.0, 0.0]},                # out of workspace
                {**good, "extra": 1},                              # unknown field
                b"\xff\x00garbage",
            ):
                data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                d.operator.inbox.put(key, data, None, now)

    _, rec = _run(load_scenario("tcp-regulation"), 0.6, daemon_hook=hook, progress=progress)
    d = state["d"]
    assert d.counters["commands_rejected"] == 5
    assert d.counters["commands_accepted"] == 0
    cyc = rec.cycles()
    assert all(c["mode"] == "running" for c in cyc)
    # the setpoint stayed the scenario's (no jump to any commanded pose)
    des = np.array([c["tcp_des_pos"] for c in cyc if 50 <= c["cycle"] <= 120])
    assert np.ptp(des[:, 1]) < 1e-9 and np.ptp(des[:, 2]) < 1e-9
    events = [m["message"] for _, m in rec.of("/rover/lru/evt/command")]
    assert len(events) == 5 and all(e.startswith("rejected") for e in events)


@pytest.mark.parametrize("code", [0x8130])
def test_estop_command_over_inbox(code: int) -> None:
    """An accepted E-stop command puts the rover in safe on the cycle it is read."""
    import time

    state: dict[str, Any] = {}

    hook = _commands_hook(state, 8)

    def progress(k: int) -> None:
        if k == 60:
            payload = json.dumps({"seq": 1, "issued_ns": time.time_ns(), "reason": "test"}).encode()
            state["d"].operator.inbox.put("rover/lru/cmd/estop", payload, None, time.time_ns())

    _, rec = _run(load_scenario("tcp-regulation"), 0.4, daemon_hook=hook, progress=progress)
    modes = {c["cycle"]: c["mode"] for c in rec.cycles()}
    assert modes[60] == "running" and modes[61] == "safe"
    del code
