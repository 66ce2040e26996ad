"""rover_hil.recorder.reading on mcap's StreamReader (issue 14): same records as the official
reader, the data-section CRC checked, and no length read from the file trusted."""

from __future__ import annotations

import io
import struct
import tracemalloc
from pathlib import Path

import pytest
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import DataEnd, Footer, Header
from mcap.writer import CompressionType, Writer

from rover_hil.recorder.reading import (
    MAGIC,
    DamagedLogError,
    ScanState,
    iter_log_messages,
    open_log,
    open_log_prefix,
    scan_messages,
)

LOGS = Path(__file__).resolve().parents[1] / "logs"


def _record(rec: object) -> bytes:
    b = RecordBuilder()
    rec.write(b)  # type: ignore[attr-defined]
    return b.end()


def _raw(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _tiny(compression: CompressionType = CompressionType.ZSTD) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, compression=compression, chunk_size=4096, enable_data_crcs=True)
    w.start("rover_hil", "test")
    w.add_metadata("config", {"yaml": "name: lru"})
    cid = w.register_channel("/x", "json", w.register_schema("S", "jsonschema", b"{}"))
    for i in range(300):
        w.add_message(cid, i * 1000, b'{"i": %d}' % i, i * 1000, i)
    w.finish()
    return buf.getvalue()


@pytest.mark.parametrize("name", ["tcp-regulation.mcap", "torque-limit.mcap"])
def test_messages_are_those_of_the_official_reader(name: str) -> None:
    path = LOGS / name
    ours = [(ch.topic, m.log_time, m.sequence, m.data) for ch, m in iter_log_messages(open_log(path))]
    with open(path, "rb") as f:
        theirs = [(ch.topic, m.log_time, m.sequence, m.data)
                  for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert sorted(ours) == sorted(theirs) and len(ours) > 1000
    assert [t for _c, t, _s, _d in ours] == sorted(t for _c, t, _s, _d in ours)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4,
                                         CompressionType.NONE])
def test_every_compression_reads(compression: CompressionType, tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    path.write_bytes(_tiny(compression))
    index = open_log(path)
    assert index.complete and index.state.chunks > 1
    assert [m.sequence for _c, m in iter_log_messages(index)] == list(range(300))
    assert index.metadata == {"config": {"yaml": "name: lru"}}


def test_a_changed_byte_outside_the_chunks_is_found_by_the_data_section_crc(tmp_path: Path) -> None:
    blob = bytearray(_tiny())
    at = blob.index(b"name: lru") + 6  # inside the metadata record: no chunk CRC covers it
    blob[at] ^= 0x20
    path = tmp_path / "changed.mcap"
    path.write_bytes(bytes(blob))
    state = ScanState()
    kinds = [k for k, _p in scan_messages(path, state)]
    assert "metadata" in kinds and kinds.count("message") == 300  # all before DataEnd is yielded
    assert state.corrupt and not state.complete
    assert "corrupt record (opcode 0x0f)" in state.stop_reason
    assert "data section CRC mismatch" in state.stop_reason
    with pytest.raises(DamagedLogError, match="data section CRC mismatch"):
        open_log(path)


def test_a_field_longer_than_its_record_is_corruption_and_is_never_allocated(tmp_path: Path) -> None:
    # a Header whose profile string claims 2 GiB inside a 12-byte record
    evil = _raw(0x01, struct.pack("<I", 2**31) + b"x" * 8)
    path = tmp_path / "evil.mcap"
    path.write_bytes(MAGIC + evil + _record(DataEnd(data_section_crc=0)))
    tracemalloc.start()
    try:
        index = open_log_prefix(path)
        _size, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    assert index.state.corrupt and index.state.damage_offset == len(MAGIC)
    assert "runs past the end of its record" in index.state.stop_reason


def test_a_message_shorter_than_its_header_is_corruption(tmp_path: Path) -> None:
    path = tmp_path / "short.mcap"
    path.write_bytes(MAGIC + _record(Header(profile="", library="x")) + _raw(0x05, b"\0" * 10)
                     + _record(DataEnd(data_section_crc=0)))
    index = open_log_prefix(path)
    assert index.state.corrupt and "corrupt record (opcode 0x05)" in index.state.stop_reason
    assert index.state.header is not None and index.state.header.library == "x"


def test_unknown_records_and_indexes_are_skipped(tmp_path: Path) -> None:
    blob = _tiny()
    head_end = len(MAGIC) + 9 + struct.unpack_from("<Q", blob, len(MAGIC) + 1)[0]
    crafted = blob[:head_end] + _raw(0x80, b"future record") + blob[head_end:]
    path = tmp_path / "future.mcap"
    path.write_bytes(crafted)
    index = open_log_prefix(path)
    # the data CRC no longer matches (the writer did not write the extra record); all is read
    assert index.state.corrupt and "data section CRC mismatch" in index.state.stop_reason
    assert sum(1 for _ in iter_log_messages(index)) == 300


def test_a_footer_without_data_end_ends_the_data(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    path.write_bytes(MAGIC + _record(Header(profile="", library="x"))
                     + _record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0))
                     + MAGIC)
    index = open_log(path)
    assert index.complete and index.state.header is not None
