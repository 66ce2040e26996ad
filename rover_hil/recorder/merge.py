"""Merge MCAP logs (the daemon's and the emulator's ground truth) into one indexed file.

Messages are written in ``(log_time, source index, sequence)`` order of the sources, so ties in time
are ordered deterministically, never by wall clock. Metadata and attachments of every source are kept
(first source wins on a name clash). Sources are read with the official reader.

A source need not be complete. One without its summary (its writer was killed, or stopped on a
full disk) is read in file order with the official stream reader, as far as it is readable: every
complete, CRC-valid chunk up to the first truncated or corrupt record (a chunk is kept whole or not
at all). :class:`MergeReport` says, per source, whether it was complete and how far it was read.

``dst`` may be one of the sources (the daemon's log, merged in place): the output goes to a
temporary file beside ``dst`` that replaces it only when the merge succeeded
(:func:`rover_hil.fileio.atomic_open`); when anything fails (a full disk, an unreadable complete
source), the exception propagates and ``dst`` is untouched.
"""

from __future__ import annotations

import heapq
import os
import stat
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from rover_hil.fileio import atomic_open

__all__ = ["MergeReport", "Rewrite", "SourceRead", "is_complete", "merge_logs"]

Rewrite = Callable[[int, bytes], "tuple[int, bytes] | None"]

_Item = tuple[int, int, int, "Schema | None", Channel, Message]


@dataclass(frozen=True)
class SourceRead:
    """How far one source was read.

    ``complete``: the file has its summary and every message was read; else it was read in file
    order up to ``reason`` (the first truncated or corrupt record). ``messages``: messages read;
    ``written``: of them, written to the output (a rewrite may drop some). ``metadata``: its
    metadata records by name (also those a first source's record of the same name shadowed).
    """

    path: str
    complete: bool
    messages: int
    written: int
    reason: str
    metadata: Mapping[str, Mapping[str, str]] = field(default_factory=dict)


@dataclass(frozen=True)
class MergeReport:
    """Result of :func:`merge_logs`: messages written and what was read of each source."""

    messages: int
    sources: tuple[SourceRead, ...]

    @property
    def complete(self) -> bool:
        """Every source was complete (nothing was cut off)."""
        return all(s.complete for s in self.sources)


def is_complete(path: str | Path) -> bool:
    """True when ``path`` is an MCAP file with its summary section (its writer finished it)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - any failure to find the summary means "not complete"
        return False


class _Exact:
    """A file whose ``read(n)`` returns exactly ``n`` bytes or raises :class:`EndOfFile`: the
    stream reader then stops at a record cut off by the end of the file instead of parsing the
    short rest."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EndOfFile()
        return data


class _Source:
    """One source: its metadata, attachments and messages, read whole or as far as readable."""

    def __init__(self, path: Path, idx: int) -> None:
        self.path, self.idx = path, idx
        self.metadata: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.complete = is_complete(path)
        self.messages = 0
        self.written = 0
        self.reason = "complete"
        self._in_order = True
        if self.complete:
            with open(path, "rb") as f:
                r = make_reader(f)
                self.metadata = list(r.iter_metadata())
                self.attachments = list(r.iter_attachments())
        else:  # first pass: metadata, attachments, how many messages, whether in log-time order
            last = None
            for rec in self._records():
                if isinstance(rec, Metadata):
                    self.metadata.append(rec)
                elif isinstance(rec, Attachment):
                    self.attachments.append(rec)
                elif isinstance(rec, Message):
                    self.messages += 1
                    if last is not None and rec.log_time < last:
                        self._in_order = False
                    last = rec.log_time

    def _records(self) -> Iterator[Any]:
        """Records of an incomplete file in file order, up to the first unreadable one (its
        cause in ``reason``)."""
        with open(self.path, "rb") as f:
            try:
                yield from StreamReader(_Exact(f), validate_crcs=True).records  # type: ignore[arg-type]
                self.reason = "read to its end"
            except EndOfFile:
                self.reason = "truncated (the file ends inside a record or before its summary)"
            except Exception as err:  # noqa: BLE001 - a corrupt record ends what is readable
                self.reason = f"unreadable from a record on ({type(err).__name__}: {err})"

    def iter_messages(self) -> Iterator[_Item]:
        """``(log_time, idx, sequence, schema, channel, message)`` in log-time order."""
        if self.complete:
            with open(self.path, "rb") as f:
                for schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
                    self.messages += 1
                    yield (msg.log_time, self.idx, msg.sequence, schema, channel, msg)
            return
        items = self._stream_messages()
        if not self._in_order:  # (events may be written after a later cycle's record)
            items = iter(sorted(items, key=lambda it: it[0]))
        yield from items

    def _stream_messages(self) -> Iterator[_Item]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        left = self.messages  # (the first pass's count: the same prefix, however the tail reads)
        reason = self.reason
        for rec in self._records():
            if left <= 0:
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                left -= 1
                ch = channels.get(rec.channel_id)
                if ch is not None:
                    yield (rec.log_time, self.idx, rec.sequence, schemas.get(ch.schema_id), ch, rec)
        self.reason = reason

    def read(self) -> SourceRead:
        """What was read (after :meth:`iter_messages` ran)."""
        return SourceRead(str(self.path), self.complete, self.messages, self.written, self.reason,
                          {m.name: dict(m.metadata) for m in self.metadata})


def merge_logs(dst: str | Path, srcs: Sequence[str | Path], *,
               rewrite: Mapping[str, Rewrite] | None = None) -> MergeReport:
    """Write ``dst`` from ``srcs`` (``dst`` may be one of them); returns the :class:`MergeReport`.

    ``rewrite[topic](log_time_ns, data)`` may relabel a message (new log time and payload) or drop
    it (None), e.g. to put the emulator's truth on the daemon's cycle numbers. Raises ``OSError``
    (e.g. disk full) or the reader's error for a complete source that cannot be read; ``dst`` is
    then untouched.
    """
    rewrite = rewrite or {}
    sources = [_Source(Path(s), i) for i, s in enumerate(srcs)]
    n = 0
    try:  # the merged file replaces dst with dst's permissions (not the temporary file's 0600)
        mode: int | None = stat.S_IMODE(os.stat(dst).st_mode)
    except OSError:
        mode = None
    with atomic_open(dst, "wb") as fh:
        if mode is not None:
            os.fchmod(fh.fileno(), mode)
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start("", "rover_hil")
        seen_meta: set[str] = set()
        seen_att: set[str] = set()
        for src in sources:
            for md in src.metadata:
                if md.name not in seen_meta:
                    seen_meta.add(md.name)
                    w.add_metadata(md.name, dict(md.metadata))
            for att in src.attachments:
                if att.name not in seen_att:
                    seen_att.add(att.name)
                    w.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schema_ids: dict[tuple[str, bytes], int] = {}
        channel_ids: dict[str, int] = {}
        for _t, i, _s, schema, channel, msg in heapq.merge(*(s.iter_messages() for s in sources)):
            key = (schema.name, schema.data) if schema is not None else ("", b"")
            if key not in schema_ids:
                schema_ids[key] = (w.register_schema(schema.name, schema.encoding, schema.data)
                                   if schema is not None else 0)
            if channel.topic not in channel_ids:
                channel_ids[channel.topic] = w.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[key], dict(channel.metadata))
            log_time, data = msg.log_time, msg.data
            fn = rewrite.get(channel.topic)
            if fn is not None:
                relabelled = fn(log_time, data)
                if relabelled is None:
                    continue
                log_time, data = relabelled
            w.add_message(channel_ids[channel.topic], log_time, data, log_time, sequence=msg.sequence)
            sources[i].written += 1
            n += 1
        w.finish()
    return MergeReport(n, tuple(s.read() for s in sources))
