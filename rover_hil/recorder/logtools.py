"""Log tools behind ``rover-hil log ...``: info, recover, export (candump / ASC / BLF, CSV), read.

No click here: the CLI calls these functions and prints their results. Every byte of a log is
read through :mod:`rover_hil.recorder.reading` (bounded, checked; a lying chunk is a damaged file).

* :func:`info` summarises a log (complete or damaged): topics and counts, duration, metadata,
  gaps in the ``cycle`` counter, the recorder's drop counters, and whether (and where) the file
  is damaged.
* :func:`recover` copies every complete record of a (possibly truncated) MCAP file - header,
  metadata, attachments, schemas, channels and every message of every complete, CRC-valid chunk -
  into a new complete, indexed file (one output chunk per input chunk).
* :func:`export_can` writes the raw CAN topics ``/rover/<id>/raw/can/<bus>`` with python-can's
  own writers: candump (``candump -L`` with R/T direction, for can-utils' ``canplayer`` and
  ``log2asc``), Vector ASC or BLF; SocketCAN interface names, unix epoch times.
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
import functools
import heapq
import json
import logging
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime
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
    "CanExport",
    "CAN_FORMATS",
    "EPOCH_MIN_NS",
    "can_output",
    "export_can",
    "frame_epoch_ns",
    "log_start_unix_ns",
    "export_csv",
    "read_messages",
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
        copier = _Copier(Writer(fout, chunk_size=1 << 62, compression=CompressionType.ZSTD, enable_data_crcs=True), state)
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
    return json_object(path, topic, msg.log_time, msg.data)


def json_object(path: Path, topic: str, log_time_ns: int, data: bytes) -> dict[str, Any]:
    """The JSON object a message's ``data`` holds, else :class:`LogError` naming the file,
    topic and log time [ns] (the one decoding of a rover_hil message, shared with replay)."""
    try:
        value = json.loads(data)
    except (ValueError, RecursionError) as err:
        raise LogError(f"{path}: the message on {topic} at log time {log_time_ns} ns is not "
                       f"JSON ({type(err).__name__}); is this a rover_hil log?") from None
    if not isinstance(value, dict):
        raise LogError(f"{path}: the message on {topic} at log time {log_time_ns} ns is a JSON "
                       f"{type(value).__name__}, not an object; is this a rover_hil log?")
    return value


# ----------------------------------------------------------------------------- raw CAN export
#: ``--format`` of a raw CAN export -> its file extension (the one python-can reads it by)
CAN_FORMATS: dict[str, str] = {"candump": ".log", "asc": ".asc", "blf": ".blf"}
#: a raw frame time [ns] at or above this (2001-09-09) is unix epoch; below it, a monotonic clock
EPOCH_MIN_NS = 10**18
#: the shipped config whose bus channels are the rover's SocketCAN interface names (can0, can1)
ROVER_CONFIG = "lru.yaml"


def frame_epoch_ns(t_ns: int, first_t_ns: int, start_unix_ns: int | None) -> int:
    """A raw frame's time ``t_ns`` [ns] as unix epoch ns, in a log whose first raw frame is at
    ``first_t_ns`` [ns] and whose recording started at ``start_unix_ns`` [ns, unix epoch] (see
    :func:`log_start_unix_ns`). Pure.

    A time that already is epoch (``>= EPOCH_MIN_NS``) is returned as is. In a log of monotonic
    frame times (older logs: ``first_t_ns < EPOCH_MIN_NS``) it is shifted so that the first frame
    falls on the recording's start; without a start it stays as it is (no date is made up).
    """
    if t_ns >= EPOCH_MIN_NS or first_t_ns >= EPOCH_MIN_NS or start_unix_ns is None:
        return t_ns
    return t_ns - first_t_ns + start_unix_ns


def log_start_unix_ns(index: LogIndex) -> tuple[int | None, str]:
    """The recording's start [ns, unix epoch] and where it comes from, the first of: a metadata
    ``t0_unix_ns`` (any record), the earliest attachment time (the recorder stamps its
    attachments with the wall clock when it opens the file), the first message's log time if it
    is epoch. ``(None, reason)`` if the log has none. ``index``: opened with ``attachments=True``."""
    for name, md in sorted(index.metadata.items()):
        with contextlib.suppress(KeyError, ValueError):
            t0 = int(md["t0_unix_ns"])
            if t0 >= EPOCH_MIN_NS:
                return t0, f"metadata {name}.t0_unix_ns"
    stamps = [t for a in index.attachment_records for t in (a.log_time, a.create_time)
              if t >= EPOCH_MIN_NS]
    if stamps:
        return min(stamps), "the time of the log's attachments (the recorder's start)"
    for _channel, msg in iter_log_messages(index):
        if msg.log_time >= EPOCH_MIN_NS:
            return msg.log_time, "the first message's log time"
        break
    return None, "no wall-clock time anywhere in the log"


@dataclass(frozen=True)
class CanExport:
    """What :func:`export_can` wrote: ``files``, in the format ``fmt``, with the interface name
    ``ifaces[bus]`` on each bus's frames; ``times`` says how the frame times became unix epoch."""

    files: list[Path]
    fmt: str
    ifaces: dict[str, str]
    times: str


def can_output(out: str | Path, fmt: str | None = None) -> tuple[str, bool]:
    """``(format, one file?)`` of a raw CAN export to ``out``.

    ``fmt`` (a key of :data:`CAN_FORMATS`) defaults to the one of ``out``'s extension, else
    ``candump``. ``out`` is one file for all buses if it ends in the format's extension or is an
    existing file (and is no folder), else a folder for one file per bus. :class:`LogUsageError`
    for an unknown format, or an extension of another format than ``fmt``.
    """
    p = Path(out)
    by_suffix = {ext: name for name, ext in CAN_FORMATS.items()}.get(p.suffix.lower())
    fmt = fmt if fmt is not None else (by_suffix or "candump")
    if fmt not in CAN_FORMATS:
        raise LogUsageError(f"export: unknown CAN log format {fmt!r}; valid: {', '.join(CAN_FORMATS)}")
    if by_suffix is not None and by_suffix != fmt:
        raise LogUsageError(f"export --format {fmt}: the output {p} ends in {p.suffix}, the extension "
                            f"of --format {by_suffix}; valid: a {CAN_FORMATS[fmt]} file or a folder")
    return fmt, not p.is_dir() and (p.suffix.lower() == CAN_FORMATS[fmt] or p.is_file())


def export_can(
    path: str | Path,
    out: str | Path,
    *,
    fmt: str | None = None,
    bus_to_iface: Mapping[str, str] | None = None,
) -> CanExport:
    """Export the raw CAN topics ``/rover/<id>/raw/can/<bus>`` with python-can's own writers.

    ``fmt``: ``candump`` (``candump -L`` text with R/T direction, :class:`can.CanutilsLogWriter`;
    can-utils' ``canplayer`` and ``log2asc`` read it), ``asc`` (Vector ASC, :class:`can.ASCWriter`)
    or ``blf`` (Vector BLF, :class:`can.BLFWriter`); default as :func:`can_output`. ``out`` is one
    file of all buses in time order (equal times in bus-name order), or a folder (created if
    missing) with one file per bus, ``<log stem>_<bus>.<ext>``, each in wire order. A bus's
    interface name is ``bus_to_iface[bus]``, else the rover's SocketCAN name (the log's own
    socketcan channel, else the bus's channel in ``configs/lru.yaml``: ``can0``/``can1``), else
    the bus name; in .asc/.blf it becomes a channel number as python-can numbers it (``can0`` -> 1,
    ``can1`` -> 2). Frame times are unix epoch seconds (:func:`frame_epoch_ns`); python-can's
    writers never write a time before the previous one of a file (a backward step repeats it).
    Every file is written atomically, all or none, never over the log itself or another MCAP log.

    Raises :class:`LogError` (no raw CAN topic, a malformed frame, a damaged log) or
    :class:`LogUsageError` (an unknown bus or a bad interface in ``bus_to_iface``, an output that
    is a log, two buses on one channel number of a single .asc/.blf file).
    """
    index = open_log(path, attachments=True)
    p = index.path
    fmt, single = can_output(out, fmt)
    buses = _raw_can_buses(index)
    ifaces = _bus_ifaces(index, sorted(set(buses.values())), bus_to_iface or {})
    if single and fmt != "candump":
        _check_channel_numbers(ifaces, fmt)
    out_p = Path(out)
    ext = CAN_FORMATS[fmt]
    targets = {bus: out_p if single else out_p / f"{p.stem}_{bus}{ext}" for bus in ifaces}
    for fp in set(targets.values()):
        _check_output(p, fp, f"export --format {fmt}")
    start_ns, source = log_start_unix_ns(index)
    first_ns = _first_frame_ns(index, buses)
    sinks: dict[Path, _CanSink] = {}
    with contextlib.ExitStack() as stack:  # every file written atomically: all of them or none
        if not single:
            out_p.mkdir(parents=True, exist_ok=True)
        for fp in sorted(set(targets.values())):
            handle = stack.enter_context(atomic_open(fp, "wb" if fmt == "blf" else "w",
                                                     **({} if fmt == "blf" else {"encoding": "ascii"})))
            sinks[fp] = _CanSink(handle, fmt)
        # one file: the buses' streams (each in wire order) merged by time, ties in bus order
        frames = (heapq.merge(*(_can_messages(index, {t: b}, ifaces, first_ns, start_ns)
                                for t, b in sorted(buses.items(), key=lambda tb: tb[1])),
                              key=lambda r: r[0])
                  if single else _can_messages(index, buses, ifaces, first_ns, start_ns))
        for _t_ns, bus, msg in frames:
            sinks[targets[bus]].write(msg)
        for sink in sinks.values():
            sink.finish((start_ns if start_ns is not None else first_ns) / 1e9)
    times = ("unix epoch, as recorded" if first_ns >= EPOCH_MIN_NS else
             f"monotonic in the log, kept as they are ({source})" if start_ns is None else
             f"monotonic in the log, the first frame put at the recording's start: {source}")
    return CanExport(files=sorted(sinks), fmt=fmt, ifaces=ifaces, times=times)


def _raw_can_buses(index: LogIndex) -> dict[str, str]:
    """Raw CAN topic -> bus name of the log, checked: at least one, names plain (a bus name
    becomes part of a file name)."""
    p = index.path
    raw = sorted({t for t in index.topics if RAW_CAN_TOPIC_RE.match(t)})
    if not raw:
        raise LogError(f"{p} has no raw CAN topics (/rover/ID/raw/can/BUS), nothing to export; "
                       f"its topics: {', '.join(sorted(set(index.topics))) or 'none'}")
    buses = {t: RAW_CAN_TOPIC_RE.match(t).group(2) for t in raw}  # type: ignore[union-attr]
    for bus in set(buses.values()):
        if not _PLAIN_NAME.fullmatch(bus):
            raise LogError(f"export: bus name {bus[:40]!r} in {p.name} is not a plain name (letters, "
                           "digits, '_', '-'); it cannot name an export file")
    return buses


def _bus_ifaces(index: LogIndex, buses: list[str], mapping: Mapping[str, str]) -> dict[str, str]:
    """Bus -> the SocketCAN interface name its frames get, by the first rule that gives a valid
    interface name: ``mapping`` (``--iface``); the bus's channel in the log's own config if it was
    recorded on ``socketcan``; the bus's channel in the shipped ``configs/lru.yaml`` (the rover's
    ``can0``/``can1``, whatever transport the log was recorded on); the bus name itself.
    :class:`LogUsageError` for an unknown bus or a bad name in ``mapping``, or two buses on one
    interface."""
    from rover_hil.config.addresses import check_can_channel

    unknown = sorted(set(mapping) - set(buses))
    if unknown:
        raise LogUsageError(f"export --iface: unknown bus {unknown[0]!r}; valid: the log's buses "
                            f"{', '.join(buses)}")
    for bus, iface in mapping.items():
        try:
            check_can_channel("socketcan", iface)
        except ValueError as err:
            raise LogUsageError(f"export --iface {bus}={iface[:40]}: {err}") from None
    recorded, rover = _socketcan_channels(index), _rover_channels()
    out: dict[str, str] = {}
    for bus in buses:
        for cand in (mapping.get(bus), recorded.get(bus), rover.get(bus), bus):
            with contextlib.suppress(ValueError):
                if cand is not None:
                    out[bus] = check_can_channel("socketcan", cand)
                    break
        else:
            raise LogUsageError(f"export: bus {bus!r} has no interface name (none configured, and the "
                                "bus name is no interface name); give one: --iface BUS=can0")
    taken: dict[str, str] = {}
    for bus, iface in out.items():
        if iface in taken:
            raise LogUsageError(f"export --iface: buses {taken[iface]!r} and {bus!r} would both be "
                                f"{iface}; valid: one interface per bus")
        taken[iface] = bus
    return out


def _socketcan_channels(index: LogIndex) -> dict[str, str]:
    """Bus -> channel of the buses the log's own config (metadata ``config.resolved_json``) put
    on ``socketcan``; empty if it has none or is unreadable."""
    try:
        cfg = json.loads(index.metadata.get("config", {}).get("resolved_json", "{}"))
        return {str(b): str(spec["channel"]) for b, spec in dict(cfg.get("buses") or {}).items()
                if spec.get("interface") == "socketcan"}
    except (ValueError, TypeError, AttributeError, KeyError, RecursionError):
        return {}


def _rover_channels() -> dict[str, str]:
    """Bus -> channel of the rover's own config (``configs/lru.yaml``), empty if it is missing."""
    from rover_hil.config.rover import default_config_path, load_config
    from rover_hil.errors import RoverHilError

    try:
        cfg = load_config(default_config_path(ROVER_CONFIG))
    except RoverHilError as err:
        _log.warning("export: the rover's interface names are unknown (%s)", err)
        return {}
    return {name: bus.channel for name, bus in cfg.buses.items()}


def _check_channel_numbers(ifaces: Mapping[str, str], fmt: str) -> None:
    """In one .asc/.blf file each bus needs its own channel number: python-can's, from the
    interface name's trailing digits (``can0`` -> 1; none -> 1)."""
    from can.util import channel2int

    seen: dict[int, str] = {}
    for bus, iface in sorted(ifaces.items()):
        n = channel2int(iface)
        number = 1 if n is None else n + 1
        if number in seen:
            raise LogUsageError(
                f"export --format {fmt}: buses {seen[number]!r} ({ifaces[seen[number]]}) and {bus!r} "
                f"({iface}) would share channel {number} of one {CAN_FORMATS[fmt]} file (the number "
                "comes from the interface name's trailing digits, can0 -> 1); valid: interfaces "
                "ending in distinct numbers (--iface BUS=canN), or a folder for one file per bus")
        seen[number] = bus


def _first_frame_ns(index: LogIndex, buses: Mapping[str, str]) -> int:
    """``t_ns`` [ns] of the log's first raw frame (log order); :data:`EPOCH_MIN_NS` if there is
    none or it is malformed (the export's pass reports that frame)."""
    for _t, _lt, msg in read_messages(index, topics=list(buses)):
        frames = msg.get("frames")
        if isinstance(frames, list) and frames:
            try:
                return int(frames[0]["t_ns"])
            except (KeyError, TypeError, ValueError):
                break
    return EPOCH_MIN_NS


def _can_messages(index: LogIndex, buses: Mapping[str, str], ifaces: Mapping[str, str],
                  first_ns: int, start_ns: int | None) -> Iterator[tuple[int, str, Any]]:
    """``(epoch t_ns, bus, can.Message)`` of every frame of the topics ``buses`` (topic -> bus),
    in log order; times as :func:`frame_epoch_ns`."""
    for t, log_time, msg in read_messages(index, topics=list(buses)):
        bus = buses[t]
        frames = msg.get("frames", ())
        for fr in frames if isinstance(frames, list) else ():
            try:
                t_ns, message = _can_message(fr, ifaces[bus])
            except (KeyError, TypeError, ValueError, OverflowError) as err:
                raise LogError(f"{index.path}: a frame on {t} at log time {log_time} ns is "
                               f"malformed ({type(err).__name__}: {err}); valid: {{'t_ns': int, "
                               "'dir': 'rx'|'tx', 'id': int, 'data': hex}") from None
            t_ns = frame_epoch_ns(t_ns, first_ns, start_ns)
            message.timestamp = t_ns / 1e9
            yield t_ns, bus, message


def _can_message(fr: Any, iface: str) -> tuple[int, Any]:
    """``(t_ns as recorded, can.Message)`` of one recorded frame (``fr``: a RawCan frame)."""
    import can

    t_ns, can_id, direction = int(fr["t_ns"]), int(fr["id"]), fr["dir"]
    data = bytes.fromhex(str(fr.get("data", "")))
    if not (0 <= can_id < 2**29 and 0 <= t_ns < 2**63 and len(data) <= 64):
        raise ValueError(f"id {can_id}, t_ns {t_ns} or {len(data)} data bytes out of range")
    if direction not in ("rx", "tx"):
        raise ValueError(f"dir {str(direction)[:20]!r} is not 'rx' or 'tx'")
    return t_ns, can.Message(timestamp=t_ns / 1e9, arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                             data=data, is_fd=len(data) > 8, is_rx=direction == "rx", channel=iface)


class _KeepOpen:
    """A file as python-can's writers see it, whose ``close`` only flushes: the atomic file
    (:func:`rover_hil.fileio.atomic_open`) is synced and moved into place by its own block."""

    def __init__(self, file: IO[Any]) -> None:
        self._file = file

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)

    def close(self) -> None:
        self._file.flush()


class _CanSink:
    """One export file: python-can's writer for ``fmt``, made at the file's first frame (an
    .asc header's date is that frame's time) and stopped by :meth:`finish`."""

    def __init__(self, handle: IO[Any], fmt: str) -> None:
        self.handle, self.fmt = _KeepOpen(handle), fmt
        self.writer: Any = None

    def write(self, msg: Any) -> None:
        if self.writer is None:
            self.writer = _can_writer(self.fmt, self.handle, msg.timestamp)
        self.writer.on_message_received(msg)

    def finish(self, start_s: float) -> None:
        if self.writer is None:  # (a bus without frames: an empty log of its format)
            self.writer = _can_writer(self.fmt, self.handle, start_s)
        self.writer.stop()


def _can_writer(fmt: str, handle: Any, start_s: float) -> Any:
    """python-can's writer of ``fmt`` on ``handle``; ``start_s`` [s, unix epoch] dates an .asc."""
    import can

    if fmt == "candump":
        return can.CanutilsLogWriter(handle)
    if fmt == "blf":
        return can.BLFWriter(handle)
    return _asc_writer_class()(handle, start_s=start_s)


@functools.cache
def _asc_writer_class() -> type:
    """:class:`can.ASCWriter` whose ``date`` header is the log's (``start_s``), not the export's
    wall clock (python-can dates it with ``datetime.now()``)."""
    import can

    class _AscWriter(can.ASCWriter):
        def __init__(self, file: Any, *, start_s: float) -> None:
            self._start = datetime.fromtimestamp(start_s)
            super().__init__(file)

        def _format_header_datetime(self, dt: datetime) -> str:
            header_written = getattr(self, "header_written", None)
            return super()._format_header_datetime(self._start if header_written is None else dt)

    return _AscWriter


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
