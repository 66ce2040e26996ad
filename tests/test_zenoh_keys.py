"""Every zenoh key docs/telemetry.md lists is really served, and a late joiner gets the state.

One in-process daemon (lock-step, against the emulator, as the fault suite runs it) with a real
zenoh link on a free loopback TCP port (multicast scouting off, nothing leaves the host). A
subscriber connected before the loop starts collects every sample on ``rover/lru/**`` while an
operator junk command (``evt/command``), an E-stop over zenoh (``safe``, ``evt/safety``) and a
drive fault (``evt/bus``) happen. The key list is read from docs/telemetry.md's "Zenoh keys"
table, so the doc and this test cannot drift. Afterwards, with the daemon stopped ``safe`` but the
link still up, a fresh session queries ``rover/lru/tlm/state`` and ``rover-hil monitor``'s
``run_monitor`` shows ``safe`` and why.
"""

from __future__ import annotations

import io
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import zenoh
from daemonkit import run, scenario, wait_until
from rich.console import Console

from rover_hil.telemetry import schemas as S
from rover_hil.telemetry.commands import CommandValidator
from rover_hil.telemetry.link import SCHEMAS_SCHEMA, STATE_SCHEMA, TelemetryPublisher, open_session
from rover_hil.telemetry.monitor import MonitorState, render, run_monitor

DOC = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"
SCHEMAS = {**S.SCHEMA_NAMES, "rover_hil.State": STATE_SCHEMA, "rover_hil.Schemas": SCHEMAS_SCHEMA}
ESTOP_CYCLE = 60


def documented_keys() -> list[tuple[str, str, str]]:
    """``(key with <id> = lru, how, schema)`` of every put / get row of the "Zenoh keys" table."""
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"^### Zenoh keys\n(.*?)(?=^#{2,3} )", text, re.S | re.M)
    assert m, "docs/telemetry.md has no '### Zenoh keys' section"
    rows = re.findall(r"^\| `(rover/<id>/[^`]+)` \| (put|get) \| `([^`]+)` \|", m.group(1), re.M)
    return [(k.replace("<id>", "lru"), how, schema) for k, how, schema in rows]


def _free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _get(session: zenoh.Session, selector: str) -> dict[str, Any]:
    """key -> decoded payload of every reply (bounded by zenoh's timeout)."""
    out = {}
    for reply in session.get(selector, timeout=5.0):
        if reply.ok is not None:
            out[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
    return out


@pytest.fixture(scope="module")
def served() -> Iterator[dict[str, Any]]:
    """Run the daemon; yield what the subscriber got, the endpoint and the run's result."""
    ep = _free_endpoint()
    got: dict[str, list[Any]] = {}
    got_lock = threading.Lock()
    st: dict[str, Any] = {}

    encodings: dict[str, set[str]] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        with got_lock:
            got.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
            encodings.setdefault(str(sample.key_expr), set()).add(str(sample.encoding))

    def hook(d: Any) -> None:
        pub = TelemetryPublisher("lru", listen=[ep], decimation=10, config_summary={"test": "zenoh_keys"})
        st["pub"] = d.telemetry = d.out.telemetry = pub
        d.operator.inbox = pub.subscribe_commands(64)
        d.operator.estop_latch = pub.subscribe_estop()
        d.operator.validator = CommandValidator(rover_id="lru", ttl_max_s=1.0, workspace_center_m=(0, 0, 0.6),
                                                workspace_radius_m=1.2)
        sub = st["sub"] = open_session(mode="peer", listen=(), connect=[ep], multicast_scouting=False)
        st["subscriber"] = sub.declare_subscriber("rover/lru/**", on_sample)
        # the route exists once a query round-trips (the subscriber was declared before it)
        assert wait_until(lambda: bool(_get(sub, "rover/lru/tlm/state")), 20.0, 0.1)
        st["d"] = d

    def progress(k: int) -> None:
        d, sub = st["d"], st["sub"]
        if k == 30:  # a junk command: rejected, said on evt/command
            sub.put("rover/lru/cmd/setpoint", b'{"junk": 1}')
            assert wait_until(lambda: d.telemetry.stats["commands_received"] >= 1, 20.0)
        if k == ESTOP_CYCLE:
            sub.put("rover/lru/cmd/estop", json.dumps({"seq": 1, "issued_ns": time.time_ns()}).encode())
            assert wait_until(lambda: d.telemetry.stats["estops_received"] >= 1, 20.0)

    faults = [{"kind": "drive_fault", "bus": "wheels", "node": 1, "t_s": 0.5, "error_code": 0x2310}]
    try:
        res, _rec = run(scenario(faults=faults), 0.7, daemon_hook=hook, progress=progress)
        yield {"ep": ep, "got": got, "enc": encodings, "lock": got_lock, "res": res, "pub": st["pub"]}
    finally:
        if "subscriber" in st:
            st["subscriber"].undeclare()
        if "sub" in st:
            st["sub"].close()
        if "pub" in st:
            st["pub"].close()


def test_the_doc_lists_the_keys_the_daemon_uses() -> None:
    keys = {k for k, _how, _schema in documented_keys()}
    for name in ("tlm/cycle", "tlm/transforms", "tlm/joint_states", "tlm/state", "tlm/schemas", "evt/lifecycle",
                 "evt/safety", "evt/bus", "evt/command"):
        assert f"rover/lru/{name}" in keys, name
    assert all(schema in SCHEMAS for _k, _how, schema in documented_keys())


def test_every_documented_key_is_served(served: dict[str, Any]) -> None:
    rows = documented_keys()
    put = [(k, schema) for k, how, schema in rows if how == "put"]

    def arrived() -> set[str]:
        with served["lock"]:
            return set(served["got"])

    wait_until(lambda: {k for k, _ in put} <= arrived(), 10.0, 0.05)  # (stragglers after the run)
    missing = sorted({k for k, _ in put} - arrived())
    assert not missing, f"documented in docs/telemetry.md but never published: {missing}"
    with open_session(mode="peer", listen=(), connect=[served["ep"]], multicast_scouting=False) as s:
        # a client without the source: the schemas come from the rover itself
        answer = _get(s, "rover/lru/tlm/schemas")["rover/lru/tlm/schemas"]
    jsonschema.validate(answer, SCHEMAS_SCHEMA)
    assert answer["schemas"] == {n: SCHEMAS[n] for n in answer["schemas"]}  # (the very ones of the source)
    assert {"setpoint", "estop", "fault_reset", "mode"} <= set(answer["commands"])
    for k, schema in put:  # every sample of every key is what the doc says, and says so itself
        with served["lock"]:
            payloads, encodings = list(served["got"][k]), set(served["enc"][k])
        assert encodings == {f"application/json;{schema}"}, (k, encodings)
        for p in payloads:
            jsonschema.validate(json.loads(p), answer["schemas"][schema])
    with open_session(mode="peer", listen=(), connect=[served["ep"]], multicast_scouting=False) as s:
        for k, how, schema in rows:
            if how == "get":
                answer = _get(s, k)
                assert k in answer, f"documented as get, nobody answers: {k}"
                jsonschema.validate(answer[k], SCHEMAS[schema])
        # a get on the root answers the latest sample of every published key as well
        latest = _get(s, "rover/lru/**")
    assert {k for k, _ in put} <= set(latest), sorted({k for k, _ in put} - set(latest))


def test_late_joiner_gets_safe_and_the_reason(served: dict[str, Any]) -> None:
    res = served["res"]
    assert res.summary.final_mode == "safe" and [t for t, _ in res.summary.safety_reasons][0] == "estop"
    with open_session(mode="peer", listen=(), connect=[served["ep"]], multicast_scouting=False) as s:
        answer = _get(s, "rover/lru/tlm/state")["rover/lru/tlm/state"]
    assert answer["mode"] == "safe", answer["mode"]
    assert answer["reasons"] and answer["reasons"][0].startswith("safe: estop"), answer["reasons"]
    assert answer["safety"] is not None and answer["lifecycle"] == "stopped"
    assert {"lifecycle", "safety", "bus", "command"} <= set(answer["events"])
    assert answer["config"]["test"] == "zenoh_keys" and answer["config"]["decimation"] == 10
    assert served["pub"].stats["queries_answered"] >= 1
    # the monitor's rendering of that answer alone
    state = MonitorState()
    state.update("rover/lru/tlm/state", json.dumps(answer).encode(), 0, answer=True)
    console = Console(file=io.StringIO(), width=200, color_system=None)
    console.print(render(state, "lru", 0))
    text = console.file.getvalue()
    assert re.search(r"mode\s+│ safe", text) and "safe because" in text and "safe: estop" in text, text
    # and the monitor itself, started late (nothing is put any more: all it has is the answer)
    out = io.StringIO()
    code = run_monitor("lru", [served["ep"]], duration_s=5.0, wait_s=10.0,  # (it asks every second)
                       console=Console(file=out, width=200, color_system=None))
    text = out.getvalue()
    assert code == 0, text
    assert f"waiting for rover/lru/** on {served['ep']}" in text
    assert re.search(r"mode\s+│ safe", text) and "safe: estop" in text and "evt/safety" in text, text
