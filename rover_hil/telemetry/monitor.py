"""``rover-hil monitor``: live telemetry table from zenoh (rich).

Subscribes to ``rover/<id>/tlm/**`` and ``rover/<id>/evt/**`` from another process or machine and
shows mode (and why it is ``safe``), loop rate (measured), overruns, TCP position error, QP
status, per-drive state and freshness, and the last events. On start it asks the daemon's
telemetry link for what it missed (a ``get`` on ``rover/<id>/**``: the ``tlm/state`` answer --
mode, the reasons ``safe`` is latched for, the recent events -- and the latest sample of every
key), so a monitor started after the rover went ``safe`` shows ``safe`` and why at once.

:class:`MonitorState` (pure bookkeeping, no I/O) is fed by the zenoh callbacks;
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
from typing import Any, NamedTuple

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from rover_hil.telemetry import MONITOR_WAIT_S
from rover_hil.telemetry.link import STATE_NAME, key_root, open_session
from rover_hil.telemetry.schemas import LOG_LEVELS, TelemetryError, key

__all__ = ["MonitorState", "DriveRow", "render", "run_monitor", "EXIT_OK", "EXIT_NO_DATA",
           "EXIT_USAGE", "DRIVES_LEGEND", "WAIT_S"]

_log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_NO_DATA = 1  # runtime failure: nothing arrived from the rover within the wait
EXIT_USAGE = 2  # bad usage (bad endpoint, session cannot open)

#: Default wait [s] for the first sample or state answer before giving up (exit 1).
WAIT_S = MONITOR_WAIT_S
#: Period [s] of the state query while nothing has answered it yet.
_QUERY_PERIOD_S = 1.0
#: Timeout [s] of one state query.
_QUERY_TIMEOUT_S = 2.0

_LEVEL_NAMES = {v: k.upper() for k, v in LOG_LEVELS.items()}
_EVENTS_SHOWN = 6
#: A drive state string ending in this marks stale feedback (older daemons packed it so).
_STALE_MARK = "*"

#: The legend under the drive table (what the freshness columns mean).
DRIVES_LEGEND = ("fresh: the drive's TPDO1 answered the cycle's SYNC; STALE: it did not; "
                 "age: cycles since its last TPDO1 (0 when fresh); a state ending in '*' "
                 "(older daemons) means STALE")


class DriveRow(NamedTuple):
    """One row of the drive table."""

    name: str  # actuator name
    state: str  # CiA 402 state
    fresh: str  # "fresh" (its TPDO1 answered the cycle's SYNC), "STALE", or "?" (not reported)
    age: str  # cycles since its last TPDO1, as text ("-": not reported)


def _drive_row(name: str, d: Any) -> DriveRow:
    """The row of one ``drives`` entry: a dict ``{"state", "fresh", "age"}`` (what the daemon
    sends; ``age_cycles`` accepted for ``age``) or a bare state string (``*``: stale)."""
    if isinstance(d, dict):
        state = str(d.get("state", "?"))
        fresh = d.get("fresh")
        age = d.get("age", d.get("age_cycles"))
    else:
        state, fresh, age = str(d), None, None
    if state.endswith(_STALE_MARK):
        state, fresh = state[: -len(_STALE_MARK)], False
    freshness = "?" if fresh is None else ("fresh" if fresh else "STALE")
    return DriveRow(name, state, freshness, str(age) if isinstance(age, int) else "-")


def _event_id(name: str, ev: dict[str, Any]) -> tuple[Any, ...]:
    ts = ev.get("timestamp")
    stamp = (ts.get("sec"), ts.get("nsec")) if isinstance(ts, dict) else None
    return (name, stamp, ev.get("cycle"), ev.get("message"))


@dataclass
class MonitorState:
    """What the monitor knows, updated from received samples and query answers.

    ``rate_window_s`` [s]: window of the loop-rate estimate (cycle counter delta over receive-time
    delta, so decimation does not bias it). Times are receive times [ns, monotonic clock].
    ``reasons``: why ``safe`` is latched (the error / fatal ``evt/safety`` messages since the
    latest info-level one, from the ``tlm/state`` answer and live events). ``seen`` counts every
    sample and answer taken (0: nothing arrived from the rover).
    """

    rate_window_s: float = 2.0
    last_cycle: dict[str, Any] | None = None
    last_cycle_recv_ns: int | None = None
    cycle_samples: int = 0
    seen: int = 0
    other: dict[str, dict[str, Any]] = field(default_factory=dict)  # tlm/<name> -> last record
    events: collections.deque[tuple[int, str, dict[str, Any]]] = field(
        default_factory=lambda: collections.deque(maxlen=_EVENTS_SHOWN)
    )
    reasons: list[str] = field(default_factory=list)
    answer: dict[str, Any] | None = None  # the latest tlm/state answer
    bad_payloads: int = 0
    _event_ids: set[tuple[Any, ...]] = field(default_factory=set)
    _history: collections.deque[tuple[int, int]] = field(
        default_factory=lambda: collections.deque(maxlen=4096)
    )

    def update(self, key_str: str, payload: bytes, recv_ns: int, *, answer: bool = False) -> None:
        """Take one sample. ``key_str`` is the zenoh key, ``recv_ns`` [ns, monotonic];
        ``answer``: it is a reply to the state query (an older cycle record is then not taken)."""
        try:
            rec = json.loads(payload)
        except ValueError:
            self.bad_payloads += 1
            return
        if not isinstance(rec, dict):
            self.bad_payloads += 1
            return
        self.seen += 1
        parts = key_str.split("/")
        kind = parts[2] if len(parts) > 2 else ""
        name = "/".join(parts[3:])
        if kind == "tlm" and name == "cycle":
            if answer and self.last_cycle is not None:
                return  # live samples are newer than the answer
            self._cycle(rec, recv_ns)
        elif kind == "tlm" and name == STATE_NAME:
            self._state(rec, recv_ns)
        elif kind == "tlm":
            self.other[name] = rec
        elif kind == "evt":
            self._event(name, rec, recv_ns, reasons=not answer)  # (the state answer has them)

    def _cycle(self, rec: dict[str, Any], recv_ns: int) -> None:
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

    def _event(self, name: str, ev: dict[str, Any], recv_ns: int, *, reasons: bool = True) -> None:
        eid = _event_id(name, ev)
        if eid in self._event_ids:
            return  # (both live and in the state answer)
        self._event_ids.add(eid)
        item = (recv_ns, name, ev)
        evs = self.events
        if not evs or self._order(item) >= self._order(evs[-1]):
            evs.append(item)
        elif len(evs) < (evs.maxlen or 0) or self._order(item) > self._order(evs[0]):
            ordered = sorted([*evs, item], key=self._order)  # (an answer's older event)
            evs.clear()
            evs.extend(ordered[-(evs.maxlen or len(ordered)):])
        if name == "safety" and reasons:
            lvl = ev.get("level")
            if isinstance(lvl, int) and lvl >= LOG_LEVELS["error"]:
                msg = str(ev.get("message", ""))
                if msg not in self.reasons:
                    self.reasons.append(msg)
            elif lvl == LOG_LEVELS["info"]:  # a fault reset: safe is left
                self.reasons.clear()

    @staticmethod
    def _order(item: tuple[int, str, dict[str, Any]]) -> tuple[int, int]:
        c = item[2].get("cycle")
        return (c if isinstance(c, int) else -1, item[0])

    def _state(self, st: dict[str, Any], recv_ns: int) -> None:
        """Take a ``tlm/state`` answer: its reasons, recent events and (without a live cycle
        yet) its mode."""
        self.answer = st
        got = st.get("reasons")
        if isinstance(got, list):
            live = [r for r in self.reasons if r not in got]
            self.reasons = [str(r) for r in got] + live
        evs = st.get("events")
        if isinstance(evs, dict):  # (in order: the answer's, then live ones it does not have)
            merged = [(ev.get("cycle", -1), name, ev) for name, lst in evs.items()
                      if isinstance(lst, list) for ev in lst if isinstance(ev, dict)]
            merged.sort(key=lambda x: x[0] if isinstance(x[0], int) else -1)
            ids = {_event_id(name, ev) for _c, name, ev in merged}
            self._event_ids |= ids
            newer = [it for it in self.events if _event_id(it[1], it[2]) not in ids]
            self.events.clear()
            self.events.extend([(recv_ns, name, ev) for _c, name, ev in merged] + newer)

    def mode(self) -> str | None:
        """The daemon's mode: of the latest cycle record, else of the state answer."""
        for src in (self.last_cycle, self.answer):
            if src is not None and isinstance(src.get("mode"), str):
                return str(src["mode"])
        return None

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

    def drives(self) -> list[DriveRow]:
        """Per-drive rows from the cycle's ``drives`` field: a dict ``actuator -> {"state",
        "fresh", "age"}`` (what the daemon sends) or a list of such dicts with a ``name`` /
        ``node`` key; a bare state string ending in ``*`` reads as stale."""
        raw = (self.last_cycle or {}).get("drives")
        if raw is None:
            raw = self.other.get("status", {}).get("drives")
        if isinstance(raw, dict):
            items = [(str(n), d) for n, d in raw.items()]
        elif isinstance(raw, list):
            items = [
                (str(d.get("name", d.get("node", i))), d) if isinstance(d, dict) else (str(i), d)
                for i, d in enumerate(raw)
            ]
        else:
            return []
        return [_drive_row(name, d) for name, d in items]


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
    mode = state.mode()
    age = state.age_s(now_ns)
    top = Table(title=f"rover_hil monitor - rover/{rover_id}", show_header=False, expand=False)
    top.add_column("field", style="bold")
    top.add_column("value")

    def row(label: str, value: str | Text) -> None:
        top.add_row(Text(label), value if isinstance(value, Text) else Text(value))

    stale = age is None or age > 1.0
    row("mode", Text(_fmt(mode), style="red" if mode == "safe" else "green"))
    if mode == "safe":
        why = "; ".join(state.reasons) if state.reasons else "not known (no safety event seen)"
        row("safe because", Text(why, style="red"))
    row("cycle", _fmt(rec.get("cycle", (state.answer or {}).get("cycle"))))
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
        dt = Table(title="drives", caption=DRIVES_LEGEND)
        dt.add_column("drive")
        dt.add_column("state")
        dt.add_column("fresh")
        dt.add_column(Text("age [cycles]"), justify="right")
        dt.add_column("command")
        for name, st, fr, ag in drives:
            why_w = withheld.get(name)
            cmd = (Text(f"WITHHELD: {why_w}", style="red" if mode == "running" else "")
                   if why_w else Text("sent"))
            dt.add_row(Text(name), Text(st), Text(fr, style="red" if fr == "STALE" else ""),
                       Text(ag), cmd)
        parts.append(dt)
    if state.events:
        et = Table(title="events")
        et.add_column("key")
        et.add_column("cycle", justify="right")
        et.add_column("level")
        et.add_column("message")
        for _t, name, ev in state.events:
            lvl = ev.get("level")
            et.add_row(Text(f"evt/{name}"), Text(_fmt(ev.get("cycle"))),
                       Text(_LEVEL_NAMES.get(lvl, str(lvl)) if isinstance(lvl, int) else str(lvl)),
                       Text(str(ev.get("message", ""))))
        parts.append(et)
    return Group(*parts)


def _where(connect: Sequence[str], zenoh_config_path: str | None) -> str:
    if connect:
        return ", ".join(connect)
    return f"the endpoints of {zenoh_config_path}" if zenoh_config_path else "no endpoint"


def run_monitor(
    rover_id: str,
    connect: Sequence[str],
    *,
    duration_s: float | None,
    console: Console,
    err_console: Console | None = None,
    wait_s: float = WAIT_S,
    refresh_hz: float = 4.0,
    zenoh_config_path: str | None = None,
) -> int:
    """Show live telemetry of ``rover_id`` until ``duration_s`` [s] elapse (``None``: until
    Ctrl-C).

    Connects to ``connect`` endpoints in peer mode, listening nowhere, multicast scouting off.
    First says on one line what it waits for (``rover/<id>/**`` on the endpoints) and asks the
    daemon for its state; if nothing arrives within ``wait_s`` [s] (or ``duration_s``, if
    shorter) it says so on one line on ``err_console`` (default ``console``), naming the
    endpoint and the options to point it elsewhere.

    Returns:
        :data:`EXIT_OK`, :data:`EXIT_NO_DATA` (nothing arrived from the rover) or
        :data:`EXIT_USAGE` (the session cannot be opened).
    """
    err = err_console if err_console is not None else console
    try:
        root = key_root(rover_id)
        session = open_session(
            mode="peer", listen=(), connect=connect, multicast_scouting=False,
            zenoh_config_path=zenoh_config_path,
        )
    except TelemetryError as exc:
        err.print(f"monitor: {exc}", markup=False, highlight=False, soft_wrap=True)
        return EXIT_USAGE
    where = _where(connect, zenoh_config_path)
    state = MonitorState()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        with lock:
            state.update(str(sample.key_expr), sample.payload.to_bytes(), now)

    def on_reply(reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is None:
            return
        now = time.monotonic_ns()
        with lock:
            state.update(str(sample.key_expr), sample.payload.to_bytes(), now, answer=True)

    subs = [
        session.declare_subscriber(key(rover_id, "tlm") + "/**", on_sample),
        session.declare_subscriber(key(rover_id, "evt") + "/**", on_sample),
    ]
    t0 = time.monotonic()
    deadline = None if duration_s is None else t0 + float(duration_s)
    give_up = t0 + float(wait_s) if deadline is None else min(deadline, t0 + float(wait_s))
    last_query = -math.inf

    def query() -> None:  # (non-blocking: the answers come through on_reply)
        nonlocal last_query
        if state.answer is None and time.monotonic() - last_query >= _QUERY_PERIOD_S:
            last_query = time.monotonic()
            try:
                session.get(root, on_reply, timeout=_QUERY_TIMEOUT_S)
            except zenoh.ZError as exc:
                _log.debug("state query: %s", exc)

    code = EXIT_OK
    try:
        console.print(f"monitor: waiting for {root} on {where} (up to {min(give_up - t0, wait_s):g} s)",
                      markup=False, highlight=False, soft_wrap=True)
        while state.seen == 0 and time.monotonic() < give_up:
            query()
            time.sleep(min(0.05, max(0.0, give_up - time.monotonic())))
        if state.seen == 0:
            err.print(f"monitor: nothing from {root} on {where} within {give_up - t0:.3g} s "
                      "(is the daemon running, with telemetry on?); point the monitor elsewhere "
                      "with --connect <proto>/<host>:<port> and --rover-id <id>",
                      markup=False, highlight=False, soft_wrap=True)
            code = EXIT_NO_DATA
        else:
            _live(state, lock, rover_id, console, deadline, refresh_hz, query)
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            try:
                s.undeclare()
            except zenoh.ZError as exc:
                _log.debug("undeclare: %s", exc)
        session.close()
    return code


def _live(state: MonitorState, lock: threading.Lock, rover_id: str, console: Console,
          deadline: float | None, refresh_hz: float, query: Any) -> None:
    """The live table until ``deadline`` (monotonic [s]; None: until Ctrl-C)."""
    period = 1.0 / refresh_hz
    with Live(console=console, refresh_per_second=refresh_hz, transient=False) as live:
        while deadline is None or time.monotonic() < deadline:
            query()  # (until the state answer came: it carries the reasons and recent events)
            with lock:
                live.update(render(state, rover_id, time.monotonic_ns()))
            remaining = period if deadline is None else min(period, deadline - time.monotonic())
            if remaining > 0:
                time.sleep(remaining)
        with lock:
            live.update(render(state, rover_id, time.monotonic_ns()))
