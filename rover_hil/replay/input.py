"""Reading a run back for replay: config, model files, scenario and the recorded frames of a log.

:func:`load_replay_input` turns a rover_hil MCAP log into a :class:`ReplayInput` (pure data once
loaded): the base config YAML of the ``config`` metadata (or another config file instead), the
URDF and EDS attachments in a private temporary folder, the scenario of the ``scenario``
metadata with its overrides, and per bus and cycle the recorded frames (:class:`BusRecord`).
Misuse (no such file, not a rover_hil log, a log without raw CAN topics) raises
:class:`rover_hil.errors.ReplayError`.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader

from drivers import codec
from rover_hil.config.rover import load_config, parse_config
from rover_hil.config.scenario import parse_scenario
from rover_hil.errors import ReplayError
from rover_hil.recorder.logtools import RAW_CAN_TOPIC_RE, read_messages
from rover_hil.telemetry.schemas import topic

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


def _read_metadata_and_attachments(path: Path) -> tuple[dict[str, dict[str, str]], dict[str, bytes]]:

    md: dict[str, dict[str, str]] = {}
    att: dict[str, bytes] = {}
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                md[m.name] = dict(m.metadata)
            for a in reader.iter_attachments():
                att[a.name] = bytes(a.data)
        except Exception as err:  # noqa: BLE001 - any reader failure means: not a usable log
            raise ReplayError(f"{path}: cannot read metadata/attachments ({err}); "
                              f"run `rover-hil log recover` on a truncated file first") from None
    return md, att


def _materialise_config(yaml_text: str, attachments: Mapping[str, bytes], workdir: Path) -> Any:
    """The base config from its YAML text, its URDF and EDS files taken from the log's attachments.

    Nothing read from the log chooses a path: the attachments named by the config (by file name)
    are written into ``workdir`` under names the replayer picks (``model/rover.urdf``,
    ``model/cia402_cst.eds``, ``model/cia402_csp.eds``) and the config is pointed at them."""
    base = parse_config(yaml_text, base_dir=workdir, source="log metadata 'config'")
    data = yaml.safe_load(yaml_text) or {}
    eds = data.get("eds") or {}
    wanted = {"urdf": (str(data.get("urdf", "urdf/lru.urdf")), "model/rover.urdf"),
              "eds.cst": (str(eds.get("cst", "eds/cia402_cst.eds")), "model/cia402_cst.eds"),
              "eds.csp": (str(eds.get("csp", "eds/cia402_csp.eds")), "model/cia402_csp.eds")}
    (workdir / "model").mkdir(parents=True, exist_ok=True)
    for rel, ours in wanted.values():
        name = Path(rel).name
        if name not in attachments:
            raise ReplayError(f"the log has no attachment '{name}' (the config's '{rel}'); "
                              f"attachments: {sorted(attachments)}")
        (workdir / ours).write_bytes(attachments[name])
    return base.with_overrides({key: ours for key, (_rel, ours) in wanted.items()})


def load_replay_input(log_path: str | Path, *, config_path: str | Path | None = None,
                      workdir: str | Path | None = None) -> ReplayInput:
    """Read a rover_hil MCAP log into a :class:`ReplayInput`.

    Args:
        log_path: a complete MCAP log with ``/rover/<id>/raw/can/<bus>`` topics.
        config_path: replaces the base config stored in the log (the scenario's overrides are
            still applied); default: the log's own config and model files.
        workdir: where the log's model files are written (default: a new temporary folder).
    """
    p = Path(log_path)
    if not p.is_file():
        raise ReplayError(f"no such log file: {p}")
    md, att = _read_metadata_and_attachments(p)
    meta = md.get("rover_hil")
    if meta is None or "config" not in md:
        raise ReplayError(f"{p}: not a rover_hil log (metadata found: {sorted(md)}; "
                          f"need 'rover_hil' and 'config')")
    wd = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="rover-hil-replay-"))
    if config_path is not None:
        base = load_config(config_path)
    else:
        base = _materialise_config(md["config"]["yaml"], att, wd)
    sc_yaml = md.get("scenario", {}).get("yaml", "")
    scenario = parse_scenario(sc_yaml, source="log metadata 'scenario'") if sc_yaml.strip() else None
    cfg = scenario.apply(base) if scenario is not None else base
    rid = meta.get("rover_id", cfg.rover_id)
    cycle_topic = topic(rid, "tlm", "cycle")
    evt_topics = {topic(rid, "evt", n): n for n in COMPARED_EVENTS}
    wanted = [cycle_topic, *evt_topics, *(topic(rid, "raw", "can", b) for b in cfg.buses)]
    buses: dict[str, BusRecord] = {}
    modes: dict[int, str] = {}
    period_ns: dict[int, int] = {}
    events: list[tuple[str, int, str]] = []
    for tp, _lt, m in read_messages(p, topics=wanted):  # (truth, transforms: not read)
        mt = RAW_CAN_TOPIC_RE.match(tp)
        if mt is not None and mt.group(1) == rid:
            br = buses.setdefault(mt.group(2), BusRecord())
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
            modes[k] = str(m.get("mode", ""))
            if "period_us" in m:
                period_ns[k] = int(round(float(m["period_us"]) * 1000.0))
        elif tp in evt_topics:
            events.append((evt_topics[tp], int(m.get("cycle", -1)), str(m.get("message", ""))))
    if not buses:
        raise ReplayError(f"{p}: no raw CAN topics /rover/{rid}/raw/can/<bus>; was it recorded "
                          f"with record_raw off?")
    missing = sorted(set(cfg.buses) - set(buses))
    if missing:
        raise ReplayError(f"{p}: the config has buses {sorted(cfg.buses)}, the log has raw frames "
                          f"of {sorted(buses)} only (missing: {missing})")
    # control cycles: those with a cycle record (the raw frames go on with the orderly stop)
    cycles = max(modes) if modes else max(max(br.rpdo) for br in buses.values())
    incomplete = _incomplete_cycles(cfg, buses)
    if incomplete:
        log.warning("%s: %d recorded cycle(s) lack a TPDO1 after their SYNC (first: %d); replay of "
                    "those is approximate", p, len(incomplete), incomplete[0])
    # (cycle, sequence) order; read_messages gives (log time, sequence) and log time is cycle-based
    events = [e for _i, e in sorted(enumerate(events), key=lambda ie: (ie[1][1], ie[0]))]
    clock = meta.get("clock", "fast")
    feedback = meta.get("feedback", "lockstep" if clock == "fast" else "same_sync")
    return ReplayInput(log_path=p, cfg=cfg, scenario=scenario, clock=clock, feedback=feedback,
                       cycles=cycles, buses=buses, modes=modes, events=events,
                       period_ns=period_ns, config_replaced=config_path is not None, workdir=wd,
                       metadata=md, incomplete_cycles=incomplete)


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
