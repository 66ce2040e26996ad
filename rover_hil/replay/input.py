"""Reading a run back for replay: config, model files, scenario and the recorded frames of a log.

:func:`load_replay_input` turns a rover_hil MCAP log into a :class:`ReplayInput` (pure data once
loaded): the base config YAML of the ``config`` metadata (or another config file instead), the
URDF and EDS attachments in a private temporary folder, the scenario of the ``scenario``
metadata with its overrides, and per bus and cycle the recorded frames (:class:`BusRecord`).
Misuse (no such file, not an MCAP file, a damaged or truncated file, not a rover_hil log, a log
without raw CAN topics, a malformed message) raises :class:`rover_hil.errors.ReplayError` (the
CLI: exit 2, "the log can't be replayed"). The log is read through
:mod:`rover_hil.recorder.reading` (bounded, checked), and nothing read from it chooses a path:
its model files are written under fixed names into a private temporary folder.
"""

from __future__ import annotations

import atexit
import logging
import re
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers import codec
from rover_hil.config.rover import load_config, parse_config
from rover_hil.config.scenario import parse_scenario
from rover_hil.errors import ReplayError
from rover_hil.fileio import write_bytes_atomic
from rover_hil.recorder.logtools import RAW_CAN_TOPIC_RE, read_messages
from rover_hil.recorder.reading import LogError, LogIndex, open_log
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


def _open(path: Path) -> LogIndex:
    """The checked index of the log (metadata, attachments, messages): :class:`ReplayError` if
    it is no MCAP file or damaged (replay needs the whole data section; a truncated file is
    rewritten by ``rover-hil log recover`` first)."""
    try:
        return open_log(path, attachments=True, allow_truncated=False)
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


def _read_recorded(index: LogIndex, rid: str, bus_names: Iterable[str]) -> _Recorded:
    """Frames, modes, periods and events of rover ``rid`` (:class:`ReplayError` if malformed)."""
    try:
        cycle_topic = topic(rid, "tlm", "cycle")
        evt_topics = {topic(rid, "evt", n): n for n in COMPARED_EVENTS}
        wanted = [cycle_topic, *evt_topics, *(topic(rid, "raw", "can", b) for b in bus_names)]
    except TelemetryError as err:
        raise ReplayError(f"cannot replay: {index.path}: its rover_hil metadata's rover_id is "
                          f"unusable ({err})") from None
    rec = _Recorded()
    try:
        for tp, lt, m in read_messages(index, topics=wanted):  # (truth, transforms: not read)
            try:
                _add_message(rec, rid, tp, m, cycle_topic, evt_topics)
            except (KeyError, TypeError, ValueError, OverflowError) as err:
                raise ReplayError(f"cannot replay: {index.path}: the message on {tp} at log time "
                                  f"{lt} ns is malformed ({type(err).__name__}: "
                                  f"{str(err)[:80]}); is this a rover_hil log?") from None
    except LogError as err:
        raise ReplayError(f"cannot replay: {err}") from None
    return rec


def _add_message(rec: _Recorded, rid: str, tp: str, m: dict[str, Any], cycle_topic: str,
                 evt_topics: Mapping[str, str]) -> None:
    """File one decoded message into ``rec`` (raises KeyError/TypeError/ValueError if it lacks
    or mistypes a field)."""
    mt = RAW_CAN_TOPIC_RE.match(tp)
    if mt is not None and mt.group(1) == rid:
        br = rec.buses.setdefault(mt.group(2), BusRecord())
        k = int(m["cycle"])
        pre: list[tuple[int, bytes]] = []
        post: list[tuple[int, bytes]] = []
        rp: dict[int, bytes] = {}
        seen_tx = False
        for fr in m["frames"]:
            data = bytes.fromhex(fr["data"])
            if fr["dir"] == "tx":
                seen_tx = True
                cid = int(fr["id"])
                if codec.COB_RPDO1 < cid < codec.COB_RPDO1 + 0x80:
                    rp[cid - codec.COB_RPDO1] = data
            else:
                (post if seen_tx else pre).append((int(fr["id"]), data))
        br.pre[k], br.post[k], br.rpdo[k] = pre, post, rp
    elif tp == cycle_topic:
        k = int(m["cycle"])
        rec.modes[k] = str(m.get("mode", ""))
        if "period_us" in m:
            rec.period_ns[k] = int(round(float(m["period_us"]) * 1000.0))
    elif tp in evt_topics:
        rec.events.append((evt_topics[tp], int(m.get("cycle", -1)), str(m.get("message", ""))))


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
    index = _open(p)
    md, att = index.metadata, index.attachments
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
    rec = _read_recorded(index, rid, cfg.buses)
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
    # (cycle, sequence) order; read_messages gives (log time, sequence) and log time is cycle-based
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
