"""``rover-hil monitor``: live telemetry table from zenoh (rich).

Subscribes to ``rover/<id>/tlm/**`` and ``rover/<id>/evt/**`` from another process or machine and
shows mode, loop rate (measured), overruns, TCP position error, QP status, per-drive state and
freshness, and the last events.

:class:`MonitorState` (pure bookkeeping, no I/O) is fed by the zenoh callback;
:func:`render` turns a state into a rich renderable; :func:`run_monitor` wires both to a zenoh
session and a ``rich.live.Live`` display.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from rover_hil.telemetry.link import open_session
from rover_hil.telemetry.schemas import TelemetryError, key

__all__ = ["MonitorState", "render", "run_monitor", "EXIT_OK", "EXIT_NO_DATA", "EXIT_USAGE"]

_log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_NO_DATA = 1  # runtime failure: no telemetry received within the duration
EXIT_USAGE = 2  # bad usage (bad endpoint, session cannot open)

_LEVEL_NAMES = {0: "UNKNOWN", 1: "DEBUG", 2: "INFO", 3: "WARNING", 4: "ERROR", 5: "FATAL"}


@dataclass
class MonitorState:
    """What the monitor knows, updated from received samples.

    ``rate_window_s`` [s]: window of the loop-rate estimate (cycle counter delta over receive-time
    delta, so decimation does not bias it). Times are receive times [ns, monotonic clock].
    """

    rate_window_s: float = 2.0
    last_cycle: dict[str, Any] | None = None
    last_cycle_recv_ns: int | None = None
    cycle_samples: int = 0
    other: dict[str, dict[str, Any]] = field(default_factory=dict)  # tlm/<name> -> last record
    events: collections.deque[tuple[int, str, dict[str, Any]]] = field(
        default_factory=lambda: collections.deque(maxlen=6)
    )
    bad_payloads: int = 0
    _history: collections.deque[tuple[int, int]] = field(
        default_factory=lambda: collections.deque(maxlen=4096)
    )

    def update(self, key_str: str, payload: bytes, recv_ns: int) -> None:
        """Take one sample. ``key_str`` is the zenoh key, ``recv_ns`` [ns, monotonic]."""
        try:
            rec = json.loads(payload)
        except ValueError:
            self.bad_payloads += 1
            return
        if not isinstance(rec, dict):
            self.bad_payloads += 1
            return
        parts = key_str.split("/")
        kind = parts[2] if len(parts) > 2 else ""
        name = "/".join(parts[3:])
        if kind == "tlm" and name == "cycle":
            self.last_cycle = rec
            self.last_cycle_recv_ns = recv_ns
            self.cycle_samples += 1
            c = rec.get("cycle")
            if isinstance(c, int):
                hist = self._history
                if hist and c < hist[-1][1]:
                    hist.clear()  # daemon restarted
                hist.append((recv_ns, c))
                horizon = recv_ns - int(self.rate_window_s * 1e9)
                while len(hist) > 2 and hist[0][0] < horizon:
                    hist.popleft()
        elif kind == "tlm":
            self.other[name] = rec
        elif kind == "evt":
            self.events.append((recv_ns, name, rec))

    def rate_hz(self) -> float | None:
        """Measured loop rate [Hz] from the cycle counter over the window, or ``None``."""
        hist = self._history
        if len(hist) < 2:
            return None
        (t0, c0), (t1, c1) = hist[0], hist[-1]
        if t1 <= t0:
            return None
        return (c1 - c0) / ((t1 - t0) / 1e9)

    def age_s(self, now_ns: int) -> float | None:
        """Seconds since the last cycle sample [s], or ``None`` if none yet."""
        if self.last_cycle_recv_ns is None:
            return None
        return (now_ns - self.last_cycle_recv_ns) / 1e9

    def tcp_error_m(self) -> float | None:
        """|tcp_des_pos - tcp_pos| [m] of the last cycle, or ``None``."""
        rec = self.last_cycle or {}
        p, d = rec.get("tcp_pos"), rec.get("tcp_des_pos")
        if not (isinstance(p, list) and isinstance(d, list) and len(p) == len(d) == 3):
            return None
        try:
            return math.sqrt(sum((float(a) - float(b)) ** 2 for a, b in zip(p, d, strict=True)))
        except (TypeError, ValueError):
            return None

    def drives(self) -> list[tuple[str, str, str]]:
        """Per-drive ``(name, state, freshness)`` rows from the cycle's ``drives`` field, which
        may be a dict ``name -> {"state", "fresh"|"age_cycles"|...}`` or a list of such dicts
        with a ``name``/``node`` key."""
        raw = (self.last_cycle or {}).get("drives")
        if raw is None:
            raw = self.other.get("status", {}).get("drives")
        rows: list[tuple[str, str, str]] = []
        if isinstance(raw, dict):
            items = list(raw.items())
        elif isinstance(raw, list):
            items = [
                (str(d.get("name", d.get("node", i))), d) if isinstance(d, dict) else (str(i), d)
                for i, d in enumerate(raw)
            ]
        else:
            return rows
        for name, d in items:
            if isinstance(d, dict):
                state = str(d.get("state", "?"))
                if "fresh" in d:
                    fresh = "fresh" if d["fresh"] else "STALE"
                elif "age_cycles" in d:
                    fresh = f"{d['age_cycles']} cycles"
                elif "age_ms" in d:
                    fresh = f"{d['age_ms']} ms"
                else:
                    fresh = "?"
            else:
                state, fresh = str(d), "?"
            rows.append((str(name), state, fresh))
        return rows


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    try:
        return format(v, spec)
    except (TypeError, ValueError):
        return str(v)


def render(state: MonitorState, rover_id: str, now_ns: int) -> Group:
    """A rich renderable of ``state`` (``now_ns`` [ns, monotonic] for the freshness column)."""
    rec = state.last_cycle or {}
    age = state.age_s(now_ns)
    top = Table(title=f"rover_hil monitor - rover/{rover_id}", show_header=False, expand=False)
    top.add_column("field", style="bold")
    top.add_column("value")

    def row(label: str, value: str | Text) -> None:
        top.add_row(Text(label), value if isinstance(value, Text) else Text(value))

    stale = age is None or age > 1.0
    row("mode", Text(str(rec.get("mode", "-")), style="red" if rec.get("mode") == "safe"
                             else "green"))
    row("cycle", _fmt(rec.get("cycle")))
    row("rate [Hz]", _fmt(state.rate_hz(), ".1f"))
    row("last sample [s ago]", Text(_fmt(age, ".2f"), style="red" if stale else ""))
    row("overruns", _fmt(rec.get("overruns")))
    row("TCP error [m]", _fmt(state.tcp_error_m(), ".4f"))
    row("QP status", f"{_fmt(rec.get('qp_status'))} ({_fmt(rec.get('qp_iter'))} it, "
                             f"{_fmt(rec.get('qp_us'), '.1f')} us)")
    row("compute / period [us]",
                f"{_fmt(rec.get('compute_us'), '.1f')} / {_fmt(rec.get('period_us'), '.1f')}")
    parts: list[Any] = [top]
    drives = state.drives()
    if drives:
        got = rec.get("withheld")
        withheld: dict[str, Any] = got if isinstance(got, dict) else {}
        dt = Table(title="drives")
        dt.add_column("drive")
        dt.add_column("state")
        dt.add_column("freshness")
        dt.add_column("command")
        for name, st, fr in drives:
            why = withheld.get(name)
            running = rec.get("mode") == "running"
            cmd = Text(f"WITHHELD: {why}", style="red" if running else "") if why else Text("sent")
            dt.add_row(Text(name), Text(st), Text(fr, style="red" if fr == "STALE" else ""), cmd)
        parts.append(dt)
    if state.events:
        et = Table(title="events")
        et.add_column("key")
        et.add_column("source")
        et.add_column("level")
        et.add_column("message")
        for _t, name, ev in state.events:
            lvl = ev.get("level")
            et.add_row(Text(f"evt/{name}"), Text(str(ev.get("name", ""))),
                       Text(_LEVEL_NAMES.get(lvl, str(lvl)) if isinstance(lvl, int) else str(lvl)), Text(str(ev.get("message", ""))))
        parts.append(et)
    return Group(*parts)


def run_monitor(
    rover_id: str,
    connect: Sequence[str],
    *,
    duration_s: float | None,
    console: Console,
    refresh_hz: float = 4.0,
    zenoh_config_path: str | None = None,
) -> int:
    """Show live telemetry of ``rover_id`` until ``duration_s`` [s] elapse (``None``: until
    Ctrl-C). Connects to ``connect`` endpoints in peer mode, listening nowhere, multicast
    scouting off. Returns :data:`EXIT_OK`, :data:`EXIT_NO_DATA` (no cycle sample arrived) or
    :data:`EXIT_USAGE` (the session cannot be opened).
    """
    try:
        session = open_session(
            mode="peer", listen=(), connect=connect, multicast_scouting=False,
            zenoh_config_path=zenoh_config_path,
        )
    except TelemetryError as exc:
        console.print(f"[red]monitor: {exc}[/red]")
        return EXIT_USAGE
    state = MonitorState()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        with lock:
            state.update(str(sample.key_expr), sample.payload.to_bytes(), now)

    subs = [
        session.declare_subscriber(key(rover_id, "tlm") + "/**", on_sample),
        session.declare_subscriber(key(rover_id, "evt") + "/**", on_sample),
    ]
    deadline = None if duration_s is None else time.monotonic() + float(duration_s)
    period = 1.0 / refresh_hz
    try:
        with Live(console=console, refresh_per_second=refresh_hz, transient=False) as live:
            while deadline is None or time.monotonic() < deadline:
                with lock:
                    live.update(render(state, rover_id, time.monotonic_ns()))
                remaining = period if deadline is None else min(period,
                                                                deadline - time.monotonic())
                if remaining > 0:
                    time.sleep(remaining)
            with lock:
                live.update(render(state, rover_id, time.monotonic_ns()))
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            try:
                s.undeclare()
            except zenoh.ZError as exc:
                _log.debug("undeclare: %s", exc)
        session.close()
    return EXIT_OK if state.cycle_samples > 0 else EXIT_NO_DATA
