"""Run a command inside a loopback-only network namespace (DESIGN.md section 3).

``udp_multicast`` CAN with ``hop_limit=0`` never leaves the host, but on a machine whose network
must not see our traffic at all (CI, a shared laptop) `rover-hil sim` isolates itself further:
it re-executes inside ``unshare -rn`` (a user + network namespace with only ``lo``), brings ``lo``
up with multicast on and routes 224.0.0.0/4 to it. Nothing in the namespace can reach any other
address. Tools started from inside (the emulator child, zenoh sessions on 127.0.0.1) share it.

The marker variable :data:`NETNS_ENV` tells a process it is already inside.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

NETNS_ENV = "ROVER_HIL_NETNS"
SETUP = "ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo"


def inside() -> bool:
    """True when this process runs in the namespace made by :func:`wrap`."""
    return os.environ.get(NETNS_ENV) == "1"


def available() -> bool:
    """True when an unprivileged loopback-only namespace can be made here (probed once)."""
    global _AVAILABLE
    if _AVAILABLE is None:
        if shutil.which("unshare") is None or shutil.which("ip") is None:
            _AVAILABLE = False
        else:
            try:
                r = subprocess.run(["unshare", "-rn", "sh", "-c", SETUP], capture_output=True, timeout=10)
                _AVAILABLE = r.returncode == 0
            except (OSError, subprocess.TimeoutExpired):
                _AVAILABLE = False
    return _AVAILABLE


_AVAILABLE: bool | None = None


def wrap(argv: Sequence[str]) -> list[str]:
    """The argv that runs ``argv`` inside a fresh loopback-only namespace."""
    return ["unshare", "-rn", "sh", "-c", f'{SETUP} && exec "$@"', "sh", *argv]


def env() -> dict[str, str]:
    """Environment for a process started with :func:`wrap` (marks it as inside)."""
    return {**os.environ, NETNS_ENV: "1"}
