"""Item 11: the wall clock jumps by +-1 h mid-run.

The daemon runs on its realtime clock (absolute deadlines on ``time.monotonic_ns``) while an operator
streams TCP setpoints (issued on the operator's, unjumped, wall clock; TTL 0.5 s). In cycle 250 the
daemon's wall clock (``time.time_ns`` / ``time.time`` as the daemon module sees them) jumps.
Pass: the cycle rate is unchanged (no burst, no stall: the 250 cycles after the jump take about 1 s of
monotonic time, like the 250 before); commands whose issue time no longer fits are rejected (expired
after +1 h, from the future after -1 h) and nothing else changes.
"""

from __future__ import annotations

import json
import time
import types
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from daemonkit import RealtimeDaemon, open_command_channel, run, scenario

import rover_hil.daemon.operator as daemon_mod

JUMP_CYCLE = 250
CYCLES = 500
# The criterion is the clock, not feedback freshness: the in-process emulator shares the GIL with a
# realtime loop on a loaded machine and misses the 3 ms receive window often, so the feedback and
# deadline supervision are relaxed out of the way here (items 2 and 6 test them).
RT_OVERRIDES = {"safety.heartbeat_timeout_ms": 60_000, "safety.master_heartbeat_ms": 4000,
                "safety.deadline_miss_limit": 100_000, "safety.stale_cycles": 100_000}


class _JumpedTime(types.ModuleType):
    """The ``time`` module with the wall clock offset by ``offset_ns`` (monotonic untouched)."""

    def __init__(self) -> None:
        super().__init__("time")
        self.offset_ns = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)

    def time_ns(self) -> int:
        return time.time_ns() + self.offset_ns

    def time(self) -> float:
        return time.time() + self.offset_ns / 1e9


def _run_with_jump(monkeypatch: pytest.MonkeyPatch, jump_s: float) -> dict[str, Any]:
    clock = _JumpedTime()
    monkeypatch.setattr(daemon_mod, "time", clock)
    st: dict[str, Any] = {"seq": 0, "accepted_at": []}

    def hook(d: Any) -> None:
        open_command_channel(d)
        st["d"] = d

    def progress(k: int) -> None:
        d = st["d"]
        if k == JUMP_CYCLE:
            clock.offset_ns = int(jump_s * 1e9)
            st["t_jump"] = time.monotonic_ns()
        st.setdefault("acc", []).append(d.counters["commands_accepted"])
        q = pin.Quaternion(d.setpoints.anchor_R)
        st["seq"] += 1
        payload = {"seq": st["seq"], "issued_ns": time.time_ns(), "ttl_s": 0.5, "kind": "tcp",
                   "pos_m": [float(v) for v in d.setpoints.anchor_pos], "quat_wxyz": [q.w, q.x, q.y, q.z]}
        d.operator.inbox.put("rover/lru/cmd/setpoint", json.dumps(payload).encode(), None, time.time_ns())

    res, rec = run(scenario(), CYCLES / 250, daemon_hook=hook, progress=progress, daemon_cls=RealtimeDaemon,
                   overrides=RT_OVERRIDES)
    cyc = rec.cycles()
    per = np.array([c["period_us"] for c in cyc]) / 1e6
    before, after = per[JUMP_CYCLE - 250 + 1:JUMP_CYCLE], per[JUMP_CYCLE:JUMP_CYCLE + 250]
    reject = [m for _, m in rec.of("/rover/lru/evt/command") if m["message"].startswith("rejected")]
    return {"res": res, "rec": rec, "cycles": cyc, "before_s": float(before.sum()), "after_s": float(after.sum()),
            "min_after_ms": float(after.min() * 1000), "max_after_ms": float(after.max() * 1000),
            "rejected": reject, "acc": st["acc"], "d": st["d"]}


@pytest.mark.parametrize("jump_s", [3600.0, -3600.0], ids=["plus_1h", "minus_1h"])
def test_wall_clock_jump_no_burst_no_stall(monkeypatch: pytest.MonkeyPatch, figures: Any, jump_s: float) -> None:
    r = _run_with_jump(monkeypatch, jump_s)
    n_before, n_after = len(r["cycles"][:JUMP_CYCLE]), len(r["cycles"][JUMP_CYCLE:])
    assert n_before == JUMP_CYCLE and n_after == CYCLES - JUMP_CYCLE
    # the rate is the monotonic one: 250 cycles take as long after the jump as before (an hour-long
    # stall or a catch-up burst of 900 000 cycles are what a wall-clock loop would do). Bounds are
    # generous: on the shared 2-core machine the loop may not hold 250 Hz at all.
    assert 0.9 <= r["after_s"] <= 4.0 and 0.9 <= r["before_s"] <= 4.0, (r["before_s"], r["after_s"])
    assert 0.5 <= r["after_s"] / r["before_s"] <= 2.0, (r["before_s"], r["after_s"])
    acc = r["acc"]
    assert acc[JUMP_CYCLE - 2] >= JUMP_CYCLE - 10  # the stream was accepted before the jump
    accepted_after = acc[-1] - acc[JUMP_CYCLE]
    assert accepted_after == 0  # every command issued after the jump is rejected ...
    why = {m["message"].split(":")[1].strip() for m in r["rejected"]}
    assert why == ({"expired"} if jump_s > 0 else {"future"}), why  # ... for its issue time only
    modes = [c["mode"] for c in r["cycles"]]
    assert all(m == "running" for m in modes[:JUMP_CYCLE]), (modes.index("safe"), r["res"].summary.safety_reasons)
    reasons = [t for t, _ in r["res"].summary.safety_reasons]
    if jump_s > 0:  # later setpoints are rejected as expired: the last accepted one runs out its TTL
        # (0.5 s, counted on the monotonic clock from receipt) and the stale-setpoint trigger fires
        first = modes.index("safe") + 1
        assert first > JUMP_CYCLE and reasons[0] == "setpoint_stale"
        t_s = np.cumsum(np.array([c["period_us"] for c in r["cycles"]]) / 1e6)
        assert t_s[first - 1] - t_s[JUMP_CYCLE - 1] <= 0.5 + 0.1
    figures("11", {
        "title": f"Wall clock jump {jump_s / 3600:+.0f} h in cycle {JUMP_CYCLE} (realtime loop, setpoint stream, TTL 0.5 s)",
        "injected": "time.time_ns/time.time of the daemon offset; time.monotonic_ns untouched",
        "daemon": f"250 cycles before the jump took {r['before_s']:.3f} s, the 250 after {r['after_s']:.3f} s "
                  f"(period {r['min_after_ms']:.2f}-{r['max_after_ms']:.2f} ms); {len(r['rejected'])} later setpoints "
                  f"rejected ({', '.join(sorted(why))}); final mode {r['res'].summary.final_mode}"
                  + (f" ({', '.join(reasons)})" if reasons else ""),
        "lost": "the operator's setpoint stream (rejected until the clocks agree again)",
    })


def test_backward_jump_does_not_stretch_the_setpoint_ttl(monkeypatch: pytest.MonkeyPatch) -> None:
    """After -1 h every new setpoint is rejected (future), so the stream is lost: the last accepted
    setpoint must still run out after its 0.5 s TTL (125 cycles) and the daemon enter ``safe``."""
    r = _run_with_jump(monkeypatch, -3600.0)
    modes = [c["mode"] for c in r["cycles"]]
    assert "safe" in modes and modes.index("safe") + 1 <= JUMP_CYCLE + 125 + 5
