"""Comparing a replay with its recording, cycle by cycle (pure: no I/O).

Per cycle and node, the RPDO1 of the replay against the recorded one, decoded: equal
controlword; torque within ±1 ‰, position within ±1 count (one quantisation step); the ``mode``
of every cycle record and the safety/lifecycle events (cycle, message) identical. Everything is
ordered by cycle number and record sequence, never by wall clock. The outcome is a value
(:class:`ReplayReport` with :class:`ReplayStatus`).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from drivers import codec
from rover_hil.recorder.memory import as_dict
from rover_hil.replay.input import COMPARED_EVENTS, ReplayInput
from rover_hil.telemetry.records import CycleRecord, RawCanRecord
from rover_hil.telemetry.schemas import topic

TORQUE_TOLERANCE_PERMILLE = 1  # one quantisation step of the CST target torque [‰ of rated]
POSITION_TOLERANCE_COUNTS = 1  # one quantisation step of the CSP target position [counts]


@dataclass
class ReplayRun:
    """What one replay produced: the in-memory recording, the daemon's summary, wall time [s]
    of its loop, recorded cycles, player errors and SYNCs answered past the log."""

    recorder: Any
    summary: Any
    wall_s: float
    cycles: int
    player_errors: list[str]
    syncs_unmatched: int


class ReplayStatus(str, Enum):
    """Outcome of a checked replay: ``equal`` (exit 0) or ``diverged`` (exit 1)."""

    EQUAL = "equal"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class Divergence:
    """One difference between recorded and replayed output.

    ``kind``: ``"rpdo"`` (a decoded command field), ``"frame"`` (an RPDO missing on one side),
    ``"mode"`` (the safety state of a cycle record) or ``"event"`` (a safety/lifecycle event).
    ``field``: ``controlword``, ``torque_permille`` [‰], ``position_counts`` [counts], ``mode``,
    ``message``. ``bus``/``node``/``actuator`` are empty/0 where they do not apply.
    """

    cycle: int
    kind: str
    field: str
    recorded: Any
    replayed: Any
    bus: str = ""
    node: int = 0
    actuator: str = ""

    def describe(self) -> str:
        """One line for people: cycle, where (bus:node actuator), field, recorded and replayed."""
        where = f"{self.bus}:{self.node} {self.actuator} " if self.bus else ""
        return (f"cycle {self.cycle}: {where}{self.field}: recorded {self.recorded!r}, "
                f"replayed {self.replayed!r}")


@dataclass
class ChannelSummary:
    """Per channel (``<bus>:<node> <actuator>.<field>``): cycles compared, max abs deviation
    (in the field's unit: ‰, counts, or 0/1 for a controlword), cycles out of tolerance."""

    cycles_compared: int = 0
    max_abs_dev: int = 0
    mismatches: int = 0


@dataclass
class ReplayReport:
    """Result of :func:`compare` (plus the replay's own figures)."""

    status: ReplayStatus
    log: str
    cycles_recorded: int
    cycles_replayed: int
    first_divergence: Divergence | None
    divergences: int
    channels: dict[str, ChannelSummary]
    modes_compared: int
    events_compared: int
    wall_s: float = 0.0
    speed_x_realtime: float = 0.0
    config_replaced: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the replay reproduced the recording (status ``equal``)."""
        return self.status is ReplayStatus.EQUAL

    @property
    def exit_code(self) -> int:
        """0 when equal, 1 when not (DESIGN.md section 5)."""
        return 0 if self.ok else 1

    def as_dict(self) -> dict[str, Any]:
        """The report as a JSON-able dict (first divergence with its text, channels sorted)."""
        fd = self.first_divergence
        return {
            "status": self.status.value, "log": self.log,
            "cycles_recorded": self.cycles_recorded, "cycles_replayed": self.cycles_replayed,
            "first_divergence": None if fd is None else {
                "cycle": fd.cycle, "kind": fd.kind, "bus": fd.bus, "node": fd.node,
                "actuator": fd.actuator, "field": fd.field, "recorded": fd.recorded,
                "replayed": fd.replayed, "text": fd.describe()},
            "divergences": self.divergences,
            "channels": {k: {"cycles_compared": v.cycles_compared, "max_abs_dev": v.max_abs_dev,
                             "mismatches": v.mismatches} for k, v in sorted(self.channels.items())},
            "modes_compared": self.modes_compared, "events_compared": self.events_compared,
            "wall_s": round(self.wall_s, 3), "speed_x_realtime": round(self.speed_x_realtime, 2),
            "config_replaced": self.config_replaced, "notes": list(self.notes),
        }



def _raw_frames(m: Any) -> tuple[int, list[tuple[str, int, bytes]]]:
    """(cycle, [(dir, id, data)]) of a raw-CAN message: a RawCanRecord as it was recorded (no
    JSON round trip), or its decoded dict."""
    if isinstance(m, RawCanRecord):
        return int(m.cycle), [(f[1], int(f[2]), bytes(f[4])) for f in m.frames]
    d = as_dict(m)
    return int(d["cycle"]), [(f["dir"], int(f["id"]), bytes.fromhex(f["data"])) for f in d["frames"]]


def _rpdos_of(m: Any) -> tuple[int, dict[int, bytes]]:
    """(cycle, {node: data}) of the tx RPDO1 frames of a raw-CAN message."""
    frames: Iterable[tuple[str, int, bytes]]
    if isinstance(m, RawCanRecord):  # (the usual case: only the tx RPDO1 frames are looked at)
        k, frames = int(m.cycle), ((f[1], int(f[2]), f[4]) for f in m.frames)
    else:
        k, frames = _raw_frames(m)
    return k, {cid - codec.COB_RPDO1: bytes(data) for d, cid, data in frames
               if d == "tx" and codec.COB_RPDO1 < cid < codec.COB_RPDO1 + 0x80}


def _raw_bus(tp: str, rover_id: str) -> str | None:
    """The bus of a raw-CAN topic ``/rover/<rover_id>/raw/can/<bus>``, else None."""
    prefix = f"/rover/{rover_id}/raw/can/"
    if "/" in rover_id or not tp.startswith(prefix):
        return None
    bus = tp[len(prefix):]
    return bus if bus and "/" not in bus else None


def _replayed_rpdos(run: ReplayRun, rover_id: str) -> dict[str, dict[int, dict[int, bytes]]]:
    """The replay's RPDO1 frames as bus -> cycle -> node -> data (a later record of the same
    cycle replaces an earlier one)."""
    out: dict[str, dict[int, dict[int, bytes]]] = {}
    buses: dict[str, str | None] = {}  # topic -> bus (None: no raw-CAN topic of this rover)
    for tp, _lt, m in run.recorder.messages:
        bus = buses[tp] if tp in buses else buses.setdefault(tp, _raw_bus(tp, rover_id))
        if bus is None:
            continue
        k, rp = _rpdos_of(m)
        out.setdefault(bus, {})[k] = rp
    return out


def rpdo_stream(run: ReplayRun, rover_id: str = "lru") -> bytes:
    r"""The replay's RPDO1 frames as one byte string, ordered by (cycle, bus, node): for each
    frame ``<cycle u32><bus name>\0<cob-id u16><dlc u8><data>``. Equal runs give equal bytes."""
    rp = _replayed_rpdos(run, rover_id)
    out = bytearray()
    cycles = sorted({k for per in rp.values() for k in per})
    for k in cycles:
        for bus in sorted(rp):
            for node, data in sorted(rp[bus].get(k, {}).items()):
                out += struct.pack("<I", k) + bus.encode() + b"\0"
                out += struct.pack("<HB", codec.COB_RPDO1 + node, len(data)) + data
    return bytes(out)


def _decode(mode: str, data: bytes) -> dict[str, int] | None:
    try:
        if mode == "cst":
            r = codec.decode_rpdo1_cst(data)
            return {"controlword": r.controlword, "torque_permille": r.target_torque_permille}
        r2 = codec.decode_rpdo1_csp(data)
        return {"controlword": r2.controlword, "position_counts": r2.target_position_counts}
    except codec.FrameError:
        return None


def compare(inp: ReplayInput, run: ReplayRun) -> ReplayReport:
    """Compare the replay with the recording cycle by cycle (pure; no I/O)."""
    cfg = inp.cfg
    rid = cfg.rover_id
    replayed = _replayed_rpdos(run, rid)
    acts = {(a.bus, a.node): a for a in cfg.actuators}
    channels: dict[str, ChannelSummary] = {}
    by_field: dict[tuple[str, int, str], ChannelSummary] = {}  # (bus, node, field) -> channels[...]
    same_frame: dict[tuple[str, int, int], list[ChannelSummary]] = {}  # (bus, node, length) -> its fields
    divs: list[Divergence] = []
    tol = {"torque_permille": TORQUE_TOLERANCE_PERMILLE, "position_counts": POSITION_TOLERANCE_COUNTS,
           "controlword": 0}

    def channel(bus: str, node: int, name: str, fld: str) -> ChannelSummary:
        ch = by_field.get((bus, node, fld))
        if ch is None:
            ch = by_field[(bus, node, fld)] = channels.setdefault(f"{bus}:{node} {name}.{fld}", ChannelSummary())
        return ch

    for bus in sorted(inp.buses):
        rec_bus = inp.buses[bus].rpdo
        rep_bus = replayed.get(bus, {})
        for k in sorted(rec_bus):
            rec_k = rec_bus[k]
            rep_k = rep_bus.get(k, {})
            for node in sorted(rec_k.keys() | rep_k.keys()):
                a = acts.get((bus, node))
                name = a.name if a is not None else "?"
                mode = a.mode if a is not None else "cst"
                if node not in rec_k or node not in rep_k:
                    divs.append(Divergence(k, "frame", "rpdo1", "present" if node in rec_k else "missing",
                                           "present" if node in rep_k else "missing", bus, node, name))
                    continue
                rd, pd = rec_k[node], rep_k[node]
                if rd == pd:  # (the usual case) the same frame: every field equal, deviation 0
                    # (whether an RPDO1 decodes, and into which fields, depends on its length alone)
                    chs = same_frame.get((bus, node, len(rd)))
                    if chs is None:
                        chs = same_frame[(bus, node, len(rd))] = [
                            channel(bus, node, name, fld) for fld in _decode(mode, rd) or ()]
                    for ch in chs:
                        ch.cycles_compared += 1
                    continue
                r, p = _decode(mode, rd), _decode(mode, pd)
                if r is None or p is None:
                    divs.append(Divergence(k, "frame", "rpdo1", rd.hex(), pd.hex(), bus, node, name))
                    continue
                for fld, rv in r.items():
                    pv = p[fld]
                    ch = channel(bus, node, name, fld)
                    ch.cycles_compared += 1
                    dev = abs(int(pv) - int(rv)) if fld != "controlword" else int(pv != rv)
                    ch.max_abs_dev = max(ch.max_abs_dev, dev)
                    if dev > tol[fld]:
                        ch.mismatches += 1
                        shown = (f"0x{rv:04X}", f"0x{pv:04X}") if fld == "controlword" else (rv, pv)
                        divs.append(Divergence(k, "rpdo", fld, shown[0], shown[1], bus, node, name))
    # safety state of every cycle record
    rep_modes: dict[int, str] = {}
    rep_events: list[tuple[str, int, str]] = []
    cyc_topic = topic(rid, "tlm", "cycle")
    evt = {topic(rid, "evt", n): n for n in COMPARED_EVENTS}
    for tp, _lt, m in run.recorder.messages:
        if tp != cyc_topic and tp not in evt:
            continue
        if tp == cyc_topic:
            if isinstance(m, CycleRecord):
                rep_modes[int(m.cycle)] = str(m.mode)
            else:
                d = as_dict(m)
                rep_modes[int(d["cycle"])] = str(d.get("mode", ""))
        elif tp in evt:
            d = as_dict(m)
            rep_events.append((evt[tp], int(d.get("cycle", -1)), str(d.get("message", ""))))
    rep_events = [e for _i, e in sorted(enumerate(rep_events), key=lambda ie: (ie[1][1], ie[0]))]
    for k in sorted(inp.modes):
        if rep_modes.get(k) != inp.modes[k]:
            divs.append(Divergence(k, "mode", "mode", inp.modes[k], rep_modes.get(k)))
    for i in range(max(len(inp.events), len(rep_events))):
        r_e = inp.events[i] if i < len(inp.events) else None
        p_e = rep_events[i] if i < len(rep_events) else None
        if r_e != p_e:
            cyc = min(e[1] for e in (r_e, p_e) if e is not None)
            divs.append(Divergence(cyc, "event", "message",
                                   None if r_e is None else f"{r_e[0]}: {r_e[2]} (cycle {r_e[1]})",
                                   None if p_e is None else f"{p_e[0]}: {p_e[2]} (cycle {p_e[1]})"))
    kind_order = {"frame": 0, "rpdo": 0, "mode": 1, "event": 2}
    divs.sort(key=lambda d: (d.cycle, kind_order.get(d.kind, 3), d.bus, d.node, d.field))
    notes = []
    if run.player_errors:
        notes += [f"player: {e}" for e in run.player_errors]
    if run.syncs_unmatched:
        notes.append(f"{run.syncs_unmatched} SYNC(s) after the recorded cycles (shutdown) were answered "
                     f"by the drive models")
    if inp.incomplete_cycles:
        notes.append(f"{len(inp.incomplete_cycles)} recorded cycle(s) had an incomplete snapshot (first: "
                     f"{inp.incomplete_cycles[0]}); there the lock-step master waits its whole window and may "
                     f"take late frames as fresh, so differences at those cycles may come from replay itself")
    counters = getattr(run.summary, "counters", {}) or {}
    n_inc = int(counters.get("incomplete_snapshots", 0))
    if n_inc > len(inp.incomplete_cycles):
        notes.append(f"the replayed daemon saw {n_inc} incomplete snapshot(s), the recording "
                     f"{len(inp.incomplete_cycles)}: the player answered after the lock-step window "
                     f"(an overloaded machine?); divergences there come from replay timing")
    replayed_cycles = int(getattr(run.summary, "cycles", 0) or 0)
    if replayed_cycles != inp.cycles:
        notes.append(f"replay ran {replayed_cycles} cycles, the log has {inp.cycles}")
    period_s = 1.0 / float(cfg.rate_hz)
    speed = (inp.cycles * period_s / run.wall_s) if run.wall_s > 0 else 0.0
    status = ReplayStatus.EQUAL if not divs and not run.player_errors else ReplayStatus.DIVERGED
    return ReplayReport(status=status, log=str(inp.log_path), cycles_recorded=inp.cycles,
                        cycles_replayed=replayed_cycles, first_divergence=divs[0] if divs else None,
                        divergences=len(divs), channels=channels, modes_compared=len(inp.modes),
                        events_compared=max(len(inp.events), len(rep_events)), wall_s=run.wall_s,
                        speed_x_realtime=speed, config_replaced=inp.config_replaced, notes=notes)


def summary_lines(report: ReplayReport, *, max_channels: int | None = None) -> Sequence[str]:
    """Human-readable lines of a report (the CLI prints them)."""
    lines = [f"{report.log}: {report.status.value} ({report.cycles_replayed}/{report.cycles_recorded} "
             f"cycles, {report.divergences} divergence(s), {report.speed_x_realtime:.1f}x real time)"]
    if report.first_divergence is not None:
        lines.append(f"first divergence: {report.first_divergence.describe()}")
    items = sorted(report.channels.items())
    if max_channels is not None:
        items = items[:max_channels]
    for k, v in items:
        lines.append(f"  {k:<40} cycles {v.cycles_compared:>6}  max |dev| {v.max_abs_dev:>6}  "
                     f"out of tolerance {v.mismatches:>6}")
    lines += [f"note: {n}" for n in report.notes]
    return lines
