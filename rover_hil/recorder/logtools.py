"""Log tools behind ``rover-hil log ...``: info, recover, export (candump, CSV), read.

No click here: the CLI calls these functions and prints their results. Every byte of a log is
read through :mod:`rover_hil.recorder.reading` (bounded, checked; a lying chunk is a damaged file).

* :func:`info` summarises a log (complete or damaged): topics and counts, duration, metadata,
  gaps in the ``cycle`` counter, the recorder's drop counters, and whether (and where) the file
  is damaged.
* :func:`recover` copies every complete record of a (possibly truncated) MCAP file - header,
  metadata, attachments, schemas, channels and every message of every complete, CRC-valid chunk -
  into a new complete, indexed file (one output chunk per input chunk).
* :func:`export_candump` writes the raw CAN topics ``/rover/<id>/raw/can/<bus>`` in the
  ``candump -l`` text format that can-utils' ``canplayer`` replays.
* :func:`export_csv` writes the cycle topic as CSV with arrays flattened (``u_0..u_9``).
* :func:`read_messages` yields decoded JSON messages of a log in log-time order.

Every file written is written atomically, and never over the source log or any other MCAP log
(:class:`LogUsageError`). Expected outcomes are values (:class:`RecoverReport.status`,
:attr:`LogInfo.complete`); misuse (missing file, not an MCAP file, no such topic) raises
:class:`LogError`, a corrupt log where a whole one is needed :class:`DamagedLogError`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.records import Header, Message
from mcap.writer import CompressionType, Writer

from rover_hil.fileio import atomic_open
from rover_hil.recorder.reading import (
    MAGIC,
    DamagedLogError,
    LogError,
    LogIndex,
    LogUsageError,
    ScanState,
    check_log_file,
    describe_damage,
    iter_log_messages,
    open_log,
    scan_messages,
    scan_records,
)
from rover_hil.recorder.writer import STATS_METADATA_NAME
from rover_hil.telemetry.schemas import CYCLE_FIELDS, flatten_record

__all__ = [
    "LogError",
    "LogUsageError",
    "DamagedLogError",
    "LogInfo",
    "CycleGap",
    "RecoverReport",
    "info",
    "recover",
    "export_candump",
    "export_csv",
    "read_messages",
    "format_candump_line",
    "RAW_CAN_TOPIC_RE",
    "CYCLE_TOPIC_RE",
]

_log = logging.getLogger(__name__)

#: MCAP topic of raw CAN frames; group 1 is the rover id, group 2 the bus name.
RAW_CAN_TOPIC_RE = re.compile(r"^/rover/([^/]+)/raw/can/([^/]+)$")
#: MCAP topic of the cycle record; group 1 is the rover id.
CYCLE_TOPIC_RE = re.compile(r"^/rover/([^/]+)/tlm/cycle$")
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")  # a name that may become part of a file name


# ----------------------------------------------------------------------------- outputs
def _check_output(src: Path, out: Path, tool: str, *, may_replace_log: bool = False,
                  hint: str = "remove it or give another output path") -> None:
    """Refuse (:class:`LogUsageError`) to write ``out`` if it is the source log ``src`` itself
    (same path, a symbolic or a hard link), or any other existing MCAP log unless
    ``may_replace_log`` (``hint``: what the user can do then)."""
    if not out.exists():
        return
    if os.path.samefile(src, out):
        how = ("the same path" if os.path.abspath(out) == os.path.abspath(src) else
               "a symbolic link to it" if out.resolve() == src.resolve() else "a hard link to it")
        raise LogUsageError(f"{tool}: the output {out} is the log {src} itself ({how}); the "
                            "output must differ from the log: give another path")
    if not may_replace_log and out.is_file() and _is_mcap(out):
        raise LogUsageError(f"{tool}: the output {out} is an existing MCAP log and is not "
                            f"overwritten; {hint}")


def _is_mcap(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(MAGIC)) == MAGIC


# ----------------------------------------------------------------------------- info
@dataclass(frozen=True)
class CycleGap:
    """Missing cycles in the cycle topic: ``after`` is the last cycle seen before the gap,
    ``missing`` how many cycle numbers are absent."""

    after: int
    missing: int


@dataclass
class LogInfo:
    """Summary of a log. Times are log times [ns]; ``duration_s`` [s].

    ``complete``: the file is whole (DataEnd, footer, closing magic); otherwise ``stop_reason``
    says what stopped the read and where, ``corrupt`` whether that was a corrupt record (else
    a truncation), and the counts cover the first ``readable_bytes`` of ``file_bytes`` only.
    """

    path: Path
    complete: bool
    topics: dict[str, int]
    schemas: dict[str, str]  # topic -> schema name
    message_count: int
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, int]  # name -> size [bytes]
    chunks: int
    cycle_topic: str | None
    cycles: int
    cycle_gaps: list[CycleGap]
    cycles_missing: int
    recorder_stats: dict[str, str]  # from the rover_hil.recorder metadata, if the file has it
    stop_reason: str
    corrupt: bool = False
    file_bytes: int = 0
    readable_bytes: int = 0
    damage: str = ""  # one line: damaged where, and that `rover-hil log recover` rewrites it

    @property
    def recorder_dropped(self) -> int | None:
        """Messages the recorder dropped (``None`` if the file carries no recorder statistics,
        e.g. after a crash, or a value that is no count)."""
        v = self.recorder_stats.get("dropped")
        return int(v) if v is not None and v.strip().isdigit() else None

    @property
    def drops(self) -> int | None:
        """Alias of :attr:`recorder_dropped`."""
        return self.recorder_dropped

    def config_summary(self) -> dict[str, str]:
        """Short config summary: the ``rover_hil`` metadata record, if any."""
        return dict(self.metadata.get("rover_hil", {}))


@dataclass
class _Counts:
    """What :func:`info` counts while it reads (times: log times [ns])."""

    per_channel: dict[int, int] = field(default_factory=dict)
    start: int | None = None
    end: int | None = None
    cycle_channels: set[int] = field(default_factory=set)
    last_cycle: int | None = None
    cycles: int = 0
    gaps: list[CycleGap] = field(default_factory=list)

    def add(self, rec: Message, is_cycle: bool) -> None:
        """Count one message (``is_cycle``: it is on a cycle topic)."""
        self.per_channel[rec.channel_id] = self.per_channel.get(rec.channel_id, 0) + 1
        self.start = rec.log_time if self.start is None else min(self.start, rec.log_time)
        self.end = rec.log_time if self.end is None else max(self.end, rec.log_time)
        if not is_cycle:
            return
        self.cycle_channels.add(rec.channel_id)
        c = _cycle_of(rec.data)
        if c is None:
            return
        self.cycles += 1
        if self.last_cycle is not None and c > self.last_cycle + 1:
            self.gaps.append(CycleGap(after=self.last_cycle, missing=c - self.last_cycle - 1))
        if self.last_cycle is None or c > self.last_cycle:
            self.last_cycle = c


def info(path: str | Path) -> LogInfo:
    """Summarise the log at ``path`` (works on complete, truncated and corrupt files: what can
    be read is counted and :attr:`LogInfo.damage` says where the rest is lost).

    Reads the whole file once (to count messages and find gaps in the cycle counter). Raises
    :class:`LogError` if ``path`` is missing or no MCAP file.
    """
    p = check_log_file(path)
    state = ScanState()
    counts = _Counts()
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, int] = {}
    for kind, rec in scan_messages(p, state):
        if kind == "message":
            ch = state.channels.get(rec.channel_id)
            counts.add(rec, ch is not None and CYCLE_TOPIC_RE.match(ch.topic) is not None)
        elif kind == "metadata":
            metadata[rec.name] = dict(rec.metadata)
        elif kind == "attachment":
            attachments[rec.name] = len(rec.data)
    return _log_info(p, state, counts, metadata, attachments)


def _log_info(p: Path, state: ScanState, counts: _Counts, metadata: dict[str, dict[str, str]],
              attachments: dict[str, int]) -> LogInfo:
    topics: dict[str, int] = {}
    schemas: dict[str, str] = {}
    for cid, ch in state.channels.items():
        topics[ch.topic] = topics.get(ch.topic, 0) + counts.per_channel.get(cid, 0)
        sch = state.schemas.get(ch.schema_id)
        schemas[ch.topic] = sch.name if sch is not None else ""
    cycle_topic = next((state.channels[c].topic for c in sorted(counts.cycle_channels)), None)
    start, end = counts.start, counts.end
    duration = (end - start) / 1e9 if start is not None and end is not None else 0.0
    gaps = counts.gaps
    return LogInfo(
        path=p, complete=state.complete, topics=topics, schemas=schemas,
        message_count=sum(counts.per_channel.values()), start_ns=start, end_ns=end,
        duration_s=duration, metadata=metadata, attachments=attachments, chunks=state.chunks,
        cycle_topic=cycle_topic, cycles=counts.cycles, cycle_gaps=gaps,
        cycles_missing=sum(g.missing for g in gaps),
        recorder_stats=metadata.get(STATS_METADATA_NAME, {}), stop_reason=state.stop_reason,
        corrupt=state.corrupt, file_bytes=state.file_size, readable_bytes=state.good_end_offset,
        damage=describe_damage(p, state),
    )


_CYCLE_RE = re.compile(rb'"cycle"\s*:\s*(-?\d{1,19})(?![0-9])')


def _cycle_of(data: bytes) -> int | None:
    m = _CYCLE_RE.search(data)  # the recorder writes "cycle" first: no full JSON parse needed
    if m is not None:
        return int(m.group(1))
    try:
        v = json.loads(data).get("cycle")
    except (ValueError, AttributeError, RecursionError):
        return None
    return int(v) if isinstance(v, int) else None


# ----------------------------------------------------------------------------- recover
@dataclass(frozen=True)
class RecoverReport:
    """Result of :func:`recover`.

    ``status``: ``"complete"`` (the source was already a complete file, copied),
    ``"recovered"`` (truncated or corrupt tail discarded), ``"empty"`` (nothing usable: the output
    is a valid file without messages). ``bytes_discarded``: bytes of the source after the last
    complete record. ``last_time_ns``: largest log time kept (``None`` without messages).
    """

    status: str
    messages_kept: int
    chunks_kept: int
    bytes_discarded: int
    last_time_ns: int | None
    metadata_kept: int
    attachments_kept: int
    reason: str


class _Copier:
    """Writes the records of a scan into an MCAP writer, renumbering schemas and channels."""

    def __init__(self, writer: Writer, state: ScanState) -> None:
        self.writer, self.state = writer, state
        self.started = False
        self.schema_map: dict[int, int] = {}
        self.channel_map: dict[int, int] = {}
        self.kept = self.chunks_kept = self.meta_kept = self.att_kept = 0
        self.last_time: int | None = None

    def start(self, header: Header | None) -> None:
        """Start the output (with the source's profile and library, once known)."""
        if not self.started:
            if header is not None:
                self.writer.start(header.profile, header.library)
            else:
                self.writer.start()
            self.started = True

    def record(self, kind: str, payload: Any) -> None:
        """Copy one record of :func:`scan_records` (``kind``, ``payload``)."""
        self.start(self.state.header)
        if kind == "metadata":
            self.writer.add_metadata(payload.name, dict(payload.metadata))
            self.meta_kept += 1
        elif kind == "attachment":
            self.writer.add_attachment(payload.create_time, payload.log_time, payload.name,
                                       payload.media_type, payload.data)
            self.att_kept += 1
        elif kind == "message":
            self._message(payload)
        elif kind == "chunk":
            for rec in payload:
                if isinstance(rec, Message):
                    self._message(rec)
            self.writer.flush()  # one output chunk per input chunk
            self.chunks_kept += 1

    def _channel(self, old_id: int) -> int | None:
        if old_id in self.channel_map:
            return self.channel_map[old_id]
        ch = self.state.channels.get(old_id)
        if ch is None:
            return None
        new_schema = 0
        if ch.schema_id != 0:
            if ch.schema_id not in self.schema_map:
                sc = self.state.schemas.get(ch.schema_id)
                if sc is None:
                    return None
                self.schema_map[ch.schema_id] = self.writer.register_schema(
                    sc.name, sc.encoding, sc.data)
            new_schema = self.schema_map[ch.schema_id]
        self.channel_map[old_id] = self.writer.register_channel(
            ch.topic, ch.message_encoding, new_schema, dict(ch.metadata))
        return self.channel_map[old_id]

    def _message(self, msg: Message) -> None:
        cid = self._channel(msg.channel_id)
        if cid is None:
            return
        self.writer.add_message(cid, msg.log_time, msg.data, msg.publish_time, msg.sequence)
        self.kept += 1
        self.last_time = msg.log_time if self.last_time is None else max(self.last_time,
                                                                          msg.log_time)


def recover(src: str | Path, dst: str | Path, *, replace_log: bool = True) -> RecoverReport:
    """Write every complete record of ``src`` into a new complete, indexed MCAP file ``dst``.

    Keeps the header, metadata, attachments, schemas, channels and every message of every complete
    and CRC-valid chunk (and of complete unchunked messages), in file order; stops at the first
    truncated or corrupt record. ``dst`` is written atomically (a temporary file renamed); it
    must not be ``src`` (same path, symbolic or hard link), nor with ``replace_log=False`` any
    other existing MCAP log (:class:`LogUsageError`, the CLI's exit 2).
    """
    s = check_log_file(src)
    d = Path(dst)
    _check_output(s, d, "recover", may_replace_log=replace_log,
                  hint="remove it, give another output path, or pass --force to replace it")
    state = ScanState(path=s)
    with open(s, "rb") as fin, atomic_open(d, "wb") as fout:
        copier = _Copier(Writer(fout, chunk_size=1 << 62, compression=CompressionType.ZSTD), state)
        for kind, payload, _offset in scan_records(fin, state):
            copier.record(kind, payload)
        copier.start(state.header)
        copier.writer.finish()
    if state.complete:
        status = "complete"
    elif copier.kept == 0 and copier.meta_kept == 0 and copier.att_kept == 0:
        status = "empty"
    else:
        status = "recovered"
    report = RecoverReport(
        status=status,
        messages_kept=copier.kept,
        chunks_kept=copier.chunks_kept,
        bytes_discarded=0 if state.complete else max(0, state.file_size - state.good_end_offset),
        last_time_ns=copier.last_time,
        metadata_kept=copier.meta_kept,
        attachments_kept=copier.att_kept,
        reason=state.stop_reason,
    )
    _log.info("recover %s -> %s: %s", s, d, report)
    return report


# ----------------------------------------------------------------------------- reading
def _log_index(log: str | Path | LogIndex) -> LogIndex:
    return log if isinstance(log, LogIndex) else open_log(log)


def read_messages(
    log: str | Path | LogIndex, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` with the message decoded from JSON (a JSON object),
    ordered by (log time, sequence).

    ``log``: a path or the :class:`LogIndex` of :func:`rover_hil.recorder.reading.open_log`. A
    truncated file (as after a crash) is read up to its last complete record; run
    :func:`recover` for an indexed copy. Raises :class:`LogError` (missing, not an MCAP file, a
    message that is no JSON object) or :class:`DamagedLogError` (a corrupt record).
    """
    index = _log_index(log)
    for channel, msg in iter_log_messages(index, topics):
        yield channel.topic, msg.log_time, _decode(index.path, channel.topic, msg)


def _decode(path: Path, topic: str, msg: Message) -> dict[str, Any]:
    """The JSON object of ``msg``, else :class:`LogError` naming the file, topic and time."""
    try:
        value = json.loads(msg.data)
    except (ValueError, RecursionError) as err:
        raise LogError(f"{path}: the message on {topic} at log time {msg.log_time} ns is not "
                       f"JSON ({type(err).__name__}); is this a rover_hil log?") from None
    if not isinstance(value, dict):
        raise LogError(f"{path}: the message on {topic} at log time {msg.log_time} ns is a JSON "
                       f"{type(value).__name__}, not an object; is this a rover_hil log?")
    return value


# ----------------------------------------------------------------------------- candump
def format_candump_line(t_ns: int, iface: str, can_id: int, data: bytes, *,
                        extended: bool | None = None) -> str:
    """One ``candump -l`` line, e.g. ``(1699999999.123456) can0 203#0F00FA00``.

    ``t_ns`` [ns, unix epoch] is truncated to microseconds; 11-bit ids print as 3 hex digits,
    29-bit ids (or ``extended=True``) as 8.
    """
    sec, usec = divmod(int(t_ns) // 1000, 1_000_000)
    ext = can_id > 0x7FF if extended is None else extended
    ident = f"{can_id:08X}" if ext else f"{can_id:03X}"
    return f"({sec}.{usec:06d}) {iface} {ident}#{data.hex().upper()}"


def export_candump(
    path: str | Path,
    out_dir_or_file: str | Path,
    *,
    bus_to_iface: Mapping[str, str] | None = None,
) -> list[Path]:
    """Export the raw CAN topics ``/rover/<id>/raw/can/<bus>`` in ``candump -l`` format.

    ``out_dir_or_file`` is a directory (created if missing) unless it ends in ``.log`` or is an
    existing file: in a directory one file per bus is written, named ``<log stem>_<iface>.log``;
    a ``.log`` file gets all buses in time order (canplayer replays multi-interface logs). The
    interface name of a bus is ``bus_to_iface[bus]`` or the bus name. Every file is written
    atomically, never over the log itself or another MCAP log. Returns the files written.
    """
    index = open_log(path)
    p = index.path
    mapping = dict(bus_to_iface or {})
    buses = _raw_can_buses(index, mapping)
    out = Path(out_dir_or_file)
    per_bus = out.is_dir() or not (out.suffix.lower() == ".log" or out.is_file())
    targets = ({bus: out / f"{p.stem}_{mapping.get(bus, bus)}.log" for bus in set(buses.values())}
               if per_bus else {bus: out for bus in set(buses.values())})
    for fp in set(targets.values()):
        _check_output(p, fp, "export --candump")
    files: dict[str, IO[str]] = {}
    written: list[Path] = []
    with contextlib.ExitStack() as stack:  # every file written atomically: all of them or none
        if per_bus:
            out.mkdir(parents=True, exist_ok=True)
        for fp in sorted(set(targets.values())):
            handle = stack.enter_context(atomic_open(fp, "w", encoding="ascii"))
            written.append(fp)
            for bus, target in targets.items():
                if target == fp:
                    files[bus] = handle
        lines: Iterable[tuple[int, int, str, str]] = _candump_lines(index, buses, mapping)
        if not per_bus:
            lines = sorted(lines, key=lambda r: (r[0], r[1]))
        for _t_ns, _order, bus, line in lines:
            files[bus].write(line + "\n")
    return written


def _raw_can_buses(index: LogIndex, mapping: Mapping[str, str]) -> dict[str, str]:
    """Raw CAN topic -> bus name of the log, checked: at least one, mapping and names plain."""
    p = index.path
    raw = sorted({t for t in index.topics if RAW_CAN_TOPIC_RE.match(t)})
    if not raw:
        raise LogError(f"{p} has no raw CAN topics (/rover/ID/raw/can/BUS), nothing to export; "
                       f"its topics: {', '.join(sorted(set(index.topics))) or 'none'}")
    buses = {t: RAW_CAN_TOPIC_RE.match(t).group(2) for t in raw}  # type: ignore[union-attr]
    unknown = set(mapping) - set(buses.values())
    if unknown:
        raise LogError(
            f"bus_to_iface names unknown buses {sorted(unknown)}: the log has "
            f"{', '.join(sorted(set(buses.values())))}"
        )
    for bus in set(buses.values()):  # a name from the log becomes part of a file name: only a plain one
        if not _PLAIN_NAME.fullmatch(mapping.get(bus, bus)):
            raise LogError(f"export: bus name {mapping.get(bus, bus)[:40]!r} in {p.name} is not a plain "
                           "name (letters, digits, '_', '-'); pass bus_to_iface to rename it")
    return buses


def _candump_lines(index: LogIndex, buses: Mapping[str, str],
                   mapping: Mapping[str, str]) -> Iterator[tuple[int, int, str, str]]:
    """``(t_ns, order, bus, line)`` of every recorded frame, in log order."""
    order = 0
    for t, log_time, msg in read_messages(index, topics=list(buses)):
        bus = buses[t]
        iface = mapping.get(bus, bus)
        frames = msg.get("frames", ())
        for fr in frames if isinstance(frames, list) else ():
            try:
                t_ns, line = _frame_line(fr, iface)
            except (KeyError, TypeError, ValueError, OverflowError) as err:
                raise LogError(f"{index.path}: a frame on {t} at log time {log_time} ns is "
                               f"malformed ({type(err).__name__}: {err}); valid: "
                               "{'t_ns': int, 'id': int, 'data': hex}") from None
            yield t_ns, order, bus, line
            order += 1


def _frame_line(fr: Any, iface: str) -> tuple[int, str]:
    t_ns, can_id = int(fr["t_ns"]), int(fr["id"])
    data = bytes.fromhex(str(fr.get("data", "")))
    if not (0 <= can_id < 2**29 and 0 <= t_ns < 2**63 and len(data) <= 64):
        raise ValueError(f"id {can_id}, t_ns {t_ns} or {len(data)} data bytes out of range")
    return t_ns, format_candump_line(t_ns, iface, can_id, data)


# ----------------------------------------------------------------------------- CSV
def export_csv(path: str | Path, out_csv: str | Path, *, topic: str | None = None) -> Path:
    """Write the cycle topic (``/rover/<id>/tlm/cycle``, or ``topic``) as CSV.

    Columns: ``log_time_ns`` then the DESIGN.md §6 fields in contract order with arrays flattened
    (``u_0..u_9``), then extra fields in order of first appearance. Missing values are empty.
    Two passes over the file (columns first), so memory stays flat. The CSV is written
    atomically, never over the log itself or another MCAP log.
    """
    index = open_log(path)
    p = index.path
    topic = _csv_topic(index, topic)
    out = Path(out_csv)
    _check_output(p, out, "export --csv")
    columns = _csv_columns(index, topic)
    with atomic_open(out, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, restval="", extrasaction="ignore")
        w.writeheader()
        for _t, lt, msg in read_messages(index, topics=[topic]):
            row = flatten_record(msg)
            row["log_time_ns"] = lt
            w.writerow(row)
    return out


def _csv_topic(index: LogIndex, topic: str | None) -> str:
    """``topic`` if the log has it, else the log's one cycle topic; :class:`LogError` if none."""
    present = sorted(set(index.topics))
    if topic is not None:
        if topic not in present:
            raise LogError(f"{index.path} has no topic {topic!r}; its topics: "
                           f"{', '.join(present) or 'none'}")
        return topic
    cyc = [t for t in present if CYCLE_TOPIC_RE.match(t)]
    if len(cyc) != 1:
        raise LogError(
            f"{index.path} has {len(cyc)} cycle topics /rover/ID/tlm/cycle, need one; give the "
            f"topic to export (--topic); its topics: {', '.join(present) or 'none'}"
        )
    return cyc[0]


def _csv_columns(index: LogIndex, topic: str) -> list[str]:
    """``log_time_ns``, the contract fields present (flattened, contract order), the rest."""
    columns: dict[str, None] = {"log_time_ns": None}
    contract = [n for n, _, _ in CYCLE_FIELDS]
    seen: dict[str, None] = {}
    for _t, _lt, msg in read_messages(index, topics=[topic]):
        for c in flatten_record(msg):
            seen.setdefault(c, None)
    for name in contract:
        for c in seen:
            if c == name or (c.startswith(name + "_") and c[len(name) + 1:].isdigit()):
                columns.setdefault(c, None)
    for c in seen:
        columns.setdefault(c, None)
    return list(columns)
