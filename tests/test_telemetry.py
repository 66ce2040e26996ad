"""Telemetry over real zenoh sessions on loopback TCP (multicast scouting off), and the monitor."""

from __future__ import annotations

import io
import json
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st
from rich.console import Console

from rover_hil.telemetry import schemas as S
from rover_hil.telemetry.link import CommandInbox, TelemetryPublisher, open_session
from rover_hil.telemetry.monitor import MonitorState, render, run_monitor


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# ----------------------------------------------------------------------------- keys
ident = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=12)


@given(ident, st.sampled_from(S.KINDS), st.lists(ident, max_size=3))
def test_key_and_topic_property(rover_id: str, kind: str, parts: list[str]) -> None:
    k = S.key(rover_id, kind, *parts)
    assert k.split("/") == ["rover", rover_id, kind, *parts]
    assert S.topic(rover_id, kind, *parts) == "/" + k == S.topic_of_key(k)
    assert S.key_of_topic(S.topic_of_key(k)) == k


def test_key_examples_and_misuse() -> None:
    assert S.topic("lru", "tlm", "cycle") == "/rover/lru/tlm/cycle"
    assert S.key("lru", "tlm", "cycle") == "rover/lru/tlm/cycle"
    assert S.topic("lru", "raw", "can", "wheels") == "/rover/lru/raw/can/wheels"
    with pytest.raises(S.TelemetryError, match="tlm, evt, cmd, raw, sim"):
        S.key("lru", "telemetry", "cycle")
    with pytest.raises(S.TelemetryError, match="'/'"):
        S.key("lru", "tlm", "a/b")
    with pytest.raises(S.TelemetryError, match="debug"):
        S.log_record(0, "loud", "x")
    assert S.log_record(1_500_000_000, "error", "m")["timestamp"] == {"sec": 1, "nsec": 500_000_000}


def test_publisher_misuse_names_choices() -> None:
    with pytest.raises(S.TelemetryError, match="peer, client, router"):
        open_session(mode="mesh", listen=(), connect=(), multicast_scouting=False)
    with pytest.raises(S.TelemetryError, match="tcp/127.0.0.1:7447"):
        open_session(mode="peer", listen=("localhost",), connect=(), multicast_scouting=False)
    with pytest.raises(S.TelemetryError, match=">= 1"):
        TelemetryPublisher("lru", listen=[free_endpoint()], decimation=0)
    with TelemetryPublisher("lru", listen=[free_endpoint()]) as pub:
        with pytest.raises(S.TelemetryError, match="evt/safety"):
            pub.publish("safety", {})
    with pytest.raises(S.TelemetryError, match="closed"):
        pub.publish_cycle(0, {})
    pub.close()  # idempotent


# ----------------------------------------------------------------------------- cross-process
SUBSCRIBER = textwrap.dedent(
    """
    import json, sys, time
    from rover_hil.telemetry.link import open_session
    ep, want = sys.argv[1], int(sys.argv[2])
    s = open_session(mode="peer", listen=(), connect=[ep], multicast_scouting=False)
    got = []
    sub = s.declare_subscriber("rover/lru/**",
                               lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
    print("ready", flush=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(got) < want:
        time.sleep(0.01)
    for k, p in list(got):
        print(json.dumps({"key": k, "payload": json.loads(p)}), flush=True)
    s.close()
    """
)


def test_subscriber_in_another_process_receives_decimated_cycles_and_events() -> None:
    ep = free_endpoint()
    with TelemetryPublisher("lru", listen=[ep], decimation=5) as pub:
        proc = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, ep, "6"], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "ready"
            # keep publishing until the child has its 6 samples (discovery takes a moment)
            done = threading.Event()

            def waiter() -> None:
                proc.wait(timeout=30)
                done.set()

            threading.Thread(target=waiter, daemon=True).start()
            cycle = 0
            while not done.is_set() and cycle < 100_000:
                pub.publish_cycle(cycle, {"cycle": cycle, "mode": "running", "u": [0.5] * 10})
                if cycle % 50 == 0:
                    pub.publish("evt/safety", S.log_record(time.time_ns(), "info", f"c{cycle}"))
                cycle += 1
                time.sleep(0.002)
            out = proc.stdout.read()
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        stats = pub.stats
    lines = [json.loads(ln) for ln in out.splitlines() if ln.strip()]
    assert len(lines) >= 6
    cycles = [ln["payload"] for ln in lines if ln["key"] == "rover/lru/tlm/cycle"]
    assert cycles, lines
    assert all(c["cycle"] % 5 == 0 and c["u"] == [0.5] * 10 for c in cycles)
    assert [c["cycle"] for c in cycles] == sorted(c["cycle"] for c in cycles)
    events = [ln for ln in lines if ln["key"] == "rover/lru/evt/safety"]
    assert all(e["payload"]["level"] == 2 for e in events)
    assert stats["errors"] == 0
    assert stats["published"] + stats["decimated"] + stats["superseded"] >= cycle
    assert stats["decimated"] == cycle - (cycle + 4) // 5


def test_publish_without_subscribers_never_fails() -> None:
    """2000 cycle records as fast as the caller can: every one is either put or superseded by a
    newer one before the worker came to it (telemetry is the newest state), none fails."""
    with TelemetryPublisher("lru", listen=[free_endpoint()], decimation=1) as pub:
        payload = json.dumps({"cycle": 1, "blob": "x" * 4000}).encode()
        for i in range(2000):
            pub.publish_cycle(i, payload)
    st = pub.stats
    assert st["published"] >= 1 and st["published"] + st["superseded"] == 2000 and st["errors"] == 0


def test_command_inbox_bounded_and_drained_in_order() -> None:
    ep = free_endpoint()
    with TelemetryPublisher("lru", listen=[ep]) as pub:
        inbox = pub.subscribe_commands(queue_size=3)
        sender = open_session(mode="peer", listen=(), connect=[ep], multicast_scouting=False)
        try:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and inbox.received == 0:
                sender.put("rover/lru/cmd/probe", b"p")  # wait for the route to exist
                time.sleep(0.05)
            inbox.drain()
            before = inbox.received
            for i in range(5):
                sender.put("rover/lru/cmd/setpoint", json.dumps({"i": i}).encode(),
                           attachment=b"token")
            sender.put("rover/other/cmd/estop", b"1")  # another rover: not ours
            while time.monotonic() < deadline and inbox.received < before + 5:
                time.sleep(0.01)
            time.sleep(0.1)
            got = inbox.drain()
        finally:
            sender.close()
        stats = pub.stats
    assert [json.loads(p)["i"] for _k, p, _a, _t, _n in got] == [2, 3, 4]  # oldest dropped
    assert all(k == "rover/lru/cmd/setpoint" and a == b"token" for k, _p, a, _t, _n in got)
    assert [n for *_, n in got] == sorted(n for *_, n in got)  # arrival numbers in order
    assert inbox.received == before + 5 and stats["commands_dropped"] >= 2
    assert inbox.drain() == []


def test_command_inbox_unit() -> None:
    inbox = CommandInbox(2)
    for i in range(4):
        inbox.put("k", bytes([i]), None, i)
    assert inbox.dropped == 2 and [p for _, p, _, _, _ in inbox.drain()] == [b"\x02", b"\x03"]
    with pytest.raises(S.TelemetryError):
        CommandInbox(0)


# ----------------------------------------------------------------------------- monitor
def test_monitor_state_rate_and_fields() -> None:
    state = MonitorState(rate_window_s=2.0)
    for k in range(100):  # 250 Hz loop, decimation 10 -> 25 samples/s
        c = 10 * k
        rec = {"cycle": c, "mode": "running", "tcp_pos": [0.0, 0.0, 0.5],
               "tcp_des_pos": [0.03, 0.04, 0.5], "qp_status": "solved", "overruns": 2,
               "drives": {"wheel_fl": {"state": "operation_enabled", "fresh": True, "age": 0},
                          "arm_2": {"state": "fault", "fresh": False, "age": 7}}}
        state.update("rover/lru/tlm/cycle", json.dumps(rec).encode(), int(c * 4e6))
    state.update("rover/lru/evt/safety", json.dumps(S.log_record(0, "error", "boom")).encode(), 0)
    state.update("rover/lru/tlm/cycle", b"{not json", 0)
    assert state.rate_hz() == pytest.approx(250.0)
    assert state.tcp_error_m() == pytest.approx(0.05)
    assert state.drives() == [("wheel_fl", "operation_enabled", "fresh", "0"),
                              ("arm_2", "fault", "STALE", "7")]
    assert state.bad_payloads == 1
    console = Console(file=io.StringIO(), width=120, color_system=None)
    console.print(render(state, "lru", int(990 * 4e6)))
    text = console.file.getvalue()
    for needle in ("running", "250.0", "0.0500", "solved", "STALE", "boom", "ERROR",
                   "TCP error [m]", "last sample [s ago]", "evt/safety", "age [cycles]",
                   "TPDO1 answered"):
        assert needle in text, needle
    assert "safe because" not in text  # (running: no reason row)


def test_monitor_drive_freshness_from_the_daemons_record_and_the_old_marker() -> None:
    """The daemon sends ``{state, fresh, age}`` (rover_hil.daemon.output.cycle_record); an older
    daemon's ``"state*"`` string reads as STALE with the marker stripped."""
    state = MonitorState()
    rec = {"cycle": 10, "mode": "running",
           "drives": {"wheel_1": {"state": "operation_enabled", "fresh": True, "age": 0},
                      "arm_3": {"state": "switch_on_disabled", "fresh": False, "age": 12},
                      "arm_4": "switch_on_disabled*", "arm_5": {"state": "fault"}}}
    state.update("rover/lru/tlm/cycle", json.dumps(rec).encode(), 1)
    assert state.drives() == [("wheel_1", "operation_enabled", "fresh", "0"),
                              ("arm_3", "switch_on_disabled", "STALE", "12"),
                              ("arm_4", "switch_on_disabled", "STALE", "-"),
                              ("arm_5", "fault", "?", "-")]
    assert "?" not in {r.fresh for r in state.drives()[:3]}


def test_monitor_takes_a_state_answer_mode_reasons_and_events() -> None:
    """A late joiner's answer (``tlm/state``) alone shows the mode and why; its events are not
    doubled by the same event arriving live, and a fault reset clears the reason."""
    ev_safe = {**S.log_record(0, "error", "safe: estop: operator"), "cycle": 61}
    ev_stop = {**S.log_record(0, "warning", "quick stop wheels:[1, 2, 3, 4]"), "cycle": 61}
    ev_run = {**S.log_record(0, "info", "running"), "cycle": 0}
    answer = {"rover_id": "lru", "stamp_ns": 1, "mode": "safe", "cycle": 70, "t": 0.28,
              "lifecycle": "running", "safety": ev_stop, "reasons": ["safe: estop: operator"],
              "events": {"lifecycle": [ev_run], "safety": [ev_safe, ev_stop]}, "config": {}}
    state = MonitorState()
    state.update("rover/lru/evt/safety", json.dumps(ev_stop).encode(), 5)  # live, before the answer
    state.update("rover/lru/tlm/state", json.dumps(answer).encode(), 6, answer=True)
    state.update("rover/lru/evt/safety", json.dumps(ev_stop).encode(), 7, answer=True)
    assert state.mode() == "safe" and state.reasons == ["safe: estop: operator"]
    assert [(n, e["message"]) for _t, n, e in state.events] == [
        ("lifecycle", "running"), ("safety", "safe: estop: operator"),
        ("safety", "quick stop wheels:[1, 2, 3, 4]")]
    console = Console(file=io.StringIO(), width=160, color_system=None)
    console.print(render(state, "lru", 10))
    text = console.file.getvalue()
    assert "safe because" in text and "safe: estop: operator" in text, text
    # a live cycle record wins over the answer's mode; an answer's older cycle is not taken
    state.update("rover/lru/tlm/cycle", json.dumps({"cycle": 80, "mode": "safe"}).encode(), 8)
    state.update("rover/lru/tlm/cycle", json.dumps({"cycle": 70, "mode": "x"}).encode(), 9, answer=True)
    assert state.last_cycle is not None and state.last_cycle["cycle"] == 80
    state.update("rover/lru/evt/safety",
                 json.dumps({**S.log_record(0, "info", "fault reset: running again"), "cycle": 90}).encode(), 10)
    assert state.reasons == []


def test_monitor_without_data_says_what_it_waits_for_and_exits_1() -> None:
    out, err = io.StringIO(), io.StringIO()
    ep = free_endpoint()
    console = Console(file=out, width=60, color_system=None)
    errc = Console(file=err, width=60, color_system=None)
    assert run_monitor("lru", [ep], duration_s=None, wait_s=0.5, console=console,
                       err_console=errc) == 1
    lines = out.getvalue().splitlines()
    assert lines == [f"monitor: waiting for rover/lru/** on {ep} (up to 0.5 s)"], lines
    (line,) = err.getvalue().splitlines()  # one line, however narrow the console
    assert ep in line and "rover/lru/**" in line and "--connect" in line and "--rover-id" in line
    # --duration shorter than the wait: the same, after the duration
    assert run_monitor("lru", [ep], duration_s=0.3, console=console, err_console=errc) == 1


MONITOR = textwrap.dedent(
    """
    import sys
    from rich.console import Console
    from rover_hil.telemetry.monitor import run_monitor
    console = Console(file=sys.stdout, width=120, color_system=None, force_terminal=False)
    sys.exit(run_monitor("lru", [sys.argv[1]], duration_s=float(sys.argv[2]), console=console))
    """
)


def test_monitor_in_another_process_shows_live_table() -> None:
    ep = free_endpoint()
    with TelemetryPublisher("lru", listen=[ep], decimation=10) as pub:
        proc = subprocess.Popen(
            [sys.executable, "-c", MONITOR, ep, "3.0"], stdout=subprocess.PIPE, text=True
        )
        try:
            cycle = 0
            while proc.poll() is None and cycle < 100_000:
                pub.publish_cycle(cycle, {
                    "cycle": cycle, "mode": "running", "qp_status": "solved", "qp_iter": 4,
                    "overruns": 0, "tcp_pos": [0.0, 0.0, 0.0], "tcp_des_pos": [0.0, 0.0, 0.01],
                    "drives": [{"name": "wheel_rr", "state": "operation_enabled", "fresh": True}],
                })
                cycle += 1
                time.sleep(0.004)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, out
    for needle in ("rover/lru", "running", "solved", "wheel_rr", "0.0100", "rate [Hz]"):
        assert needle in out, needle
