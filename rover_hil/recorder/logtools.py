"""Log tools behind ``rover-hil log ...``: info, recover, export (candump, CSV), read.

No click here: the CLI calls these functions and prints their results.

* :func:`info` summarises a log (complete or truncated): topics and counts, duration, metadata,
  gaps in the ``cycle`` counter, the recorder's drop counters.
* :func:`recover` copies every complete record of a (possibly truncated) MCAP file - header,
  metadata, attachments, schemas, channels and every message of every complete, CRC-valid chunk -
  into a new complete, indexed file (one output chunk per input chunk).
* :func:`export_candump` writes the raw CAN topics ``/rover/<id>/raw/can/<bus>`` in the
  ``candump -l`` text format that can-utils' ``canplayer`` replays.
* :func:`export_csv` writes the cycle topic as CSV with arrays flattened (``u_0..u_9``).
* :func:`read_messages` yields decoded JSON messages of a complete log in log-time order.

Expected failures are values (:class:`RecoverReport.status`); misuse (missing file, not an MCAP
file, no such topic) raises :class:`LogError`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import re
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from rover_hil.fileio import atomic_open
from rover_hil.recorder.writer import STATS_METADATA_NAME
from rover_hil.telemetry.schemas import CYCLE_FIELDS, TelemetryError, flatten_record

__all__ = [
    "LogError",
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

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")

#: MCAP topic of raw CAN frames; group 1 is the rover id, group 2 the bus name.
RAW_CAN_TOPIC_RE = re.compile(r"^/rover/([^/]+)/raw/can/([^/]+)$")
#: MCAP topic of the cycle record; group 1 is the rover id.
CYCLE_TOPIC_RE = re.compile(r"^/rover/([^/]+)/tlm/cycle$")
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")  # a name that may become part of a file name


class LogError(TelemetryError):
    """Misuse of a log tool: missing file, not an MCAP file, no such topic, bad argument."""


# ----------------------------------------------------------------------------- robust scanner
@dataclass
class _ScanState:
    """What a sequential scan of a file has seen so far."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    data_complete: bool = False  # DataEnd reached: every data record was read
    complete: bool = False  # DataEnd reached and the file ends with a footer and magic
    good_end_offset: int = 0  # end of the last complete record kept [bytes]
    file_size: int = 0
    chunks: int = 0
    stop_reason: str = ""


def _scan(f: BinaryIO, state: _ScanState) -> Iterator[tuple[str, Any]]:
    """Yield ``(kind, payload)`` for every complete record of an MCAP stream, stopping at the
    first incomplete or corrupt record. Kinds: ``"header"``, ``"schema"``, ``"channel"``,
    ``"metadata"``, ``"attachment"``, ``"chunk"`` (payload: list of records, already CRC-checked
    and decompressed), ``"message"`` (unchunked message), ``"end"``.
    """
    f.seek(0, io.SEEK_END)
    state.file_size = size = f.tell()
    f.seek(0)
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
        if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
            state.stop_reason = "truncated inside the magic"
            return
        raise LogError("not an MCAP file (bad magic): give the path of a .mcap log")
    pos = len(MAGIC)
    state.good_end_offset = pos
    while True:
        head = f.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            state.stop_reason = "end of file" if not head else "truncated record header"
            return
        opcode, length = _RECORD_HEADER.unpack(head)
        if length > size - pos - _RECORD_HEADER.size:
            state.stop_reason = f"truncated record (opcode 0x{opcode:02x}) at offset {pos}"
            return
        body = f.read(length)
        try:
            kind, payload = _parse(opcode, body, length)
        except Exception as exc:  # noqa: BLE001 - any parse failure means a corrupt record
            state.stop_reason = f"corrupt record (opcode 0x{opcode:02x}) at offset {pos}: {exc}"
            return
        pos += _RECORD_HEADER.size + length
        state.good_end_offset = pos
        if kind == "header":
            state.header = payload
        elif kind == "schema":
            state.schemas[payload.id] = payload
        elif kind == "channel":
            state.channels[payload.id] = payload
        elif kind == "chunk":
            state.chunks += 1
            for rec in payload:
                if isinstance(rec, Schema):
                    state.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    state.channels[rec.id] = rec
        if kind == "end":
            state.data_complete = True
            state.complete = _has_footer(f, size)
            state.stop_reason = "complete" if state.complete else "summary section truncated"
        if kind:
            yield kind, payload
        if kind == "end":
            return


def _has_footer(f: BinaryIO, size: int) -> bool:
    """True if the stream ends with a footer record and the closing magic."""
    tail = 9 + 20 + len(MAGIC)
    if size < len(MAGIC) + tail:
        return False
    here = f.tell()
    f.seek(size - tail)
    data = f.read(tail)
    f.seek(here)
    return data[0] == Opcode.FOOTER and data[-len(MAGIC):] == MAGIC


def _parse(opcode: int, body: bytes, length: int) -> tuple[str, Any]:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        return "header", Header.read(stream)
    if opcode == Opcode.SCHEMA:
        return "schema", Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return "channel", Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return "message", Message.read(stream, length)
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        return "chunk", breakup_chunk(chunk, validate_crc=True)
    if opcode == Opcode.METADATA:
        return "metadata", Metadata.read(stream)
    if opcode == Opcode.ATTACHMENT:
        return "attachment", Attachment.read(stream)
    if opcode in (Opcode.DATA_END, Opcode.FOOTER):
        return "end", None
    return "", None  # indexes, statistics, summary offsets: rebuilt by the writer


def _iter_scan_messages(
    path: Path, state: _ScanState
) -> Iterator[tuple[str, Any]]:
    """Like :func:`_scan` on ``path`` but flattens chunks into ``("message", Message)`` items."""
    with open(path, "rb") as f:
        for kind, payload in _scan(f, state):
            if kind == "chunk":
                for rec in payload:
                    if isinstance(rec, Message):
                        yield "message", rec
            else:
                yield kind, payload


def _open_checked(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise LogError(f"log file {str(p)!r} does not exist: give the path of a .mcap log")
    return p


# ----------------------------------------------------------------------------- info
@dataclass(frozen=True)
class CycleGap:
    """Missing cycles in the cycle topic: ``after`` is the last cycle seen before the gap,
    ``missing`` how many cycle numbers are absent."""

    after: int
    missing: int


@dataclass
class LogInfo:
    """Summary of a log. Times are log times [ns]; ``duration_s`` [s]."""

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

    @property
    def recorder_dropped(self) -> int | None:
        """Messages the recorder dropped (``None`` if the file carries no recorder statistics,
        e.g. after a crash)."""
        v = self.recorder_stats.get("dropped")
        return int(v) if v is not None else None

    @property
    def drops(self) -> int | None:
        """Alias of :attr:`recorder_dropped`."""
        return self.recorder_dropped

    def config_summary(self) -> dict[str, str]:
        """Short config summary: the ``rover_hil`` metadata record, if any."""
        return dict(self.metadata.get("rover_hil", {}))


def info(path: str | Path) -> LogInfo:
    """Summarise the log at ``path`` (works on complete and truncated files).

    Reads the whole file once (to count messages and find gaps in the cycle counter).
    """
    p = _open_checked(path)
    state = _ScanState()
    counts: dict[int, int] = {}
    start: int | None = None
    end: int | None = None
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, int] = {}
    cycle_ids: set[int] = set()
    last_cycle: int | None = None
    gaps: list[CycleGap] = []
    cycles = 0
    for kind, rec in _iter_scan_messages(p, state):
        if kind == "message":
            counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
            start = rec.log_time if start is None else min(start, rec.log_time)
            end = rec.log_time if end is None else max(end, rec.log_time)
            ch = state.channels.get(rec.channel_id)
            if ch is not None and CYCLE_TOPIC_RE.match(ch.topic):
                cycle_ids.add(rec.channel_id)
                c = _cycle_of(rec.data)
                if c is not None:
                    cycles += 1
                    if last_cycle is not None and c > last_cycle + 1:
                        gaps.append(CycleGap(after=last_cycle, missing=c - last_cycle - 1))
                    if last_cycle is None or c > last_cycle:
                        last_cycle = c
        elif kind == "metadata":
            metadata[rec.name] = dict(rec.metadata)
        elif kind == "attachment":
            attachments[rec.name] = len(rec.data)
    topics: dict[str, int] = {}
    schemas: dict[str, str] = {}
    for cid, ch in state.channels.items():
        topics[ch.topic] = topics.get(ch.topic, 0) + counts.get(cid, 0)
        sch = state.schemas.get(ch.schema_id)
        schemas[ch.topic] = sch.name if sch is not None else ""
    cycle_topic = next((state.channels[c].topic for c in sorted(cycle_ids)), None)
    duration = (end - start) / 1e9 if start is not None and end is not None else 0.0
    return LogInfo(
        path=p,
        complete=state.complete,
        topics=topics,
        schemas=schemas,
        message_count=sum(counts.values()),
        start_ns=start,
        end_ns=end,
        duration_s=duration,
        metadata=metadata,
        attachments=attachments,
        chunks=state.chunks,
        cycle_topic=cycle_topic,
        cycles=cycles,
        cycle_gaps=gaps,
        cycles_missing=sum(g.missing for g in gaps),
        recorder_stats=metadata.get(STATS_METADATA_NAME, {}),
        stop_reason=state.stop_reason,
    )


_CYCLE_RE = re.compile(rb'"cycle"\s*:\s*(-?\d+)')


def _cycle_of(data: bytes) -> int | None:
    m = _CYCLE_RE.search(data)  # the recorder writes "cycle" first: no full JSON parse needed
    if m is not None:
        return int(m.group(1))
    try:
        v = json.loads(data).get("cycle")
    except (ValueError, AttributeError):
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


def recover(src: str | Path, dst: str | Path) -> RecoverReport:
    """Write every complete record of ``src`` into a new complete, indexed MCAP file ``dst``.

    Keeps the header, metadata, attachments, schemas, channels and every message of every complete
    and CRC-valid chunk (and of complete unchunked messages), in file order; stops at the first
    truncated or corrupt record. ``src`` and ``dst`` must differ.
    """
    s = _open_checked(src)
    d = Path(dst)
    if d.exists() and d.resolve() == s.resolve():
        raise LogError("recover: dst must differ from src (write the recovered log elsewhere)")
    state = _ScanState()
    kept = chunks_kept = meta_kept = att_kept = 0
    last_time: int | None = None
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with open(s, "rb") as fin, atomic_open(d, "wb") as fout:
        writer = Writer(fout, chunk_size=1 << 62, compression=CompressionType.ZSTD)
        started = False

        def ensure_started(header: Header | None) -> None:
            nonlocal started
            if not started:
                if header is not None:
                    writer.start(header.profile, header.library)
                else:
                    writer.start()
                started = True

        def ensure_channel(old_id: int) -> int | None:
            if old_id in channel_map:
                return channel_map[old_id]
            ch = state.channels.get(old_id)
            if ch is None:
                return None
            new_schema = 0
            if ch.schema_id != 0:
                if ch.schema_id not in schema_map:
                    sc = state.schemas.get(ch.schema_id)
                    if sc is None:
                        return None
                    schema_map[ch.schema_id] = writer.register_schema(
                        sc.name, sc.encoding, sc.data
                    )
                new_schema = schema_map[ch.schema_id]
            channel_map[old_id] = writer.register_channel(
                ch.topic, ch.message_encoding, new_schema, dict(ch.metadata)
            )
            return channel_map[old_id]

        def add(msg: Message) -> bool:
            nonlocal kept, last_time
            cid = ensure_channel(msg.channel_id)
            if cid is None:
                return False
            writer.add_message(cid, msg.log_time, msg.data, msg.publish_time, msg.sequence)
            kept += 1
            last_time = msg.log_time if last_time is None else max(last_time, msg.log_time)
            return True

        try:
            for kind, payload in _scan(fin, state):
                ensure_started(state.header)
                if kind == "metadata":
                    writer.add_metadata(payload.name, dict(payload.metadata))
                    meta_kept += 1
                elif kind == "attachment":
                    writer.add_attachment(
                        payload.create_time, payload.log_time, payload.name,
                        payload.media_type, payload.data,
                    )
                    att_kept += 1
                elif kind == "message":
                    add(payload)
                elif kind == "chunk":
                    for rec in payload:
                        if isinstance(rec, Message):
                            add(rec)
                    writer.flush()  # one output chunk per input chunk
                    chunks_kept += 1
        finally:
            ensure_started(state.header)
            writer.finish()
    if state.complete:
        status = "complete"
    elif kept == 0 and meta_kept == 0 and att_kept == 0:
        status = "empty"
    else:
        status = "recovered"
    report = RecoverReport(
        status=status,
        messages_kept=kept,
        chunks_kept=chunks_kept,
        bytes_discarded=max(0, state.file_size - state.good_end_offset) if not state.complete
        else 0,
        last_time_ns=last_time,
        metadata_kept=meta_kept,
        attachments_kept=att_kept,
        reason=state.stop_reason,
    )
    _log.info("recover %s -> %s: %s", s, d, report)
    return report


# ----------------------------------------------------------------------------- reading
def read_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` with the message decoded from JSON, ordered by
    (log time, sequence) for complete files. A truncated file (no summary) is read sequentially in
    file order, up to its last complete chunk; run :func:`recover` first for an indexed copy.
    """
    p = _open_checked(path)
    wanted = None if topics is None else set(topics)
    with open(p, "rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
        except Exception:  # noqa: BLE001 - unreadable summary: fall back to the robust scan
            summary = None
        if summary is not None:
            rows: list[tuple[int, int, str, bytes]] = []
            batch_end = None
            for _schema, channel, message in reader.iter_messages(
                topics=None if wanted is None else sorted(wanted), log_time_order=True
            ):
                # group equal log times so that ties come out in sequence order
                if batch_end is not None and message.log_time != batch_end:
                    rows.sort(key=lambda r: (r[0], r[1]))
                    for lt, _seq, t, data in rows:
                        yield t, lt, json.loads(data)
                    rows.clear()
                batch_end = message.log_time
                rows.append((message.log_time, message.sequence, channel.topic, message.data))
            rows.sort(key=lambda r: (r[0], r[1]))
            for lt, _seq, t, data in rows:
                yield t, lt, json.loads(data)
            return
    state = _ScanState()
    for kind, rec in _iter_scan_messages(p, state):
        if kind != "message":
            continue
        ch = state.channels.get(rec.channel_id)
        if ch is None or (wanted is not None and ch.topic not in wanted):
            continue
        yield ch.topic, rec.log_time, json.loads(rec.data)


def _topics_in(path: Path) -> list[str]:
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # noqa: BLE001 - fall back to a scan
            summary = None
    if summary is not None:
        return [c.topic for c in summary.channels.values()]
    state = _ScanState()
    for _ in _iter_scan_messages(path, state):
        pass
    return [c.topic for c in state.channels.values()]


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
    a ``.log`` file gets all buses in time order (canplayer replays multi-interface logs). The interface name of a bus is
    ``bus_to_iface[bus]`` or the bus name. Returns the files written.
    """
    p = _open_checked(path)
    mapping = dict(bus_to_iface or {})
    raw_topics = [t for t in _topics_in(p) if RAW_CAN_TOPIC_RE.match(t)]
    if not raw_topics:
        raise LogError(f"{p} has no raw CAN topics (/rover/<id>/raw/can/<bus>): nothing to export")
    buses = {t: RAW_CAN_TOPIC_RE.match(t).group(2) for t in raw_topics}  # type: ignore[union-attr]
    unknown = set(mapping) - set(buses.values())
    if unknown:
        raise LogError(
            f"bus_to_iface names unknown buses {sorted(unknown)}: the log has "
            f"{', '.join(sorted(set(buses.values())))}"
        )
    out = Path(out_dir_or_file)
    per_bus = out.is_dir() or not (out.suffix.lower() == ".log" or out.is_file())
    for bus in set(buses.values()):  # a name from the log becomes part of a file name: only a plain one
        if not _PLAIN_NAME.fullmatch(mapping.get(bus, bus)):
            raise LogError(f"export: bus name {mapping.get(bus, bus)[:40]!r} in {p.name} is not a plain "
                           "name (letters, digits, '_', '-'); pass bus_to_iface to rename it")
    files: dict[str, IO[str]] = {}
    written: list[Path] = []
    with contextlib.ExitStack() as stack:  # every file written atomically: all of them or none
        if per_bus:
            out.mkdir(parents=True, exist_ok=True)
            for bus in sorted(set(buses.values())):
                fp = out / f"{p.stem}_{mapping.get(bus, bus)}.log"
                files[bus] = stack.enter_context(atomic_open(fp, "w", encoding="ascii"))
                written.append(fp)
        else:
            single = stack.enter_context(atomic_open(out, "w", encoding="ascii"))
            written.append(out)
            for bus in set(buses.values()):
                files[bus] = single
        lines: list[tuple[int, int, str, str]] = []  # (t_ns, order, bus, line) for merging
        order = 0
        for t, _log_time, msg in read_messages(p, topics=raw_topics):
            bus = buses[t]
            iface = mapping.get(bus, bus)
            for fr in msg.get("frames", ()):
                data = bytes.fromhex(fr.get("data", ""))
                line = format_candump_line(int(fr["t_ns"]), iface, int(fr["id"]), data)
                if per_bus:
                    files[bus].write(line + "\n")
                else:
                    lines.append((int(fr["t_ns"]), order, bus, line))
                    order += 1
        if not per_bus:
            lines.sort(key=lambda r: (r[0], r[1]))
            for *_rest, line in lines:
                files[next(iter(files))].write(line + "\n")
    return written


# ----------------------------------------------------------------------------- CSV
def export_csv(path: str | Path, out_csv: str | Path, *, topic: str | None = None) -> Path:
    """Write the cycle topic (``/rover/<id>/tlm/cycle``, or ``topic``) as CSV.

    Columns: ``log_time_ns`` then the DESIGN.md §6 fields in contract order with arrays flattened
    (``u_0..u_9``), then extra fields in order of first appearance. Missing values are empty.
    Two passes over the file (columns first), so memory stays flat.
    """
    p = _open_checked(path)
    if topic is None:
        cyc = [t for t in _topics_in(p) if CYCLE_TOPIC_RE.match(t)]
        if len(cyc) != 1:
            raise LogError(
                f"{p} has {len(cyc)} cycle topics ({', '.join(cyc) or 'none'}): pass topic= one"
                " of them"
            )
        topic = cyc[0]
    columns: dict[str, None] = {"log_time_ns": None}
    contract = [n for n, _, _ in CYCLE_FIELDS]
    seen: dict[str, None] = {}
    for _t, _lt, msg in read_messages(p, topics=[topic]):
        for c in flatten_record(msg):
            seen.setdefault(c, None)
    # contract order first (flattened), then the rest
    for name in contract:
        for c in seen:
            if c == name or (c.startswith(name + "_") and c[len(name) + 1:].isdigit()):
                columns.setdefault(c, None)
    for c in seen:
        columns.setdefault(c, None)
    out = Path(out_csv)
    with atomic_open(out, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), restval="", extrasaction="ignore")
        w.writeheader()
        for _t, lt, msg in read_messages(p, topics=[topic]):
            row = flatten_record(msg)
            row["log_time_ns"] = lt
            w.writerow(row)
    return out
