"""What a replay does around its loop, done cheaply, gives exactly what it gave before.

* The log is read in one checked pass and only the messages replay uses are decoded: the result
  equals decoding every message of those topics with :func:`rover_hil.recorder.logtools.read_messages`
  (the reference below is the former code); a cycle record decoded with its floats kept as text
  gives the fields the general decoding gives, or leaves the record to it.
* Bad messages still fail with the same one line (file, topic, log time, what is wrong).
* The player's prebuilt answers carry the recorded frames in order, equal frames as one object.
* ``compare`` of equal frames (the fast path) and of frames that do not decode.
* The CLI: a subcommand imports only its own module; ``replay`` prints plain lines and no rich;
  a replay process ends without the interpreter's teardown only when nothing else would happen.

No timings are asserted here: docs/performance.md has the figures.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from drivers import codec
from rover_hil.errors import ReplayError
from rover_hil.recorder.logtools import RAW_CAN_TOPIC_RE, read_messages
from rover_hil.recorder.memory import MemoryRecorder
from rover_hil.recorder.reading import open_log
from rover_hil.replay.compare import ReplayRun, ReplayStatus, compare
from rover_hil.replay.input import COMPARED_EVENTS, BusRecord, _cycle_fields, load_replay_input
from rover_hil.replay.player import RecordedDrives
from rover_hil.telemetry.schemas import topic

ROOT = Path(__file__).resolve().parent.parent
LOGS = ROOT / "logs"
SHORT_LOG = LOGS / "slope-hold.mcap"  # the shortest golden log (750 cycles)
READ_LOGS = [SHORT_LOG, LOGS / "qr-sweep-0.1.mcap"]


# --------------------------------------------------------------------------- reading the log
def _reference(log: Path, rid: str, buses: list[str]) -> dict[str, Any]:
    """What replay read from a log before it read it in one pass (the former code): every
    message of its topics decoded by ``read_messages``."""
    index = open_log(log, attachments=True, allow_truncated=False)
    cyc, evt = topic(rid, "tlm", "cycle"), {topic(rid, "evt", n): n for n in COMPARED_EVENTS}
    wanted = [cyc, *evt, *(topic(rid, "raw", "can", b) for b in buses)]
    out: dict[str, Any] = {"buses": {}, "modes": {}, "period_ns": {}, "events": [],
                           "metadata": index.metadata}
    for tp, _lt, m in read_messages(index, topics=wanted):
        mt = RAW_CAN_TOPIC_RE.match(tp)
        if mt is not None and mt.group(1) == rid:
            br = out["buses"].setdefault(mt.group(2), BusRecord())
            k = int(m["cycle"])
            pre: list[tuple[int, bytes]] = []
            post: list[tuple[int, bytes]] = []
            rp: dict[int, bytes] = {}
            seen_tx = False
            for fr in m["frames"]:
                data = bytes.fromhex(fr["data"])
                if fr["dir"] == "tx":
                    seen_tx = True
                    cid = int(fr["id"])
                    if codec.COB_RPDO1 < cid < codec.COB_RPDO1 + 0x80:
                        rp[cid - codec.COB_RPDO1] = data
                else:
                    (post if seen_tx else pre).append((int(fr["id"]), data))
            br.pre[k], br.post[k], br.rpdo[k] = pre, post, rp
        elif tp == cyc:
            k = int(m["cycle"])
            out["modes"][k] = str(m.get("mode", ""))
            if "period_us" in m:
                out["period_ns"][k] = int(round(float(m["period_us"]) * 1000.0))
        elif tp in evt:
            out["events"].append((evt[tp], int(m.get("cycle", -1)), str(m.get("message", ""))))
    out["events"] = [e for _i, e in sorted(enumerate(out["events"]), key=lambda ie: (ie[1][1], ie[0]))]
    return out


@pytest.mark.parametrize("log", READ_LOGS, ids=[p.stem for p in READ_LOGS])
def test_one_pass_read_gives_what_decoding_every_message_gave(log: Path) -> None:
    inp = load_replay_input(log)
    ref = _reference(log, inp.cfg.rover_id, list(inp.cfg.buses))
    assert inp.modes == ref["modes"] and len(inp.modes) == inp.cycles
    assert inp.period_ns == ref["period_ns"]
    assert inp.events == ref["events"] and inp.events
    assert inp.metadata == ref["metadata"]
    assert list(inp.buses) == list(ref["buses"])
    for name, br in inp.buses.items():
        want = ref["buses"][name]
        assert (br.pre, br.post, br.rpdo) == (want.pre, want.post, want.rpdo), name


def _general(data: bytes) -> tuple[int, str, int | None]:
    """The general decoding of a cycle record (raises where it fails)."""
    m = json.loads(data)
    k = int(m["cycle"])
    mode = str(m.get("mode", ""))
    return k, mode, int(round(float(m["period_us"]) * 1000.0)) if "period_us" in m else None


@pytest.mark.parametrize("data", [
    b'{"cycle":7,"t":0.028,"mode":"running","q":[0.1,-2.5e-05,3.0],"period_us":4000.25}',
    b'{"cycle":7,"mode":"safe"}',  # no period
    b'{"cycle":7}',  # no mode
    b'{"cycle":7,"mode":"running","period_us":4000}',  # an integer period
    b'{"cycle":7,"mode":"running","period_us":"4000.5"}',  # a string period (float() of it)
    b' {"cycle" : 7 , "mode" : "running" } ',  # whitespace
    b'\xef\xbb\xbf{"cycle":7,"mode":"running"}',  # a UTF-8 BOM (json.loads accepts it)
    b'{"cycle":7.0,"mode":"running"}',  # a float cycle: int() of it
    b'{"cycle":"7","mode":"running"}',  # a string cycle: int() of it
    b'{"cycle":true,"mode":"running"}',  # a bool cycle
    b'{"cycle":7,"mode":1.50}',  # a float mode: str() of the float, not of its text
    b'{"cycle":7,"mode":"1.50"}',  # a mode that looks like a number
    b'{"cycle":7,"mode":-1}',
    b'{"cycle":7,"mode":[1.5]}',
    b'{"cycle":7,"mode":"running","period_us":1e400}',  # overflow
    b'{"cycle":7,"mode":"running","period_us":null}',
    b'{"cycle":7,"mode":"running","period_us":"x"}',
    b'{"mode":"running"}',  # no cycle
    b'[1, 2]', b'"cycle"', b'{"cycle":7,', b'not json', b'\xff\xfe{}', b'',
    b'{"cycle":7,"mode":"running","cycle":8}',  # a key given twice: the last one
])
def test_cycle_fields_are_those_of_the_general_decoding(data: bytes) -> None:
    fast = _cycle_fields(data)
    try:
        general: tuple[int, str, int | None] | Exception = _general(data)
    except Exception as err:  # noqa: BLE001 - whatever the general path raises
        general = err
    if fast is not None:  # (None: the general path decides, errors included)
        assert fast == general


def _rewritten(src: Path, dst: Path, change: Callable[[str, int, bytes], bytes]) -> None:
    """A copy of the log ``src`` whose messages are ``change(topic, index on the topic, data)``."""
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start("rover_hil", "test")
    with open(src, "rb") as f:
        reader = make_reader(f)
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, dict(rec.metadata))
        for a in reader.iter_attachments():
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        channels: dict[int, int] = {}
        seen: dict[str, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data) if schema else 0
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            i = seen[channel.topic] = seen.get(channel.topic, -1) + 1
            w.add_message(channels[channel.id], msg.log_time, change(channel.topic, i, msg.data),
                          msg.publish_time, msg.sequence)
    w.finish()
    dst.write_bytes(buf.getvalue())


CYCLE_TOPIC = "/rover/lru/tlm/cycle"
ARM_TOPIC = "/rover/lru/raw/can/arm"


@pytest.mark.parametrize(("which", "i", "new", "message"), [
    (CYCLE_TOPIC, 5, b'{"cycle":6,"mode":"runn', r"the message on /rover/lru/tlm/cycle at log time \d+ ns "
                                                   r"is not JSON \(JSONDecodeError\); is this a rover_hil log\?"),
    (CYCLE_TOPIC, 5, b'[6, "running"]', r"the message on /rover/lru/tlm/cycle at log time \d+ ns is a "
                                         r"JSON list, not an object"),
    (CYCLE_TOPIC, 5, b'{"mode":"running"}', r"the message on /rover/lru/tlm/cycle at log time \d+ ns is "
                                             r"malformed \(KeyError: 'cycle'\)"),
    (CYCLE_TOPIC, 5, b'{"cycle":6,"mode":"running","period_us":null}',
     r"the message on /rover/lru/tlm/cycle at log time \d+ ns is malformed \(TypeError: float\(\) argument"),
    (ARM_TOPIC, 3, b'{"cycle":3,"frames":[{"t_ns":0,"dir":"rx","id":385,"dlc":1,"data":"zz"}]}',
     r"the message on /rover/lru/raw/can/arm at log time \d+ ns is malformed \(ValueError: non-hexadecimal"),
    (ARM_TOPIC, 3, b'{"cycle":3,"frames":[{"t_ns":0,"id":385,"dlc":1,"data":"00"}]}',
     r"the message on /rover/lru/raw/can/arm at log time \d+ ns is malformed \(KeyError: 'dir'\)"),
])
def test_a_bad_message_fails_with_its_line(tmp_path: Path, which: str, i: int, new: bytes, message: str) -> None:
    bad = tmp_path / "bad.mcap"
    _rewritten(SHORT_LOG, bad, lambda tp, j, data: new if (tp, j) == (which, i) else data)
    with pytest.raises(ReplayError, match=r"^cannot replay: " + str(bad).replace(".", r"\.") + ": " + message):
        load_replay_input(bad)


def test_a_damaged_log_is_refused_before_anything_is_decoded(tmp_path: Path) -> None:
    blob = SHORT_LOG.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ReplayError, match=r"^cannot replay: .*half\.mcap is damaged \(incomplete\).*log recover"):
        load_replay_input(half)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(ReplayError, match=r"^cannot replay: .*junk\.mcap is not an MCAP file"):
        load_replay_input(junk)


# --------------------------------------------------------------------------- the player
def test_prebuilt_answers_are_the_recorded_frames_equal_ones_shared() -> None:
    inp = load_replay_input(SHORT_LOG)
    drives = RecordedDrives(inp.cfg, inp.buses)
    pre0 = drives.begin_playback()
    for name, rec in inp.buses.items():
        assert [(m.arbitration_id, bytes(m.data)) for m in pre0[name]] == rec.pre.get(0, [])
        answers = drives._answers[name]
        assert sorted(answers) == sorted(rec.post)
        objects: dict[tuple[int, bytes], int] = {}
        for j, msgs in answers.items():
            closing = [m for m in msgs if m.arbitration_id == codec.COB_TIME]
            assert closing and all(m is closing[0] for m in closing)  # one TIME frame object per answer
            want = [(cid, d) for cid, d in rec.post[j] + rec.pre.get(j + 1, []) if cid != codec.COB_TIME]
            got = [(m.arbitration_id, bytes(m.data)) for m in msgs if m.arbitration_id != codec.COB_TIME]
            assert got == want, (name, j)
            for m in msgs:
                if m.arbitration_id != codec.COB_TIME:
                    assert objects.setdefault((m.arbitration_id, bytes(m.data)), id(m)) == id(m)
        assert len(objects) < sum(len(v) for v in answers.values())  # (a heartbeat repeats)


# --------------------------------------------------------------------------- compare
@pytest.fixture(scope="module")
def short_replay() -> tuple[Any, ReplayRun]:
    from rover_hil.replay.run import run_replay

    inp = load_replay_input(SHORT_LOG)
    return inp, run_replay(inp)


def test_compare_of_frames_that_do_not_decode(short_replay: tuple[Any, ReplayRun]) -> None:
    """Equal frames count for every field; a frame of the wrong length counts for none, equal on
    both sides is no divergence, unequal is one ``frame`` divergence with both as hex."""
    inp, run = short_replay
    rep = compare(inp, run)
    assert rep.status is ReplayStatus.EQUAL
    n = rep.channels["arm:2 arm_2.torque_permille"].cycles_compared
    assert n == sum(2 in v for v in inp.buses["arm"].rpdo.values())
    assert rep.channels["arm:2 arm_2.controlword"].cycles_compared == n

    def with_arm_node2(k: int, data: bytes) -> MemoryRecorder:
        rec = MemoryRecorder()
        for tp, lt, m in run.recorder.messages:
            if tp == ARM_TOPIC and m.cycle == k:
                m = type(m)(m.cycle, tuple(f._replace(data=data) if f[1] == "tx" and f[2] == 0x202 else f
                                            for f in m.frames))
            rec.messages.append((tp, lt, m))
        return rec

    k = 100
    recorded = inp.buses["arm"].rpdo[k][2]
    inp.buses["arm"].rpdo[k][2] = b"\x0f\x00\x01"  # three bytes: no CST RPDO1
    try:
        same = compare(inp, ReplayRun(with_arm_node2(k, b"\x0f\x00\x01"), run.summary, run.wall_s,
                                      run.cycles, [], run.syncs_unmatched))
        assert same.status is ReplayStatus.EQUAL
        assert same.channels["arm:2 arm_2.torque_permille"].cycles_compared == n - 1
        assert same.channels["arm:1 arm_1.torque_permille"].cycles_compared == n
        other = compare(inp, ReplayRun(with_arm_node2(k, b"\x0f\x00\x02"), run.summary, run.wall_s,
                                       run.cycles, [], run.syncs_unmatched))
        assert other.divergences == 1 and other.first_divergence is not None
        fd = other.first_divergence
        assert (fd.cycle, fd.kind, fd.recorded, fd.replayed, fd.node) == (k, "frame", "0f0001", "0f0002", 2)
    finally:
        inp.buses["arm"].rpdo[k][2] = recorded


# --------------------------------------------------------------------------- the CLI
def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          check=True, timeout=120, env={**os.environ, **env})


def test_a_subcommand_imports_only_its_own_module() -> None:
    code = ("import sys, click; from rover_hil.cli.app import main, COMMANDS\n"
            "ctx = click.Context(main)\n"
            "print(main.list_commands(ctx) == sorted(COMMANDS))\n"
            "main.get_command(ctx, 'replay')\n"
            "print(sorted(m for m in sys.modules if m.startswith(('rover_hil.cli.', 'rich'))))")
    lines = _python(code).stdout.split("\n")
    assert lines[0] == "True"
    assert lines[1] == str(["rover_hil.cli.app", "rover_hil.cli.boundary", "rover_hil.cli.common",
                            "rover_hil.cli.replay"])


def test_replay_process_prints_plain_lines_and_leaves_no_folder(tmp_path: Path) -> None:
    """The whole command as a user runs it: its report lines unwrapped on a narrow terminal
    width, the report written, the temporary model folder removed (``atexit`` ran before the
    process ended without its teardown), rich never imported."""
    report = tmp_path / "report.json"
    env = {**os.environ, "TMPDIR": str(tmp_path), "COLUMNS": "40"}
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "rover_hil.cli", "replay", str(SHORT_LOG),
                        "--check", "--report", str(report)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    assert lines[0].startswith(f"{SHORT_LOG}: equal (750/750 cycles, 0 divergence(s), ")
    assert lines[0].endswith("x real time)")  # one line, whatever the terminal's width
    assert lines[-1] == f"wrote {report}"
    assert json.loads(report.read_text())["status"] == "equal"
    assert not list(tmp_path.glob("rover-hil-replay-*"))
    imported = {line.rsplit("|", 1)[-1].strip() for line in p.stderr.splitlines() if line.startswith("import time:")}
    assert "rover_hil.daemon.loop" in imported
    assert not {m for m in imported if m == "rich" or m.startswith(("rich.", "rover_hil.cli.bench"))}


def test_the_teardown_is_kept_while_a_thread_would_be_waited_for() -> None:
    from rover_hil.cli import _teardown_skippable

    free = sys.gettrace() is None and sys.getprofile() is None  # (coverage, a debugger: kept)
    assert _teardown_skippable() is free
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=False)
    worker.start()
    try:
        assert _teardown_skippable() is False
    finally:
        stop.set()
        worker.join()
