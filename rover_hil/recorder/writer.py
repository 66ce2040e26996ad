"""MCAP recorder: its own writer thread behind a bounded queue, so the control loop never blocks.

* :meth:`Recorder.record` serializes the message in the caller (``json.dumps`` with compact
  separators; the caller converts numpy arrays with ``.tolist()`` first, or passes ``bytes`` it has
  already encoded as JSON) and puts it into a bounded queue without waiting. A full queue drops the
  message and counts it (``stats.dropped``); ``record`` then returns ``False``.
* The writer thread owns the :class:`mcap.writer.Writer`. It closes a chunk when its uncompressed
  size reaches ``chunk_size_bytes`` or when it holds more than ``max_chunk_duration_ns`` of data
  (by message log time or by wall time, whichever first; also when the loop is idle), and flushes
  the file after every chunk. A killed process therefore loses at most ``max_chunk_duration_ns``
  (0.5 s by default, DESIGN.md: <= 1 s) plus the queue; ``rover_hil.recorder.logtools.recover`` turns such a
  file into a complete indexed one.
* Disk errors (``OSError``, e.g. disk full) in the writer thread are counted in
  ``stats.write_errors``; the recorder then stops writing (later messages count as dropped), the
  loop is unaffected.
* Metadata and attachments (config YAML, URDF, EDS) are written first, so they survive a crash.
  On :meth:`Recorder.close` the recorder adds a ``rover_hil.recorder`` metadata record with its
  final statistics, then the summary and index.

All messages use ``message_encoding="json"`` and JSON Schema (``schema_encoding="jsonschema"``),
which Foxglove and the official ``mcap`` tools read.
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from mcap.writer import CompressionType, Writer

from rover_hil.telemetry import schemas as S
from rover_hil.telemetry.schemas import TelemetryError

__all__ = [
    "Recorder",
    "RecorderError",
    "RecorderStats",
    "COMPRESSIONS",
    "STATS_METADATA_NAME",
    "register_rover_topics",
]

_log = logging.getLogger(__name__)

#: Valid ``compression`` choices (mcap's python writer supports these three).
COMPRESSIONS: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

#: Name of the metadata record holding the recorder's final statistics (written on close).
STATS_METADATA_NAME = "rover_hil.recorder"

#: MCAP header profile (empty: no ROS profile; JSON messages).
PROFILE = ""

# Bytes of MCAP framing per message record in a chunk (opcode 1, length 8, channel 2, seq 4,
# log_time 8, publish_time 8) - used to estimate the uncompressed chunk size.
_MESSAGE_OVERHEAD_BYTES = 31

_JSON_SEPARATORS = (",", ":")

_STOP = object()


class RecorderError(TelemetryError):
    """Misuse of the recorder (unregistered topic, bad argument, recording after close)."""


@dataclass(frozen=True)
class RecorderStats:
    """Counters of a recorder. ``recorded``: messages accepted into the queue; ``written``:
    messages handed to the MCAP writer; ``dropped``: messages lost (queue full, or after a write
    error); ``bytes``: payload bytes written; ``write_errors``: disk errors seen by the writer
    thread; ``chunks``: chunks closed; ``queue_high_water``: largest queue length seen."""

    recorded: int = 0
    written: int = 0
    dropped: int = 0
    bytes: int = 0
    write_errors: int = 0
    chunks: int = 0
    queue_high_water: int = 0

    def as_metadata(self) -> dict[str, str]:
        """The statistics as MCAP metadata (string values)."""
        return {k: str(v) for k, v in asdict(self).items()}


class Recorder:
    """Record JSON messages to an MCAP file from a real-time loop without blocking it.

    :param path: output ``.mcap`` file (created/truncated; its directory must exist).
    :param metadata: MCAP metadata records, name -> {key: value} (strings), e.g.
        ``{"rover_hil": {"rover_id": "lru", "version": "0.1.0"}, "config": {"yaml": ...}}``.
    :param attachments: name -> bytes (config YAML, URDF, EDS files), stored as MCAP attachments.
    :param chunk_size_bytes: close a chunk when its uncompressed size reaches this [bytes].
    :param max_chunk_duration_ns: close a chunk when it spans more than this [ns] of log time,
        or when its first message is older than this in wall time [ns]; must be in (0, 1 s].
    :param queue_size: capacity of the queue between ``record`` and the writer thread [messages].
    :param compression: one of :data:`COMPRESSIONS` (``"zstd"``, ``"lz4"``, ``"none"``).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        chunk_size_bytes: int = 65536,
        max_chunk_duration_ns: int = 500_000_000,
        queue_size: int = 4096,
        compression: str = "zstd",
    ) -> None:
        if compression not in COMPRESSIONS:
            raise RecorderError(
                f"compression {compression!r} is not valid: choose one of {', '.join(COMPRESSIONS)}"
            )
        if not 0 < int(max_chunk_duration_ns) <= 1_000_000_000:
            raise RecorderError(
                f"max_chunk_duration_ns={max_chunk_duration_ns} is not valid: choose 1..1e9 ns"
            )
        if int(chunk_size_bytes) < 1024:
            raise RecorderError(f"chunk_size_bytes={chunk_size_bytes} is not valid: choose >= 1024")
        if int(queue_size) < 1:
            raise RecorderError(f"queue_size={queue_size} is not valid: choose >= 1")
        self.path = Path(path)
        self._chunk_size_bytes = int(chunk_size_bytes)
        self._max_chunk_ns = int(max_chunk_duration_ns)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=int(queue_size))
        self._lock = threading.Lock()  # guards the mcap writer (writer thread vs register/close)
        self._topic_schema: dict[str, str] = {}  # caller side: topic -> schema name
        self._pending: collections.deque[tuple[str, str, bytes]] = collections.deque()
        self._pending_metadata: collections.deque[tuple[str, dict[str, str]]] = collections.deque()
        self._channels: dict[str, int] = {}  # writer side: topic -> MCAP channel id
        self._count_lock = threading.Lock()  # record() may be called from several threads
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._closed = False
        self._late_metadata: dict[str, dict[str, str]] = {}
        self._failed = False
        # counters (ints updated by one thread each; read as a snapshot by `stats`)
        self._recorded = 0
        self._dropped_caller = 0
        self._dropped_writer = 0
        self._written = 0
        self._bytes = 0
        self._write_errors = 0
        self._chunks = 0
        self._high_water = 0
        # current chunk bookkeeping (writer thread only)
        self._chunk_bytes = 0
        self._chunk_first_log_ns: int | None = None
        self._chunk_first_wall_ns = 0

        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RecorderError(f"cannot open {self.path} for writing: {exc}") from exc
        # The mcap writer may never grow chunks on its own: we close them (size and time).
        self._writer = Writer(
            self._file,
            chunk_size=1 << 62,
            compression=COMPRESSIONS[compression],
            enable_crcs=True,
            enable_data_crcs=True,  # (the data-section CRC at DataEnd, checked by reading.py)
        )
        now_ns = time.time_ns()
        self._guarded(self._writer.start, PROFILE, "rover_hil")
        for name, data in (metadata or {}).items():
            self._guarded(self._writer.add_metadata, name, {str(k): str(v) for k, v in data.items()})
        for name, blob in (attachments or {}).items():
            self._guarded(
                self._writer.add_attachment, now_ns, now_ns, name, _media_type(name), bytes(blob)
            )
        self._guarded(self._file.flush)
        self._thread = threading.Thread(target=self._run, name="rover_hil-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ caller side
    def register(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> None:
        """Declare ``topic`` with a JSON Schema named ``schema_name`` (e.g. ``"rover_hil.Cycle"``).

        Never blocks on the disk (the writer thread writes the schema and channel records before
        the topic's first message), so it may be called from the loop, e.g. for an event topic
        on first use. Registering a topic again with the same schema name is a no-op; another
        name raises.
        """
        if self._closed:
            raise RecorderError("recorder is closed: register() before close()")
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise RecorderError(f"topic {topic!r} is not valid: use an MCAP topic such as "
                                "'/rover/lru/tlm/cycle' (see rover_hil.telemetry.schemas.topic)")
        with self._count_lock:
            known = self._topic_schema.get(topic)
            if known is not None:
                if known != schema_name:
                    raise RecorderError(
                        f"topic {topic!r} is already registered with schema {known!r}, "
                        f"not {schema_name!r}"
                    )
                return
            data = json.dumps(schema, separators=_JSON_SEPARATORS).encode()
            self._pending.append((topic, schema_name, data))
            self._topic_schema[topic] = schema_name

    def record(self, topic: str, log_time_ns: int, message: Any) -> bool:
        """Queue one message; never blocks, never encodes. Returns ``False`` if it was dropped.

        :param topic: a topic given to :meth:`register` before (else :class:`RecorderError`).
        :param log_time_ns: log time [ns] (unix epoch by convention: ``time.time_ns()``). Use
            one clock for all topics: chunks close when their log times span
            ``max_chunk_duration_ns``, so mixed clocks give tiny chunks.
        :param message: a record with ``to_json() -> bytes`` (:mod:`rover_hil.telemetry.records`),
            encoded later by the writer thread (the caller must not change it afterwards); a
            dict of plain JSON values, encoded here (NaN/inf are written as ``NaN``/``Infinity``;
            a value JSON cannot encode raises ``TypeError``); or ``bytes`` already JSON.
        """
        return self.record_many(((topic, log_time_ns, message),))

    def record_many(self, items: Any) -> bool:
        """Queue several ``(topic, log_time_ns, message)`` at once (one wake-up of the writer
        thread, e.g. everything one control cycle produced); ``False`` if they were dropped."""
        batch = tuple((t, lt, json.dumps(m, separators=_JSON_SEPARATORS).encode() if isinstance(m, dict) else m)
                      for t, lt, m in items)
        for topic, _t, _m in batch:
            if topic not in self._topic_schema:
                raise RecorderError(
                    f"topic {topic!r} is not registered: registered topics are "
                    f"{', '.join(sorted(self._topic_schema)) or '(none)'}"
                )
        if self._closed:
            raise RecorderError("recorder is closed: record() before close()")
        with self._count_lock:
            if self._failed:
                self._dropped_caller += len(batch)
                return False
            try:
                self._queue.put_nowait(batch)
            except queue.Full:
                self._dropped_caller += len(batch)
                return False
            self._recorded += len(batch)
        return True

    @property
    def stats(self) -> RecorderStats:
        """A snapshot of the counters (see :class:`RecorderStats`)."""
        return RecorderStats(
            recorded=self._recorded,
            written=self._written,
            dropped=self._dropped_caller + self._dropped_writer,
            bytes=self._bytes,
            write_errors=self._write_errors,
            chunks=self._chunks,
            queue_high_water=self._high_water,
        )

    @property
    def topics(self) -> tuple[str, ...]:
        """Registered topics."""
        return tuple(self._topic_schema)

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record written now, by the writer thread before the next messages (e.g.
        the log's time origin, known at the start), so it survives a crash; never blocks."""
        if self._closed:
            raise RecorderError(f"write_metadata({name!r}): the recorder is closed")
        with self._count_lock:
            self._pending_metadata.append((str(name), {str(k): str(v) for k, v in data.items()}))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record written on :meth:`close` (e.g. the run's outcome, known only at the
        end); a later one of the same name replaces it."""
        if self._closed:
            raise RecorderError(f"add_metadata({name!r}): the recorder is closed")
        self._late_metadata[str(name)] = {str(k): str(v) for k, v in data.items()}

    def close(self) -> None:
        """Drain the queue, write the statistics metadata, summary and index; idempotent."""
        if self._closed:
            return
        self._closed = True
        while self._thread.is_alive():  # the writer thread drains the queue, then stops
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join()
        with self._lock:
            self._apply_pending()
            self._guarded_locked(self._writer.flush)
            self._chunks_from_flush()
            for name, data in self._late_metadata.items():
                self._guarded_locked(self._writer.add_metadata, name, data)
            self._guarded_locked(
                self._writer.add_metadata, STATS_METADATA_NAME, self.stats.as_metadata()
            )
            self._guarded_locked(self._writer.finish)
        try:
            self._file.close()
        except OSError as exc:
            self._write_errors += 1
            _log.error("recorder: closing %s failed: %s", self.path, exc)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        try:
            self._run_loop()
        except Exception:  # noqa: BLE001 - a writer bug must not hang close() or the loop
            _log.exception("recorder: writer thread failed, recording stops")
            self._failed = True
            while True:  # keep draining so that close() can finish; count what is lost
                item = self._queue.get()
                if item is _STOP:
                    return
                self._dropped_writer += len(item)

    def _run_loop(self) -> None:
        q = self._queue
        max_ns = self._max_chunk_ns
        timeout_s = max_ns / 4e9
        while True:
            try:
                item = q.get(timeout=timeout_s)
            except queue.Empty:
                item = None
            qlen = q.qsize() + (1 if item is not None else 0)
            if qlen > self._high_water:
                self._high_water = qlen
            if item is _STOP:
                return
            encoded = [] if item is None else [(topic, t, _encode(m)) for topic, t, m in item]
            with self._lock:
                self._apply_pending()
                for one in encoded:
                    self._write_one(*one)
                self._maybe_close_chunk()

    def _apply_pending(self) -> None:
        while self._pending_metadata:
            self._guarded_locked(self._writer.add_metadata, *self._pending_metadata.popleft())
        while self._pending:
            topic, schema_name, data = self._pending.popleft()
            if schema_name not in self._schemas:
                sid = self._guarded_locked(self._writer.register_schema, schema_name,
                                           "jsonschema", data)
                self._schemas[schema_name] = sid if sid is not None else 0
            cid = self._guarded_locked(
                self._writer.register_channel, topic, "json", self._schemas[schema_name]
            )
            self._channels[topic] = cid if cid is not None else 0
            self._sequence[self._channels[topic]] = 0

    def _write_one(self, topic: str, log_time_ns: int, data: bytes) -> None:
        if self._failed:
            self._dropped_writer += 1
            return
        channel_id = self._channels[topic]
        seq = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = seq + 1
        self._guarded_locked(
            self._writer.add_message, channel_id, log_time_ns, data, log_time_ns, seq
        )
        if self._failed:
            self._dropped_writer += 1
            return
        self._written += 1
        self._bytes += len(data)
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD_BYTES
        if self._chunk_first_log_ns is None:
            self._chunk_first_log_ns = log_time_ns
            self._chunk_first_wall_ns = time.monotonic_ns()
            self._chunk_min_log_ns = log_time_ns
            self._chunk_max_log_ns = log_time_ns
        else:
            if log_time_ns < self._chunk_min_log_ns:
                self._chunk_min_log_ns = log_time_ns
            if log_time_ns > self._chunk_max_log_ns:
                self._chunk_max_log_ns = log_time_ns

    def _maybe_close_chunk(self) -> None:
        if self._chunk_first_log_ns is None or self._failed:
            return
        if (
            self._chunk_bytes >= self._chunk_size_bytes
            or self._chunk_max_log_ns - self._chunk_min_log_ns >= self._max_chunk_ns
            or time.monotonic_ns() - self._chunk_first_wall_ns >= self._max_chunk_ns
        ):
            self._guarded_locked(self._writer.flush)  # finalizes the chunk and flushes the file
            self._chunks_from_flush()

    def _chunks_from_flush(self) -> None:
        if self._chunk_first_log_ns is not None:
            self._chunks += 1
        self._chunk_bytes = 0
        self._chunk_first_log_ns = None

    # ------------------------------------------------------------------ helpers
    def _guarded(self, fn: Any, *args: Any) -> Any:
        with self._lock:
            return self._guarded_locked(fn, *args)

    def _guarded_locked(self, fn: Any, *args: Any) -> Any:
        if self._failed:
            return None
        try:
            return fn(*args)
        except OSError as exc:
            self._write_errors += 1
            self._failed = True
            _log.error("recorder: writing %s failed, recording stops: %s", self.path, exc)
            return None


def _encode(message: Any) -> bytes:
    """JSON bytes of a message (writer thread): bytes as they are, records by ``to_json``."""
    if isinstance(message, (bytes, bytearray)):
        return bytes(message)
    to_json = getattr(message, "to_json", None)
    if to_json is not None:
        return to_json()
    return json.dumps(message, separators=_JSON_SEPARATORS).encode()


def _media_type(name: str) -> str:
    lower = name.lower()
    if lower.endswith((".yaml", ".yml")):
        return "application/yaml"
    if lower.endswith((".urdf", ".xml", ".xacro")):
        return "application/xml"
    if lower.endswith(".json"):
        return "application/json"
    if lower.endswith((".eds", ".dcf", ".ini", ".txt")):
        return "text/plain"
    return "application/octet-stream"


def register_rover_topics(
    recorder: Any,
    rover_id: str,
    *,
    buses: Sequence[str] = ("wheels", "arm"),
    truth: bool = False,
    events: Sequence[str] = ("safety",),
    transforms: bool = True,
    joint_states: bool = True,
    robot_description: bool = True,
) -> dict[str, str]:
    """Register the DESIGN.md §6 topics of one rover on ``recorder`` (anything with
    ``register(topic, schema_name, schema)``: :class:`Recorder`, the in-memory recorder) and return
    them by role. The daemon's own registration is this function (``CycleOutput.register``).

    Roles: ``"cycle"``, ``"truth"`` (if ``truth``), ``"raw/<bus>"`` per bus, ``"evt/<name>"`` per
    event name, ``"transforms"`` (``/rover/<id>/tlm/transforms``, foxglove.FrameTransforms),
    ``"joint_states"`` (``/rover/<id>/tlm/joint_states``, foxglove.JointStates) and
    ``"robot_description"`` (``/rover/<id>/tlm/robot_description``, std_msgs/String: the URDF
    for Foxglove's URDF layer).
    """
    def reg(role: str, part: str) -> None:
        name = S.schema_name_of(part)
        if name is None:  # pragma: no cover - every part below is in the table
            raise RecorderError(f"no schema for rover topic part {part!r}")
        topics[role] = S.topic(rover_id, *part.split("/"))
        recorder.register(topics[role], name, S.SCHEMA_NAMES[name])

    topics: dict[str, str] = {}
    reg("cycle", "tlm/cycle")
    if truth:
        reg("truth", "sim/truth")
    for bus in buses:
        reg(f"raw/{bus}", f"raw/can/{bus}")
    for name in events:
        reg(f"evt/{name}", f"evt/{name}")
    if transforms:
        reg("transforms", "tlm/transforms")
    if joint_states:
        reg("joint_states", "tlm/joint_states")
    if robot_description:
        reg("robot_description", "tlm/robot_description")
    return topics
