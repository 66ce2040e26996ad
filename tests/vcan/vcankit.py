"""Helpers of the SocketCAN test set (tests/vcan/; see its conftest.py)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
from netns import vcan_available

REPO = Path(__file__).resolve().parents[2]
#: set by scripts/vcan-vm inside its VM: there a missing vcan bus or tool fails, never skips
IN_VM = os.environ.get("ROVER_HIL_VCAN_VM") == "1"
CHANNELS = ("vcan0", "vcan1")
HOW = "run them with `scripts/vcan-vm .venv/bin/python -m pytest -m vcan tests/vcan` (docs/vcan.md)"
#: the config of the set: configs/lru.yaml's rover on vcan0 (wheels) and vcan1 (arm)
VCAN_CONFIG = REPO / "configs" / "vcan.yaml"


def skip_or_fail(msg: str) -> None:
    """Skip with ``msg`` on the host; fail inside the VM (the set must run there)."""
    if IN_VM:
        pytest.fail(msg)
    pytest.skip(msg)


def missing_channels() -> list[str]:
    return [c for c in CHANNELS if not vcan_available(c)]


def rover_hil_argv(*args: str) -> list[str]:
    """The CLI of this checkout, run by this interpreter (no PATH or venv activation needed)."""
    return [sys.executable, "-m", "rover_hil.cli", *args]


def tool(name: str) -> str:
    """Path of an external tool the set needs (can-utils)."""
    path = shutil.which(name)
    if path is None:
        skip_or_fail(f"needs {name} (apt-get install can-utils; scripts/vcan-vm --setup installs it)")
    return str(path)


def cli_env() -> dict[str, str]:
    """The environment of a CLI child: this checkout first on the path; no network namespace
    (``ROVER_HIL_NETNS=1``: vcan0/vcan1 are invisible inside one)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    env["ROVER_HIL_NETNS"] = "1"
    return env
