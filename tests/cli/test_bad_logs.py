"""Bad-input table, issue 13: logs are never destroyed nor trusted blindly.

Every row runs ``rover-hil ...`` on a hostile or damaged log (built in the test's folder from a
golden log, or crafted with mcap's own record classes) and expects exit 1 (a damaged log or no
log: runtime) or 2 (an output that would overwrite a log; replay's "this log can't be replayed",
docs/replay.md) and one stderr line naming the file and what is wrong. The golden logs are only
copied, never touched.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import pytest
import zstandard
from badinput import LOGS, Bad, check_row, run_cli
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, Header
from mcap.writer import CompressionType, Writer

GOLDEN = LOGS / "tcp-regulation.mcap"
CYCLE = "/rover/lru/tlm/cycle"
MAGIC = b"\x89MCAP0\r\n"


# ----------------------------------------------------------------------------- building inputs
def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _top_records(blob: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the top-level records up to DataEnd."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(blob):
        op, length = struct.unpack_from("<BQ", blob, pos)
        out.append((op, pos, length))
        if op == 0x0F:  # DataEnd
            break
        pos += 9 + length
    return out


def _chunks(blob: bytes) -> list[int]:
    return [off for op, off, _n in _top_records(blob) if op == 0x06]


def copy_golden(name: str = "victim.mcap") -> Callable[[Path], None]:
    def prep(tmp: Path) -> None:
        shutil.copyfile(GOLDEN, tmp / name)
    return prep


def write(name: str, data: bytes) -> Callable[[Path], None]:
    def prep(tmp: Path) -> None:
        (tmp / name).write_bytes(data)
    return prep


def half(tmp: Path) -> None:
    blob = GOLDEN.read_bytes()
    (tmp / "half.mcap").write_bytes(blob[: len(blob) // 2])


def corrupt_chunk(tmp: Path) -> None:
    """One byte flipped in the compressed data of the golden log's middle chunk."""
    blob = bytearray(GOLDEN.read_bytes())
    offs = _chunks(bytes(blob))
    blob[offs[len(offs) // 2] + 9 + 40 + 100] ^= 0xFF
    (tmp / "corrupt.mcap").write_bytes(bytes(blob))


def _record(rec: object) -> bytes:
    b = RecordBuilder()
    rec.write(b)  # type: ignore[attr-defined]
    return b.end()


def tiny_log(messages: list[bytes] | None = None, topic: str = CYCLE,
             metadata: dict[str, dict[str, str]] | None = None) -> bytes:
    """A small complete MCAP (one zstd chunk) written with mcap's Writer."""
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD, chunk_size=1 << 20)
    w.start("rover_hil", "test")
    for name, md in (metadata or {}).items():
        w.add_metadata(name, md)
    sid = w.register_schema("rover_hil.Cycle", "jsonschema", b"{}")
    cid = w.register_channel(topic, "json", sid)
    msgs = messages if messages is not None else [b'{"cycle": %d, "t": %f}' % (i, i * 0.004)
                                                  for i in range(200)]
    for i, data in enumerate(msgs):
        w.add_message(cid, i * 4_000_000, data, i * 4_000_000, i)
    w.finish()
    return buf.getvalue()


def lying_chunk(claimed: int = 4 << 30) -> bytes:
    """:func:`tiny_log` whose chunk's header claims ``claimed`` uncompressed bytes [4 GiB]."""
    blob = bytearray(tiny_log())
    struct.pack_into("<Q", blob, _chunks(bytes(blob))[0] + 9 + 16, claimed)
    return bytes(blob)


def zstd_bomb() -> bytes:
    """A chunk that claims 1000 bytes but whose zstd frame (no content size) inflates to 64 MiB."""
    data = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * (64 << 20))
    chunk = Chunk(compression="zstd", data=data, message_start_time=0, message_end_time=0,
                  uncompressed_crc=0, uncompressed_size=1000)
    return (MAGIC + _record(Header(profile="", library="bomb")) + _record(chunk)
            + _record(DataEnd(data_section_crc=0))
            + _record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0)) + MAGIC)


def crafted_replay_log(path: Path, *, urdf_ref: str, attachment_name: str,
                       attachment: bytes) -> None:
    """The golden log rewritten (mcap's Writer) with its config's ``urdf`` set to ``urdf_ref``
    and the URDF attachment replaced by ``attachment`` named ``attachment_name``."""
    with open(GOLDEN, "rb") as f:
        r = make_reader(f)
        header = r.get_header()
        metadata = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        attachments = list(r.iter_attachments())
        messages = list(r.iter_messages(log_time_order=False))
    with open(path, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(header.profile, header.library)
        for name, md in metadata:
            if name == "config":
                md["yaml"] = md["yaml"].replace("urdf: urdf/lru.urdf", f"urdf: {urdf_ref}")
            w.add_metadata(name, md)
        for a in attachments:
            if a.name == "lru.urdf":
                w.add_attachment(a.create_time, a.log_time, attachment_name, a.media_type, attachment)
            else:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, m in messages:
            if channel.id not in channels:
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding,
                    schemas[schema.id] if schema is not None else 0, dict(channel.metadata))
            w.add_message(channels[channel.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


EVIL_REF = "../../../../outside/evil.sh"
EVIL = b"#!/bin/sh\necho owned\n"


def evil_by_config(tmp: Path) -> None:
    crafted_replay_log(tmp / "evil.mcap", urdf_ref=EVIL_REF, attachment_name="evil.sh",
                       attachment=EVIL)


def evil_by_name(tmp: Path) -> None:
    crafted_replay_log(tmp / "evil.mcap", urdf_ref=EVIL_REF, attachment_name=EVIL_REF,
                       attachment=EVIL)


def links(tmp: Path) -> None:
    """victim.mcap (a golden copy), link.mcap (a hard link), sym.mcap (a symbolic link),
    other.mcap (another log), out/victim_wheels.log (a hard link inside an export folder)."""
    copy_golden()(tmp)
    os.link(tmp / "victim.mcap", tmp / "link.mcap")
    os.symlink(tmp / "victim.mcap", tmp / "sym.mcap")
    shutil.copyfile(LOGS / "torque-limit.mcap", tmp / "other.mcap")
    (tmp / "out").mkdir()
    os.link(tmp / "victim.mcap", tmp / "out" / "victim_wheels.log")


def logs_intact(tmp: Path) -> None:
    assert _sha(tmp / "victim.mcap") == _sha(GOLDEN)
    assert os.path.samefile(tmp / "victim.mcap", tmp / "link.mcap")
    assert _sha(tmp / "other.mcap") == _sha(LOGS / "torque-limit.mcap")
    assert os.path.samefile(tmp / "victim.mcap", tmp / "out" / "victim_wheels.log")
    assert not list(tmp.rglob("*.part"))


def nothing_outside(tmp: Path) -> None:
    assert not (tmp / "outside").exists()
    assert not Path("/outside/evil.sh").exists()
    assert not list(tmp.parent.glob("outside"))


def no_output(name: str) -> Callable[[Path], None]:
    def after(tmp: Path) -> None:
        assert not (tmp / name).exists()
        assert not list(tmp.rglob("*.part"))
    return after


# ----------------------------------------------------------------------------- the table
DAMAGED = r"is damaged \(corrupt\): corrupt record \(opcode 0x06\) at offset \d+"
LIES = r"chunk claims 4294967296 uncompressed bytes from \d+ compressed; at most \d+ is plausible"
SAME = r"the output .*{out} is the log .*victim\.mcap itself \({how}\)"
A_LOG = r"the output .*{out} is an existing MCAP log and is not overwritten"
NOT_MCAP = r"junk\.mcap is not an MCAP file"

ROWS = [
    # item 1: an output that is the log (hard link, symbolic link, same path) or another log: exit 2
    Bad("recover-hard-link", ["log", "recover", "victim.mcap", "link.mcap"], 2,
        SAME.format(out=r"link\.mcap", how="a hard link to it"), prepare=links, after=logs_intact),
    Bad("recover-symlink", ["log", "recover", "victim.mcap", "sym.mcap"], 2,
        SAME.format(out=r"sym\.mcap", how="a symbolic link to it"), prepare=links,
        after=logs_intact),
    Bad("recover-same-path", ["log", "recover", "victim.mcap", "./victim.mcap"], 2,
        SAME.format(out=r"victim\.mcap", how="the same path"), prepare=links, after=logs_intact),
    Bad("recover-over-another-log", ["log", "recover", "victim.mcap", "other.mcap"], 2,
        A_LOG.format(out=r"other\.mcap"), prepare=links, after=logs_intact),
    Bad("export-csv-hard-link", ["log", "export", "victim.mcap", "--csv", "link.mcap"], 2,
        SAME.format(out=r"link\.mcap", how="a hard link to it"), prepare=links, after=logs_intact),
    Bad("export-csv-over-another-log", ["log", "export", "victim.mcap", "--csv", "other.mcap"], 2,
        A_LOG.format(out=r"other\.mcap"), prepare=links, after=logs_intact),
    Bad("export-candump-file-hard-link", ["log", "export", "victim.mcap", "--candump", "link.mcap"],
        2, SAME.format(out=r"link\.mcap", how="a hard link to it"), prepare=links,
        after=logs_intact),
    Bad("export-candump-folder-hard-link", ["log", "export", "victim.mcap", "--candump", "out"], 2,
        SAME.format(out=r"victim_wheels\.log", how="a hard link to it"), prepare=links,
        after=logs_intact),
    # item 2: nothing read from a log chooses a path
    Bad("replay-urdf-path-traversal", ["replay", "--check", "evil.mcap"], 2,
        r"rover-hil-replay-\w+/model/rover\.urdf: cannot read the URDF", prepare=evil_by_config,
        after=nothing_outside),
    Bad("replay-attachment-name-traversal", ["replay", "--check", "evil.mcap"], 2,
        r"the log has no attachment 'evil\.sh' \(the config's urdf '\.\./\.\./\.\./\.\./outside/evil\.sh'\)",
        prepare=evil_by_name, after=nothing_outside),
    # item 3: info on a damaged file: what it read on stdout, exit 1, the damage on stderr
    Bad("info-truncated", ["log", "info", "half.mcap"], 1,
        r"half\.mcap is damaged \(incomplete\): truncated record \(opcode 0x06, \d+ bytes\) at "
        r"offset \d+; the first \d+ of \d+ bytes are readable, and `rover-hil log recover",
        prepare=half),
    Bad("info-corrupt-chunk", ["log", "info", "corrupt.mcap"], 1,
        DAMAGED + r": chunk CRC mismatch.*`rover-hil log recover corrupt\.mcap", prepare=corrupt_chunk),
    Bad("info-zero-bytes", ["log", "info", "empty.mcap"], 1,
        r"empty\.mcap is damaged \(incomplete\): empty file \(0 bytes\); nothing in it is readable",
        prepare=write("empty.mcap", b"")),
    Bad("info-not-mcap", ["log", "info", "junk.mcap"], 1, NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n")),
    # item 4: a chunk whose header lies about its size is a damaged file, found at once
    Bad("info-lying-chunk-size", ["log", "info", "lying.mcap"], 1, DAMAGED + ": " + LIES,
        prepare=write("lying.mcap", lying_chunk())),
    Bad("info-zstd-bomb", ["log", "info", "bomb.mcap"], 1,
        DAMAGED + r": chunk decompresses to more bytes, its header says 1000",
        prepare=write("bomb.mcap", zstd_bomb())),
    Bad("export-csv-lying-chunk-size", ["log", "export", "lying.mcap", "--csv", "o.csv"], 1, LIES,
        prepare=write("lying.mcap", lying_chunk()), after=no_output("o.csv")),
    Bad("replay-lying-chunk-size", ["replay", "--check", "lying.mcap"], 2,
        r"cannot replay: lying\.mcap " + DAMAGED, prepare=write("lying.mcap", lying_chunk())),
    Bad("plot-lying-chunk-size", ["plot", "lying.mcap", "-o", "pl"], 1, LIES,
        prepare=write("lying.mcap", lying_chunk())),
    # item 5: no tracebacks: not an MCAP file, nothing to export, corrupt chunks, bad records
    Bad("recover-nothing-recoverable", ["log", "recover", "head.mcap", "o.mcap"], 1,
        r"^error: nothing in head\.mcap could be recovered \(truncated record .*\); o\.mcap is a valid log",
        prepare=lambda tmp: (tmp / "head.mcap").write_bytes((LOGS / "tcp-regulation.mcap").read_bytes()[:100])),
    Bad("recover-not-mcap", ["log", "recover", "junk.mcap", "o.mcap"], 1, NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n"), after=no_output("o.mcap")),
    Bad("export-csv-not-mcap", ["log", "export", "junk.mcap", "--csv", "o.csv"], 1, NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n"), after=no_output("o.csv")),
    Bad("export-candump-not-mcap", ["log", "export", "junk.mcap", "--candump", "cd"], 1, NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n"), after=no_output("cd")),
    Bad("plot-not-mcap", ["plot", "junk.mcap", "-o", "pl"], 1, NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n")),
    Bad("replay-not-mcap", ["replay", "--check", "junk.mcap"], 2, "cannot replay: " + NOT_MCAP,
        prepare=write("junk.mcap", b"not an mcap file at all\n")),
    Bad("export-candump-no-raw-can", ["log", "export", "c.mcap", "--candump", "cd"], 1,
        r"c\.mcap has no raw CAN topics .*nothing to export; its topics: /rover/lru/tlm/cycle",
        prepare=write("c.mcap", tiny_log()), after=no_output("cd")),
    Bad("export-csv-no-cycle-topic", ["log", "export", "c.mcap", "--csv", "o.csv"], 1,
        r"c\.mcap has 0 cycle topics .*give the topic to export \(--topic\); its topics: /x",
        prepare=write("c.mcap", tiny_log(topic="/x")), after=no_output("o.csv")),
    Bad("export-csv-unknown-topic", ["log", "export", "c.mcap", "--csv", "o.csv", "--topic", "/y"],
        1, r"c\.mcap has no topic '/y'; its topics: /rover/lru/tlm/cycle",
        prepare=write("c.mcap", tiny_log()), after=no_output("o.csv")),
    Bad("export-csv-corrupt-chunk", ["log", "export", "corrupt.mcap", "--csv", "o.csv"], 1,
        r"corrupt\.mcap " + DAMAGED, prepare=corrupt_chunk, after=no_output("o.csv")),
    Bad("export-candump-corrupt-chunk", ["log", "export", "corrupt.mcap", "--candump", "cd.log"], 1,
        r"corrupt\.mcap " + DAMAGED, prepare=corrupt_chunk, after=no_output("cd.log")),
    Bad("export-csv-not-json", ["log", "export", "c.mcap", "--csv", "o.csv"], 1,
        r"c\.mcap: the message on /rover/lru/tlm/cycle at log time 0 ns is not JSON",
        prepare=write("c.mcap", tiny_log([b"\xff\xfe not json"])), after=no_output("o.csv")),
    Bad("replay-corrupt-chunk", ["replay", "--check", "corrupt.mcap"], 2,
        r"cannot replay: corrupt\.mcap " + DAMAGED, prepare=corrupt_chunk),
    Bad("replay-truncated", ["replay", "--check", "half.mcap"], 2,
        r"cannot replay: half\.mcap is damaged \(incomplete\).*`rover-hil log recover",
        prepare=half),
    Bad("replay-not-a-rover-hil-log", ["replay", "--check", "c.mcap"], 2,
        r"c\.mcap: not a rover_hil log", prepare=write("c.mcap", tiny_log())),
    Bad("plot-corrupt-chunk", ["plot", "corrupt.mcap", "-o", "pl"], 1,
        r"corrupt\.mcap " + DAMAGED, prepare=corrupt_chunk),
    Bad("plot-zero-bytes", ["plot", "empty.mcap", "-o", "pl"], 1,
        r"empty\.mcap is damaged \(incomplete\): empty file", prepare=write("empty.mcap", b"")),
    Bad("plot-malformed-records", ["plot", "c.mcap", "-o", "pl"], 1,
        r"c\.mcap: the records on /rover/lru/tlm/cycle or /rover/lru/sim/truth are malformed",
        prepare=write("c.mcap", tiny_log([b'{"t": 0.0}', b'{"t": 0.004}']))),
]

@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.id)
def test_bad_log(row: Bad, tmp_path: Path) -> None:
    check_row(row, tmp_path)


def test_info_of_a_damaged_log_prints_what_it_read(tmp_path: Path) -> None:
    """Item 3: the partial counts and the completeness are on stdout, the damage on stderr."""
    half(tmp_path)
    p = run_cli(["log", "info", "half.mcap"], tmp_path)
    assert p.returncode == 1
    assert "/rover/lru/tlm/cycle" in p.stdout
    assert "complete: no (truncated record (opcode 0x06" in p.stdout
    assert "readable" in p.stdout
    ok = run_cli(["log", "info", str(GOLDEN)], tmp_path)
    assert ok.returncode == 0 and "complete: yes" in ok.stdout and not ok.stderr.strip()


def test_replay_writes_attachments_only_under_its_own_names(tmp_path: Path) -> None:
    """Item 2: a config naming ``../../../../outside/evil.sh`` and an attachment of that name:
    the bytes land in replay's folder as ``model/rover.urdf``, nothing outside it."""
    from rover_hil.replay.input import load_replay_input

    with open(GOLDEN, "rb") as f:
        urdf = next(a.data for a in make_reader(f).iter_attachments() if a.name == "lru.urdf")
    log = tmp_path / "evil.mcap"
    crafted_replay_log(log, urdf_ref=EVIL_REF, attachment_name="evil.sh", attachment=urdf)
    work = tmp_path / "a" / "b" / "c" / "work"  # ../../../../outside from here is tmp_path/outside
    inp = load_replay_input(log, workdir=work)
    assert inp.cfg.urdf_path == (work / "model" / "rover.urdf").resolve()
    assert (work / "model" / "rover.urdf").read_bytes() == urdf
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert written == ["a/b/c/work/model/cia402_csp.eds", "a/b/c/work/model/cia402_cst.eds",
                       "a/b/c/work/model/rover.urdf", "evil.mcap"]
    nothing_outside(tmp_path)
    default = load_replay_input(log)  # a private temporary folder of its own
    try:
        assert default.workdir.name.startswith("rover-hil-replay-")
        assert default.cfg.urdf_path.is_relative_to(default.workdir.resolve())
        assert sorted(p.name for p in default.workdir.rglob("*") if p.is_file()) == [
            "cia402_csp.eds", "cia402_cst.eds", "rover.urdf"]
    finally:
        shutil.rmtree(default.workdir)


def test_recover_force_replaces_another_log_but_never_the_source(tmp_path: Path) -> None:
    links(tmp_path)
    p = run_cli(["log", "recover", "victim.mcap", "other.mcap", "--force"], tmp_path)
    assert p.returncode == 0, p.stderr
    assert _sha(tmp_path / "other.mcap") != _sha(LOGS / "torque-limit.mcap")
    assert _sha(tmp_path / "victim.mcap") == _sha(GOLDEN)
    q = run_cli(["log", "recover", "victim.mcap", "link.mcap", "--force"], tmp_path)
    assert q.returncode == 2 and "a hard link to it" in q.stderr
    assert _sha(tmp_path / "victim.mcap") == _sha(GOLDEN)
