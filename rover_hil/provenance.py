"""Where the running code came from: the project version and, from a git checkout, its revision.

Recorded in every log's metadata (with the resolved config's hash), so a log names the code and
the config that made it.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from rover_hil import __version__

_ROOT = Path(__file__).resolve().parents[1]
_GIT_TIMEOUT_S = 5.0


@functools.lru_cache(maxsize=1)
def source_revision() -> str:
    """``<40-hex commit>`` of the checkout the package runs from, ``+dirty`` if it has uncommitted
    changes to tracked files; ``"unknown"`` when it is not a git checkout (an installed wheel) or
    git is missing. Called once per process (cached), never in the loop."""
    if not (_ROOT / ".git").exists():
        return "unknown"
    try:
        rev = subprocess.run(["git", "-C", str(_ROOT), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=_GIT_TIMEOUT_S, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_ROOT), "diff", "--quiet", "HEAD", "--"],
                               capture_output=True, timeout=_GIT_TIMEOUT_S).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "") if rev else "unknown"


def provenance() -> dict[str, str]:
    """``{"version", "git_revision"}`` of the running code."""
    return {"version": __version__, "git_revision": source_revision()}
