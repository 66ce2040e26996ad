"""Raw CAN export (``rover-hil log export --can/--candump``, issue 14): python-can's own writers.

The golden log is exported in each format and read back with python-can's ``can.LogReader``:
every frame (count, order, id, data, R/T direction, interface, unix epoch time) equals the log's
raw frames. The candump file goes through can-utils' ``log2asc`` and ``asc2log`` and comes back
the same, with ``log2asc``'s header dated the day the log was recorded (not 1970). Monotonic frame
times of older logs are shifted to the recording's start (:func:`frame_epoch_ns`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from datetime import datetime, timezone
from functools import cache
from pathlib import Path

import can
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.cli.app import main
from rover_hil.recorder.logtools import (
    EPOCH_MIN_NS,
    CanExport,
    LogError,
    LogUsageError,
    export_can,
    frame_epoch_ns,
    read_messages,
)
from rover_hil.recorder.reading import open_log
from rover_hil.recorder.writer import Recorder
from rover_hil.telemetry import schemas as S

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "logs" / "tcp-regulation.mcap"
IFACES = {"wheels": "can0", "arm": "can1"}  # configs/lru.yaml
T0 = 1_700_000_000_000_000_000
HAS_CAN_UTILS = shutil.which("log2asc") is not None and shutil.which("asc2log") is not None


def raw_topic(bus: str) -> str:
    return S.topic("lru", "raw", "can", bus)


Frame = tuple[int, str, int, bytes, bool]  # (t_ns, iface, id, data, is_rx)


@cache
def golden_frames() -> tuple[Frame, ...]:
    """Every raw frame of the golden log in log order (its times are already unix epoch)."""
    out = []
    for t, _lt, msg in read_messages(GOLDEN, topics=[raw_topic("wheels"), raw_topic("arm")]):
        for fr in msg["frames"]:
            out.append((fr["t_ns"], IFACES[t.rsplit("/", 1)[1]], fr["id"], bytes.fromhex(fr["data"]),
                        fr["dir"] == "rx"))
    assert len(out) > 1000 and all(f[0] >= EPOCH_MIN_NS for f in out)
    return tuple(out)


@pytest.fixture(scope="module")
def golden_candump(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, CanExport]:
    """The golden log exported once as one candump file (shared by the tests that read it)."""
    out = tmp_path_factory.mktemp("can") / "all.log"
    return out, export_can(GOLDEN, out)


def in_time_order(frames: tuple[Frame, ...] | list[Frame]) -> list[Frame]:
    """The order of a one-file export: by time; equal times by bus name (arm, wheels), then wire order."""
    rank = {iface: k for k, (_bus, iface) in enumerate(sorted(IFACES.items()))}
    return [f for _i, f in sorted(enumerate(frames), key=lambda x: (x[1][0], rank[x[1][1]], x[0]))]


def assert_same_frames(got: list[can.Message], want: list[Frame], *, channels: dict[str, object],
                       abs_tol_s: float = 1.5e-6, rel_only: bool = False) -> None:
    """``got`` (python-can) is ``want``: count, order, id, data, direction, channel, time."""
    assert len(got) == len(want)
    for k, (m, (t_ns, iface, cid, data, is_rx)) in enumerate(zip(got, want, strict=True)):
        where = f"frame {k}: {m}"
        assert m.arbitration_id == cid and not m.is_extended_id, where
        assert bytes(m.data) == data and m.dlc == len(data), where
        assert m.is_rx == is_rx, where
        assert m.channel == channels[iface], where
        if rel_only:
            assert abs((m.timestamp - got[0].timestamp) - (t_ns - want[0][0]) / 1e9) <= abs_tol_s, where
        else:
            assert abs(m.timestamp - t_ns / 1e9) <= abs_tol_s, where


# ----------------------------------------------------------------------------- epoch time
def test_frame_epoch_ns_keeps_epoch_times_and_shifts_monotonic_ones_to_the_start() -> None:
    start = 1_797_338_605_425_149_828
    assert frame_epoch_ns(T0, 5, start) == T0  # already epoch: as recorded
    assert frame_epoch_ns(319_125_167_000, 319_000_000_000, start) == start + 125_167_000
    assert frame_epoch_ns(319_000_000_000, 319_000_000_000, start) == start
    assert frame_epoch_ns(319_000_000_000, 319_000_000_000, None) == 319_000_000_000  # no start known
    assert EPOCH_MIN_NS == 10**18  # 2001-09-09


def _monotonic_log(path: Path, metadata: dict[str, dict[str, str]]) -> list[int]:
    """A log whose raw frames carry monotonic times (as older logs do); returns those times."""
    times = [319_125_167_000 + k * 250_000 for k in range(6)]
    with Recorder(path, metadata=metadata, attachments={"config.yaml": b"rover_id: lru\n"}) as r:
        r.register(raw_topic("arm"), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
        for c in range(3):
            fr = [{"t_ns": times[2 * c + j], "dir": "tx" if j == 0 else "rx", "id": 0x201 + j,
                   "dlc": 1, "data": f"{c:02x}"} for j in range(2)]
            r.record(raw_topic("arm"), c * 4_000_000, {"cycle": c, "frames": fr})
    return times


def test_monotonic_frame_times_start_at_the_recording_start(tmp_path: Path) -> None:
    path = tmp_path / "mono.mcap"
    times = _monotonic_log(path, {})
    index = open_log(path, attachments=True)
    start = min(a.create_time for a in index.attachment_records)  # the recorder's wall clock
    rep = export_can(path, tmp_path / "m.log")
    assert "shifted" not in rep.times and "recording's start" in rep.times and "attachments" in rep.times
    got = list(can.CanutilsLogReader(tmp_path / "m.log"))
    assert len(got) == len(times)
    for m, t in zip(got, times, strict=True):
        assert abs(m.timestamp - (start + t - times[0]) / 1e9) <= 1.5e-6, (m, start, t)
    assert [m.is_rx for m in got] == [False, True] * 3 and {m.channel for m in got} == {"can1"}
    # a start time in the metadata (the recorder's t0_unix_ns) comes first
    path2 = tmp_path / "mono2.mcap"
    t0 = 1_750_000_000_123_456_000
    _monotonic_log(path2, {"rover_hil": {"t0_unix_ns": str(t0)}})
    rep = export_can(path2, tmp_path / "m2.log")
    assert "t0_unix_ns" in rep.times
    first = next(iter(can.CanutilsLogReader(tmp_path / "m2.log")))
    assert abs(first.timestamp - t0 / 1e9) <= 1.5e-6


def test_epoch_frame_times_are_exported_as_recorded(golden_candump: tuple[Path, CanExport]) -> None:
    rep = golden_candump[1]
    assert rep.times == "unix epoch, as recorded" and rep.ifaces == IFACES and rep.fmt == "candump"


# ----------------------------------------------------------------------------- golden log, every format
@pytest.mark.parametrize(("fmt", "channels"), [
    ("candump", {"can0": "can0", "can1": "can1"}),
    ("asc", {"can0": 0, "can1": 1}),  # ASC/BLF channels 1 and 2, as python-can numbers can0/can1
    ("blf", {"can0": 0, "can1": 1}),
])
def test_the_golden_log_reads_back_with_can_logreader_frame_by_frame(
        fmt: str, channels: dict, tmp_path: Path, golden_candump: tuple[Path, CanExport]) -> None:
    ext = {"candump": ".log", "asc": ".asc", "blf": ".blf"}[fmt]
    out, rep = golden_candump if fmt == "candump" else (tmp_path / f"all{ext}", export_can(GOLDEN, tmp_path / f"all{ext}"))
    assert rep.fmt == fmt and rep.files == [out]
    kw = {"relative_timestamp": False} if fmt == "asc" else {}
    with can.LogReader(out, **kw) as reader:
        got = list(reader)
    want = in_time_order(golden_frames())
    # (an ASC file dates its first frame to the millisecond and counts from it in microseconds)
    assert_same_frames(got, want, channels=channels, rel_only=fmt == "asc")
    if fmt == "asc":
        assert abs(got[0].timestamp - want[0][0] / 1e9) <= 1e-3
        first_day = datetime.fromtimestamp(want[0][0] / 1e9)  # (ASC dates are local time)
        header = (tmp_path / "all.asc").read_text().splitlines()[0]
        assert header.startswith(f"date {first_day:%a %b %d %H:%M:%S}") and header.endswith(str(first_day.year))


def test_one_file_per_bus_named_by_bus_with_mapped_interfaces(tmp_path: Path) -> None:
    out = tmp_path / "cd"
    rep = export_can(GOLDEN, out, fmt="candump", bus_to_iface={"arm": "vcan1"})
    assert rep.files == [out / "tcp-regulation_arm.log", out / "tcp-regulation_wheels.log"]
    assert rep.ifaces == {"arm": "vcan1", "wheels": "can0"}
    for bus, iface in (("arm", "can1"), ("wheels", "can0")):
        got = list(can.CanutilsLogReader(out / f"tcp-regulation_{bus}.log"))
        want = [f for f in golden_frames() if f[1] == iface]
        assert_same_frames(got, want, channels={iface: rep.ifaces[bus]})


def test_a_log_recorded_on_socketcan_keeps_its_own_interface_names(tmp_path: Path) -> None:
    cfg = {"buses": {"arm": {"interface": "socketcan", "channel": "can7"},
                     "wheels": {"interface": "rover_hil_burst", "channel": "239.74.163.2"}}}
    path = tmp_path / "sc.mcap"
    with Recorder(path, metadata={"config": {"resolved_json": json.dumps(cfg)}}) as r:
        for bus in ("arm", "wheels"):
            r.register(raw_topic(bus), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
            r.record(raw_topic(bus), T0, {"cycle": 0, "frames": [
                {"t_ns": T0, "dir": "tx", "id": 0x80, "dlc": 0, "data": ""}]})
    rep = export_can(path, tmp_path / "sc.log")
    assert rep.ifaces == {"arm": "can7", "wheels": "can0"}  # its own socketcan name, else lru.yaml's
    assert [m.channel for m in can.CanutilsLogReader(tmp_path / "sc.log")] == ["can7", "can0"]


def test_the_candump_alias_and_iface_option_on_the_command_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(main, ["log", "export", str(GOLDEN), "--candump", str(tmp_path / "a.log"),
                                  "--iface", "wheels=vcan0"])
    assert r.exit_code == 0, r.output
    assert f"wrote {tmp_path / 'a.log'}" in r.output
    assert "--candump (candump): interfaces arm=can1, wheels=vcan0; times: unix epoch, as recorded" in r.output
    lines = (tmp_path / "a.log").read_text().splitlines()
    assert len(lines) == len(golden_frames())
    assert re.fullmatch(r"\(\d{10}\.\d{6}\) (vcan0|can1) [0-9A-F]{3}#([0-9A-F]{2})* [RT]", lines[0])
    assert {ln.split()[1] for ln in lines} == {"vcan0", "can1"}
    assert {ln[-1] for ln in lines} == {"R", "T"}  # transmitted RPDOs read as transmitted


def test_bad_interface_mappings_name_the_valid_choices(tmp_path: Path) -> None:
    with pytest.raises(LogUsageError, match=r"unknown bus 'legs'; valid: the log's buses arm, wheels"):
        export_can(GOLDEN, tmp_path / "x.log", bus_to_iface={"legs": "can2"})
    with pytest.raises(LogUsageError, match=r"--iface arm=can 1: .*not a network interface name"):
        export_can(GOLDEN, tmp_path / "x.log", bus_to_iface={"arm": "can 1"})
    with pytest.raises(LogUsageError, match=r"'arm' and 'wheels' would both be can0"):
        export_can(GOLDEN, tmp_path / "x.log", bus_to_iface={"arm": "can0"})
    with pytest.raises(LogUsageError, match=r"would share channel 1 of one \.asc file"):
        export_can(GOLDEN, tmp_path / "x.asc", bus_to_iface={"arm": "vcan0"})
    with pytest.raises(LogUsageError, match=r"ends in \.log, the extension of --format candump"):
        export_can(GOLDEN, tmp_path / "x.log", fmt="blf")
    assert not list(tmp_path.iterdir())  # nothing written


# ----------------------------------------------------------------------------- can-utils
@pytest.mark.skipif(not HAS_CAN_UTILS, reason="can-utils' log2asc/asc2log are not installed "
                    "(apt-get install can-utils; .ci/run installs them)")
def test_candump_round_trips_through_can_utils_log2asc_and_asc2log(
        tmp_path: Path, golden_candump: tuple[Path, CanExport]) -> None:
    env = {**os.environ, "TZ": "UTC"}
    subprocess.run(["log2asc", "-I", str(golden_candump[0]), "-O", str(tmp_path / "all.asc"), "can0", "can1"],
                   check=True, env=env, capture_output=True, timeout=60)
    header = (tmp_path / "all.asc").read_text().splitlines()[0]
    want = in_time_order(golden_frames())
    day = datetime.fromtimestamp(want[0][0] / 1e9, tz=timezone.utc)
    assert header.startswith("date ") and "1970" not in header
    assert f"{day:%b %d}" in header and header.endswith(str(day.year)), (header, day)
    assert f"{day:%M:%S}" in header, (header, day)  # (the hour may be printed as 12-hour)
    # the ASC of log2asc reads back with python-can, frame by frame (channels 1, 2 -> 0, 1)
    with can.LogReader(tmp_path / "all.asc") as reader:
        assert_same_frames(list(reader), want, channels={"can0": 0, "can1": 1}, rel_only=True)
    # and back to candump with asc2log: the same frames (asc2log dates them itself)
    p = subprocess.run(["asc2log", "-I", str(tmp_path / "all.asc"), "-O", str(tmp_path / "back.log")],
                       env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    back = list(can.CanutilsLogReader(tmp_path / "back.log"))
    assert_same_frames(back, want, channels={"can0": "can0", "can1": "can1"}, rel_only=True)


# ----------------------------------------------------------------------------- any frames, errors
frame_st = st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.sampled_from(["rx", "tx"]))


@settings(max_examples=15, deadline=None)
@given(st.lists(st.lists(frame_st, max_size=6), min_size=1, max_size=10),
       st.lists(st.lists(frame_st, max_size=6), min_size=1, max_size=10),
       st.sampled_from(["candump", "asc", "blf"]))
def test_any_frames_round_trip_through_python_can(wheels: list, arm: list, fmt: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "can.mcap"
        sent: list[Frame] = []
        with Recorder(path, metadata={}) as r:
            for bus, cycles in (("wheels", wheels), ("arm", arm)):
                r.register(raw_topic(bus), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
                for c, frames in enumerate(cycles):
                    t_cycle = T0 + c * 4_000_000 + (1000 if bus == "arm" else 0)
                    fr = []
                    for j, (cid, payload, direction) in enumerate(frames):
                        t_ns = t_cycle + j * 50_000 + 123
                        fr.append({"t_ns": t_ns, "dir": direction, "id": cid, "dlc": len(payload),
                                   "data": payload.hex()})
                        sent.append((t_ns, IFACES[bus], cid, payload, direction == "rx"))
                    r.record(raw_topic(bus), t_cycle, {"cycle": c, "frames": fr})
        out = Path(d) / f"all.{'log' if fmt == 'candump' else fmt}"
        export_can(path, out)
        kw = {"relative_timestamp": False} if fmt == "asc" else {}
        with can.LogReader(out, **kw) as reader:
            got = list(reader)
        channels = {"can0": "can0", "can1": "can1"} if fmt == "candump" else {"can0": 0, "can1": 1}
        assert_same_frames(got, in_time_order(sent), channels=channels, rel_only=fmt == "asc")


def test_malformed_frames_and_logs_without_raw_can_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with Recorder(path, metadata={}) as r:
        r.register(raw_topic("arm"), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
        r.record(raw_topic("arm"), T0, {"cycle": 0, "frames": [{"t_ns": 1, "dir": "rx", "id": 5, "data": "zz"}]})
    with pytest.raises(LogError, match=r"f\.mcap: a frame on /rover/lru/raw/can/arm at log time \d+ ns is malformed"):
        export_can(path, tmp_path / "out.log")
    path2 = tmp_path / "g.mcap"
    with Recorder(path2, metadata={}) as r:
        r.register(raw_topic("arm"), "rover_hil.RawCan", S.RAW_CAN_SCHEMA)
        r.record(raw_topic("arm"), T0, {"cycle": 0, "frames": [{"t_ns": T0, "dir": "up", "id": 5, "data": ""}]})
    with pytest.raises(LogError, match=r"malformed .*dir 'up' is not 'rx' or 'tx'"):
        export_can(path2, tmp_path / "out.blf")
    path3 = tmp_path / "nocan.mcap"
    with Recorder(path3, metadata={}) as r:
        r.register(S.topic("lru", "tlm", "cycle"), "rover_hil.Cycle", S.CYCLE_SCHEMA)
        r.record(S.topic("lru", "tlm", "cycle"), 0, {"cycle": 0})
    with pytest.raises(LogError, match="no raw CAN"):
        export_can(path3, tmp_path / "x.log")
    assert not list(tmp_path.glob("out*")) and not (tmp_path / "x.log").exists()
