"""Run CAN tests that need IP multicast inside a loopback-only network namespace.

python-can's ``udp_multicast`` interface is how separate processes share a CAN bus in CI.
To be sure no test traffic leaves the host, such tests run inside a fresh *user + network*
namespace (``unshare -rn``) whose only interface is ``lo``, with multicast enabled on it and
the 224.0.0.0/4 route pointing there (DESIGN.md §3)::

    unshare -rn sh -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec CMD'

Everything started from that shell (or from processes it starts) shares the ONE namespace,
so a test can start an emulator and a daemon as separate processes on the same buses.

API (import as ``from netns import ...``; ``tests/conftest.py`` puts ``tests/`` on sys.path):

* :func:`netns_available` -> bool (cached): can this machine create such a namespace?
* :func:`in_netns` -> bool: are we running inside one made by this module?
* :func:`run_in_netns` (argv, timeout_s) -> ``subprocess.CompletedProcess`` (text output).
* :func:`netns_shell` (script, timeout_s) -> CompletedProcess of a bash snippet run in one
  namespace; start several background processes with ``&`` and ``wait`` for them.
* :func:`popen_in_netns` (argv) -> ``subprocess.Popen`` for a long-running process tree.
* :func:`requires_netns`: test decorator (``netns`` marker + skip with a reason if unavailable).
* :func:`vcan_available`: SocketCAN vcan is missing on kernels like this one (the SocketCAN
  tests live in ``tests/vcan``, run in a VM by ``scripts/vcan-vm``).
* fixture ``netns`` (in ``tests/conftest.py``): skips if unavailable, else gives this module.

Example::

    from netns import requires_netns, run_in_netns

    @requires_netns
    def test_two_processes():
        r = run_in_netns([sys.executable, "-m", "my.script"], timeout_s=60)
        assert r.returncode == 0, r.stdout + r.stderr
"""

from __future__ import annotations

import functools
import os
import shlex
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from rover_hil.sim.netns import NETNS_ENV as ENV_FLAG
from rover_hil.sim.netns import SETUP
from rover_hil.sim.netns import available as _available

REPO_ROOT = Path(__file__).resolve().parent.parent


def _wrap(command: str) -> list[str]:
    return ["unshare", "-rn", "sh", "-c", f"{SETUP} && exec {command}"]


def _env(extra: Mapping[str, str] | None) -> dict[str, str]:
    env = dict(os.environ)
    env[ENV_FLAG] = "1"
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    if extra:
        env.update(extra)
    return env


def netns_available() -> bool:
    """True if ``unshare -rn`` plus the loopback multicast setup works here."""
    return _available()


def in_netns() -> bool:
    """True inside a namespace started by this module."""
    return os.environ.get(ENV_FLAG) == "1"


def run_in_netns(argv: Sequence[str], timeout_s: float, *,
                 env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` in a new loopback-only namespace; capture stdout/stderr as text."""
    return subprocess.run(_wrap(shlex.join(argv)), capture_output=True, text=True,
                          timeout=timeout_s, env=_env(env), cwd=cwd or REPO_ROOT, check=False)


def netns_shell(script: str, timeout_s: float, *, env: Mapping[str, str] | None = None,
                cwd: str | Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run a bash ``script`` in ONE new loopback-only namespace (``$PYTHON`` is set to this
    interpreter); capture output as text."""
    extra = {"PYTHON": sys.executable, **(env or {})}
    return subprocess.run(_wrap("bash -c " + shlex.quote(script)), capture_output=True,
                          text=True, timeout=timeout_s, env=_env(extra), cwd=cwd or REPO_ROOT,
                          check=False)


def popen_in_netns(argv: Sequence[str], *, env: Mapping[str, str] | None = None,
                   cwd: str | Path | None = None, **popen_kwargs) -> subprocess.Popen:
    """Start ``argv`` in a new namespace (stdout/stderr as given in ``popen_kwargs``)."""
    return subprocess.Popen(_wrap(shlex.join(argv)), env=_env(env), cwd=cwd or REPO_ROOT,
                            **popen_kwargs)


@functools.lru_cache(maxsize=1)
def vcan_available(channel: str = "vcan0") -> bool:
    """True if a SocketCAN interface ``channel`` can be bound (kernel with vcan set up)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
    except OSError:
        return False
    finally:
        s.close()
    return True


_skip_no_netns = pytest.mark.skipif(
    not netns_available(), reason="needs a loopback-only network namespace (unshare -rn); "
    "unavailable on this machine")


def requires_netns(fn):
    """Decorator: mark ``netns`` and skip with a reason where namespaces are unavailable."""
    return pytest.mark.netns(_skip_no_netns(fn))

