"""The bad-input suite: puts ``tests/cli`` on sys.path for :mod:`badinput`, and at the end of the
session merges what its rows did into ``build/badinput.json`` (rows that ran replace their older
entries), which ``tests/faults/render_report.py`` renders into docs/reliability.md."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import badinput  # noqa: E402

REPORT_JSON = Path(__file__).resolve().parents[2] / "build" / "badinput.json"


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    del session, exitstatus
    if not badinput.RESULTS:
        return
    REPORT_JSON.parent.mkdir(parents=True, exist_ok=True)
    old: dict[str, Any] = {}
    if REPORT_JSON.exists():
        try:
            old = {r["id"]: r for r in json.loads(REPORT_JSON.read_text())["rows"]}
        except (ValueError, KeyError, TypeError):
            old = {}
    old.update(badinput.RESULTS)
    tmp = REPORT_JSON.with_suffix(".json.part")
    tmp.write_text(json.dumps({"rows": sorted(old.values(), key=lambda r: (r["command"], r["id"]))}, indent=1))
    tmp.replace(REPORT_JSON)
