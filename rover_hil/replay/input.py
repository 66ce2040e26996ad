"""Reading a run back for replay: config, model files, scenario and the recorded frames of a log.

:func:`load_replay_input` turns a rover_hil MCAP log into a :class:`ReplayInput` (pure data once
loaded): the base config YAML of the ``config`` metadata (or another config file instead), the
URDF and EDS attachments in a private temporary folder, the scenario of the ``scenario``
metadata with its overrides, and per bus and cycle the recorded frames (:class:`BusRecord`).
Misuse (no such file, not an MCAP file, a damaged or truncated file, not a rover_hil log, a log
without raw CAN topics, a malformed message) raises :class:`rover_hil.errors.ReplayError` (the
CLI: exit 2, "the log can't be replayed"). The log is read through
:mod:`rover_hil.recorder.reading` (bounded, checked), in one pass (:func:`_read_log`: every chunk
is decompressed and CRC-checked once), and nothing read from it chooses a path: its model files
are written under fixed names into a private temporary folder.
"""

from __future__ import annotations

import atexit
import json
import logging
import re
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message

from drivers import codec
from rover_hil.config.rover import load_config, parse_config
from rover_hil.config.scenario import parse_scenario
from rover_hil.errors import ReplayError
from rover_hil.fileio import write_bytes_atomic
from rover_hil.recorder.reading import LogError, ScanState, describe_damage, scan_records
from rover_hil.telemetry.schemas import TelemetryError, topic

log = logging.getLogger(__name__)

#: event topics /rover/<id>/evt/<name> that replay compares
COMPARED_EVENTS = ("safety", "lifecycle")


@dataclass
class BusRecord:
    """Recorded raw frames of one bus: per cycle, ``pre`` (rx before the cycle's first tx),
    ``post`` (rx after it) and ``rpdo`` ({node: data}) of the tx RPDO1 frames."""

    pre: dict[int, list[tuple[int, bytes]]] = field(default_factory=dict)
    post: dict[int, list[tuple[int, bytes]]] = field(default_factory=dict)
    rpdo: dict[int, dict[int, bytes]] = field(default_factory=dict)


@dataclass
class ReplayInput:
    """Everything replay needs from a log (pure data once loaded).

    ``cfg``: the rover config (scenario overrides applied; model files in ``workdir``);
    ``scenario``: the :class:`rover_hil.config.scenario.Scenario` or None; ``clock``: the recorded clock;
    ``feedback``: which TPDOs a recorded cycle used (``lockstep``, ``same_sync``, ``previous_sync``);
    ``cycles``: the last recorded cycle number N (cycles 0..N); ``buses``: recorded frames per bus;
    ``modes``: cycle -> ``mode`` of the cycle record; ``events``: ``(topic name, cycle, message)``
    of :data:`COMPARED_EVENTS` in (cycle, sequence) order; ``period_ns``: cycle -> recorded
    period [ns]; ``rate_hz``: control rate.
    """

    log_path: Path
    cfg: Any
    scenario: Any | None
    clock: str
    feedback: str
    cycles: int
    buses: dict[str, BusRecord]
    modes: dict[int, str]
    events: list[tuple[str, int, str]]
    period_ns: dict[int, int]
    config_replaced: bool
    workdir: Path
    metadata: dict[str, dict[str, str]]
    incomplete_cycles: list[int] = field(default_factory=list)


@dataclass
class _Log:
    """A complete log, read once (:func:`_read_log`): ``metadata`` (name -> {key: value}, a
    name's last record), ``attachments`` (name -> bytes, a name's last), ``channels`` (id ->
    channel) and every message as ``(log time [ns], sequence, offset of its chunk or record
    [bytes], index among its chunk's messages, channel id, data)``."""

    path: Path
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    channels: dict[int, Channel]
    messages: list[tuple[int, int, int, int, int, bytes]]

    def of(self, topics: Iterable[str]) -> list[tuple[str, int, bytes]]:
        """``(topic, log time [ns], data)`` of the messages on ``topics``, in (log time,
        sequence, file position) order: that of
        :func:`rover_hil.recorder.reading.iter_log_messages`."""
        wanted = set(topics)
        names = {cid: ch.topic for cid, ch in self.channels.items() if ch.topic in wanted}
        picked = sorted(m for m in self.messages if m[4] in names)
        return [(names[m[4]], m[0], m[5]) for m in picked]


def _read_log(path: Path) -> _Log:
    """The whole log at ``path`` in one pass of :func:`rover_hil.recorder.reading.scan_records`
    (every record bounded and checked, every chunk decompressed and CRC-checked once): replay
    needs all of its data section, so :class:`ReplayError` if it is no MCAP file, damaged or
    truncated (as :func:`rover_hil.recorder.reading.open_log` with ``allow_truncated=False``; a
    truncated file is rewritten by ``rover-hil log recover`` first)."""
    state = ScanState(path=path)
    log = _Log(path, {}, {}, state.channels, [])
    msgs = log.messages
    try:
        with open(path, "rb") as f:
            for kind, payload, offset in scan_records(f, state):
                if kind == "chunk":
                    k = 0
                    for r in payload:
                        if type(r) is Message:
                            msgs.append((r.log_time, r.sequence, offset, k, r.channel_id, r.data))
                            k += 1
                elif kind == "message":
                    msgs.append((payload.log_time, payload.sequence, offset, 0, payload.channel_id,
                                 payload.data))
                elif kind == "metadata":
                    log.metadata[payload.name] = dict(payload.metadata)
                elif kind == "attachment":
                    log.attachments[payload.name] = bytes(payload.data)
    except LogError as err:  # (not an MCAP file)
        raise ReplayError(f"cannot replay: {err}") from None
    if state.corrupt or not state.data_complete:
        raise ReplayError(f"cannot replay: {describe_damage(path, state)}")
    return log


def _json_object(path: Path, tp: str, log_time: int, data: bytes) -> dict[str, Any]:
    """The JSON object of a message, else :class:`ReplayError` naming file, topic and time (the
    words of :func:`rover_hil.recorder.logtools.read_messages`)."""
    from rover_hil.recorder.logtools import json_object

    try:
        return json_object(path, tp, log_time, data)
    except LogError as err:
        raise ReplayError(f"cannot replay: {err}") from None


#: attachment name -> the file name replay gives it in its folder (fixed: nothing read from the
#: log chooses a path)
_MODEL_FILES = {"urdf": "model/rover.urdf", "eds.cst": "model/cia402_cst.eds",
                "eds.csp": "model/cia402_csp.eds"}
_PLAIN_FILE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,127}")


def _materialise_config(yaml_text: str, attachments: Mapping[str, bytes], workdir: Path) -> Any:
    """The base config from its YAML text, its URDF and EDS files taken from the log's attachments.

    Nothing read from the log chooses a path: the attachment named by each of the config's
    ``urdf``, ``eds.cst`` and ``eds.csp`` (by its plain file name) is written into ``workdir``
    under the name replay picks (:data:`_MODEL_FILES`) and the config is pointed at it."""
    base = parse_config(yaml_text, base_dir=workdir, source="log metadata 'config'")
    refs = {"urdf": base.urdf, "eds.cst": base.eds.cst, "eds.csp": base.eds.csp}
    (workdir / "model").mkdir(parents=True, exist_ok=True)
    for key, rel in refs.items():
        name = Path(rel).name
        if not _PLAIN_FILE_NAME.fullmatch(name):
            raise ReplayError(f"the log's config names {key} {rel[:80]!r}, whose file name is not "
                              "plain (letters, digits, '.', '_', '-'): no attachment can match it")
        if name not in attachments:
            raise ReplayError(f"the log has no attachment '{name}' (the config's {key} '{rel[:80]}'); "
                              f"attachments: {sorted(attachments)}")
        write_bytes_atomic(workdir / _MODEL_FILES[key], attachments[name])
    return base.with_overrides(_MODEL_FILES)


@dataclass
class _Recorded:
    """What :func:`load_replay_input` collects from the messages of a log."""

    buses: dict[str, BusRecord] = field(default_factory=dict)
    modes: dict[int, str] = field(default_factory=dict)
    period_ns: dict[int, int] = field(default_factory=dict)
    events: list[tuple[str, int, str]] = field(default_factory=list)


def _read_recorded(log: _Log, rid: str, bus_names: Iterable[str]) -> _Recorded:
    """Frames, modes, periods and events of rover ``rid`` (:class:`ReplayError` if malformed)."""
    try:
        cycle_topic = topic(rid, "tlm", "cycle")
        evt_topics = {topic(rid, "evt", n): n for n in COMPARED_EVENTS}
        raw_topics = {topic(rid, "raw", "can", b): b for b in bus_names}
    except TelemetryError as err:
        raise ReplayError(f"cannot replay: {log.path}: its rover_hil metadata's rover_id is "
                          f"unusable ({err})") from None
    rec = _Recorded()
    for tp, lt, data in log.of([cycle_topic, *evt_topics, *raw_topics]):  # (truth, transforms: not read)
        if tp == cycle_topic:
            got = _cycle_fields(data)
            if got is not None:  # (the usual case)
                k, mode, period_ns = got
                rec.modes[k] = mode
                if period_ns is not None:
                    rec.period_ns[k] = period_ns
                continue
        m = _json_object(log.path, tp, lt, data)
        try:
            bus = raw_topics.get(tp)
            if bus is not None:
                br = rec.buses.get(bus)
                if br is None:
                    br = rec.buses[bus] = BusRecord()
                _add_frames(br, m)
            elif tp == cycle_topic:
                k = int(m["cycle"])
                rec.modes[k] = str(m.get("mode", ""))
                if "period_us" in m:
                    rec.period_ns[k] = int(round(float(m["period_us"]) * 1000.0))
            else:
                rec.events.append((evt_topics[tp], int(m.get("cycle", -1)), str(m.get("message", ""))))
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ReplayError(f"cannot replay: {log.path}: the message on {tp} at log time "
                              f"{lt} ns is malformed ({type(err).__name__}: "
                              f"{str(err)[:80]}); is this a rover_hil log?") from None
    return rec


#: a cycle record decoded with its JSON floats left as their text: of its many numbers only
#: ``period_us`` is used (a third less decoding time)
_FLOATS_AS_TEXT = json.JSONDecoder(parse_float=str)
_NUMBER_START = frozenset("-0123456789")  # how a JSON number's text starts


def _cycle_fields(data: bytes) -> tuple[int, str, int | None] | None:
    """``(cycle, mode, period [ns] or None)`` of a cycle record, exactly as the general path
    (:func:`_json_object`, then ``int(m["cycle"])``, ``str(m.get("mode", ""))`` and the
    rounded ``float(m["period_us"])`` in ns) gives them; None where that path must decide
    (it also raises its errors): anything that is not UTF-8 JSON, a cycle that is not a JSON
    integer, a mode that is not a string, or is one that a JSON number's text could be."""
    try:
        m = _FLOATS_AS_TEXT.decode(data.decode("utf-8"))
        if not isinstance(m, dict):
            return None
        k, mode = m["cycle"], m.get("mode", "")
        if type(k) is not int or type(mode) is not str or mode[:1] in _NUMBER_START:
            return None
        # (a JSON float arrives as its text: float() of it is the float json would have made)
        period = int(round(float(m["period_us"]) * 1000.0)) if "period_us" in m else None
    except (ValueError, KeyError, TypeError, OverflowError, RecursionError):
        return None
    return k, mode, period


_RPDO1_FIRST, _RPDO1_END = codec.COB_RPDO1 + 1, codec.COB_RPDO1 + 0x80  # RPDO1 of nodes 1..127


def _add_frames(br: BusRecord, m: dict[str, Any]) -> None:
    """File one raw-CAN message (a cycle of one bus) into ``br``: the rx frames before the
    cycle's first tx frame, those after it, the data of the tx RPDO1 frames by node (raises
    KeyError/TypeError/ValueError if it lacks or mistypes a field)."""
    k = int(m["cycle"])
    pre: list[tuple[int, bytes]] = []
    post: list[tuple[int, bytes]] = []
    rp: dict[int, bytes] = {}
    rx = pre  # until the first tx frame
    fromhex = bytes.fromhex
    for fr in m["frames"]:
        data = fromhex(fr["data"])
        if fr["dir"] == "tx":
            rx = post
            cid = int(fr["id"])
            if _RPDO1_FIRST <= cid < _RPDO1_END:
                rp[cid - codec.COB_RPDO1] = data
        else:
            rx.append((int(fr["id"]), data))
    br.pre[k], br.post[k], br.rpdo[k] = pre, post, rp


def _private_workdir() -> Path:
    """A new private temporary folder (mode 0700), removed when the process exits."""
    wd = Path(tempfile.mkdtemp(prefix="rover-hil-replay-"))
    atexit.register(shutil.rmtree, wd, ignore_errors=True)
    return wd


def load_replay_input(log_path: str | Path, *, config_path: str | Path | None = None,
                      workdir: str | Path | None = None) -> ReplayInput:
    """Read a rover_hil MCAP log into a :class:`ReplayInput`.

    Args:
        log_path: a complete MCAP log with ``/rover/<id>/raw/can/<bus>`` topics.
        config_path: replaces the base config stored in the log (the scenario's overrides are
            still applied); default: the log's own config and model files.
        workdir: where the log's model files are written (default: a new private temporary
            folder, :func:`tempfile.mkdtemp`, removed when the process exits).

    Raises:
        ReplayError: no such file, not an MCAP file, a damaged or truncated file, not a
            rover_hil log, no raw CAN topics, a malformed message.
        ConfigError: the stored config or scenario (or ``config_path``) is invalid.
    """
    p = Path(log_path)
    if not p.is_file():
        raise ReplayError(f"no such log file: {p}")
    log_file = _read_log(p)
    md, att = log_file.metadata, log_file.attachments
    meta = md.get("rover_hil")
    if meta is None or "config" not in md:
        raise ReplayError(f"{p}: not a rover_hil log (metadata found: {sorted(md)}; "
                          f"need 'rover_hil' and 'config')")
    if config_path is None and "yaml" not in md["config"]:
        raise ReplayError(f"{p}: not a rover_hil log (its 'config' metadata has no 'yaml' key; "
                          f"keys: {sorted(md['config'])})")
    wd = Path(workdir) if workdir is not None else _private_workdir()
    if config_path is not None:
        base = load_config(config_path)
    else:
        base = _materialise_config(md["config"]["yaml"], att, wd)
    sc_yaml = md.get("scenario", {}).get("yaml", "")
    scenario = parse_scenario(sc_yaml, source="log metadata 'scenario'") if sc_yaml.strip() else None
    cfg = scenario.apply(base) if scenario is not None else base
    rid = meta.get("rover_id", cfg.rover_id)
    rec = _read_recorded(log_file, rid, cfg.buses)
    buses = rec.buses
    if not buses:
        raise ReplayError(f"{p}: no raw CAN topics /rover/{rid}/raw/can/<bus>; was it recorded "
                          f"with record_raw off?")
    missing = sorted(set(cfg.buses) - set(buses))
    if missing:
        raise ReplayError(f"{p}: the config has buses {sorted(cfg.buses)}, the log has raw frames "
                          f"of {sorted(buses)} only (missing: {missing})")
    # control cycles: those with a cycle record (the raw frames go on with the orderly stop)
    cycles = max(rec.modes) if rec.modes else max(max(br.rpdo) for br in buses.values())
    incomplete = _incomplete_cycles(cfg, buses)
    if incomplete:
        log.warning("%s: %d recorded cycle(s) lack a TPDO1 after their SYNC (first: %d); replay of "
                    "those is approximate", p, len(incomplete), incomplete[0])
    # (cycle, sequence) order; the log gives (log time, sequence) and log time is cycle-based
    events = [e for _i, e in sorted(enumerate(rec.events), key=lambda ie: (ie[1][1], ie[0]))]
    clock = meta.get("clock", "fast")
    feedback = meta.get("feedback", "lockstep" if clock == "fast" else "same_sync")
    return ReplayInput(log_path=p, cfg=cfg, scenario=scenario, clock=clock, feedback=feedback,
                       cycles=cycles, buses=buses, modes=rec.modes, events=events,
                       period_ns=rec.period_ns, config_replaced=config_path is not None,
                       workdir=wd, metadata=md, incomplete_cycles=incomplete)


def _incomplete_cycles(cfg: Any, buses: Mapping[str, BusRecord]) -> list[int]:
    """Recorded cycles in which some node's TPDO1 did not arrive after that cycle's SYNC."""
    want = {name: {a.node for a in cfg.actuators if a.bus == name} for name in buses}
    out = set()
    for name, br in buses.items():
        for k, post in br.post.items():
            if not br.rpdo.get(k):  # not an exchange (e.g. the orderly stop's NMT frames)
                continue
            got = {cid - codec.COB_TPDO1 for cid, _d in post if codec.COB_TPDO1 < cid < codec.COB_RPDO1}
            if not want.get(name, set()) <= got:
                out.add(k)
    return sorted(out)
