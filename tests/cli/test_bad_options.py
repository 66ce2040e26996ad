"""Bad-input table, options and signals: every hostile option value of every subcommand, and a
stop signal during start-up, end with the documented exit code and one line naming the option.

Option values are refused at parse time (exit 2, before any bus, file or process is touched).
Output paths are checked before any work is done: a folder that does not exist is a usage error;
one the file system refuses at write time is a runtime error naming the file (exit 1).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from badinput import CONFIGS, LOGS, Bad, check_row

from rover_hil.cli.boundary import exit_code_of, one_line
from rover_hil.errors import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_SAFE,
    EXIT_USAGE,
    ConfigError,
    Interrupted,
    LifecycleError,
    ReplayError,
    SafetyStop,
    StartupInterrupted,
)

GOLDEN = str(LOGS / "tcp-regulation.mcap")
NO_FOLDER = "{tmp}/no/such/folder"


_REFUSED_AT_WRITE = ((EXIT_FAILURE, r"^error: /proc/.*(No such file|Permission denied|not permitted)")
                     if os.geteuid() == 0 else (EXIT_USAGE, r"Invalid value for .*folder /proc is not writable"))


def _not_created(name: str):
    def after(tmp: Path) -> None:
        assert not (tmp / name).exists(), f"{name} was created"
    return after


def _a_file(tmp: Path) -> None:
    (tmp / "afile").write_text("x")


ROWS = [
    # --- numbers: nan, inf, zero, negative, not a number -----------------------------------
    *[Bad(f"sim-duration-{v}", ["sim", "--no-isolate", "--duration", v, "--log", "{tmp}/x.mcap"], EXIT_USAGE,
          r"Invalid value for '--duration'.*valid: a finite number above 0 s", after=_not_created("x.mcap"))
      for v in ("nan", "inf", "-1", "0", "ten")],
    *[Bad(f"run-duration-{v}", ["run", "--config", str(CONFIGS / "sim.yaml"), "--duration", v], EXIT_USAGE,
          r"Invalid value for '--duration'") for v in ("nan", "-inf")],
    *[Bad(f"bench-cycles-{v}", ["bench", "--cycles", v], EXIT_USAGE,
          r"Invalid value for '--cycles'.*valid: a whole number above 0") for v in ("0", "-5", "1.5")],
    Bad("bench-realtime-s-nan", ["bench", "--realtime-s", "nan"], EXIT_USAGE, r"Invalid value for '--realtime-s'"),
    Bad("golden-duration-neg", ["golden", "--out", "{tmp}/g", "--duration", "-2"], EXIT_USAGE,
        r"Invalid value for '--duration'", after=_not_created("g")),
    Bad("experiments-duration-scale-0", ["experiments", "--out", "{tmp}/e", "--duration-scale", "0"], EXIT_USAGE,
        r"Invalid value for '--duration-scale'", after=_not_created("e")),
    Bad("monitor-duration-nan", ["monitor", "--duration", "nan"], EXIT_USAGE, r"Invalid value for '--duration'"),
    Bad("emulator-idle-timeout-neg", ["emulator", "--idle-timeout", "-1"], EXIT_USAGE,
        r"Invalid value for '--idle-timeout'"),
    # --- output paths in a folder that does not exist, or on a file -------------------------
    Bad("sim-log-missing-folder", ["sim", "--no-isolate", "--duration", "0.1", "--log", f"{NO_FOLDER}/x.mcap"],
        EXIT_USAGE, r"Invalid value for '--log'.*folder .*/no/such/folder does not exist"),
    Bad("run-log-missing-folder", ["run", "--config", str(CONFIGS / "sim.yaml"), "--log", f"{NO_FOLDER}/x.mcap"],
        EXIT_USAGE, r"Invalid value for '--log'.*does not exist"),
    Bad("bench-json-missing-folder", ["bench", "--cycles", "5", "--json", f"{NO_FOLDER}/b.json"], EXIT_USAGE,
        r"Invalid value for '--json'.*does not exist"),
    Bad("bench-report-is-folder", ["bench", "--cycles", "5", "--report", "{tmp}"], EXIT_USAGE,
        r"Invalid value for '--report'.*is a folder"),
    Bad("replay-report-missing-folder", ["replay", GOLDEN, "--report", f"{NO_FOLDER}/r.json"], EXIT_USAGE,
        r"Invalid value for '--report'.*does not exist"),
    Bad("replay-out-missing-folder", ["replay", GOLDEN, "--out", f"{NO_FOLDER}/r.mcap"], EXIT_USAGE,
        r"Invalid value for '--out'.*does not exist"),
    Bad("plot-out-on-a-file", ["plot", GOLDEN, "-o", "{tmp}/afile"], EXIT_USAGE,
        r"Invalid value for '-o' / '--out'.*exists and is not a folder", prepare=_a_file),
    Bad("golden-out-on-a-file", ["golden", "--out", "{tmp}/afile"], EXIT_USAGE,
        r"Invalid value for '--out'.*exists and is not a folder", prepare=_a_file),
    Bad("emulator-truth-log-missing-folder", ["emulator", "--truth-log", f"{NO_FOLDER}/t.mcap"], EXIT_USAGE,
        r"Invalid value for '--truth-log'.*does not exist"),
    # --- a file the system refuses at write time: runtime error naming the file --------------
    # (/proc passes the access check for root, who may write anywhere, and then refuses the file;
    # for any other user it is a folder that is not writable: a usage error at parse time)
    Bad("bench-json-unwritable", ["bench", "--cycles", "5", "--no-baselines", "--json", "/proc/x.json"],
        *_REFUSED_AT_WRITE),
    Bad("replay-report-unwritable", ["replay", GOLDEN, "--report", "/proc/r.json"], *_REFUSED_AT_WRITE),
    Bad("sim-log-not-writable", ["sim", "--no-isolate", "--duration", "0.1", "--log", "/proc/self/x.mcap"],
        EXIT_USAGE, r"Invalid value for '--log'.*folder /proc/self is not writable"),
    # --- unknown choices ----------------------------------------------------------------------
    Bad("replay-transport-unknown", ["replay", GOLDEN, "--transport", "carrier-pigeon"], EXIT_USAGE,
        r"Invalid value for '--transport'.*'sync', 'virtual', 'network'"),
    Bad("sim-scenario-unknown", ["sim", "--no-isolate", "--scenario", "no-such-scenario"], EXIT_USAGE,
        r"config error: .*no-such-scenario"),
    # --- log export's raw CAN options (issue 14): format, interfaces, output paths ------------
    Bad("log-export-format-unknown", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--format", "pcap"],
        EXIT_USAGE, r"Invalid value for '--format'.*'candump', 'asc', 'blf'", after=_not_created("x.log")),
    Bad("log-export-iface-unknown-bus", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--iface", "legs=can2"],
        EXIT_USAGE, r"^config error: export --iface: unknown bus 'legs'; valid: the log's buses arm, wheels",
        after=_not_created("x.log")),
    Bad("log-export-iface-bad-name", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--iface", "arm=can#1"],
        EXIT_USAGE, r"export --iface arm=can#1: 'can#1' is not a network interface name; valid for socketcan",
        after=_not_created("x.log")),
    Bad("log-export-iface-not-a-pair", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--iface", "arm"],
        EXIT_USAGE, r"Invalid value for '--iface': 'arm' is not BUS=IFACE; valid: e\.g\. wheels=can0"),
    Bad("log-export-iface-shared", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--iface", "arm=can0"],
        EXIT_USAGE, r"buses 'arm' and 'wheels' would both be can0; valid: one interface per bus",
        after=_not_created("x.log")),
    Bad("log-export-can-missing-folder", ["log", "export", GOLDEN, "--can", f"{NO_FOLDER}/x.asc"], EXIT_USAGE,
        r"Invalid value for '--can'.*folder .*/no/such/folder does not exist"),
    Bad("log-export-can-extension-of-another-format", ["log", "export", GOLDEN, "--can", "{tmp}/x.log",
                                                       "--format", "blf"],
        EXIT_USAGE, r"export --format blf: the output .*x\.log ends in \.log, the extension of --format candump",
        after=_not_created("x.log")),
    Bad("log-export-can-and-candump", ["log", "export", GOLDEN, "--can", "{tmp}/x.log", "--candump", "{tmp}/y.log"],
        EXIT_USAGE, r"^log export: give --can OUT or --candump OUT, not both"),
    Bad("log-export-format-without-can", ["log", "export", GOLDEN, "--csv", "{tmp}/o.csv", "--format", "asc"],
        EXIT_USAGE, r"^log export: --format applies to the raw CAN export: give --can OUT",
        after=_not_created("o.csv")),
    Bad("log-export-can-unwritable", ["log", "export", GOLDEN, "--can", "/proc/x.asc"], *_REFUSED_AT_WRITE),
]


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.id)
def test_a_bad_option_gets_its_exit_code_and_one_line(row: Bad, tmp_path: Path) -> None:
    check_row(row, tmp_path)


def test_bench_runs_a_single_cycle(tmp_path: Path) -> None:
    """The smallest valid ``--cycles`` is a real run (the edge the old IndexError was at)."""
    out = tmp_path / "b.json"
    row = Bad("bench-cycles-1", ["bench", "--cycles", "1", "--no-baselines", "--json", str(out)], 0, r".")
    from badinput import run_cli

    p = run_cli(row.argv, tmp_path)
    assert p.returncode == 0, p.stderr
    assert out.exists()


@pytest.mark.parametrize(("err", "code", "line"), [
    (ConfigError("rate_hz: must be above 0", source="x.yaml"), EXIT_USAGE, "config error: x.yaml: rate_hz: must be above 0"),
    (ReplayError("a.mcap: no rover_hil log"), EXIT_USAGE, "error: a.mcap: no rover_hil log"),
    (SafetyStop("safe"), EXIT_SAFE, "error: safe"),
    (StartupInterrupted("start-up\ninterrupted"), EXIT_INTERRUPTED, "error: start-up interrupted"),
    (Interrupted("interrupted by SIGTERM"), EXIT_INTERRUPTED, "error: interrupted by SIGTERM"),
    (KeyboardInterrupt(), EXIT_INTERRUPTED, "interrupted (SIGINT)"),
    (FileNotFoundError(2, "No such file or directory", "/a/b"), EXIT_FAILURE, "error: /a/b: No such file or directory"),
    (LifecycleError("bad transition"), EXIT_FAILURE, "error: bad transition"),
])
def test_the_boundary_maps_each_error_kind_to_its_code_and_one_line(err: BaseException, code: int, line: str) -> None:
    assert exit_code_of(err) == code
    assert one_line(err) == line


def test_an_unexpected_exception_is_one_line_that_says_it_is_a_bug() -> None:
    msg = one_line(IndexError("list index out of range"))
    assert exit_code_of(IndexError()) == EXIT_FAILURE
    assert msg.startswith("internal error: IndexError: list index out of range") and "-vv" in msg


@pytest.mark.netns
def test_sigterm_during_start_up_aborts_it_at_once_with_the_interrupted_code(netns, tmp_path: Path) -> None:
    """``run`` on buses where no drive ever answers retries start-up for 20 s; SIGTERM at its
    first retry ends it within seconds: exit 130, one line saying start-up was interrupted, and
    not one control cycle (the log, if any, has no cycle message)."""
    from badinput import REPO

    log = tmp_path / "run.mcap"
    p = netns.popen_in_netns([sys.executable, "-m", "rover_hil.cli", "-v", "run", "--config",
                              str(CONFIGS / "sim.yaml"), "--log", str(log)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    lines: list[str] = []
    try:
        assert p.stderr is not None
        for line in p.stderr:
            lines.append(line)
            if "drives not ready yet" in line:
                break
        else:
            raise AssertionError("start-up never retried:\n" + "".join(lines))
        t_sig = time.monotonic()
        p.send_signal(signal.SIGTERM)
        rest = p.communicate(timeout=60)[1]
        took = time.monotonic() - t_sig
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = "".join(lines) + rest
    assert "Traceback" not in err, err
    assert p.returncode == EXIT_INTERRUPTED, err
    assert sum("start-up interrupted by SIGTERM" in ln for ln in err.splitlines()) == 1, err
    assert took < 15.0, f"start-up went on for {took:.1f} s after SIGTERM (its retries last 20 s)"
    if log.exists():
        from mcap.reader import make_reader

        with open(log, "rb") as f:
            topics = {ch.topic for _s, ch, _m in make_reader(f).iter_messages()}
        assert not any(t.endswith("/tlm/cycle") for t in topics), topics


@pytest.mark.parametrize("when", ["loading", "running"])
def test_ctrl_c_during_replay_ends_in_one_line_and_exit_130(when: str, tmp_path: Path) -> None:
    """SIGINT while replay loads the log, or once it records (``--out`` exists): one line, exit
    130 (or 0 when the replay finished before the signal landed), never a traceback."""
    from badinput import REPO

    out = tmp_path / "r.mcap"
    p = subprocess.Popen([sys.executable, "-m", "rover_hil.cli", "replay", GOLDEN, "--check", "--out", str(out)],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while when == "running" and not (out.exists() and out.stat().st_size > 0) and p.poll() is None:
            assert time.monotonic() < deadline, "replay never started recording"
            time.sleep(0.005)
        if when == "loading":
            time.sleep(0.2)  # inside the imports and the log loading
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert "Traceback" not in stderr, stderr
    assert p.returncode in (0, EXIT_INTERRUPTED), stderr
    if p.returncode == EXIT_INTERRUPTED:
        lines = [ln for ln in stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "interrupted" in lines[0], stderr
    else:
        assert "equal" in stdout, stdout


@pytest.mark.netns
def test_a_second_daemon_on_a_taken_zenoh_port_says_so_in_one_line(netns, tmp_path: Path) -> None:
    """A zenoh session already listens on the config's telemetry port: ``sim`` exits 1 with one
    line naming ``telemetry.listen`` and the way out."""
    holder = tmp_path / "hold.py"
    holder.write_text(
        "import sys, time, zenoh\n"
        "c = zenoh.Config()\n"
        "c.insert_json5('listen/endpoints', '[\"tcp/127.0.0.1:7447\"]')\n"
        "c.insert_json5('scouting/multicast/enabled', 'false')\n"
        "s = zenoh.open(c)\n"
        "print('listening', flush=True)\n"
        "sys.stdin.read()\n")
    script = (f'mkfifo {tmp_path}/go; $PYTHON {holder} < {tmp_path}/go > {tmp_path}/held & exec 3>{tmp_path}/go\n'
              f'until grep -q listening {tmp_path}/held; do sleep 0.05; done\n'
              f'$PYTHON -m rover_hil.cli sim --duration 0.2 --log {tmp_path}/x.mcap; rc=$?\n'
              'exec 3>&-; wait; exit $rc\n')
    r = netns.netns_shell(script, 120)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == EXIT_FAILURE, r.stderr
    hits = [ln for ln in r.stderr.splitlines() if "telemetry.listen tcp/127.0.0.1:7447: the address is in use" in ln]
    assert len(hits) == 1, r.stderr


def test_a_sigterm_is_not_swallowed_by_library_except_exception_blocks() -> None:
    """SIGTERM's Interrupted is raised wherever the main thread is; a reader's or a parser's
    ``except Exception`` (which turns errors into "damaged file" or "bad config") must let it
    through to the boundary's exit 130."""
    def library_code() -> None:
        try:
            raise Interrupted("interrupted by SIGTERM")
        except Exception:  # noqa: BLE001 - what a tolerant reader does
            raise AssertionError("swallowed") from None

    with pytest.raises(Interrupted):
        library_code()
