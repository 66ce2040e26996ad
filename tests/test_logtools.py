"""Log tools: recover (truncation, corruption), CSV export, info, read_messages (raw CAN
export: tests/test_can_export.py)."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import struct
import tempfile
from functools import cache
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from rover_hil.errors import ConfigError
from rover_hil.recorder.logtools import (
    DamagedLogError,
    LogError,
    LogUsageError,
    export_csv,
    info,
    read_messages,
    recover,
)
from rover_hil.recorder.reading import (
    MAX_CHUNK_BYTES,
    MAX_COMPRESSION_RATIO,
    MIN_CHUNK_ALLOWANCE_BYTES,
    chunk_limit_bytes,
    open_log,
)
from rover_hil.recorder.writer import Recorder
from rover_hil.telemetry import schemas as S

CYCLE = S.topic("lru", "tlm", "cycle")
EVT = S.topic("lru", "evt", "safety")
T0 = 1_700_000_000_000_000_000


def raw_topic(bus: str) -> str:
    return S.topic("lru", "raw", "can", bus)


@cache
def reference_log() -> tuple[bytes, list[tuple[int, int, list[tuple[str, int, bytes]]]]]:
    """A small multi-chunk log and, per chunk, (start, end offset, messages) from its index."""
    tmp = Path(tempfile.mkdtemp(prefix="rover_hil_ref_"))
    path = tmp / "ref.mcap"
    with Recorder(
        path,
        metadata={"rover_hil": {"rover_id": "lru"}},
        attachments={"lru.urdf": b"<robot name='lru'/>" * 20},
        chunk_size_bytes=2048,
    ) as r:
        r.register(CYCLE, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.register(EVT, "foxglove.Log", S.LOG_SCHEMA)
        for i in range(400):
            t = T0 + i * 4_000_000
            r.record(CYCLE, t, {"cycle": i, "t": i * 0.004, "u": [float(i)] * 10})
            if i % 37 == 0:
                r.record(EVT, t, S.log_record(t, "info", f"e{i}"))
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.id: c.topic for c in summary.channels.values()}
    chunks = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        # decode this chunk record on its own with mcap's chunk decoder
        body = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        msgs = [(topics[m.channel_id], m.log_time, m.data) for m in breakup_chunk(chunk)
                if isinstance(m, Message)]
        chunks.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, msgs))
    shutil.rmtree(tmp)
    return data, chunks


def recovered_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # complete, indexed
        return [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(
            log_time_order=False)]


def test_reference_log_has_many_chunks() -> None:
    _, chunks = reference_log()
    assert len(chunks) >= 8
    assert sum(len(m) for *_, m in chunks) == 400 + 11


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_recover_truncated_keeps_every_complete_chunk(data: st.DataObject) -> None:
    blob, chunks = reference_log()
    cut = data.draw(st.integers(0, len(blob)), label="cut")
    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d) / "cut.mcap", Path(d) / "rec.mcap"
        src.write_bytes(blob[:cut])
        rep = recover(src, dst)
        got = recovered_messages(dst)
    expected = [m for start, end, msgs in chunks if end <= cut for m in msgs]
    assert got == expected
    assert rep.messages_kept == len(expected)
    assert rep.chunks_kept == sum(1 for _s, end, _m in chunks if end <= cut)
    if cut < len(blob) - 8:
        assert rep.status in ("recovered", "empty")
    assert 0 <= rep.bytes_discarded <= cut


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_recover_corrupt_byte_never_crashes(data: st.DataObject) -> None:
    """A flipped byte inside a chunk stops recovery at that chunk (CRC), keeping those before."""
    blob, chunks = reference_log()
    k = data.draw(st.integers(0, len(chunks) - 1), label="chunk")
    start, end, _ = chunks[k]
    pos = data.draw(st.integers(start + 9 + 28, end - 1), label="pos")  # inside the payload
    bad = bytearray(blob)
    bad[pos] ^= 0xFF
    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d) / "bad.mcap", Path(d) / "rec.mcap"
        src.write_bytes(bytes(bad))
        rep = recover(src, dst)
        got = recovered_messages(dst)
    before = [m for _s, _e, msgs in chunks[:k] for m in msgs]
    assert got[: len(before)] == before
    assert rep.chunks_kept >= k
    assert rep.status in ("recovered", "complete")


def test_recover_complete_file_is_a_copy(tmp_path: Path) -> None:
    blob, chunks = reference_log()
    src = tmp_path / "full.mcap"
    src.write_bytes(blob)
    rep = recover(src, tmp_path / "copy.mcap")
    assert rep.status == "complete" and rep.bytes_discarded == 0
    assert recovered_messages(tmp_path / "copy.mcap") == [m for *_, ms in chunks for m in ms]
    with open(tmp_path / "copy.mcap", "rb") as f:
        reader = make_reader(f)
        assert [a.name for a in reader.iter_attachments()] == ["lru.urdf"]
        assert "rover_hil" in {m.name for m in reader.iter_metadata()}
    with pytest.raises(LogError, match="differ"):
        recover(src, src)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP"):
        recover(tmp_path / "junk.mcap", tmp_path / "x.mcap")
    with pytest.raises(LogError, match="does not exist"):
        recover(tmp_path / "missing.mcap", tmp_path / "x.mcap")


def test_info_counts_gaps_and_truncation(tmp_path: Path) -> None:
    path = tmp_path / "gaps.mcap"
    with Recorder(path, metadata={"rover_hil": {"rover_id": "lru", "rate_hz": "250"}}) as r:
        r.register(CYCLE, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.register(raw_topic("arm"), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
        for i in list(range(0, 50)) + list(range(53, 100)) + [110]:
            r.record(CYCLE, T0 + i * 4_000_000, {"cycle": i})
        r.record(raw_topic("arm"), T0, {"cycle": 0, "frames": []})
    inf = info(path)
    assert inf.complete
    assert inf.topics == {CYCLE: 98, raw_topic("arm"): 1}
    assert inf.schemas[CYCLE] == "rover_hil.Cycle"
    assert inf.cycles == 98 and inf.cycles_missing == 3 + 10
    assert [(g.after, g.missing) for g in inf.cycle_gaps] == [(49, 3), (99, 10)]
    assert inf.duration_s == pytest.approx(110 * 0.004)
    assert inf.start_ns == T0 and inf.end_ns == T0 + 110 * 4_000_000
    assert inf.recorder_dropped == 0
    assert inf.config_summary() == {"rover_id": "lru", "rate_hz": "250"}
    # a truncated copy: info still works and says so
    blob = path.read_bytes()
    (tmp_path / "t.mcap").write_bytes(blob[: len(blob) // 2])
    tinf = info(tmp_path / "t.mcap")
    assert not tinf.complete and "truncated" in tinf.stop_reason
    (tmp_path / "t2.mcap").write_bytes(blob[:200])  # inside the first chunk
    t2 = info(tmp_path / "t2.mcap")
    assert not t2.complete and t2.recorder_dropped is None and t2.message_count == 0


def test_export_csv_flattens_arrays(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with Recorder(path, metadata={}) as r:
        r.register(CYCLE, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        for i in range(20):
            rec = {"cycle": i, "t": i * 0.004, "mode": "running",
                   "u": [i + k / 10 for k in range(10)], "tcp_pos": [1.0, 2.0, float(i)],
                   "stage_us": {"qp": 3.5}}
            if i == 5:
                rec["late_extra"] = 7
            r.record(CYCLE, T0 + i, rec)
    out = export_csv(path, tmp_path / "c.csv")
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
        f.seek(0)
        header = next(csv.reader(f))
    assert header[:4] == ["log_time_ns", "cycle", "t", "mode"]
    assert [f"u_{k}" for k in range(10)] == [h for h in header if h.startswith("u_")]
    assert header.index("tcp_pos_0") < header.index("u_0")  # contract order
    assert "stage_us_qp" in header and "late_extra" in header
    assert len(rows) == 20
    assert float(rows[3]["u_9"]) == pytest.approx(3.9)
    assert int(rows[3]["log_time_ns"]) == T0 + 3
    assert rows[5]["late_extra"] == "7" and rows[4]["late_extra"] == ""


def test_read_messages_is_time_ordered(tmp_path: Path) -> None:
    path = tmp_path / "o.mcap"
    times = [50, 10, 30, 10, 20, 40]
    with Recorder(path, metadata={}) as r:
        r.register(CYCLE, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.register(EVT, "foxglove.Log", S.LOG_SCHEMA)
        for k, t in enumerate(times):
            r.record(CYCLE if k % 2 else EVT, t, {"k": k})
    got = list(read_messages(path))
    assert [lt for _, lt, _ in got] == sorted(times)
    assert [m["k"] for _, lt, m in got if lt == 10] == [1, 3]
    assert {t for t, _, _ in read_messages(path, topics=[CYCLE])} == {CYCLE}


@given(st.dictionaries(
    st.text(alphabet="abcxyz", min_size=1, max_size=4),
    st.one_of(st.integers(), st.lists(st.integers(), max_size=5)),
    max_size=5,
))
def test_flatten_record_property(rec: dict) -> None:
    flat = S.flatten_record(rec)
    n_expected = sum(len(v) if isinstance(v, list) else 1 for v in rec.values())
    # names may collide only if a key looks like "<other>_<i>"; our alphabet has no "_"
    assert len(flat) == n_expected
    for k, v in rec.items():
        if isinstance(v, list):
            assert [flat[f"{k}_{i}"] for i in range(len(v))] == v
        else:
            assert flat[k] == v
    json.dumps(flat)


def test_errors_share_the_package_base(tmp_path: Path) -> None:
    from rover_hil.errors import RoverHilError

    with pytest.raises(RoverHilError):
        info(tmp_path / "missing.mcap")


# ----------------------------------------------------------------------------- issue 13: hostile logs
def _chunk_offset(blob: bytes) -> int:
    pos = 8
    while True:
        op, length = struct.unpack_from("<BQ", blob, pos)
        if op == 0x06:
            return pos
        pos += 9 + length


def test_a_chunk_that_lies_about_its_size_is_damage_found_before_decompressing(tmp_path: Path) -> None:
    blob, _chunks = reference_log()
    off = _chunk_offset(blob)
    bad = bytearray(blob)
    struct.pack_into("<Q", bad, off + 9 + 16, 4 << 30)  # uncompressed_size: 4 GiB
    path = tmp_path / "lying.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(DamagedLogError, match=rf"lying\.mcap .*at offset {off}: chunk claims "
                       "4294967296 uncompressed bytes") as exc:
        open_log(path)
    assert exc.value.offset == off and exc.value.path == path
    with pytest.raises(DamagedLogError):
        list(read_messages(path))
    inf = info(path)  # info reads what it can and says where it stopped
    assert not inf.complete and inf.corrupt and f"offset {off}" in inf.damage
    assert inf.message_count == 0 and inf.metadata  # the metadata before the chunk is read
    rep = recover(path, tmp_path / "rec.mcap")
    assert rep.status == "recovered" and rep.messages_kept == 0 and rep.metadata_kept == 1


def test_chunk_limit_is_bounded_by_ratio_and_ceiling() -> None:
    assert chunk_limit_bytes(10) == MIN_CHUNK_ALLOWANCE_BYTES
    assert chunk_limit_bytes(100_000) == 100_000 * MAX_COMPRESSION_RATIO
    assert chunk_limit_bytes(10**9) == MAX_CHUNK_BYTES


def test_an_understated_chunk_is_never_inflated_beyond_its_header(tmp_path: Path) -> None:
    """A chunk claiming 100 bytes whose zstd frame inflates to 16 MiB: damage, read 101 bytes."""
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Header

    def rec(r: object) -> bytes:
        b = RecordBuilder()
        r.write(b)  # type: ignore[attr-defined]
        return b.end()

    data = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * (16 << 20))
    chunk = Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0,
                  uncompressed_crc=0, uncompressed_size=100)
    path = tmp_path / "bomb.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + rec(Header(profile="", library="x")) + rec(chunk)
                     + rec(DataEnd(data_section_crc=0)))
    with pytest.raises(DamagedLogError, match="chunk decompresses to more bytes, its header says 100"):
        open_log(path)


def test_outputs_never_replace_a_log(tmp_path: Path) -> None:
    blob, _ = reference_log()
    src = tmp_path / "src.mcap"
    src.write_bytes(blob)
    os.link(src, tmp_path / "hard.mcap")
    (tmp_path / "sym.mcap").symlink_to(src)
    (tmp_path / "other.mcap").write_bytes(blob)
    for out, how in (("hard.mcap", "a hard link"), ("sym.mcap", "a symbolic link"),
                     ("src.mcap", "the same path")):
        with pytest.raises(LogUsageError, match=how):
            recover(src, tmp_path / out)
        with pytest.raises(LogUsageError, match=how):
            export_csv(src, tmp_path / out)
    with pytest.raises(LogUsageError, match="existing MCAP log .*--force"):
        recover(src, tmp_path / "other.mcap", replace_log=False)
    for out in ("hard.mcap", "src.mcap"):  # replace_log never means the source itself
        with pytest.raises(LogUsageError, match="itself"):
            recover(src, tmp_path / out, replace_log=True)
    with pytest.raises(ConfigError):  # the CLI's exit 2
        export_csv(src, tmp_path / "other.mcap")
    assert src.read_bytes() == blob and (tmp_path / "other.mcap").read_bytes() == blob
    assert not list(tmp_path.glob("*.part")) and not list(tmp_path.glob(".*.part"))


def test_read_messages_rejects_non_json_and_non_objects(tmp_path: Path) -> None:
    path = tmp_path / "j.mcap"
    with Recorder(path, metadata={}) as r:
        r.register(CYCLE, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.record(CYCLE, T0, {"cycle": 0})
    index = open_log(path)
    assert [m for *_, m in read_messages(index)] == [{"cycle": 0}]
    bad = tmp_path / "bad.mcap"
    buf = io.BytesIO()
    from mcap.writer import Writer
    w = Writer(buf)
    w.start()
    cid = w.register_channel(CYCLE, "json", 0)
    w.add_message(cid, 5, b"[1, 2]", 5)
    w.finish()
    bad.write_bytes(buf.getvalue())
    with pytest.raises(LogError, match=r"bad\.mcap: the message on /rover/lru/tlm/cycle at log time 5 ns is a JSON list"):
        list(read_messages(bad))
