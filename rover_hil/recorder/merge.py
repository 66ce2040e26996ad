"""Merge MCAP logs (the daemon's and the emulator's ground truth) into one indexed file.

Messages are written in ``(log_time, source index, sequence)`` order of the sources (log times
after a rewrite: :func:`merge_logs`), so ties in time are ordered deterministically, never by wall
clock. Metadata and attachments of every source are kept
(first source wins on a name clash). Sources are read with :mod:`rover_hil.recorder.reading`, the
project's one tolerant reader (no index trusted, chunk sizes bounded, CRCs checked).

A source need not be complete. One without its summary (its writer was killed, or stopped on a
full disk) is read as far as it is readable (:func:`~rover_hil.recorder.reading.open_log_prefix`):
every complete, CRC-valid chunk up to the first truncated or corrupt record (a chunk is kept whole
or not at all). A source its writer finished (it ends with a footer) must be readable to its end:
if it is not, it is damaged, not cut off, and the merge fails. :class:`MergeReport` says, per
source, whether it was complete and how far it was read.

``dst`` may be one of the sources (the daemon's log, merged in place): the output goes to a
temporary file beside ``dst`` that replaces it only when the merge succeeded
(:func:`rover_hil.fileio.atomic_open`); when anything fails (a full disk, an unreadable complete
source), the exception propagates and ``dst`` is untouched.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from rover_hil.fileio import atomic_open
from rover_hil.recorder.reading import (
    DamagedLogError,
    LogError,
    describe_damage,
    has_footer,
    iter_log_messages,
    open_log_prefix,
)
from rover_hil.telemetry.schemas import TIME_METADATA_NAME

__all__ = ["MergeReport", "Rewrite", "SourceRead", "is_complete", "merge_logs", "time_origin_ns"]

Rewrite = Callable[[int, bytes], "tuple[int, bytes] | None"]

_Item = tuple[int, int, int, "Schema | None", Channel, bytes]


@dataclass(frozen=True)
class SourceRead:
    """How far one source was read.

    ``complete``: the file is complete (readable to its DataEnd, footer and closing magic) and
    every message was read; else it was read up to ``reason`` (the first truncated or corrupt
    record). ``messages``: messages read;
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
    """True when ``path`` is a complete MCAP file: readable to its DataEnd, footer and closing
    magic (``LogIndex.complete`` of :mod:`rover_hil.recorder.reading`); False when it is
    missing, not MCAP, truncated or corrupt."""
    try:
        return open_log_prefix(path).complete
    except LogError:
        return False


class _Source:
    """One source: its metadata, attachments and messages, read whole or as far as readable.

    Raises :class:`~rover_hil.recorder.reading.DamagedLogError` for a finished (footer) source
    that is not readable to its end, ``LogError`` for a missing or non-MCAP one."""

    def __init__(self, path: Path, idx: int) -> None:
        self.path, self.idx = path, idx
        self.index = index = open_log_prefix(path, attachments=True)
        state = index.state
        self.complete = state.complete
        if not self.complete and has_footer(path):
            raise DamagedLogError(describe_damage(path, state), path=index.path,
                                  offset=state.damage_offset or 0, reason=state.stop_reason)
        self.metadata = index.metadata_records
        self.attachments = index.attachment_records
        self.messages = 0
        self.written = 0
        if self.complete:
            self.reason = "complete"
        elif state.corrupt:
            self.reason = f"unreadable from a record on ({state.stop_reason})"
        else:
            self.reason = "truncated (the file ends inside a record or before its summary)"

    def iter_messages(self, rewrite: Mapping[str, Rewrite], t0_ns: int) -> Iterator[_Item]:
        """``(log_time, idx, sequence, schema, channel, data)`` in (log time, sequence) order,
        relabelled by ``rewrite`` (its control time plus ``t0_ns``; dropped ones left out)."""
        schema_of, idx = self.index.schema_of, self.idx
        for channel, msg in iter_log_messages(self.index):
            self.messages += 1
            log_time, data = msg.log_time, msg.data
            fn = rewrite.get(channel.topic)
            if fn is not None:
                relabelled = fn(log_time, data)
                if relabelled is None:
                    continue
                log_time, data = relabelled[0] + t0_ns, relabelled[1]
            yield (log_time, idx, msg.sequence, schema_of(channel), channel, data)

    def read(self) -> SourceRead:
        """What was read (after :meth:`iter_messages` ran)."""
        return SourceRead(str(self.path), self.complete, self.messages, self.written, self.reason,
                          {m.name: dict(m.metadata) for m in self.metadata})


def time_origin_ns(metadata: Mapping[str, Mapping[str, str]]) -> int:
    """The log's time origin [ns, unix epoch] from its metadata by name (the daemon's
    ``rover_hil.time`` record, ``t0_unix_ns``); 0 for a log without one (older logs, whose log
    times are control time)."""
    try:
        return int(metadata.get(TIME_METADATA_NAME, {}).get("t0_unix_ns", 0))
    except ValueError:
        return 0


def merge_logs(dst: str | Path, srcs: Sequence[str | Path], *,
               rewrite: Mapping[str, Rewrite] | None = None) -> MergeReport:
    """Write ``dst`` from ``srcs`` (``dst`` may be one of them); returns the :class:`MergeReport`.

    ``rewrite[topic](log_time_ns, data)`` may relabel a message (new payload and its *control*
    time [ns since the run's start]) or drop it (None), e.g. to put the emulator's truth on the
    daemon's cycle numbers; the merge adds the time origin of the first source that has one
    (:func:`time_origin_ns`: the daemon's start), so a relabelled message gets the log time of
    the daemon's messages of the same cycle. Raises ``OSError``
    (e.g. disk full), :class:`~rover_hil.recorder.reading.DamagedLogError` for a complete source
    that cannot be read to its end, or ``LogError`` for a missing or non-MCAP source; ``dst`` is
    then untouched.
    """
    rewrite = rewrite or {}
    sources = [_Source(Path(s), i) for i, s in enumerate(srcs)]
    t0 = next((t for t in (time_origin_ns({m.name: m.metadata for m in src.metadata}) for src in sources) if t), 0)
    n = 0
    with atomic_open(dst, "wb") as fh:  # (it keeps dst's permissions)
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024, enable_data_crcs=True)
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
        for log_time, i, seq, schema, channel, data in heapq.merge(*(s.iter_messages(rewrite, t0) for s in sources)):
            key = (schema.name, schema.data) if schema is not None else ("", b"")
            if key not in schema_ids:
                schema_ids[key] = (w.register_schema(schema.name, schema.encoding, schema.data)
                                   if schema is not None else 0)
            if channel.topic not in channel_ids:
                channel_ids[channel.topic] = w.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[key], dict(channel.metadata))
            w.add_message(channel_ids[channel.topic], log_time, data, log_time, sequence=seq)
            sources[i].written += 1
            n += 1
        w.finish()
    return MergeReport(n, tuple(s.read() for s in sources))
