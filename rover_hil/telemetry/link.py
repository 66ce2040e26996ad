"""Zenoh telemetry: non-blocking publisher of cycle records and events, and the command inbox.

Keys (DESIGN.md §6, contract): ``rover/<id>/tlm/...`` telemetry, ``rover/<id>/evt/...`` events,
``rover/<id>/cmd/...`` commands. Payloads are JSON (``application/json``), the same JSON the
recorder writes to MCAP topic ``"/" + key``.

The publisher declares every publisher with ``CongestionControl.DROP``: a congested or absent
subscriber makes zenoh drop the sample instead of blocking ``put``, so the control loop never
waits. Zenoh does not report such drops to the caller; ``stats`` counts what this side can see:
``published``, ``decimated`` (cycles skipped by design), ``errors`` (``put`` raised) and the
command inbox counters.

Late joiners: the publisher declares a queryable on ``rover/<id>/**``. A ``get`` on
``rover/<id>/tlm/state`` answers the current state (:data:`STATE_SCHEMA`: the latest lifecycle
mode, the reasons ``safe`` is latched for, the last :data:`EVENT_HISTORY` events of every event
topic and the config summary); a ``get`` on any key this link published answers its latest
sample (so ``get rover/<id>/**`` returns the latest of each). The answer is built from immutable
copies the publishing threads replace whole (the queryable runs on zenoh's thread and never takes
a lock the loop holds, nor reads the loop's objects).

Defaults: peer mode, listen on ``tcp/127.0.0.1:7447``, multicast scouting off (so nothing leaves
the host unless endpoints say so). A zenoh JSON5 config file (``zenoh_config_path``) is the base
(e.g. for TLS / access control, which DESIGN.md requires before commands are enabled); the keyword
arguments then override ``mode``, ``listen/endpoints``, ``connect/endpoints`` and
``scouting/multicast/enabled``, except that ``None`` keeps the file's value.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, NamedTuple

import zenoh

from rover_hil.telemetry.schemas import (
    KINDS,
    LOG_LEVELS,
    SCHEMA_NAMES,
    TOPIC_SCHEMAS,
    TelemetryError,
    key,
    schema_name_of,
)

__all__ = ["TelemetryPublisher", "CommandInbox", "open_session", "MODES", "Command",
           "EVENT_HISTORY", "STATE_NAME", "STATE_SCHEMA", "SCHEMAS_NAME", "SCHEMAS_SCHEMA", "KEY_SCHEMAS",
           "all_schemas", "key_root", "schema_of"]

_log = logging.getLogger(__name__)

#: Valid zenoh session modes.
MODES: tuple[str, ...] = ("peer", "client", "router")

_JSON_SEPARATORS = (",", ":")

#: One received command: (key, payload bytes, attachment bytes or None, receive time [ns, unix]).
Command = tuple[str, bytes, "bytes | None", int, int]  # key, payload, attachment, recv ns, arrival


#: Events kept per event topic for late joiners (the ``events`` of ``rover/<id>/tlm/state``).
EVENT_HISTORY = 16

#: The late joiners' key is ``rover/<id>/tlm/<STATE_NAME>`` (answered by a queryable, never put).
STATE_NAME = "state"

_LOG_EVENT = {"type": "object", "description": "an event record (foxglove.Log fields + cycle)"}

#: JSON Schema of the answer on ``rover/<id>/tlm/state`` (title ``rover_hil.State``).
STATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "rover_hil.State",
    "description": "What a late joiner needs: the daemon's current mode, why it is safe, its recent "
                   "events and its config summary (answered by the telemetry link's queryable).",
    "type": "object",
    "properties": {
        "rover_id": {"type": "string", "description": "the <id> of the keys"},
        "stamp_ns": {"type": "integer", "description": "when the answer was built [ns, unix epoch]"},
        "mode": {"type": ["string", "null"],
                 "description": "lifecycle / safety mode of the latest published cycle record "
                                "(running, safe, ...); null before the first"},
        "cycle": {"type": ["integer", "null"], "description": "that record's cycle counter"},
        "t": {"type": ["number", "null"], "description": "that record's control time [s]"},
        "lifecycle": {"type": ["string", "null"],
                      "description": "message of the latest evt/lifecycle event"},
        "safety": {"anyOf": [_LOG_EVENT, {"type": "null"}],
                   "description": "the latest evt/safety event"},
        "reasons": {"type": "array", "items": {"type": "string"},
                    "description": "messages of the error / fatal evt/safety events since the "
                                   "latest info-level one (a fault reset): why safe is latched"},
        "events": {"type": "object", "additionalProperties": {"type": "array", "items": _LOG_EVENT},
                   "description": "event name -> its last EVENT_HISTORY events, oldest first"},
        "config": {"type": "object", "description": "config summary: the link's own settings "
                                                     "and what the daemon gave it"},
    },
    "required": ["rover_id", "stamp_ns", "mode", "cycle", "t", "lifecycle", "safety", "reasons",
                 "events", "config"],
    "additionalProperties": True,
}


#: The key that answers every JSON Schema the link's payloads follow: ``rover/<id>/tlm/<SCHEMAS_NAME>``.
SCHEMAS_NAME = "schemas"

#: The schema name of each key the link serves (the part after ``rover/<id>/``; ``evt/*``: every
#: event topic). Every sample and reply carries it in its encoding, ``application/json;<name>``;
#: ``rover/<id>/tlm/schemas`` answers the schemas themselves (:data:`SCHEMAS_SCHEMA`).
KEY_SCHEMAS: dict[str, str] = {
    **{k: TOPIC_SCHEMAS[k] for k in ("tlm/cycle", "tlm/transforms", "tlm/joint_states", "evt/*")},
    f"tlm/{STATE_NAME}": "rover_hil.State",
    f"tlm/{SCHEMAS_NAME}": "rover_hil.Schemas",
}

#: JSON Schema of the answer on ``rover/<id>/tlm/schemas`` (title ``rover_hil.Schemas``).
SCHEMAS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "rover_hil.Schemas",
    "description": "Every JSON Schema of the rover's zenoh payloads, so a client needs no source "
                   "checkout: which schema each key follows, the schemas by name, and the operator "
                   "commands' payload schemas.",
    "type": "object",
    "properties": {
        "keys": {"type": "object", "additionalProperties": {"type": "string"},
                 "description": "key (rover/<id>/..., evt/* for every event topic) -> schema name"},
        "schemas": {"type": "object", "additionalProperties": {"type": "object"},
                    "description": "schema name -> JSON Schema"},
        "commands": {"type": "object", "additionalProperties": {"type": "object"},
                     "description": "command name (rover/<id>/cmd/<name>) -> its payload's JSON Schema"},
    },
    "required": ["keys", "schemas", "commands"],
}


def schema_of(part: str) -> str | None:
    """The schema name of the key ``rover/<id>/<part>`` (:data:`KEY_SCHEMAS`), or None."""
    return schema_name_of(part, KEY_SCHEMAS)


def _encoding(part: str) -> zenoh.Encoding:
    """``application/json;<schema name>`` of the key ``rover/<id>/<part>`` (plain JSON if none)."""
    name = schema_of(part)
    return zenoh.Encoding.APPLICATION_JSON if name is None else zenoh.Encoding.APPLICATION_JSON.with_schema(name)


def all_schemas() -> dict[str, Any]:
    """The answer on ``rover/<id>/tlm/schemas`` (:data:`SCHEMAS_SCHEMA`): plain JSON values."""
    # (the command models need pydantic: imported on the first request only)
    from rover_hil.telemetry.commands import SCHEMAS as COMMAND_SCHEMAS

    named = {**SCHEMA_NAMES, "rover_hil.State": STATE_SCHEMA, "rover_hil.Schemas": SCHEMAS_SCHEMA}
    used = set(KEY_SCHEMAS.values())
    return {"keys": {f"rover/<id>/{k}": v for k, v in KEY_SCHEMAS.items()},
            "schemas": {n: named[n] for n in sorted(used)},
            "commands": {n: dict(sc) for n, sc in COMMAND_SCHEMAS.items()}}


def key_root(rover_id: str) -> str:
    """``rover/<id>/**``: every key of one rover (what the monitor waits for).

    Raises:
        TelemetryError: ``rover_id`` is not a valid key chunk.
    """
    return key(rover_id, "tlm").rpartition("/")[0] + "/**"


def open_session(
    *,
    mode: str = "peer",
    listen: Sequence[str] | None = (),
    connect: Sequence[str] | None = (),
    multicast_scouting: bool | None = False,
    zenoh_config_path: str | None = None,
) -> zenoh.Session:
    """Open a zenoh session (shared by the publisher and ``rover-hil monitor``).

    :param mode: one of :data:`MODES`.
    :param listen: endpoints to listen on (e.g. ``["tcp/127.0.0.1:7447"]``); ``()`` listens on
        none; ``None`` keeps the config file's (or zenoh's default) value.
    :param connect: endpoints to connect to; same conventions as ``listen``.
    :param multicast_scouting: enable UDP multicast scouting (off by default); ``None`` keeps the
        config file's value.
    :param zenoh_config_path: optional zenoh JSON5 config file used as the base.
    :raises TelemetryError: bad mode, bad endpoint, unreadable config file, or zenoh refuses to
        open (e.g. the listen port is taken).
    """
    if mode not in MODES:
        raise TelemetryError(f"zenoh mode {mode!r} is not valid: choose one of {', '.join(MODES)}")
    for name, eps in (("listen", listen), ("connect", connect)):
        if eps is None:
            continue
        if isinstance(eps, str):
            raise TelemetryError(f"{name} must be a sequence of endpoints, not the string {eps!r}")
        for ep in eps:
            if not isinstance(ep, str) or "/" not in ep:
                raise TelemetryError(
                    f"{name} endpoint {ep!r} is not valid: use '<proto>/<address>', "
                    "e.g. 'tcp/127.0.0.1:7447'"
                )
    try:
        conf = zenoh.Config.from_file(zenoh_config_path) if zenoh_config_path else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if multicast_scouting is not None:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        # nothing this process receives is larger than a command: zenoh drops bigger messages
        # before they are reassembled in memory
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_COMMAND_BYTES))
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        if "Address already in use" in str(exc):
            raise TelemetryError(
                f"telemetry.listen {', '.join(listen or ()) or '(from the zenoh config)'}: the address is in use (another rover-hil daemon "
                "or zenoh router on this host?); stop it, or give telemetry.listen a free port"
            ) from exc
        raise TelemetryError(
            f"cannot open zenoh session (mode={mode}, listen={listen}, connect={connect}, "
            f"config={zenoh_config_path}): {exc}"
        ) from exc


#: Arrival order of everything received on ``rover/<id>/cmd/**`` (commands and E-stops of every
#: subscriber of the process): orders a fault reset against an E-stop.
_ARRIVALS = itertools.count(1)

#: Command payloads longer than this are dropped on receipt, before they are copied or queued
#: (the validator's own limit is smaller; zenoh's link limit is set to the same in open_session).
MAX_COMMAND_BYTES = 65_536


class CommandInbox:
    """Bounded inbox of commands received on ``rover/<id>/cmd/**``.

    Zenoh's callback thread appends; the control loop calls :meth:`drain`. When full, the oldest
    command is discarded and counted in ``dropped`` (the newest is kept); a payload longer than
    ``max_payload_bytes`` is not even copied (``oversize``). Every item carries its arrival
    number. The inbox only transports bytes: parsing and authorisation are the daemon's. E-stops
    also come through their own :class:`EstopLatch`, which no flood of this inbox can starve.
    """

    def __init__(self, queue_size: int = 64, max_payload_bytes: int = MAX_COMMAND_BYTES) -> None:
        if int(queue_size) < 1:
            raise TelemetryError(f"queue_size={queue_size} is not valid: choose >= 1")
        self._size = int(queue_size)
        self._max_bytes = int(max_payload_bytes)
        self._items: collections.deque[Command] = collections.deque()
        self._lock = threading.Lock()
        self.received = 0
        self.dropped = 0
        self.oversize = 0
        self._subscriber: Any = None

    def put(self, key_str: str, payload: bytes, attachment: bytes | None, recv_ns: int,
            arrival: int | None = None) -> None:
        """Append one command (called from zenoh's thread; never blocks for long)."""
        n = next(_ARRIVALS) if arrival is None else arrival
        with self._lock:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append((key_str, payload, attachment, recv_ns, n))
            self.received += 1

    def drain(self) -> list[Command]:
        """All commands received since the last call, oldest first:
        ``(key, payload, attachment, recv_ns, arrival)``."""
        with self._lock:
            out = list(self._items)
            self._items.clear()
        return out

    def __len__(self) -> int:
        return len(self._items)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > self._max_bytes:
            with self._lock:
                self.oversize += 1
                self.received += 1
            return
        att = sample.attachment
        self.put(
            str(sample.key_expr),
            sample.payload.to_bytes(),
            att.to_bytes() if att is not None else None,
            time.time_ns(),
        )

    def close(self) -> None:
        """Undeclare the zenoh subscriber (idempotent)."""
        sub, self._subscriber = self._subscriber, None
        _undeclare(sub, "command subscriber")


class EstopLatch:
    """The E-stop's own path: a subscriber on ``rover/<id>/cmd/estop`` that latches on receipt.

    No queue, no parsing, no sequence or clock check: whatever arrives on the key is an E-stop,
    and no flood of other commands, queue limit or sequence number can drop or refuse it
    (DESIGN.md section 7). The daemon reads :attr:`arrival` (the arrival number of the latest E-stop,
    0 for none) once per cycle; ``count`` is how many arrived.
    """

    def __init__(self) -> None:
        self.arrival = 0
        self.count = 0
        self._subscriber: Any = None

    def trigger(self) -> int:
        """Latch an E-stop now (also what a received sample does); returns its arrival number."""
        self.arrival = next(_ARRIVALS)
        self.count += 1
        return self.arrival

    def _on_sample(self, sample: zenoh.Sample) -> None:
        del sample
        self.trigger()

    def close(self) -> None:
        """Undeclare the zenoh subscriber (idempotent)."""
        sub, self._subscriber = self._subscriber, None
        _undeclare(sub, "E-stop subscriber")


def _undeclare(sub: Any, what: str) -> None:
    """Undeclare a zenoh subscriber, if there is one; a zenoh error at shutdown is only logged."""
    if sub is None:
        return
    try:
        sub.undeclare()
    except zenoh.ZError as exc:
        _log.debug("%s undeclare: %s", what, exc)


class _Kept(NamedTuple):
    """What the link published, for late joiners: immutable, replaced whole under the writers'
    lock and read without any lock by the queryable."""

    latest: Mapping[str, bytes]  # key -> the last JSON payload :meth:`TelemetryPublisher.publish` put
    events: Mapping[str, tuple[bytes, ...]]  # event name -> its last payloads, oldest first
    reasons: tuple[str, ...]  # error / fatal evt/safety messages since the latest info-level one


def _loads(data: bytes | None) -> Any:
    """JSON of ``data``, or None (no data, or not JSON)."""
    if data is None:
        return None
    try:
        return json.loads(data)
    except ValueError:
        return None


class TelemetryPublisher:
    """Publish per-cycle records (decimated) and events to zenoh without ever blocking.

    :param rover_id: the ``<id>`` of the keys (default rover: ``"lru"``).
    :param mode: zenoh mode, one of :data:`MODES`.
    :param listen: endpoints to listen on (monitors connect there).
    :param connect: endpoints to connect to.
    :param multicast_scouting: zenoh multicast scouting (off by default; never on in tests).
    :param decimation: publish every ``decimation``-th cycle (``cycle % decimation == 0``), >= 1.
    :param zenoh_config_path: optional zenoh JSON5 config file (base for the options above).
    :param config_summary: plain JSON values describing the run (e.g. config hash, rate) that
        ``rover/<id>/tlm/state`` answers under ``config`` beside the link's own settings
        (:meth:`set_config_summary` replaces it later).
    :param event_history: events kept per event topic for late joiners, >= 1.
    """

    def __init__(
        self,
        rover_id: str,
        *,
        mode: str = "peer",
        listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
        connect: Sequence[str] = (),
        multicast_scouting: bool = False,
        decimation: int = 10,
        zenoh_config_path: str | None = None,
        config_summary: Mapping[str, Any] | None = None,
        event_history: int = EVENT_HISTORY,
    ) -> None:
        if int(decimation) < 1:
            raise TelemetryError(f"decimation={decimation} is not valid: choose an int >= 1")
        if int(event_history) < 1:
            raise TelemetryError(f"event_history={event_history} is not valid: choose an int >= 1")
        self.rover_id = rover_id
        self.decimation = int(decimation)
        self._cycle_key = key(rover_id, "tlm", "cycle")
        self._state_key = key(rover_id, "tlm", STATE_NAME)
        self._schemas_key = key(rover_id, "tlm", SCHEMAS_NAME)
        self._prefix = key_root(rover_id)[:-2]  # "rover/<id>/"
        self._event_history = int(event_history)
        self._own_config: dict[str, Any] = {
            "rover_id": rover_id, "zenoh_mode": mode, "listen": list(listen),
            "connect": list(connect), "decimation": self.decimation,
            "event_history": self._event_history}
        self._config: Mapping[str, Any] = dict(self._own_config)
        self.set_config_summary(config_summary or {})
        self._session = open_session(
            mode=mode,
            listen=listen,
            connect=connect,
            multicast_scouting=multicast_scouting,
            zenoh_config_path=zenoh_config_path,
        )
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()  # guards the publisher cache (publish() from any thread)
        self._inboxes: list[CommandInbox] = []
        self._latches: list[EstopLatch] = []
        self._closed = False
        self._published = 0
        self._decimated = 0
        self._errors = 0
        self._superseded = 0
        self._queries = 0
        # late joiners: what was published, replaced whole (copy on write), never changed in place
        self._kept = _Kept({}, {}, ())
        self._kept_cycle: bytes | None = None  # the latest cycle record put (set by the worker)
        self._kept_lock = threading.Lock()  # (between publishing threads only; readers take none)
        self._cycle_pub = self._publisher(self._cycle_key)
        # the latest cycle record waiting for the worker (encoding off the control loop's thread)
        self._latest: Any = None
        self._pending: dict[str, tuple[str, str, Any]] = {}  # key -> (kind, name, record) for the worker
        self._events: list[tuple[str, str, str, Any]] = []  # (key, kind, name, dict or bytes), in order
        self._latest_lock = threading.Lock()
        self._wake = threading.Event()
        self._worker = threading.Thread(target=self._serve_cycles, name="rover_hil-telemetry", daemon=True)
        self._worker.start()
        # the schemas' answer is constant: built now, before any loop runs (the command models
        # need pydantic; building them in a query would stall a running loop for ~0.15 s)
        self._schemas_answer = self._encode(all_schemas())
        self._queryable: Any = None
        try:
            self._queryable = self._session.declare_queryable(
                key_root(rover_id), self._on_query, complete=False)
        except zenoh.ZError as exc:  # (e.g. refused by the config's access control: no late joiners)
            _log.warning("telemetry: no state queryable on %s: %s", key_root(rover_id), exc)

    @property
    def session(self) -> zenoh.Session:
        """The underlying zenoh session (e.g. for extra subscribers)."""
        return self._session

    def _publisher(self, key_str: str) -> zenoh.Publisher:
        pub = self._publishers.get(key_str)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key_str)
                if pub is None:
                    pub = self._session.declare_publisher(
                        key_str,
                        encoding=_encoding(self._part(key_str)),
                        congestion_control=zenoh.CongestionControl.DROP,
                    )
                    self._publishers[key_str] = pub
        return pub

    def _part(self, key_str: str) -> str:
        """``tlm/cycle`` of ``rover/<id>/tlm/cycle``."""
        return key_str[len(self._prefix):]

    @staticmethod
    def _encode(record: Any) -> bytes:
        if isinstance(record, bytes):
            return record
        if hasattr(record, "to_json"):
            return bytes(record.to_json())
        return json.dumps(record, separators=_JSON_SEPARATORS).encode()

    def _put(self, pub: zenoh.Publisher, data: bytes) -> None:
        try:
            pub.put(data)
        except zenoh.ZError as exc:
            self._errors += 1
            if self._errors == 1 or self._errors % 1000 == 0:
                _log.warning("telemetry put failed (%d errors so far): %s", self._errors, exc)
            return
        self._published += 1

    def publish_cycle(self, cycle: int, record: Any) -> None:
        """Publish the cycle record on ``rover/<id>/tlm/cycle`` if ``cycle % decimation == 0``.

        ``record``: a record with ``to_json()`` (:class:`rover_hil.telemetry.records.CycleRecord`),
        a dict of plain JSON values or JSON ``bytes``. It is handed to the publisher's worker
        thread, which encodes and sends it; the caller never waits. A record the worker had not
        sent yet when the next one came is replaced by it (telemetry is the newest state) and
        counted as ``superseded``.
        """
        if self._closed:
            raise TelemetryError("telemetry publisher is closed: publish before close()")
        if cycle % self.decimation:
            self._decimated += 1
            return
        with self._latest_lock:
            if self._latest is not None:
                self._superseded += 1
            self._latest = record
        self._wake.set()

    def _serve_cycles(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            closing = self._closed  # read before taking the record: nothing published later
            with self._latest_lock:
                rec, self._latest = self._latest, None
                pending, self._pending = self._pending, {}
                events, self._events = self._events, []
            for key_str, kind, name, record in events:  # (in the order they were published)
                data = self._encode(record)
                self._keep(kind, name, key_str, record, data)
                self._put(self._publisher(key_str), data)
            if rec is not None:
                data = self._encode(rec)
                self._kept_cycle = data  # (one reference replaced: the queryable reads it as is)
                self._put(self._cycle_pub, data)
            for key_str, (kind, name, record) in pending.items():
                data = self._encode(record)
                self._keep(kind, name, key_str, record, data)
                self._put(self._publisher(key_str), data)
            if closing:
                return

    def publish(self, kind_and_name: str, record: Any) -> None:
        """Publish one record on ``rover/<id>/<kind_and_name>`` (e.g. ``"evt/safety"``,
        ``"tlm/status"``); ``kind`` is one of :data:`rover_hil.telemetry.schemas.KINDS`. Not decimated.

        The worker thread encodes and sends it, like the cycle record, so the control loop never
        builds JSON: ``record`` is a dict of plain JSON values or JSON ``bytes`` (events: all of
        them, in the order published), or a record with ``to_json()``
        (:mod:`rover_hil.telemetry.records`: the transforms, the joint states), of which one not
        sent yet when the next one for the same key came is replaced by it (``superseded``).
        """
        if self._closed:
            raise TelemetryError("telemetry publisher is closed: publish before close()")
        kind, _, rest = kind_and_name.partition("/")
        if kind not in KINDS or not rest:
            raise TelemetryError(
                f"{kind_and_name!r} is not valid: use '<kind>/<name>' with kind one of "
                f"{', '.join(KINDS)}, e.g. 'evt/safety'"
            )
        key_str = key(self.rover_id, kind, *rest.split("/"))
        with self._latest_lock:
            if hasattr(record, "to_json"):
                if key_str in self._pending:
                    self._superseded += 1
                self._pending[key_str] = (kind, rest, record)
            else:
                self._events.append((key_str, kind, rest, record))
        self._wake.set()

    def _keep(self, kind: str, name: str, key_str: str, record: Any, data: bytes) -> None:
        """Remember a published record for late joiners (a new :class:`_Kept`, replaced whole)."""
        level: Any = None
        message = ""
        if kind == "evt" and name == "safety":
            rec = record if isinstance(record, dict) else _loads(data)
            if isinstance(rec, dict):
                level, message = rec.get("level"), str(rec.get("message", ""))
        with self._kept_lock:
            old = self._kept
            events, reasons = old.events, old.reasons
            if kind == "evt":
                events = {**events, name: (*events.get(name, ()), data)[-self._event_history:]}
            if isinstance(level, int) and level >= LOG_LEVELS["error"]:
                reasons = (*reasons, message)[-self._event_history:]
            elif level == LOG_LEVELS["info"]:  # a fault reset: safe is left
                reasons = ()
            self._kept = _Kept({**old.latest, key_str: data}, events, reasons)

    def set_config_summary(self, summary: Mapping[str, Any]) -> None:
        """Replace the run's part of the config summary late joiners get (plain JSON values;
        the link's own settings stay).

        Raises:
            TelemetryError: a value is not plain JSON.
        """
        try:
            json.dumps(dict(summary), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise TelemetryError(f"config_summary is not valid: plain JSON values only ({exc})") from exc
        self._config = {**self._own_config, **summary}

    def state(self) -> dict[str, Any]:
        """The answer on ``rover/<id>/tlm/state`` now (:data:`STATE_SCHEMA`; plain JSON values).

        Built from the immutable copies only (safe from any thread, takes no lock).
        """
        kept, cycle = self._kept, self._kept_cycle
        rec = _loads(cycle)
        rec = rec if isinstance(rec, dict) else {}
        events = {n: [e for e in map(_loads, bs) if isinstance(e, dict)] for n, bs in kept.events.items()}
        safety, lifecycle = events.get("safety", []), events.get("lifecycle", [])
        return {
            "rover_id": self.rover_id, "stamp_ns": time.time_ns(), "mode": rec.get("mode"),
            "cycle": rec.get("cycle"), "t": rec.get("t"),
            "lifecycle": str(lifecycle[-1].get("message", "")) if lifecycle else None,
            "safety": safety[-1] if safety else None, "reasons": list(kept.reasons),
            "events": events, "config": dict(self._config),
        }

    def _on_query(self, query: zenoh.Query) -> None:
        """Answer a ``get`` on ``rover/<id>/**`` (zenoh's thread): the state, and the latest sample
        of every published key the query's key expression intersects."""
        try:
            with query:
                ke = query.key_expr
                kept, cycle = self._kept, self._kept_cycle
                answers: list[tuple[str, bytes]] = []
                if ke.intersects(self._state_key):
                    answers.append((self._state_key, self._encode(self.state())))
                if ke.intersects(self._schemas_key):
                    answers.append((self._schemas_key, self._schemas_answer))
                if cycle is not None and ke.intersects(self._cycle_key):
                    answers.append((self._cycle_key, cycle))
                answers += [(k, d) for k, d in kept.latest.items() if ke.intersects(k)]
                for k, d in answers:
                    query.reply(k, d, encoding=_encoding(self._part(k)))
                self._queries += 1
        except zenoh.ZError as exc:  # (a querier gone meanwhile: nothing to answer)
            _log.debug("telemetry query: %s", exc)

    def subscribe_estop(self) -> EstopLatch:
        """Subscribe to ``rover/<id>/cmd/estop`` on its own path (:class:`EstopLatch`)."""
        if self._closed:
            raise TelemetryError("telemetry publisher is closed: subscribe before close()")
        latch = EstopLatch()
        latch._subscriber = self._session.declare_subscriber(key(self.rover_id, "cmd", "estop"),
                                                             latch._on_sample)
        self._latches.append(latch)
        return latch

    def subscribe_commands(self, queue_size: int = 64) -> CommandInbox:
        """Subscribe to ``rover/<id>/cmd/**``; the returned inbox collects what arrives.

        Commands must be enabled by configuration and authenticated at the session level
        (zenoh config file); this method only transports them.
        """
        if self._closed:
            raise TelemetryError("telemetry publisher is closed: subscribe before close()")
        inbox = CommandInbox(queue_size)
        inbox._subscriber = self._session.declare_subscriber(
            key(self.rover_id, "cmd") + "/**", inbox._on_sample
        )
        self._inboxes.append(inbox)
        return inbox

    @property
    def stats(self) -> dict[str, int]:
        """Counters: ``published``, ``decimated``, ``superseded`` (cycle records replaced by a
        newer one before the worker sent them), ``errors``, ``commands_received``,
        ``commands_dropped`` (inbox overflow), ``queries_answered`` (late joiners' ``get``)."""
        return {
            "published": self._published,
            "queries_answered": self._queries,
            "decimated": self._decimated,
            "superseded": self._superseded,
            "errors": self._errors,
            "commands_received": sum(i.received for i in self._inboxes),
            "commands_dropped": sum(i.dropped for i in self._inboxes),
            "commands_oversize": sum(i.oversize for i in self._inboxes),
            "estops_received": sum(x.count for x in self._latches),
        }

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._worker.join(2.0)
        qbl, self._queryable = self._queryable, None
        _undeclare(qbl, "state queryable")
        for inbox in self._inboxes:
            inbox.close()
        for latch in self._latches:
            latch.close()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError as exc:
                _log.debug("publisher undeclare: %s", exc)
        self._publishers.clear()
        try:
            self._session.close()
        except zenoh.ZError as exc:
            _log.debug("zenoh session close: %s", exc)

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
