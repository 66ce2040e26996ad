"""Safe reading of MCAP logs: the one place where rover_hil parses a log file.

A log is untrusted input: a crash leaves it truncated, a disk flips a bit, anyone can craft one.
So nothing here trusts a length, a size or an index read from the file:

* records are read one after the other from the magic on; a record whose length runs past the
  end of the file is a *truncation*, a record that does not parse is *corruption*;
* a chunk's stated uncompressed size must be plausible, at most :func:`chunk_limit_bytes` of its
  compressed size (:data:`MAX_COMPRESSION_RATIO` times it, never more than
  :data:`MAX_CHUNK_BYTES`), decompression never produces more than that stated size, and the
  CRC of the decompressed bytes is checked. A chunk that lies is corruption;
* the data section's CRC (DataEnd) is checked when the writer wrote one (mcap's
  ``enable_data_crcs``): a changed byte outside any chunk is corruption at DataEnd;
* the summary section (indexes, statistics) is never read: where the messages are is rebuilt
  from the data section itself, so a lying index cannot point anywhere.

Who does what. The records are read by the official ``mcap`` package's
:class:`mcap.stream_reader.StreamReader` (``emit_chunks=True``: chunks come unparsed;
``validate_crcs``: the DataEnd CRC) and parsed by its record classes. Our own code is kept for
exactly what the library cannot guarantee, each shown by a test in tests/test_reading_stream.py
or tests/cli/test_bad_logs.py:

* *Lengths* (:class:`_Framed`, the stream StreamReader reads from): StreamReader passes every
  length from the file straight to ``read(n)``. CPython's buffered ``read(n)`` allocates ``n``
  bytes before reading (``read(2**30)`` on a 5-byte file peaks at 1 GiB), a field may run on into
  the next record, a Message record shorter than its header reads ``read(negative)`` (all that is
  left), and a read cut short by the end of the file is accepted as is. ``_Framed`` checks each
  record's length against the rest of the file (a truncation, with the record's opcode, length
  and offset, before anything is allocated) and each field against its record (corruption).
* *Chunks* (:func:`_chunk_records`): mcap's ``breakup_chunk`` decompresses what the frame says,
  not what the chunk may hold (a zstd frame whose header says 64 MiB inflates to 64 MiB in a
  chunk claiming 1000 bytes; lz4 has no bound at all) and then parses the records inside
  without bounds (a message that runs past the chunk's end, or one of 10 bytes, is returned as
  a message). So the size bound, the bounded decompression, the CRC and the loop over a chunk's
  records (Schema and Channel parsed by mcap's classes; messages by one ``struct`` unpack, since
  going through StreamReader field by field made reading a golden log 2.4 times slower) are ours.
* *The footer* (:func:`has_footer`): only the file's last 37 bytes are looked at; StreamReader
  would read the whole summary section to get there.
* The index records after each chunk are skipped unparsed (:class:`_DataReader`, through
  StreamReader's ``_read_record`` hook): parsing them cost about a fifth of the read time,
  for nothing.

Read speed (logs/tcp-regulation.mcap, 2419 messages, best of 9 in-process on the shared 2-core
machine, the former hand-written reader / this one): ``open_log`` 12.0 / 9.8 ms (the index pass
no longer copies message data), ``open_log`` and every message 24.1 / 21.5 ms,
``scan_messages`` (what ``log info`` reads) 11.5 / 11.8 ms; the whole ``rover-hil log info``
process 260 / 266 ms (fastest of 20), median 319 / 317 ms.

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
from typing import IO, Any, BinaryIO, cast

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import CRCValidationError, StreamReader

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


def _chunk_records(chunk: Chunk, *, heads: bool = False) -> list[Any]:
    """The schema, channel and message records of ``chunk`` (from :class:`StreamReader` with
    ``emit_chunks``), after checking its claimed size (:func:`chunk_limit_bytes`), decompressing
    at most that many bytes and checking the CRC. Raises :class:`_Corrupt` if the chunk lies.
    With ``heads``, a message is only its ``(channel id, log time)`` (all an index needs)."""
    compression, data, size = chunk.compression, chunk.data, chunk.uncompressed_size
    if len(compression) > 64:
        raise _Corrupt("chunk compression name longer than 64 characters")
    limit = len(data) if compression == "" else chunk_limit_bytes(len(data))
    if size > limit:
        raise _Corrupt(f"chunk claims {size} uncompressed bytes from {len(data)} compressed; "
                       f"at most {limit} is plausible")
    out = _decompress(compression, data, size)
    if chunk.uncompressed_crc != 0 and zlib.crc32(out) != chunk.uncompressed_crc:
        raise _Corrupt("chunk CRC mismatch")
    return _chunk_content(out, heads)


def _chunk_content(data: bytes, heads: bool) -> list[Any]:
    """The schema, channel and message records inside decompressed chunk ``data``: our own loop
    (why, not StreamReader: the module docstring), each record bounded by the chunk; messages as
    ``(channel id, log time)`` with ``heads``."""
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
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise _Corrupt(f"message record of {length} bytes, shorter than its header")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, pos)
            if heads:
                records.append((channel_id, log_time))
            else:
                records.append(Message(channel_id, log_time,  # (positional: the dataclass's order)
                                   bytes(view[pos + _MESSAGE_HEAD.size:pos + length]),
                                   publish_time, sequence))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            body = io.BytesIO(view[pos:pos + length])
            framed = _Framed(body, 0, length, inside_chunk=True)
            framed._end = length  # one record's fields, without its header
            rec = (Schema if opcode == Opcode.SCHEMA else Channel).read(ReadDataStream(
                cast("IO[bytes]", framed)))
            records.append(rec)
        pos += length
    return records


# ----------------------------------------------------------------------------- record framing
class _End(Exception):
    """Internal: the stream ends at a record boundary (``_Framed.read`` of the next opcode)."""


class _Truncated(Exception):
    """Internal: the file ends inside a record (or its header); the text says where."""


class _Framed:
    """The byte stream :class:`StreamReader` reads, bounded by MCAP's record framing.

    StreamReader reads a record's opcode (1 byte) and length (8 bytes) at a record boundary and
    then its fields, each with a ``read(n)`` whose ``n`` comes from the file. That ``n`` is not
    checked against anything: CPython's buffered ``read(n)`` allocates ``n`` bytes before it
    reads, a field may run on into the next record, a Message shorter than its own header reads
    ``read(negative)`` (everything that is left), and a read cut short by the end of the data is
    silently accepted. So this object, not the library, checks every length against what is
    there: a record's length against the rest of the data (beyond it: :class:`_Truncated` for a
    file, :class:`_Corrupt` inside a chunk), each field against the end of its record
    (:class:`_Corrupt`), opcode 0 (:class:`_Corrupt`); at the end of the data on a record
    boundary it raises :class:`_End`. ``record_start`` / ``opcode``: the record being read
    (after StreamReader yields a record: that record).
    """

    __slots__ = ("_end", "_f", "_head", "_inside", "_limit", "_pos", "opcode", "record_start")

    def __init__(self, f: BinaryIO, pos: int, limit: int, *, inside_chunk: bool = False,
                 magic: bool = False) -> None:
        self._f, self._pos, self._limit, self._inside = f, pos, limit, inside_chunk
        self._end = pos + len(MAGIC) if magic else pos  # end of the current record (or magic)
        self._head = b""  # a record's length bytes, read with its opcode, handed out next
        self.record_start, self.opcode = pos, -1

    def read(self, n: int) -> bytes:
        """``n`` bytes of the current record (see the class docstring for what is refused)."""
        pos = self._pos
        if 0 <= n and pos + n <= self._end and not self._head:  # inside a record: the usual case
            data = self._f.read(n)
            if len(data) != n:
                raise _Truncated(f"the file got shorter while it was read (at offset {pos})")
            self._pos = pos + n
            return data
        if self._head and n == len(self._head):  # the length of the record whose opcode was read
            data, self._head = self._head, b""
            self._pos = pos + n
            return data
        if pos == self._end and n == 1:
            return self._record_header()
        raise _Corrupt(f"a field of {n} bytes runs past the end of its record "
                       f"(record of {self._end - self.record_start - 9} bytes)")

    def _record_header(self) -> bytes:
        pos, rest = self._pos, self._limit - self._pos
        self.record_start, self.opcode = pos, -1
        if rest <= 0:
            raise _End
        head = self._f.read(min(rest, _RECORD_HEADER.size))
        if len(head) < _RECORD_HEADER.size:
            if self._inside:
                raise _Corrupt("record header cut short inside a chunk")
            raise _Truncated(f"truncated record header at offset {pos}")
        opcode, length = _RECORD_HEADER.unpack(head)
        self.opcode = opcode
        if length > rest - _RECORD_HEADER.size or opcode == 0:
            if self._inside:
                raise _Corrupt(f"bad record (opcode 0x{opcode:02x}, {length} bytes) inside a chunk")
            if opcode == 0:
                raise _Corrupt("record with opcode 0x00")
            raise _Truncated(f"truncated record (opcode 0x{opcode:02x}, {length} bytes) "
                             f"at offset {pos}")
        self._end = pos + _RECORD_HEADER.size + length
        self._head = head[1:]
        self._pos = pos + 1
        return head[:1]


def _kind(rec: Any) -> str:
    """The :func:`scan_records` kind of a top-level record; ``""`` for those never used
    (indexes, statistics, summary offsets: rebuilt from the data, never trusted)."""
    return _KINDS.get(type(rec), "")


_KINDS: dict[type, str] = {Header: "header", Schema: "schema", Channel: "channel",
                           Metadata: "metadata", Attachment: "attachment", Chunk: "chunk",
                           Message: "message", DataEnd: "end", Footer: "end"}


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


class _DataReader(StreamReader):
    """StreamReader that skips (reads past, unparsed) the records :func:`scan_records` never
    uses: a log has a message index after every chunk, and parsing them would make a read 20 %
    slower for nothing. Relies on StreamReader's ``_read_record(opcode, length)`` hook (mcap
    1.x); without it (another version) everything is parsed as before, only slower."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode in _UNUSED:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


#: records never used (indexes, statistics, summary offsets: never trusted, rebuilt from the data)
_UNUSED = frozenset({Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX,
                     Opcode.METADATA_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET})


def _records_at(f: BinaryIO, offset: int, limit: int) -> tuple[_Framed, Iterator[Any]]:
    """A framed stream from ``offset`` (a record boundary, or 0: the magic) and StreamReader's
    records of it (chunks unparsed; with CRCs: the data section's is checked at DataEnd when
    reading from the magic)."""
    f.seek(offset)
    framed = _Framed(f, offset, limit, magic=offset == 0)
    reader = _DataReader(cast("IO[bytes]", framed), skip_magic=offset != 0, emit_chunks=True,
                          validate_crcs=offset == 0, record_size_limit=None)
    return framed, reader.records


def scan_records(f: BinaryIO, state: ScanState) -> Iterator[tuple[str, Any, int]]:
    """Yield ``(kind, payload, offset)`` for every complete record of an MCAP stream, stopping at
    the first incomplete or corrupt record (``state`` says which and where).

    Kinds: ``"header"``, ``"schema"``, ``"channel"``, ``"metadata"``, ``"attachment"``,
    ``"chunk"`` (payload: its schema, channel and message records, CRC-checked and decompressed
    within the limits of :func:`chunk_limit_bytes`), ``"message"`` (unchunked), ``"end"``
    (DataEnd). ``offset`` [bytes]: where the record starts. Raises :class:`LogError` if the
    stream does not start with the MCAP magic.
    """
    return _scan(f, state, heads=False)


def _scan(f: BinaryIO, state: ScanState, *, heads: bool) -> Iterator[tuple[str, Any, int]]:
    """:func:`scan_records`; with ``heads`` a chunk's messages are only ``(channel id, log time)``
    (:func:`open_log_prefix`: skips copying every message's data in the index pass)."""
    f.seek(0, io.SEEK_END)
    state.file_size = size = f.tell()
    f.seek(0)
    if not _read_magic(f, state):
        return
    state.good_end_offset = len(MAGIC)
    framed, records = _records_at(f, 0, size)
    while True:
        try:
            rec = next(records)
            kind = _kind(rec)
            payload = _chunk_records(rec, heads=heads) if kind == "chunk" else rec
        except _End:
            pos = framed.record_start
            state._stop(f"the file ends at offset {pos} without a DataEnd record", pos,
                        corrupt=False)
            return
        except _Truncated as exc:
            state._stop(str(exc), framed.record_start, corrupt=False)
            return
        except CRCValidationError as exc:  # (of DataEnd: the chunks' CRCs are ours)
            pos = framed.record_start
            state._stop(f"corrupt record (opcode 0x{framed.opcode:02x}) at offset {pos}: data "
                        f"section CRC mismatch (expected {exc.expected:#010x}, the bytes before it "
                        f"give {exc.actual:#010x}: a record before it was changed)", pos,
                        corrupt=True)
            return
        except Exception as exc:  # noqa: BLE001 - any parse failure means a corrupt record
            pos = framed.record_start
            state._stop(f"corrupt record (opcode 0x{framed.opcode & 0xFF:02x}) at offset {pos}: "
                        f"{_short(exc)}", pos, corrupt=True)
            return
        pos, end = framed.record_start, framed._end
        _note(state, kind, payload)
        if kind == "end":
            state.data_complete = True
            state.complete = _has_footer(f, size)
            state.stop_reason = "complete" if state.complete else "summary section truncated"
            state.good_end_offset = size if state.complete else end
            yield kind, None, pos
            return
        if kind:
            yield kind, payload, pos
        state.good_end_offset = end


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
        for kind, payload, offset in _scan(f, state, heads=True):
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
        # (a chunk's messages are (channel id, log time) here: _scan(heads=True))
        msgs = ([r for r in payload if type(r) is tuple] if kind == "chunk"
                else [(payload.channel_id, payload.log_time)])
        if msgs:
            index.units.append(_Unit(first_log_time=min(t for _c, t in msgs), offset=offset,
                                     channel_ids=frozenset(c for c, _t in msgs)))


def _read_unit(f: BinaryIO, index: LogIndex, unit: _Unit) -> list[Message]:
    """The messages of ``unit``, read again (and checked again) from the file."""
    size = f.seek(0, io.SEEK_END)
    _framed, records = _records_at(f, unit.offset, size)
    try:
        rec = next(records)
        if isinstance(rec, Message):
            return [rec]
        if not isinstance(rec, Chunk):
            raise _Corrupt(f"a record of another kind ({type(rec).__name__}) is there now")
        return [r for r in _chunk_records(rec) if isinstance(r, Message)]
    except Exception as err:  # noqa: BLE001 - whatever no longer parses: the file changed
        reason = (f"record at offset {unit.offset} no longer reads (did the file change while it "
                  f"was read?): {_short(err)}")
        raise DamagedLogError(f"{index.path} is damaged: {reason}", path=index.path,
                              offset=unit.offset, reason=reason) from None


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
