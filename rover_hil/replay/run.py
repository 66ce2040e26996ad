"""Log-driven regression: re-run the daemon against the drive answers recorded in an MCAP log.

``rover-hil replay LOG [--check]`` rebuilds the run from the log, plays the drive side from the
recorded raw frames and compares the daemon's commands with the recorded ones.

* **Reconstruction** (:func:`load_replay_input`): the base config YAML of the ``config`` metadata
  (or ``--config PATH`` instead, to test a changed one); the URDF and EDS attachments are written
  into a temporary folder laid out as the config's relative paths expect, so the replay uses the
  log's own model files; then the scenario of the ``scenario`` metadata and its overrides.
* **Player** (:class:`RecordedDrivePlayer`): the drive side of every bus, one thread each. During
  the daemon's start-up it is made of real :class:`drivers.drive.DriveNode` objects (SDO server,
  NMT, CiA 402 state machine answering the enable sequence, heartbeats) that answer SYNC with the
  feedback of the recorded cycle 0. Once :meth:`RecordedDrivePlayer.begin_playback` was called
  (right after ``Daemon.start()`` returned) it answers SYNC number ``j`` (``j = 0`` for ``run()``'s
  first, unarmed exchange) with exactly the rx frames recorded for cycle ``j`` of that bus, in
  recorded order: first those received after that cycle's SYNC, then those the daemon found queued
  at the start of cycle ``j + 1`` (late frames, heartbeats), so that every frame reaches the same
  half of the same exchange as in the recording.
* **Daemon**: :class:`rover_hil.daemon.Daemon` with ``clock="fast"`` (lock-step); for a log
  recorded in real time ``period_source`` gives it the recorded ``period_us`` of every cycle, so
  the estimator integrates the same dt. Its output goes to an in-memory recorder
  (:class:`MemoryRecorder`).
* **Check** (:func:`compare`): per cycle and node, the RPDO1 of the replay against the recorded
  one, decoded: equal controlword; torque within ±1 ‰, position within ±1 count (one quantisation
  step); the ``mode`` of every cycle record and the safety/lifecycle events (cycle, message)
  identical. Everything is ordered by cycle number and record sequence, never by wall clock.

Expected outcomes are values (:class:`ReplayStatus`, :class:`ReplayReport`); misuse (no such file,
a log without raw CAN topics or without a stored config) raises :class:`ReplayError`.
"""

from __future__ import annotations

import json
import logging
import struct
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from rover_hil.errors import RoverHilError
from rover_hil.recorder.writer import RecorderStats

log = logging.getLogger(__name__)

__all__ = [
    "ReplayError",
    "ReplayStatus",
    "Divergence",
    "ChannelSummary",
    "ReplayReport",
    "ReplayInput",
    "ReplayRun",
    "MemoryRecorder",
    "RecordedDrivePlayer",
    "load_replay_input",
    "run_replay",
    "compare",
    "replay_log",
    "rpdo_stream",
    "TORQUE_TOLERANCE_PERMILLE",
    "POSITION_TOLERANCE_COUNTS",
    "COMPARED_EVENTS",
    "REPLAY_HEARTBEAT_TIMEOUT_MS",
]

TORQUE_TOLERANCE_PERMILLE = 1  # one quantisation step of the CST target torque [‰ of rated]
POSITION_TOLERANCE_COUNTS = 1  # one quantisation step of the CSP target position [counts]
COMPARED_EVENTS = ("safety", "lifecycle")  # event topics /rover/<id>/evt/<name> that must match
#: Wall-clock heartbeat/TPDO timeout of the replay's master [ms]. Lock-step replay has no wall
#: clock to honour (a loaded machine may pause it for 100 ms); staleness comes from the recorded
#: frames instead (a node missing from the log for ``safety.stale_cycles`` cycles).
REPLAY_HEARTBEAT_TIMEOUT_MS = 60_000
#: ``safety.master_heartbeat_ms`` of the replayed daemon [ms]: it only sets the drives' watchdog
#: (the player's is off) and caps the daemon's lock-step receive timeout at a quarter of it, so a
#: replay paused by a loaded machine waits for the player (250 ms) instead of calling it late.
REPLAY_MASTER_HEARTBEAT_MS = 60_000
#: Receive window of the replay's master during start-up (SDO/enable exchanges) [s]: the log's
#: own window (2-3 ms) is for drives that answer in microseconds; the player shares the CPU.
REPLAY_STARTUP_RECEIVE_TIMEOUT_S = 0.1
_COB_RPDO1 = 0x200
_COB_SYNC = 0x080
_COB_NMT = 0x000


class ReplayError(RoverHilError):
    """Misuse of replay: the file is missing, is no rover_hil log, or lacks what replay needs."""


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
        return self.status is ReplayStatus.EQUAL

    @property
    def exit_code(self) -> int:
        """0 when equal, 1 when not (DESIGN.md section 5)."""
        return 0 if self.ok else 1

    def as_dict(self) -> dict[str, Any]:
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


# ----------------------------------------------------------------------------- in-memory recorder
class MemoryRecorder:
    """Duck type of :class:`rover_hil.recorder.Recorder` that keeps every message in memory.

    ``messages``: ``(topic, log_time_ns, message)`` in record order (the sequence); ``message`` is
    the dict or the JSON bytes the daemon passed. ``forward``: optional real recorder that gets
    every call too (``--out``).
    """

    def __init__(self, forward: Any | None = None) -> None:
        self.messages: list[tuple[str, int, dict[str, Any] | bytes]] = []
        self.schemas: dict[str, str] = {}
        self.forward = forward
        self._closed = False
        self._lock = threading.Lock()

    def register(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> None:
        self.schemas[topic] = schema_name
        if self.forward is not None:
            self.forward.register(topic, schema_name, schema)

    def record(self, topic: str, log_time_ns: int, message: dict[str, Any] | bytes) -> bool:
        if self._closed:
            return False
        with self._lock:
            self.messages.append((topic, int(log_time_ns), message))
        if self.forward is not None:
            self.forward.record(topic, log_time_ns, message)
        return True

    def close(self) -> None:
        self._closed = True
        if self.forward is not None:
            self.forward.close()

    @property
    def stats(self) -> RecorderStats:
        n = len(self.messages)
        return RecorderStats(recorded=n, written=n)

    def decoded(self, topics: Iterable[str] | None = None) -> list[tuple[str, int, dict[str, Any]]]:
        """The messages of ``topics`` (all if None) decoded to dicts, in record order."""
        want = None if topics is None else set(topics)
        out = []
        for t, lt, m in self.messages:
            if want is not None and t not in want:
                continue
            out.append((t, lt, json.loads(m) if isinstance(m, (bytes, bytearray)) else m))
        return out


# ----------------------------------------------------------------------------- reading the log
@dataclass
class _BusRecord:
    """Recorded raw frames of one bus: per cycle, ``pre`` (rx before the cycle's first tx),
    ``post`` (rx after it) and ``rpdo`` ({node: data}) of the tx RPDO1 frames."""

    pre: dict[int, list[tuple[int, bytes]]] = field(default_factory=dict)
    post: dict[int, list[tuple[int, bytes]]] = field(default_factory=dict)
    rpdo: dict[int, dict[int, bytes]] = field(default_factory=dict)


@dataclass
class ReplayInput:
    """Everything replay needs from a log (pure data once loaded).

    ``cfg``: the rover config (scenario overrides applied; model files in ``workdir``);
    ``scenario``: the :class:`rover_hil.scenario.Scenario` or None; ``clock``: the recorded clock;
    ``cycles``: the last recorded cycle number N (cycles 0..N); ``buses``: recorded frames per bus;
    ``modes``: cycle -> ``mode`` of the cycle record; ``events``: ``(topic name, cycle, message)``
    of :data:`COMPARED_EVENTS` in (cycle, sequence) order; ``period_ns``: cycle -> recorded
    period [ns]; ``rate_hz``: control rate.
    """

    log_path: Path
    cfg: Any
    scenario: Any | None
    clock: str
    cycles: int
    buses: dict[str, _BusRecord]
    modes: dict[int, str]
    events: list[tuple[str, int, str]]
    period_ns: dict[int, int]
    config_replaced: bool
    workdir: Path
    metadata: dict[str, dict[str, str]]
    incomplete_cycles: list[int] = field(default_factory=list)


def _read_metadata_and_attachments(path: Path) -> tuple[dict[str, dict[str, str]], dict[str, bytes]]:
    from mcap.reader import make_reader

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
    """The base config from its YAML text, with its URDF/EDS written from the attachments into
    ``workdir`` at the relative paths the config names."""
    import yaml

    from rover_hil.config.rover import parse_config

    data = yaml.safe_load(yaml_text) or {}
    rels = [str(data.get("urdf", "urdf/lru.urdf"))]
    eds = data.get("eds") or {}
    rels += [str(eds.get("cst", "eds/cia402_cst.eds")), str(eds.get("csp", "eds/cia402_csp.eds"))]
    for rel in rels:
        name = Path(rel).name
        if Path(rel).is_absolute():
            if not Path(rel).exists():
                raise ReplayError(f"config names the absolute path {rel}, which does not exist here")
            continue
        if name not in attachments:
            raise ReplayError(f"the log has no attachment '{name}' (needed for '{rel}'); "
                              f"attachments: {sorted(attachments)}")
        dst = workdir / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(attachments[name])
    return parse_config(yaml_text, base_dir=workdir, source="log metadata 'config'")


def load_replay_input(log_path: str | Path, *, config_path: str | Path | None = None,
                      workdir: str | Path | None = None) -> ReplayInput:
    """Read a rover_hil MCAP log into a :class:`ReplayInput`.

    Args:
        log_path: a complete MCAP log with ``/rover/<id>/raw/can/<bus>`` topics.
        config_path: replaces the base config stored in the log (the scenario's overrides are
            still applied); default: the log's own config and model files.
        workdir: where the log's model files are written (default: a new temporary folder).
    """
    from rover_hil.config.rover import load_config
    from rover_hil.config.scenario import parse_scenario
    from rover_hil.recorder.logtools import RAW_CAN_TOPIC_RE, read_messages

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
    cycle_topic = f"/rover/{rid}/tlm/cycle"
    evt_topics = {f"/rover/{rid}/evt/{n}": n for n in COMPARED_EVENTS}
    buses: dict[str, _BusRecord] = {}
    modes: dict[int, str] = {}
    period_ns: dict[int, int] = {}
    events: list[tuple[str, int, str]] = []
    for topic, _lt, m in read_messages(p):
        mt = RAW_CAN_TOPIC_RE.match(topic)
        if mt is not None and mt.group(1) == rid:
            br = buses.setdefault(mt.group(2), _BusRecord())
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
                    if _COB_RPDO1 < cid < _COB_RPDO1 + 0x80:
                        rp[cid - _COB_RPDO1] = data
                else:
                    (post if seen_tx else pre).append((int(fr["id"]), data))
            br.pre[k], br.post[k], br.rpdo[k] = pre, post, rp
        elif topic == cycle_topic:
            k = int(m["cycle"])
            modes[k] = str(m.get("mode", ""))
            if "period_us" in m:
                period_ns[k] = int(round(float(m["period_us"]) * 1000.0))
        elif topic in evt_topics:
            events.append((evt_topics[topic], int(m.get("cycle", -1)), str(m.get("message", ""))))
    if not buses:
        raise ReplayError(f"{p}: no raw CAN topics /rover/{rid}/raw/can/<bus>; was it recorded "
                          f"with record_raw off?")
    missing = sorted(set(cfg.buses) - set(buses))
    if missing:
        raise ReplayError(f"{p}: the config has buses {sorted(cfg.buses)}, the log has raw frames "
                          f"of {sorted(buses)} only (missing: {missing})")
    cycles = max(max(br.rpdo) for br in buses.values())
    incomplete = _incomplete_cycles(cfg, buses)
    if incomplete:
        log.warning("%s: %d recorded cycle(s) lack a TPDO1 after their SYNC (first: %d); replay of "
                    "those is approximate", p, len(incomplete), incomplete[0])
    # (cycle, sequence) order; read_messages gives (log time, sequence) and log time is cycle-based
    events = [e for _i, e in sorted(enumerate(events), key=lambda ie: (ie[1][1], ie[0]))]
    return ReplayInput(log_path=p, cfg=cfg, scenario=scenario, clock=meta.get("clock", "fast"),
                       cycles=cycles, buses=buses, modes=modes, events=events,
                       period_ns=period_ns, config_replaced=config_path is not None, workdir=wd,
                       metadata=md, incomplete_cycles=incomplete)


def _incomplete_cycles(cfg: Any, buses: Mapping[str, _BusRecord]) -> list[int]:
    """Recorded cycles in which some node's TPDO1 did not arrive after that cycle's SYNC."""
    want = {name: {a.node for a in cfg.actuators if a.bus == name} for name in buses}
    out = set()
    for name, br in buses.items():
        for k, post in br.post.items():
            got = {cid - 0x180 for cid, _d in post if 0x180 < cid < 0x200}
            if not want.get(name, set()) <= got:
                out.add(k)
    return sorted(out)


# ----------------------------------------------------------------------------- the player
class RecordedDrivePlayer:
    """The drive side of all buses, played from a log (one thread per bus).

    Start-up: real :class:`drivers.drive.DriveNode` objects answer SDO, NMT, the enable sequence
    and send heartbeats; on SYNC they answer with the feedback of the recorded cycle 0 (CSP nodes
    report the position the daemon commanded in cycle 0, i.e. the last position it had read).
    Playback (after :meth:`begin_playback`): SYNC ``j`` is answered with the recorded rx frames of
    cycle ``j`` (after its SYNC) and then those found queued at the start of cycle ``j + 1``.

    SYNCs beyond the recorded cycles (the daemon's shutdown exchanges) are answered by the drive
    models, fed with the daemon's latest RPDO of each node; ``syncs_unmatched`` counts them.
    """

    def __init__(self, cfg: Any, buses: Mapping[str, _BusRecord], bus_factory: Callable[[str], Any]) -> None:
        from drivers.drive import DriveNode
        from rover_hil.config.drives import actuator_spec

        self.cfg = cfg
        self.records = buses
        self._stop = threading.Event()
        self._playback = threading.Event()
        self.syncs_unmatched = 0
        self._buses: dict[str, Any] = {}
        self._nodes: dict[str, dict[int, Any]] = {}
        self._fb0: dict[str, dict[int, Any]] = {}
        self._sync_no: dict[str, int] = {}
        self._last_rpdo: dict[str, dict[int, Any]] = {name: {} for name in cfg.buses}
        self._threads: list[threading.Thread] = []
        self._errors: list[str] = []
        for name in cfg.buses:
            acts = [a for a in cfg.actuators if a.bus == name]
            nodes = {}
            for a in acts:
                spec = actuator_spec(a)
                nodes[a.node] = DriveNode(spec, cfg.eds_path(a.mode), watchdog="off")
            self._nodes[name] = nodes
            self._fb0[name] = self._feedback0(name, {a.node: actuator_spec(a) for a in acts})
            self._buses[name] = bus_factory(name)
            self._sync_no[name] = 0

    def _feedback0(self, bus: str, specs: Mapping[int, Any]) -> dict[int, Any]:
        """Start-up feedback per node from the recorded cycle 0 (OUTPUT side units)."""
        from drivers import codec
        from drivers.drive import DriveFeedback

        rec = self.records[bus]
        pos: dict[int, int] = {}
        vel: dict[int, int] = {}
        tq: dict[int, int] = {}
        for cid, data in rec.pre.get(0, []) + rec.post.get(0, []):
            kind, node = codec.classify(cid)
            try:
                if kind is codec.FrameKind.TPDO1:
                    t1 = codec.decode_tpdo1(data)
                    pos[node], tq[node] = t1.position_counts, t1.torque_permille
                elif kind is codec.FrameKind.TPDO2:
                    vel[node] = codec.decode_tpdo2(data).velocity_counts_s
            except codec.FrameError:
                continue
        for node, data in rec.rpdo.get(0, {}).items():
            s = specs.get(node)
            if s is not None and s.mode == "csp":
                try:
                    pos[node] = codec.decode_rpdo1_csp(data).target_position_counts
                except codec.FrameError:
                    pass
        out = {}
        for node, s in specs.items():
            out[node] = DriveFeedback(position_rad=s.counts_to_rad(pos.get(node, 0)),
                                      velocity_rad_s=s.counts_s_to_rad_s(vel.get(node, 0)),
                                      torque_nm=s.permille_to_joint_torque_nm(tq.get(node, 0)))
        return out

    # --- control
    def start(self) -> None:
        for name in self._buses:
            th = threading.Thread(target=self._serve, args=(name,), name=f"rover_hil-replay-{name}",
                                  daemon=True)
            th.start()
            self._threads.append(th)

    def begin_playback(self) -> None:
        """Switch every bus to playback: call after ``Daemon.start()`` returned, before ``run()``.

        Queues the rx frames recorded before cycle 0's first tx (late answers of the start-up)."""
        for name, bus in self._buses.items():
            for cid, data in self.records[name].pre.get(0, []):
                bus.send_frame(cid, data)
        self._playback.set()

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(5.0)
        for bus in self._buses.values():
            try:
                bus.shutdown()
            except Exception as err:  # noqa: BLE001 - closing must go on for the other buses
                log.warning("player bus close failed: %s", err)

    @property
    def errors(self) -> list[str]:
        return list(self._errors)

    # --- the per-bus loop (I/O only)
    def _serve(self, name: str) -> None:
        from drivers import codec

        bus = self._buses[name]
        nodes = self._nodes[name]
        next_tick = 0
        try:
            for n in nodes.values():
                for m in n.boot(time.monotonic_ns()):
                    bus.send(m)
            while not self._stop.is_set():
                msg = bus.recv(0.002)
                t = time.monotonic_ns()
                playing = self._playback.is_set()
                if not playing and t >= next_tick:
                    next_tick = t + 2_000_000
                    for n in nodes.values():
                        for m in n.tick(t):
                            bus.send(m)
                if msg is None or msg.is_error_frame or msg.is_remote_frame:
                    continue
                kind, node = codec.classify(msg.arbitration_id)
                if kind in (codec.FrameKind.NMT, codec.FrameKind.SYNC, codec.FrameKind.HEARTBEAT):
                    if kind is codec.FrameKind.SYNC and playing:
                        self._play_sync(name)
                        continue
                    for n in nodes.values():
                        replies = n.handle(msg, t)
                        if not playing:
                            for m in replies:
                                bus.send(m)
                    if kind is codec.FrameKind.SYNC:
                        self._startup_answer(name, t)
                    continue
                target = nodes.get(node)
                if target is None:
                    continue
                if playing:  # kept for the live answers after the log (shutdown exchanges)
                    self._last_rpdo[name][node] = msg
                    continue
                for m in target.handle(msg, t):
                    bus.send(m)
        except Exception as err:  # noqa: BLE001 - reported with the result, never silent
            log.exception("replay player bus %s failed", name)
            self._errors.append(f"bus {name}: {err}")

    def _startup_answer(self, name: str, t_ns: int) -> None:
        """Start-up SYNC: TPDO1 + TPDO2 of every operational node with the cycle-0 feedback.

        TPDO2 goes out on *every* start-up SYNC (also for nodes mapped to every N-th): the master
        then expects the N-th-SYNC TPDO2 at a fixed place relative to run cycle 0 (4 for N = 5)
        whatever the length of the start-up, and re-learns the recorded phase from the first
        recorded TPDO2 of the playback, so no cycle waits for a TPDO2 the log does not have."""
        from drivers import codec

        bus = self._buses[name]
        fb = self._fb0[name]
        for nid, n in self._nodes[name].items():
            msgs = n.on_sync(fb[nid], t_ns)
            cob2 = n.get(0x1801, 1)
            if n.operational and not cob2 & 0x80000000 and all(m.arbitration_id != cob2 & 0x7FF for m in msgs):
                vel = n.spec.rad_s_to_counts_s(fb[nid].velocity_rad_s)
                bus.send_frame(cob2 & 0x7FF, codec.encode_tpdo2(vel, n.get(0x603F, 0), n.get(0x6061, 0)))
            for m in msgs:
                bus.send(m)

    def _play_sync(self, name: str) -> None:
        j = self._sync_no[name]
        self._sync_no[name] = j + 1
        rec = self.records[name]
        bus = self._buses[name]
        if j not in rec.post:  # past the log (the daemon's shutdown exchanges): answer live
            self.syncs_unmatched += 1
            t = time.monotonic_ns()
            fb = self._fb0[name]
            for nid, n in self._nodes[name].items():
                last = self._last_rpdo[name].pop(nid, None)
                if last is not None:
                    n.handle(last, t)
                for m in n.on_sync(fb[nid], t):
                    bus.send(m)
            return
        for cid, data in rec.post[j] + rec.pre.get(j + 1, []):
            bus.send_frame(cid, data)


# ----------------------------------------------------------------------------- running
@dataclass
class ReplayRun:
    """What one replay produced: the in-memory recording, the daemon's summary, wall time [s]."""

    recorder: MemoryRecorder
    summary: Any
    wall_s: float
    cycles: int
    player_errors: list[str]
    syncs_unmatched: int


def run_replay(inp: ReplayInput, *, transport: str = "virtual",
               progress: Callable[[int], None] | None = None, forward: Any | None = None) -> ReplayRun:
    """Run the daemon (``fast``) against the recorded drive answers of ``inp``.

    ``transport``: ``"virtual"`` (python-can virtual buses, run-unique channels) or
    ``"udp_multicast"`` (the config's own buses; only inside a loopback-only network namespace).
    ``progress(k)`` is called after every cycle ``k``; ``forward`` is an optional real recorder.
    """
    from drivers.bus import open_bus
    from rover_hil.config.drives import bus_spec, drive_bus_factory
    from rover_hil.daemon.loop import Daemon
    from rover_hil.sim.inproc import virtual_config

    if transport not in ("virtual", "udp_multicast"):
        raise ReplayError(f"transport={transport!r}: choose 'virtual' or 'udp_multicast'")
    cfg = inp.cfg.with_overrides({"safety.master_heartbeat_ms": REPLAY_MASTER_HEARTBEAT_MS})
    bcfg = virtual_config(cfg) if transport == "virtual" else cfg
    player = RecordedDrivePlayer(bcfg, inp.buses, lambda n: open_bus(bus_spec(n, bcfg.buses[n])))
    factory = drive_bus_factory(bcfg, heartbeat_timeout_ms=REPLAY_HEARTBEAT_TIMEOUT_MS,
                                receive_timeout_s=REPLAY_STARTUP_RECEIVE_TIMEOUT_S)

    period_source = None
    if inp.clock == "realtime" and inp.period_ns:
        table = dict(inp.period_ns)
        default = cfg.period_ns
        period_source = lambda k: table.get(k, default)  # noqa: E731
    rec = MemoryRecorder(forward=forward)
    daemon = Daemon(cfg, scenario=inp.scenario, clock="fast", bus_factory=factory, recorder=rec,
                    period_source=period_source)
    player.start()
    t0 = time.monotonic()
    try:
        daemon.start()
        player.begin_playback()
        summary = daemon.run(max_cycles=inp.cycles, progress=progress)
    finally:
        daemon.stop()
        player.stop()
        rec.close()
    wall = time.monotonic() - t0
    return ReplayRun(rec, summary, summary.wall_s if summary is not None else wall,
                     inp.cycles, player.errors, player.syncs_unmatched)


# ----------------------------------------------------------------------------- comparing
def _replayed_rpdos(run: ReplayRun, rover_id: str) -> dict[str, dict[int, dict[int, bytes]]]:
    from rover_hil.recorder.logtools import RAW_CAN_TOPIC_RE

    out: dict[str, dict[int, dict[int, bytes]]] = {}
    for topic, _lt, m in run.recorder.decoded():
        mt = RAW_CAN_TOPIC_RE.match(topic)
        if mt is None or mt.group(1) != rover_id:
            continue
        per = out.setdefault(mt.group(2), {})
        rp: dict[int, bytes] = {}
        for fr in m["frames"]:
            cid = int(fr["id"])
            if fr["dir"] == "tx" and _COB_RPDO1 < cid < _COB_RPDO1 + 0x80:
                rp[cid - _COB_RPDO1] = bytes.fromhex(fr["data"])
        per[int(m["cycle"])] = rp
    return out


def rpdo_stream(run: ReplayRun, rover_id: str = "lru") -> bytes:
    """The replay's RPDO1 frames as one byte string, ordered by (cycle, bus, node): for each
    frame ``<cycle u32><bus name>\\0<cob-id u16><dlc u8><data>``. Equal runs give equal bytes."""
    rp = _replayed_rpdos(run, rover_id)
    out = bytearray()
    cycles = sorted({k for per in rp.values() for k in per})
    for k in cycles:
        for bus in sorted(rp):
            for node, data in sorted(rp[bus].get(k, {}).items()):
                out += struct.pack("<I", k) + bus.encode() + b"\0"
                out += struct.pack("<HB", _COB_RPDO1 + node, len(data)) + data
    return bytes(out)


def _decode(mode: str, data: bytes) -> dict[str, int] | None:
    from drivers import codec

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
    divs: list[Divergence] = []
    tol = {"torque_permille": TORQUE_TOLERANCE_PERMILLE, "position_counts": POSITION_TOLERANCE_COUNTS,
           "controlword": 0}
    for bus in sorted(inp.buses):
        rec_bus = inp.buses[bus].rpdo
        rep_bus = replayed.get(bus, {})
        for k in sorted(rec_bus):
            rec_k = rec_bus[k]
            rep_k = rep_bus.get(k, {})
            for node in sorted(set(rec_k) | set(rep_k)):
                a = acts.get((bus, node))
                name = a.name if a is not None else "?"
                mode = a.mode if a is not None else "cst"
                if node not in rec_k or node not in rep_k:
                    divs.append(Divergence(k, "frame", "rpdo1", "present" if node in rec_k else "missing",
                                           "present" if node in rep_k else "missing", bus, node, name))
                    continue
                r, p = _decode(mode, rec_k[node]), _decode(mode, rep_k[node])
                if r is None or p is None:
                    if rec_k[node] != rep_k[node]:
                        divs.append(Divergence(k, "frame", "rpdo1", rec_k[node].hex(), rep_k[node].hex(),
                                               bus, node, name))
                    continue
                for fld, rv in r.items():
                    pv = p[fld]
                    ch = channels.setdefault(f"{bus}:{node} {name}.{fld}", ChannelSummary())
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
    cyc_topic = f"/rover/{rid}/tlm/cycle"
    evt = {f"/rover/{rid}/evt/{n}": n for n in COMPARED_EVENTS}
    for topic, _lt, m in run.recorder.decoded():
        if topic == cyc_topic:
            rep_modes[int(m["cycle"])] = str(m.get("mode", ""))
        elif topic in evt:
            rep_events.append((evt[topic], int(m.get("cycle", -1)), str(m.get("message", ""))))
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


def replay_log(log_path: str | Path, *, config_path: str | Path | None = None,
               transport: str = "virtual", progress: Callable[[int], None] | None = None,
               out_path: str | Path | None = None, inp: ReplayInput | None = None
               ) -> tuple[ReplayReport, ReplayRun]:
    """Load, replay and compare ``log_path``; ``out_path`` also writes the replay as MCAP.

    ``inp``: an already loaded :func:`load_replay_input` of the same log (its ``workdir`` is
    removed afterwards either way)."""
    import shutil

    if inp is None:
        inp = load_replay_input(log_path, config_path=config_path)
    forward = None
    try:
        if out_path is not None:
            from rover_hil.daemon.session import open_recorder

            forward = open_recorder(inp.cfg, Path(out_path), inp.scenario, "fast",
                                    inp.cfg.source_yaml)
        run = run_replay(inp, transport=transport, progress=progress, forward=forward)
        return compare(inp, run), run
    finally:
        shutil.rmtree(inp.workdir, ignore_errors=True)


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
