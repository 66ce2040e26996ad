"""Merge MCAP logs (the daemon's and the emulator's ground truth) into one indexed file.

Messages are written in ``(log_time, source index, sequence)`` order of the sources, so ties in time
are ordered deterministically, never by wall clock. Metadata and attachments of every source are kept
(first source wins on a name clash). Sources are read with the official reader.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from rover_hil.fileio import atomic_open


def _iter(path: Path, idx: int) -> Iterator[tuple[int, int, int, Schema | None, Channel, Message]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            yield (msg.log_time, idx, msg.sequence, schema, channel, msg)


Rewrite = Callable[[int, bytes], "tuple[int, bytes] | None"]


def merge_logs(dst: str | Path, srcs: Sequence[str | Path], *,
               rewrite: Mapping[str, Rewrite] | None = None) -> int:
    """Write ``dst`` from ``srcs``; returns the number of messages written.

    ``rewrite[topic](log_time_ns, data)`` may relabel a message (new log time and payload) or drop
    it (None), e.g. to put the emulator's truth on the daemon's cycle numbers.
    """
    rewrite = rewrite or {}
    paths = [Path(s) for s in srcs]
    n = 0
    with atomic_open(dst, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        w.start("", "rover_hil")
        seen_meta: set[str] = set()
        seen_att: set[str] = set()
        for p in paths:
            with open(p, "rb") as f:
                r = make_reader(f)
                for md in r.iter_metadata():
                    if md.name not in seen_meta:
                        seen_meta.add(md.name)
                        w.add_metadata(md.name, dict(md.metadata))
                for att in r.iter_attachments():
                    if att.name not in seen_att:
                        seen_att.add(att.name)
                        w.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schema_ids: dict[tuple[str, bytes], int] = {}
        channel_ids: dict[str, int] = {}
        for _t, _i, _s, schema, channel, msg in heapq.merge(*(_iter(p, i) for i, p in enumerate(paths))):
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
            n += 1
        w.finish()
    return n
