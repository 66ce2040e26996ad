"""The emulator's ground truth on the daemon's cycle numbers (one rule, used in process and by
the ``sim`` merge).

The emulator counts every SYNC, start-up ones included; the daemon numbers its control cycles
from 0 after start-up. :func:`relabel_truth` maps one onto the other with the daemon's start-up
SYNC count (``RunSummary.sync_offset``) and drops the truth of start-up.
"""

from __future__ import annotations

from typing import Any


def emulator_cycle_to_daemon(emu_cycle: int, sync_offset: int) -> int:
    """Daemon cycle of the emulator's truth record ``emu_cycle`` (negative: before cycle 0).

    The emulator steps once per SYNC set and labels the state after SYNC ``j`` (0-based) as
    cycle ``j + 1``; the daemon reads that state in its exchange ``j = sync_offset + k``.
    """
    return emu_cycle - 1 - sync_offset


def relabel_truth(rec: dict[str, Any], sync_offset: int, period_s: float) -> dict[str, Any] | None:
    """A copy of truth record ``rec`` with the daemon's ``cycle`` and control time ``t`` [s]
    (``cycle * period_s``, the same product as the cycle record's ``t``); None for a record of
    start-up (before the daemon's cycle 0)."""
    k = emulator_cycle_to_daemon(int(rec["cycle"]), sync_offset)
    if k < 0:
        return None
    return {**rec, "cycle": k, "t": k * period_s}
