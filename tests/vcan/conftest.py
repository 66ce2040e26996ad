"""The SocketCAN test set (marker ``vcan``): real kernel CAN sockets on vcan0 and vcan1.

Every test here needs SocketCAN ``vcan0`` and ``vcan1``. Where they are missing (a kernel
without AF_CAN/vcan, like CI's) the tests skip and say so; ``scripts/vcan-vm`` runs them in a
throw-away VM that has them (docs/vcan.md)::

    scripts/vcan-vm .venv/bin/python -m pytest -m vcan tests/vcan

Inside that VM (``ROVER_HIL_VCAN_VM=1``) a missing vcan bus is a failure, never a skip: the set
must not pass there by skipping. Everything runs lock-step (no wall-clock assertion), with
generous timeouts: under software emulation the VM is 25-45x slower than the host.
"""

from __future__ import annotations

import pytest
from vcankit import HOW, missing_channels, skip_or_fail


@pytest.fixture(autouse=True)
def _vcan_buses() -> None:
    missing = missing_channels()
    if missing:
        skip_or_fail(f"needs SocketCAN {' and '.join(missing)} (this kernel has no AF_CAN/vcan): {HOW}")
