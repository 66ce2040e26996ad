"""Recorder: real MCAP files read back with the official mcap reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from rover_hil.recorder.logtools import info, recover
from rover_hil.recorder.writer import Recorder, RecorderError, register_rover_topics
from rover_hil.telemetry import schemas as S
from rover_hil.telemetry.records import FrameTransformsRecord, JointStatesRecord

CYCLE_TOPIC = S.topic("lru", "tlm", "cycle")
RAW_TOPIC = S.topic("lru", "raw", "can", "wheels")
TRUTH_TOPIC = S.topic("lru", "sim", "truth")
EVT_TOPIC = S.topic("lru", "evt", "safety")
TF_TOPIC = S.topic("lru", "tlm", "transforms")
JS_TOPIC = S.topic("lru", "tlm", "joint_states")


def cycle_record(i: int) -> dict:
    """A record with every contract field (DESIGN.md §6) filled, values depending on i."""
    rec: dict = {}
    for name, kind, n in S.CYCLE_FIELDS:
        if kind == "int":
            rec[name] = i
        elif kind == "float":
            rec[name] = i * 0.004
        elif kind == "str":
            rec[name] = "running" if name == "mode" else "solved"
        else:
            rec[name] = [i + 0.5 * k for k in range(n)]
    rec["drives"] = {"wheel_fl": {"state": "operation_enabled", "fresh": True}}
    return rec


def truth_record(i: int) -> dict:
    rec: dict = {}
    for name, kind, n in S.TRUTH_FIELDS:
        rec[name] = i if kind == "int" else (i * 0.004 if kind == "float" else [0.1 * i] * n)
    return rec


def check_against_fields(rec: dict, fields: tuple) -> None:
    for name, kind, n in fields:
        assert name in rec, name
        v = rec[name]
        if kind == "int":
            assert isinstance(v, int)
        elif kind == "float":
            assert isinstance(v, (int, float))
        elif kind == "str":
            assert isinstance(v, str)
        else:
            assert isinstance(v, list) and len(v) == n


def register_all(r: Recorder) -> None:
    topics = register_rover_topics(r, "lru", buses=["wheels"], truth=True, events=["safety"],
                                   robot_description=False)
    assert topics == {"cycle": CYCLE_TOPIC, "truth": TRUTH_TOPIC, "raw/wheels": RAW_TOPIC,
                      "evt/safety": EVT_TOPIC, "transforms": TF_TOPIC, "joint_states": JS_TOPIC}


def test_roundtrip_through_official_reader(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    t0 = 1_700_000_000_000_000_000
    n = 300
    urdf = b"<robot name='lru'/>"
    with Recorder(
        path,
        metadata={"rover_hil": {"rover_id": "lru"}, "config": {"yaml": "rate_hz: 250\n"}},
        attachments={"lru.yaml": b"rate_hz: 250\n", "lru.urdf": urdf, "drive.eds": b"[FileInfo]"},
        chunk_size_bytes=8192,
        max_chunk_duration_ns=200_000_000,
    ) as r:
        register_all(r)
        register_all(r)  # idempotent
        r.add_metadata("rover_hil.run", {"final_mode": "safe"})
        r.add_metadata("rover_hil.run", {"final_mode": "running", "late_periods": 3})  # the last wins
        for i in range(n):
            t = t0 + i * 4_000_000
            assert r.record(CYCLE_TOPIC, t, cycle_record(i))
            assert r.record(TRUTH_TOPIC, t, truth_record(i))
            frames = [{"t_ns": t, "dir": "tx", "id": 0x201, "dlc": 4, "data": "0f00fa00"}]
            assert r.record(RAW_TOPIC, t, json.dumps({"cycle": i, "frames": frames}).encode())
            if i % 100 == 0:
                assert r.record(EVT_TOPIC, t, S.log_record(t, "warning", f"event {i}"))
            tf = FrameTransformsRecord(t, ("world",), ("base_link",), [[0.01 * i, 0.0, 0.0, 0.5, -0.5, 0.5, 0.5]])
            assert r.record(TF_TOPIC, t, tf)
            nan = float("nan")  # (not measured: left out of the joint)
            assert r.record(JS_TOPIC, t, JointStatesRecord(t, ("arm_joint_1",), [0.1 * i], [nan], [nan]))
    st_ = r.stats
    assert st_.dropped == 0 and st_.write_errors == 0
    assert st_.recorded == st_.written == n * 5 + 3
    r.close()  # idempotent

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {s.name for s in summary.schemas.values()} == {
            "rover_hil.Cycle", "rover_hil.RawCan", "rover_hil.Truth", "foxglove.Log",
            "foxglove.FrameTransforms", "foxglove.JointStates",
        }
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        for s in summary.schemas.values():
            assert json.loads(s.data) == S.SCHEMA_NAMES[s.name]
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        # chunks <= max_chunk_duration of log time, and there are several
        assert len(summary.chunk_indexes) > 3
        for ci in summary.chunk_indexes:
            assert ci.message_end_time - ci.message_start_time <= 200_000_000
        cycles = []
        for _schema, _channel, message in reader.iter_messages(topics=[CYCLE_TOPIC]):
            rec = json.loads(message.data)
            check_against_fields(rec, S.CYCLE_FIELDS)
            cycles.append(rec["cycle"])
            assert rec == cycle_record(rec["cycle"])
        assert cycles == list(range(n))
        truths = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[TRUTH_TOPIC])]
        assert len(truths) == n
        check_against_fields(truths[7], S.TRUTH_FIELDS)
        ev = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[EVT_TOPIC])]
        assert [e["message"] for e in ev] == ["event 0", "event 100", "event 200"]
        assert ev[0]["level"] == 3 and set(ev[0]) == {"timestamp", "level", "message", "name", "file", "line"}
        tfs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[TF_TOPIC])]
        tf0 = tfs[3]["transforms"][0]
        assert tf0["rotation"] == {"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5}  # (w,x,y,z) in
        assert tf0["translation"]["x"] == pytest.approx(0.03)
        assert tf0["timestamp"] == {"sec": (t0 + 12_000_000) // 10**9,
                                    "nsec": (t0 + 12_000_000) % 10**9}
        js = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[JS_TOPIC])]
        assert js[2]["joints"] == [{"name": "arm_joint_1", "position": pytest.approx(0.2)}]
        atts = {a.name: a.data for a in reader.iter_attachments()}
        assert atts["lru.urdf"] == urdf and set(atts) == {"lru.yaml", "lru.urdf", "drive.eds"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["config"]["yaml"] == "rate_hz: 250\n"
        assert meta["rover_hil.recorder"]["dropped"] == "0"
        assert int(meta["rover_hil.recorder"]["written"]) == n * 5 + 3
        assert meta["rover_hil.run"] == {"final_mode": "running", "late_periods": "3"}


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressions_readable(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    with Recorder(path, metadata={}, compression=compression) as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        for i in range(50):
            r.record(CYCLE_TOPIC, i, cycle_record(i))
    with open(path, "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    assert len(msgs) == 50
    if compression != "none":
        with open(path, "rb") as f:
            assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {
                compression
            }


def test_the_data_section_crc_is_written_and_holds(tmp_path: Path) -> None:
    """The recorder writes DataEnd's data-section CRC (0 would mean "not written"): it is the CRC
    of every byte before DataEnd, so a changed byte outside the chunks is found on reading."""
    import zlib

    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    path = tmp_path / "crc.mcap"
    with Recorder(path, metadata={"m": {"k": "v"}}) as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        for i in range(20):
            r.record(CYCLE_TOPIC, i, cycle_record(i))
    data = path.read_bytes()
    with open(path, "rb") as f:
        ends = [rec for rec in StreamReader(f, emit_chunks=True).records if isinstance(rec, DataEnd)]
    assert len(ends) == 1 and ends[0].data_section_crc != 0
    # DataEnd: opcode 0x0F, u64 length 4, u32 crc; the CRC covers everything before it
    at = data.rindex(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00")
    assert zlib.crc32(data[:at]) == ends[0].data_section_crc


def test_tiny_queue_drops_are_counted_never_block(tmp_path: Path) -> None:
    """A writer that cannot keep up (tiny queue) makes record() return False, not wait."""
    path = tmp_path / "slow.mcap"
    n = 20_000
    accepted = 0
    with Recorder(path, metadata={}, queue_size=2) as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        payload = json.dumps(cycle_record(1)).encode()
        for i in range(n):
            accepted += r.record(CYCLE_TOPIC, i, payload)
        mid = r.stats
    final = r.stats
    assert mid.dropped > 0
    assert final.recorded == accepted and final.recorded + final.dropped == n
    assert final.written == final.recorded
    with open(path, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == final.recorded
    assert info(path).recorder_dropped == final.dropped


def test_disk_full_is_counted_not_raised() -> None:
    """/dev/full fails every write with ENOSPC: counted, the caller never sees an exception."""
    r = Recorder("/dev/full", metadata={"a": {"b": "c" * 100_000}})
    r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
    for i in range(200):
        r.record(CYCLE_TOPIC, i, cycle_record(i))
    r.close()
    s = r.stats
    assert s.write_errors >= 1
    assert s.written == 0
    assert s.dropped + s.written >= 1


def test_idle_chunk_is_closed_by_wall_time(tmp_path: Path) -> None:
    """A message is on disk in a complete chunk after max_chunk_duration, even if the loop idles."""
    path = tmp_path / "idle.mcap"
    r = Recorder(path, metadata={}, max_chunk_duration_ns=100_000_000)
    try:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.record(CYCLE_TOPIC, 1, cycle_record(0))
        deadline = time.monotonic() + 5.0
        report = None
        while time.monotonic() < deadline:
            time.sleep(0.05)
            report = recover(path, tmp_path / "copy.mcap")
            if report.messages_kept == 1:
                break
        assert report is not None and report.messages_kept == 1
        assert report.status == "recovered"
    finally:
        r.close()


def test_misuse_raises_naming_choices(tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="zstd, lz4, none"):
        Recorder(tmp_path / "x.mcap", metadata={}, compression="gzip")
    with pytest.raises(RecorderError, match="1..1e9"):
        Recorder(tmp_path / "x.mcap", metadata={}, max_chunk_duration_ns=2_000_000_000)
    with pytest.raises(RecorderError, match="cannot open"):
        Recorder(tmp_path / "no" / "such" / "dir.mcap", metadata={})
    r = Recorder(tmp_path / "y.mcap", metadata={})
    r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
    with pytest.raises(RecorderError, match="/rover/lru/tlm/cycle"):
        r.record("/rover/lru/tlm/other", 0, {})
    with pytest.raises(RecorderError, match="already registered"):
        r.register(CYCLE_TOPIC, "rover_hil.Truth", S.TRUTH_SCHEMA)
    with pytest.raises(TypeError):
        r.record(CYCLE_TOPIC, 0, {"x": object()})  # not JSON-able: the caller's bug
    r.close()
    with pytest.raises(RecorderError, match="closed"):
        r.record(CYCLE_TOPIC, 0, {})


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.dictionaries(
            st.text(min_size=1, max_size=8),
            st.one_of(st.integers(-(2**53), 2**53), st.floats(allow_nan=False), st.text(),
                      st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=10)),
            max_size=6,
        ),
        min_size=1,
        max_size=20,
    )
)
def test_any_json_record_roundtrips(tmp_path_factory: pytest.TempPathFactory,
                                    records: list[dict]) -> None:
    path = tmp_path_factory.mktemp("prop") / "p.mcap"
    with Recorder(path, metadata={}, compression="none") as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        for i, rec in enumerate(records):
            assert r.record(CYCLE_TOPIC, i, rec)
    with open(path, "rb") as f:
        got = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    assert got == records


CHILD = textwrap.dedent(
    """
    import sys, time
    from rover_hil.telemetry import schemas as S
    from rover_hil.recorder.writer import Recorder
    path = sys.argv[1]
    r = Recorder(path, metadata={"rover_hil": {"rover_id": "lru"}},
                 attachments={"lru.yaml": b"rate_hz: 250"}, max_chunk_duration_ns=500_000_000)
    topic = S.topic("lru", "tlm", "cycle")
    r.register(topic, "rover_hil.Cycle", S.CYCLE_SCHEMA)
    i = 0
    next_t = time.monotonic()
    while True:
        r.record(topic, time.time_ns(), {"cycle": i, "t": i * 0.004, "u": [0.0] * 10})
        if i == 10:
            print("started", flush=True)
        i += 1
        next_t += 0.004
        time.sleep(max(0.0, next_t - time.monotonic()))
    """
)


def test_sigkilled_writer_recovers_losing_at_most_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "started"
        time.sleep(2.3)
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - not a complete file
        make_reader(f).get_summary()
    out = tmp_path / "recovered.mcap"
    rep = recover(path, out)
    assert rep.status == "recovered"
    assert rep.messages_kept > 200 and rep.last_time_ns is not None
    assert kill_ns - rep.last_time_ns <= 1_000_000_000
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        cycles = [json.loads(m.data)["cycle"] for _, _, m in reader.iter_messages()]
        atts = [a.name for a in reader.iter_attachments()]
    assert cycles == list(range(len(cycles))) and len(cycles) == rep.messages_kept
    assert atts == ["lru.yaml"]
    inf = info(out)
    assert inf.complete and inf.cycle_gaps == [] and inf.recorder_dropped is None


def test_register_from_the_loop_needs_no_writer_lock(tmp_path: Path) -> None:
    """register() only queues: a topic first used mid-run gets its channel before its data."""
    path = tmp_path / "late.mcap"
    with Recorder(path, metadata={}) as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", S.CYCLE_SCHEMA)
        for i in range(100):
            r.record(CYCLE_TOPIC, i, {"cycle": i})
            if i == 50:
                r.register(EVT_TOPIC, "foxglove.Log", S.LOG_SCHEMA)
                r.record(EVT_TOPIC, i, S.log_record(i, "info", "late"))
        r.register(S.topic("lru", "evt", "unused"), "foxglove.Log", S.LOG_SCHEMA)
    with open(path, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        evs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[EVT_TOPIC])]
    assert topics == {CYCLE_TOPIC, EVT_TOPIC, "/rover/lru/evt/unused"}
    assert [e["message"] for e in evs] == ["late"]


def _finished_log(path: Path, n: int) -> None:
    with Recorder(path, metadata={"rover_hil": {"source": "test"}}, attachments={"config.yaml": b"a: 1\n"},
                  chunk_size_bytes=2048) as r:
        r.register(CYCLE_TOPIC, "rover_hil.Cycle", {"type": "object"})
        for k in range(n):
            r.record(CYCLE_TOPIC, k * 4_000_000, {"cycle": k, "pad": "x" * 64})


def test_merge_reads_sources_with_the_tolerant_reader(tmp_path: Path) -> None:
    """merge_logs reads through rover_hil.recorder.reading: the prefix index of a cut file never
    raises, a finished file that is damaged before its footer fails the merge (dst untouched),
    is_complete is the reader's completeness, and metadata/attachments keep their records."""
    from rover_hil.recorder.merge import is_complete, merge_logs
    from rover_hil.recorder.reading import DamagedLogError, has_footer, open_log_prefix

    src, dst = tmp_path / "src.mcap", tmp_path / "dst.mcap"
    _finished_log(src, 400)
    data = src.read_bytes()
    index = open_log_prefix(src, attachments=True)
    assert index.complete and has_footer(src) and is_complete(src) and len(index.units) > 3
    assert [a.name for a in index.attachment_records] == ["config.yaml"]
    assert index.attachment_records[0].media_type and index.attachments["config.yaml"] == b"a: 1\n"
    assert [m.name for m in index.metadata_records][0] == "rover_hil"
    (channel,) = index.state.channels.values()
    schema = index.schema_of(channel)
    assert schema is not None and schema.name == "rover_hil.Cycle"

    # a finished file with a flipped byte in a chunk: the merge fails, dst is left as it was
    mid = index.units[2].offset + 60  # (inside its compressed data)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:mid] + bytes([data[mid] ^ 0xFF]) + data[mid + 1:])
    assert has_footer(bad) and not is_complete(bad)
    dst.write_bytes(b"before")
    with pytest.raises(DamagedLogError, match="is damaged"):
        merge_logs(dst, [src, bad])
    assert dst.read_bytes() == b"before"

    # the same bytes without the footer: a cut-off source, read as far as readable
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:mid] + bytes([data[mid] ^ 0xFF]) + data[mid + 1:len(data) // 2])
    prefix = open_log_prefix(cut)
    assert prefix.state.corrupt and not has_footer(cut) and not is_complete(cut)
    rep = merge_logs(dst, [src, cut])
    s, c = rep.sources
    assert s.complete and s.messages == 400 and s.reason == "complete"
    assert not c.complete and 0 < c.messages < 400 and c.reason.startswith("unreadable from a record on (corrupt")
    assert rep.messages == 400 + c.messages and c.metadata["rover_hil"] == {"source": "test"}
    with dst.open("rb") as f:
        reader = make_reader(f)
        assert [a.name for a in reader.iter_attachments()] == ["config.yaml"]  # first source wins
        got = [(m.log_time, m.sequence) for _, _, m in reader.iter_messages(log_time_order=False)]
    assert got == sorted(got) and len(got) == rep.messages
    assert not is_complete(tmp_path / "missing.mcap") and not is_complete(tmp_path)
