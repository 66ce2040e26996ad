"""Safe reading of MCAP logs: the one place where rover_hil parses a log file.

A log is untrusted input: a crash leaves it truncated, a disk flips a bit, anyone can craft one.
So nothing here trusts a length, a size or an index read from the file:

* records are parsed one after the other from the magic on; a record whose length runs past the
  end of the file is a *truncation*, a record that does not parse is *corruption*;
* a chunk's stated uncompressed size must be plausible, at most :func:`chunk_limit_bytes` of its
  compressed size (:data:`MAX_COMPRESSION_RATIO` times it, never more than
  :data:`MAX_CHUNK_BYTES`), decompression never produces more than that stated size, and the
  CRC of the decompressed bytes is checked. A chunk that lies is corruption;
* the summary section (indexes, statistics) is never read: where the messages are is rebuilt
  from the data section itself, so a lying index cannot point anywhere.

API:

* :func:`scan_records` / :func:`scan_messages`: every complete record in file order, stopping
  (without raising) at the first truncated or corrupt one and saying where in a
  :class:`ScanState` (``rover-hil log info`` and ``log recover`` report how far they got).
* :func:`open_log`: one pass over a log into a :class:`LogIndex` (channels, metadata,
  attachments, where the messages are). Raises :class:`DamagedLogError` on corruption, and on a
  truncation unless ``allow_truncated``.
* :func:`open_log_prefix`: the same index of whatever is readable, never raising for damage
  (the :class:`LogIndex` says how far the log is readable and why not further); with
  :func:`has_footer` for whether its writer finished the file (the ``sim`` merge).
* :func:`iter_log_messages`: the messages of a :class:`LogIndex` in (log time, sequence) order,
  re-reading one chunk at a time (memory stays about one chunk).

Errors: :class:`LogError` (no such file, not an MCAP file), its subclasses
:class:`DamagedLogError` (runtime, exit 1) and :class:`LogUsageError` (bad arguments, also a
:class:`rover_hil.errors.ConfigError`: exit 2). Every message names the file.
"""

from __future__ import annotations

import heapq
import io
import logging
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from rover_hil.errors import ConfigError
from rover_hil.telemetry.schemas import TelemetryError

__all__ = [
    "MAGIC",
    "MAX_CHUNK_BYTES",
    "MAX_COMPRESSION_RATIO",
    "MIN_CHUNK_ALLOWANCE_BYTES",
    "DamagedLogError",
    "LogError",
    "LogIndex",
    "LogUsageError",
    "ScanState",
    "check_log_file",
    "chunk_limit_bytes",
    "describe_damage",
    "has_footer",
    "iter_log_messages",
    "open_log",
    "open_log_prefix",
    "scan_messages",
    "scan_records",
]

_log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length [bytes]
_CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

#: ceiling of a chunk's uncompressed size [bytes] (the recorder closes chunks after <= 1 s of
#: data, 64 KiB by default; a golden log's chunks are ~ 65 KiB)
MAX_CHUNK_BYTES = 256 * 2**20
#: largest plausible uncompressed/compressed size ratio of a chunk (recorded telemetry: 13-19)
MAX_COMPRESSION_RATIO = 1000
#: a chunk may always claim this much [bytes], however small its compressed data
MIN_CHUNK_ALLOWANCE_BYTES = 64 * 2**10


class LogError(TelemetryError):
    """Misuse of a log tool or an unusable log: missing file, not an MCAP file, no such topic."""


class LogUsageError(LogError, ConfigError):
    """Bad arguments to a log tool (e.g. an output that is the input log itself). Also a
    :class:`rover_hil.errors.ConfigError`, so the CLI exits 2 (usage)."""


class DamagedLogError(LogError):
    """A log is truncated or corrupt where a reader needs it whole. ``path``: the file;
    ``offset``: where the damage starts [bytes from the file start]; ``reason``: what is wrong."""

    def __init__(self, message: str, *, path: Path, offset: int, reason: str) -> None:
        super().__init__(message)
        self.path, self.offset, self.reason = path, offset, reason


class _Corrupt(Exception):
    """Internal: a record that does not parse (becomes a stop reason or a DamagedLogError)."""


# ----------------------------------------------------------------------------- scan state
@dataclass
class ScanState:
    """What a sequential scan of a file has seen so far.

    ``good_end_offset`` [bytes]: end of the last complete record read; ``file_size`` [bytes];
    ``corrupt``: the scan stopped at a record that does not parse (else at a truncation or at
    the end); ``damage_offset`` [bytes]: where that record starts (None if none);
    ``stop_reason``: ``"complete"`` or what stopped the scan, with the offset.
    """

    path: Path | None = None
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    data_complete: bool = False  # DataEnd reached: every data record was read
    complete: bool = False  # DataEnd reached and the file ends with a footer and magic
    good_end_offset: int = 0
    file_size: int = 0
    chunks: int = 0
    corrupt: bool = False
    damage_offset: int | None = None
    stop_reason: str = ""

    def _stop(self, reason: str, offset: int, *, corrupt: bool) -> None:
        self.stop_reason, self.damage_offset, self.corrupt = reason, offset, corrupt


def describe_damage(path: str | Path, state: ScanState) -> str:
    """One line saying that ``path`` is damaged, where, what is still readable, and that
    ``rover-hil log recover`` rewrites it; ``""`` for a complete file."""
    if state.complete:
        return ""
    what = "corrupt" if state.corrupt else "incomplete"
    if state.good_end_offset <= len(MAGIC):
        return (f"{path} is damaged ({what}): {state.stop_reason}; nothing in it is readable "
                "(no complete record after the MCAP magic)")
    return (f"{path} is damaged ({what}): {state.stop_reason}; the first {state.good_end_offset} "
            f"of {state.file_size} bytes are readable, and `rover-hil log recover {path} "
            f"OUT.mcap` rewrites them into a complete log")


def check_log_file(path: str | Path) -> Path:
    """``path`` as a :class:`Path` if it is an existing file, else :class:`LogError`."""
    p = Path(path)
    if not p.is_file():
        what = ("is a folder" if p.is_dir() else "is not a regular file" if p.exists()
                else "does not exist")
        raise LogError(f"log file {str(p)!r} {what}: give the path of a .mcap log")
    return p


# ----------------------------------------------------------------------------- chunks
def chunk_limit_bytes(compressed_bytes: int) -> int:
    """Largest uncompressed size [bytes] a chunk of ``compressed_bytes`` may claim."""
    plausible = max(MIN_CHUNK_ALLOWANCE_BYTES, compressed_bytes * MAX_COMPRESSION_RATIO)
    return min(MAX_CHUNK_BYTES, plausible)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """The ``size`` bytes that ``data`` decompresses to; never more than ``size + 1`` are
    produced. Raises :class:`_Corrupt` if the sizes differ or the data does not decompress."""
    if compression == "":
        out = data
    elif compression == "zstd":
        import zstandard

        try:
            reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
            parts, got = [], 0
            while got <= size:
                part = reader.read(size + 1 - got)
                if not part:
                    break
                parts.append(part)
                got += len(part)
            out = b"".join(parts)
        except zstandard.ZstdError as err:
            raise _Corrupt(f"zstd data does not decompress ({err})") from None
    elif compression == "lz4":
        try:
            import lz4.frame  # type: ignore[import-untyped]  # (no stubs, no py.typed)
        except ImportError:
            raise _Corrupt("lz4 chunk, but the lz4 package is not installed") from None
        try:
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        except RuntimeError as err:  # (what lz4.frame raises for bad data)
            raise _Corrupt(f"lz4 data does not decompress ({err})") from None
    else:
        raise _Corrupt(f"unknown chunk compression {compression[:20]!r}; valid: 'zstd', 'lz4', ''")
    if len(out) != size:
        more = "more" if len(out) > size else f"{len(out)}"
        raise _Corrupt(f"chunk decompresses to {more} bytes, its header says {size}")
    return out


def _chunk_payload(body: bytes) -> tuple[int, int, bytes]:
    """(uncompressed size, crc, uncompressed bytes) of a chunk record's body, checked."""
    if len(body) < _CHUNK_HEAD.size + 4:
        raise _Corrupt("chunk header cut short")
    _start, _end, size, crc = _CHUNK_HEAD.unpack_from(body)
    pos = _CHUNK_HEAD.size
    (n_comp,) = struct.unpack_from("<I", body, pos)
    pos += 4
    if n_comp > 64 or pos + n_comp + 8 > len(body):
        raise _Corrupt("chunk compression name cut short")
    try:
        compression = body[pos:pos + n_comp].decode("ascii")
    except UnicodeDecodeError:
        raise _Corrupt("chunk compression name is not text") from None
    pos += n_comp
    (n_data,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if n_data != len(body) - pos:
        raise _Corrupt(f"chunk data length {n_data} does not match its record ({len(body) - pos})")
    data = body[pos:]
    limit = len(data) if compression == "" else chunk_limit_bytes(len(data))
    if size > limit:
        raise _Corrupt(f"chunk claims {size} uncompressed bytes from {len(data)} compressed; "
                       f"at most {limit} is plausible")
    out = _decompress(compression, data, size)
    if crc != 0 and zlib.crc32(out) != crc:
        raise _Corrupt("chunk CRC mismatch")
    return size, crc, out


def _message(body: bytes | memoryview) -> Message:
    if len(body) < _MESSAGE_HEAD.size:
        raise _Corrupt(f"message record of {len(body)} bytes, shorter than its header")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
    return Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                   publish_time=publish_time, data=bytes(body[_MESSAGE_HEAD.size:]))


def _chunk_records(data: bytes) -> list[Any]:
    """The schema, channel and message records inside decompressed chunk ``data``."""
    view = memoryview(data)
    records: list[Any] = []
    pos, n = 0, len(data)
    while pos < n:
        if n - pos < _RECORD_HEADER.size:
            raise _Corrupt("record header cut short inside a chunk")
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        pos += _RECORD_HEADER.size
        if length > n - pos or opcode == 0:
            raise _Corrupt(f"bad record (opcode 0x{opcode:02x}, {length} bytes) inside a chunk")
        body = view[pos:pos + length]
        pos += length
        if opcode == Opcode.MESSAGE:
            records.append(_message(body))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(_stream(bytes(body))))
        elif opcode == Opcode.CHANNEL:
            records.append(Channel.read(_stream(bytes(body))))
    return records


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _parse(opcode: int, body: bytes) -> tuple[str, Any]:
    """(kind, payload) of one top-level record; kinds as in :func:`scan_records`."""
    if opcode == Opcode.CHUNK:
        return "chunk", _chunk_records(_chunk_payload(body)[2])
    if opcode == Opcode.MESSAGE:
        return "message", _message(body)
    parsers: dict[int, tuple[str, Any]] = {
        Opcode.HEADER: ("header", Header), Opcode.SCHEMA: ("schema", Schema),
        Opcode.CHANNEL: ("channel", Channel), Opcode.METADATA: ("metadata", Metadata),
        Opcode.ATTACHMENT: ("attachment", Attachment),
    }
    if opcode in parsers:
        kind, cls = parsers[opcode]
        return kind, cls.read(_stream(body))
    if opcode in (Opcode.DATA_END, Opcode.FOOTER):
        return "end", None
    if opcode == 0:
        raise _Corrupt("record with opcode 0x00")
    return "", None  # indexes, statistics, summary offsets: never trusted, rebuilt from the data


# ----------------------------------------------------------------------------- sequential scan
def _read_magic(f: BinaryIO, state: ScanState) -> bool:
    """True if the file starts with the MCAP magic; False (state says why) if it is cut inside
    it; :class:`LogError` if it is something else."""
    magic = f.read(len(MAGIC))
    if magic == MAGIC:
        return True
    if not magic:
        state._stop("empty file (0 bytes)", 0, corrupt=False)
        return False
    if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
        state._stop("truncated inside the magic", 0, corrupt=False)
        return False
    name = state.path if state.path is not None else "the file"
    raise LogError(f"{name} is not an MCAP file (bad magic; it does not start like a .mcap log): "
                   "give the path of a .mcap log")


def scan_records(f: BinaryIO, state: ScanState) -> Iterator[tuple[str, Any, int]]:
    """Yield ``(kind, payload, offset)`` for every complete record of an MCAP stream, stopping at
    the first incomplete or corrupt record (``state`` says which and where).

    Kinds: ``"header"``, ``"schema"``, ``"channel"``, ``"metadata"``, ``"attachment"``,
    ``"chunk"`` (payload: its schema, channel and message records, CRC-checked and decompressed
    within the limits of :func:`chunk_limit_bytes`), ``"message"`` (unchunked), ``"end"``
    (DataEnd). ``offset`` [bytes]: where the record starts. Raises :class:`LogError` if the
    stream does not start with the MCAP magic.
    """
    f.seek(0, io.SEEK_END)
    state.file_size = size = f.tell()
    f.seek(0)
    if not _read_magic(f, state):
        return
    pos = state.good_end_offset = len(MAGIC)
    while True:
        head = f.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            if head:
                state._stop(f"truncated record header at offset {pos}", pos, corrupt=False)
            else:
                state._stop(f"the file ends at offset {pos} without a DataEnd record", pos,
                            corrupt=False)
            return
        opcode, length = _RECORD_HEADER.unpack(head)
        if length > size - pos - _RECORD_HEADER.size:
            state._stop(f"truncated record (opcode 0x{opcode:02x}, {length} bytes) at offset {pos}",
                        pos, corrupt=False)
            return
        try:
            kind, payload = _parse(opcode, f.read(length))
        except Exception as exc:  # noqa: BLE001 - any parse failure means a corrupt record
            state._stop(f"corrupt record (opcode 0x{opcode:02x}) at offset {pos}: {_short(exc)}",
                        pos, corrupt=True)
            return
        _note(state, kind, payload)
        if kind == "end":
            state.data_complete = True
            state.complete = _has_footer(f, size)
            state.stop_reason = "complete" if state.complete else "summary section truncated"
            state.good_end_offset = size if state.complete else pos + _RECORD_HEADER.size + length
            yield kind, payload, pos
            return
        if kind:
            yield kind, payload, pos
        pos += _RECORD_HEADER.size + length
        state.good_end_offset = pos


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:160]


def _note(state: ScanState, kind: str, payload: Any) -> None:
    """Keep the header, schemas and channels a record defines."""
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


def has_footer(path: str | Path) -> bool:
    """True if the file ``path`` ends with a footer record and the closing magic: its writer
    finished it. Only those last bytes are read; nothing in the footer is trusted or used (a
    finished file may still be damaged before it: :func:`open_log` says). Raises
    :class:`LogError` if there is no such file."""
    p = check_log_file(path)
    with open(p, "rb") as f:
        return _has_footer(f, f.seek(0, io.SEEK_END))


def _has_footer(f: BinaryIO, size: int) -> bool:
    """True if the stream ends with a footer record and the closing magic."""
    tail = _RECORD_HEADER.size + 20 + len(MAGIC)
    if size < len(MAGIC) + tail:
        return False
    here = f.tell()
    f.seek(size - tail)
    data = f.read(tail)
    f.seek(here)
    return data[0] == Opcode.FOOTER and data[-len(MAGIC):] == MAGIC


def scan_messages(path: str | Path, state: ScanState) -> Iterator[tuple[str, Any]]:
    """Like :func:`scan_records` on the file ``path`` but with chunks flattened into
    ``("message", Message)`` items (file order) and without offsets."""
    p = check_log_file(path)
    state.path = p
    with open(p, "rb") as f:
        for kind, payload, _offset in scan_records(f, state):
            if kind == "chunk":
                for rec in payload:
                    if isinstance(rec, Message):
                        yield "message", rec
            else:
                yield kind, payload


# ----------------------------------------------------------------------------- index and order
@dataclass(frozen=True)
class _Unit:
    """Where messages are: a chunk or an unchunked message record."""

    first_log_time: int  # [ns]
    offset: int  # [bytes]
    channel_ids: frozenset[int]


@dataclass
class LogIndex:
    """One pass over a log (:func:`open_log`): what :func:`iter_log_messages` needs.

    ``metadata``: name -> {key: value}; ``attachments``: name -> bytes (only with
    ``attachments=True``, else empty); ``attachment_sizes``: name -> size [bytes];
    ``state``: the scan (channels, schemas, completeness); ``units``: where the messages are.
    ``metadata_records`` / ``attachment_records``: the records themselves in file order, a name
    possibly repeated (``metadata`` keeps a name's last; attachment records, with their times
    and media type, only with ``attachments=True``), for a tool that copies them (a merge).
    """

    path: Path
    state: ScanState
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    attachment_sizes: dict[str, int] = field(default_factory=dict)
    units: list[_Unit] = field(default_factory=list)
    metadata_records: list[Metadata] = field(default_factory=list)
    attachment_records: list[Attachment] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Whether the log is a complete file (DataEnd, footer and closing magic)."""
        return self.state.complete

    @property
    def topics(self) -> list[str]:
        """Topics of the log's channels, in channel-id order (a topic may repeat)."""
        return [c.topic for _i, c in sorted(self.state.channels.items())]

    def schema_of(self, channel: Channel) -> Schema | None:
        """The schema of ``channel``: None for schema id 0 (no schema) or an id the log does
        not define."""
        return self.state.schemas.get(channel.schema_id) if channel.schema_id else None


def open_log(path: str | Path, *, attachments: bool = False,
             allow_truncated: bool = True) -> LogIndex:
    """Read the log at ``path`` once, checking every record (see the module docstring).

    Args:
        path: an MCAP file.
        attachments: also keep the attachments' bytes (``LogIndex.attachments``).
        allow_truncated: accept a file that ends early (as after a crash): its complete records
            are used (with a logged warning); if False, such a file raises
            :class:`DamagedLogError` too, as does one with no complete record at all.

    Raises:
        LogError: no such file, or not an MCAP file.
        DamagedLogError: a corrupt record (or a truncation, see ``allow_truncated``).
    """
    index = open_log_prefix(path, attachments=attachments)
    p, state = index.path, index.state
    truncated = not state.data_complete
    if state.corrupt or (truncated and (not allow_truncated or state.good_end_offset <= len(MAGIC))):
        raise DamagedLogError(describe_damage(p, state), path=p,
                              offset=state.damage_offset or 0, reason=state.stop_reason)
    if truncated:
        _log.warning("%s (reading what is there)", describe_damage(p, state))
    return index


def open_log_prefix(path: str | Path, *, attachments: bool = False) -> LogIndex:
    """The :class:`LogIndex` of what is readable in the log at ``path``: like :func:`open_log`,
    but damage never raises and nothing is logged.

    The index holds every complete record up to the first truncated or corrupt one; a chunk is
    one record, so it is indexed whole (decompressed and CRC-checked) or not at all. How far the
    file was readable is in ``index.state``: ``complete``, ``data_complete``, ``corrupt``,
    ``stop_reason``, ``damage_offset``, ``good_end_offset``. An empty file, or one cut inside or
    right after the magic, gives an empty index. :func:`open_log` is this plus its policy on
    damage; :func:`iter_log_messages` reads the index's messages.

    Raises:
        LogError: no such file, or not an MCAP file.
    """
    p = check_log_file(path)
    state = ScanState(path=p)
    index = LogIndex(path=p, state=state)
    with open(p, "rb") as f:
        for kind, payload, offset in scan_records(f, state):
            _index_record(index, kind, payload, offset, keep_attachments=attachments)
    return index


def _index_record(index: LogIndex, kind: str, payload: Any, offset: int, *,
                  keep_attachments: bool) -> None:
    if kind == "metadata":
        index.metadata[payload.name] = dict(payload.metadata)
        index.metadata_records.append(payload)
    elif kind == "attachment":
        index.attachment_sizes[payload.name] = len(payload.data)
        if keep_attachments:
            index.attachments[payload.name] = bytes(payload.data)
            index.attachment_records.append(payload)
    elif kind in ("chunk", "message"):
        msgs = [r for r in payload if isinstance(r, Message)] if kind == "chunk" else [payload]
        if msgs:
            index.units.append(_Unit(first_log_time=min(m.log_time for m in msgs), offset=offset,
                                     channel_ids=frozenset(m.channel_id for m in msgs)))


def _read_unit(f: BinaryIO, index: LogIndex, unit: _Unit) -> list[Message]:
    """The messages of ``unit``, read again (and checked again) from the file."""
    f.seek(unit.offset)
    head = f.read(_RECORD_HEADER.size)
    try:
        opcode, length = _RECORD_HEADER.unpack(head)
        body = f.read(length)
        if len(body) != length:
            raise _Corrupt("record cut short (did the file change while it was read?)")
        kind, payload = _parse(opcode, body)
    except (struct.error, _Corrupt, ValueError) as err:
        reason = f"record at offset {unit.offset} no longer reads: {_short(err)}"
        raise DamagedLogError(f"{index.path} is damaged: {reason}", path=index.path,
                              offset=unit.offset, reason=reason) from None
    if kind == "message":
        return [payload]
    return [r for r in payload if isinstance(r, Message)]


def iter_log_messages(index: LogIndex,
                      topics: Iterable[str] | None = None) -> Iterator[tuple[Channel, Message]]:
    """Yield ``(channel, message)`` of ``index``'s log in (log time, sequence, file position)
    order, only for ``topics`` if given. One chunk at a time is read again from the file (each
    chunk is merged in before the first message later than its earliest one is yielded)."""
    channels = index.state.channels
    wanted = None if topics is None else set(topics)
    ids = {cid for cid, ch in channels.items() if wanted is None or ch.topic in wanted}
    units = sorted((u for u in index.units if u.channel_ids & ids),
                   key=lambda u: (u.first_log_time, u.offset))
    heap: list[tuple[int, int, int, int, Message]] = []  # (log time, sequence, offset, k, msg)
    nxt = 0
    with open(index.path, "rb") as f:
        while nxt < len(units) or heap:
            while nxt < len(units) and (not heap or units[nxt].first_log_time <= heap[0][0]):
                unit = units[nxt]
                for k, m in enumerate(_read_unit(f, index, unit)):
                    if m.channel_id in ids:
                        heapq.heappush(heap, (m.log_time, m.sequence, unit.offset, k, m))
                nxt += 1
            if heap:
                msg = heapq.heappop(heap)[-1]
                yield channels[msg.channel_id], msg
