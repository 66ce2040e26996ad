"""Item 8: command fuzzing through the running daemon's inbox.

100 000 seeded payloads on the command keys while the daemon runs lock-step: NaN/Infinity/overflow,
wrong types, oversize, unknown and missing fields, replayed sequence numbers, garbage bytes, and
values out of range (workspace, quaternion, TTL, time). Two valid commands that change nothing
(``mode track`` and a ``fault_reset`` while running) are accepted first so that replays of their
sequence numbers are real replays. Pass: no exception, every fuzzed payload rejected and counted
(by reason), nothing moves (the setpoint stays the scenario's, the mode stays running).

The E-stop key is not fuzzed here: it is fail-safe, whatever arrives on it stops the rover
(``test_garbage_on_the_estop_key_is_an_estop``).
"""

from __future__ import annotations

import json
import random
import time
from collections import Counter
from typing import Any

import numpy as np
from daemonkit import open_command_channel, run, scenario

from rover_hil.telemetry.commands import RejectReason

PER_CYCLE = 100
CYCLES = 1012  # fuzz from cycle 10 on: 1002 x 100 = 100 200 payloads
KEYS = ("setpoint", "fault_reset", "mode")
PREFIX = "rover/lru/cmd/"


def _base(name: str, now: int) -> dict[str, Any]:
    if name == "setpoint":
        return {"seq": 10, "issued_ns": now, "ttl_s": 0.5, "kind": "tcp", "pos_m": [0.5, 0.0, 0.75],
                "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}
    if name == "estop":
        return {"seq": 10, "issued_ns": now, "reason": "fuzz"}
    if name == "mode":
        return {"seq": 10, "issued_ns": now, "mode": "track"}
    return {"seq": 10, "issued_ns": now}


WRONG_VALUES = ("x", [1, 2], {"a": 1}, True, None, 1.5)


def fuzz_payload(rng: random.Random, now: int) -> tuple[str, bytes, str]:
    """(key, payload, category); every payload is invalid by construction."""
    name = rng.choice(KEYS)
    key = PREFIX + name
    obj = _base(name, now)
    cat = rng.choice(("non_finite", "wrong_type", "oversize", "unknown_field", "missing_field",
                      "replay", "garbage", "unknown_key", "range", "time"))
    if cat == "non_finite":
        bad = rng.choice(("NaN", "Infinity", "-Infinity", "1e999"))
        field = rng.choice(("seq", "issued_ns", "ttl_s", "pos_m", "quat_wxyz") if name == "setpoint"
                           else ("seq", "issued_ns"))
        obj[field] = "__BAD__"
        text = json.dumps(obj).replace('"__BAD__"', bad if field not in ("pos_m", "quat_wxyz")
                                       else f"[{bad}, 0, 0{', 0' if field == 'quat_wxyz' else ''}]")
        return key, text.encode(), cat
    if cat == "wrong_type":
        field = rng.choice(sorted(obj))
        obj[field] = rng.choice([v for v in WRONG_VALUES if type(v) is not type(obj[field])
                                 and not (isinstance(obj[field], float) and isinstance(v, int | float))])
        if field == "ttl_s" and isinstance(obj[field], int | float) and not isinstance(obj[field], bool):
            obj[field] = "x"
    elif cat == "oversize":
        obj["reason" if name == "estop" else "pad"] = "x" * rng.randrange(4100, 20000)
    elif cat == "unknown_field":
        obj[rng.choice(("extra", "cmd", "admin", "__proto__", "pos"))] = rng.random()
    elif cat == "missing_field":
        del obj[rng.choice(sorted(set(obj) - {"reason"}))]  # an E-stop without a reason is valid
    elif cat == "replay":
        name = rng.choice(("fault_reset", "mode"))
        key = PREFIX + name
        obj = _base(name, now)
        obj["seq"] = rng.choice((0, 1))  # seq 1 was accepted on both keys; 0 is older
    elif cat == "garbage":
        return key, rng.randbytes(rng.randrange(0, 64)), cat
    elif cat == "unknown_key":
        key = PREFIX + rng.choice(("Setpoint", "setpoint/x", "shutdown", "", "estop2"))
    elif cat == "range":
        name = "setpoint"
        key = PREFIX + name
        obj = _base(name, now)
        which = rng.choice(("workspace", "quat", "ttl", "ttl0"))
        if which == "workspace":
            obj["pos_m"] = [rng.uniform(5, 100), 0.0, 0.75]
        elif which == "quat":
            obj["quat_wxyz"] = [rng.uniform(1.1, 3.0), 0.0, 0.0, 0.0]
        elif which == "ttl":
            obj["ttl_s"] = rng.uniform(1.01, 1e6)
        else:
            obj["ttl_s"] = -rng.random()
    else:  # time: expired setpoint, commands from the future, stale mode / fault reset
        obj["issued_ns"] = now + int(rng.uniform(0.6, 3600) * 1e9) if rng.random() < 0.5 else (
            now - int(rng.uniform(1.5, 3600) * 1e9))
        if name == "estop" and obj["issued_ns"] < now:
            obj["issued_ns"] = now + 10**12  # an old E-stop is still an E-stop (by design)
    return key, json.dumps(obj).encode(), cat


def test_command_fuzz_100k_payloads_nothing_moves(figures: Any) -> None:
    rng = random.Random(8)
    st: dict[str, Any] = {"cats": Counter(), "sent": 0}

    def hook(d: Any) -> None:
        open_command_channel(d, 4 * PER_CYCLE)
        st["d"] = d

    def progress(k: int) -> None:
        d = st["d"]
        now = time.time_ns()
        if k == 5:  # two valid commands that change nothing
            d.operator.inbox.put(PREFIX + "mode", json.dumps({"seq": 1, "issued_ns": now, "mode": "track"}).encode(), None, now)
            d.operator.inbox.put(PREFIX + "fault_reset", json.dumps({"seq": 1, "issued_ns": now}).encode(), None, now)
            return
        if k < 10 or k >= CYCLES:
            return
        for _ in range(PER_CYCLE):
            key, payload, cat = fuzz_payload(rng, now)
            d.operator.inbox.put(key, payload, None, now)
            st["cats"][cat] += 1
            st["sent"] += 1

    res, rec = run(scenario("tcp-regulation"), (CYCLES + 1) / 250, daemon_hook=hook, progress=progress)
    d = st["d"]
    sent = st["sent"]
    c = res.summary.counters
    assert sent >= 100_000
    assert d.operator.inbox.dropped == 0
    assert c["commands_accepted"] == 2
    assert c["commands_rejected"] == sent  # each rejection counted ...
    vc = dict(d.operator.validator.counters)
    assert vc["accepted"] == 2 and sum(vc.values()) == sent + 2
    rejected_events = [e for e in rec.events("command") if e.startswith("rejected")]
    assert len(rejected_events) == sent  # ... and an event for each
    cyc = rec.cycles()
    assert all(x["mode"] == "running" for x in cyc)  # no E-stop, no fault reset, no mode change
    # nothing moved: the setpoint is the scenario's trajectory from the anchor, every cycle
    sc = scenario("tcp-regulation")
    des = np.array([x["tcp_des_pos"] for x in cyc])
    off = np.array([sc.setpoint_offset(x["t"])[0] for x in cyc])
    anchor = des - off
    assert float(np.max(np.ptp(anchor, axis=0))) < 1e-5
    reasons = {r.value: vc[r.value] for r in RejectReason if vc[r.value]}
    figures("8", {
        "title": "Command fuzz through the daemon's inbox (seed 8)",
        "injected": f"{sent} payloads: " + ", ".join(f"{k} {v}" for k, v in sorted(st["cats"].items())),
        "daemon": f"no exception; {c['commands_rejected']} rejected and counted ({len(rejected_events)} "
                  f"events), 2 valid no-op commands accepted; rejections by reason: "
                  + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())),
        "lost": "nothing moved: mode running every cycle, setpoint = scenario trajectory "
                f"(anchor spread {float(np.max(np.ptp(anchor, axis=0))):.1e} m)",
    })


def test_garbage_on_the_estop_key_is_an_estop() -> None:
    """Not JSON, a replayed seq, a clock an hour off: each one on rover/<id>/cmd/estop latches the
    E-stop (fail-safe), safe in the cycle that reads it, and the malformed one is reported."""
    st: dict[str, Any] = {}

    def hook(d: Any) -> None:
        open_command_channel(d)
        st["d"] = d

    def progress(k: int) -> None:
        if k == 20:
            st["d"].operator.inbox.put(PREFIX + "estop", b"\xff not json", None, time.time_ns())

    res, rec = run(scenario("tcp-regulation"), 0.2, daemon_hook=hook, progress=progress)
    cyc = {c["cycle"]: c["mode"] for c in rec.cycles()}
    assert cyc[20] == "running" and cyc[21] == "safe"
    assert [t for t, _ in res.summary.safety_reasons] == ["estop"]
    assert any("E-stop honoured although malformed" in e for e in rec.events("command"))
