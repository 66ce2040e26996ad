"""Fault suite fixtures: every test reports its measured figures to ``build/reliability.json``.

A test asks for the ``figures`` fixture and calls ``figures(item, row)``: ``item`` is the issue's
item ("1".."12"), ``row`` a dict of what was injected, the counts, what the daemon did and what was
lost. At the end of the session the rows are merged into ``build/reliability.json`` (rows of a test
that ran replace its older rows), which ``tests/faults/render_report.py`` renders into
``docs/reliability.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
REPORT_JSON = REPO / "build" / "reliability.json"
_ROWS: dict[str, dict[str, Any]] = {}


@pytest.fixture
def figures(request: pytest.FixtureRequest):
    """``figures(item, row)``: record one result row of this test (the test's node id keys it)."""

    def add(item: str, row: dict[str, Any]) -> None:
        key = request.node.nodeid
        _ROWS[key] = {"item": str(item), "test": key, "t_unix_s": round(time.time(), 1), **row}

    return add


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    del session, exitstatus
    if not _ROWS:
        return
    REPORT_JSON.parent.mkdir(parents=True, exist_ok=True)
    old: dict[str, Any] = {}
    if REPORT_JSON.exists():
        try:
            old = {r["test"]: r for r in json.loads(REPORT_JSON.read_text())["rows"]}
        except (ValueError, KeyError, TypeError):
            old = {}
    old.update(_ROWS)
    rows = sorted(old.values(), key=lambda r: (int(r["item"]), r["test"]))
    REPORT_JSON.write_text(json.dumps({"rows": rows}, indent=1, default=str))
