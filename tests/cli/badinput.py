"""The bad-input table's runner: one row = one hostile input to one subcommand, run as a user runs
it (a fresh ``python -m rover_hil.cli`` process), judged by its exit code and its stderr.

A row passes when the process exits with the row's code within its timeout, stderr holds no
Python traceback, and exactly one non-empty stderr line matches the row's message pattern (the
one line naming the file, field or option and what would be valid). Rows are collected by
``tests/cli/test_*.py`` into ``pytest.mark.parametrize`` tables; docs/reliability.md counts them.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
LOGS = REPO / "logs"

#: a subprocess that has not answered in this long hangs (the rule: never a hang)
DEFAULT_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Bad:
    """One hostile input.

    ``argv``: the arguments after ``rover-hil``; ``{tmp}`` in an argument is the test's private
    folder. ``prepare(tmp)`` builds the input files there first. ``code``: the expected exit code
    (1 runtime, 2 usage/config). ``message``: a regular expression one stderr line must match.
    ``after(tmp)``: checks on what the command left behind (e.g. the source log is untouched).
    """

    id: str
    argv: Sequence[str]
    code: int
    message: str
    prepare: Callable[[Path], None] | None = None
    after: Callable[[Path], None] | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S
    env: dict[str, str] = field(default_factory=dict)


def run_cli(argv: Sequence[str], cwd: Path, *, timeout_s: float = DEFAULT_TIMEOUT_S,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``rover-hil ARGV`` in a fresh interpreter in ``cwd`` (stdin closed, no terminal)."""
    full_env = {**os.environ, "COLUMNS": "200", **(env or {})}
    return subprocess.run([sys.executable, "-m", "rover_hil.cli", *argv], cwd=cwd, env=full_env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s)


#: what each row did in this session, by row id (tests/cli/conftest.py writes it to
#: build/badinput.json; tests/faults/render_report.py renders the table of docs/reliability.md)
RESULTS: dict[str, dict[str, object]] = {}


def command_of(argv: Sequence[str]) -> str:
    """The subcommand an argv runs: ``"sim"``, ``"log info"`` (groups take their next word)."""
    return " ".join(argv[:2]) if argv and argv[0] == "log" else (argv[0] if argv else "")


def check_row(row: Bad, tmp: Path) -> subprocess.CompletedProcess[str]:
    """Run ``row`` in ``tmp`` and assert the contract above; returns the finished process.
    The outcome (passed or not, the exit code, the matched line) goes to :data:`RESULTS`."""
    res: dict[str, object] = {"id": row.id, "command": command_of(row.argv),
                              "argv": " ".join(a.replace("{tmp}", "TMP").replace(str(REPO) + "/", "")
                                               for a in row.argv),
                              "want_code": row.code, "passed": False}
    RESULTS[row.id] = res
    p = _check_row(row, tmp)
    line = next(ln for ln in p.stderr.splitlines() if ln.strip() and re.search(row.message, ln))
    res.update(passed=True, code=p.returncode, line=line.strip().replace(str(tmp), "TMP").replace(str(REPO) + "/", ""))
    return p


def _check_row(row: Bad, tmp: Path) -> subprocess.CompletedProcess[str]:
    if row.prepare is not None:
        row.prepare(tmp)
    argv = [a.replace("{tmp}", str(tmp)) for a in row.argv]
    try:
        p = run_cli(argv, tmp, timeout_s=row.timeout_s, env=row.env)
    except subprocess.TimeoutExpired as err:
        raise AssertionError(f"{row.id}: rover-hil {' '.join(argv)} hung (> {row.timeout_s:g} s)") from err
    where = f"{row.id}: rover-hil {' '.join(argv)} -> exit {p.returncode}\nstderr:\n{p.stderr}\nstdout:\n{p.stdout[-2000:]}"
    assert "Traceback (most recent call last)" not in p.stderr, where
    assert p.returncode == row.code, where
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    hits = [ln for ln in lines if re.search(row.message, ln)]
    assert len(hits) == 1, f"{where}\n(want exactly one stderr line matching {row.message!r})"
    if row.after is not None:
        row.after(tmp)
    return p
