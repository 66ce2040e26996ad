"""Wire-time model of a CAN bus: worst-case bit-stuffed frame lengths and bus load.

Pure maths, no I/O. Classic CAN, 11-bit identifiers. A data frame with ``dlc`` bytes has
``47 + 8*dlc`` bits before stuffing (SOF, ID, RTR, IDE, r0, DLC, data, CRC, CRC delimiter,
ACK slot + delimiter, EOF, 3-bit intermission); the ``34 + 8*dlc`` bits from SOF to the end
of the CRC are subject to stuffing, worst case one stuff bit per 4 bits after the first:
``floor((34 + 8*dlc - 1) / 4)``. An 8-byte frame is thus 135 bits; a SYNC (DLC 0) 55 bits.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from drivers.errors import SpecError
from drivers.spec import ActuatorSpec

DEFAULT_LOAD_BUDGET = 0.70
DRIVE_HEARTBEAT_PERIOD_S = 0.020


def frame_bits_worst_case(dlc: int) -> int:
    """Length in bits of a classic 11-bit-ID data frame with ``dlc`` bytes, worst-case stuffing."""
    if not isinstance(dlc, int) or not 0 <= dlc <= 8:
        raise SpecError(f"dlc must be an int in 0..8, got {dlc!r}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


@dataclass(frozen=True)
class FrameSet:
    """Frames of one bus. ``per_cycle``: (name, dlc, frames per cycle, may be fractional for
    every-N-th-SYNC PDOs); ``periodic``: (name, dlc, frames per second, independent of rate)."""

    per_cycle: tuple[tuple[str, int, float], ...]
    periodic: tuple[tuple[str, int, float], ...]

    @property
    def bits_per_cycle(self) -> float:
        """Average worst-case bits per control cycle."""
        return sum(frame_bits_worst_case(d) * n for _, d, n in self.per_cycle)

    @property
    def peak_bits_per_cycle(self) -> int:
        """Worst single cycle (every every-N PDO due at once), bits."""
        return sum(frame_bits_worst_case(d) * math.ceil(n) for _, d, n in self.per_cycle)

    @property
    def frames_per_cycle(self) -> float:
        """Average number of frames per control cycle."""
        return sum(n for _, _, n in self.per_cycle)

    @property
    def periodic_bits_per_s(self) -> float:
        """Rate-independent traffic (heartbeats), bit/s."""
        return sum(frame_bits_worst_case(d) * r for _, d, r in self.periodic)


def bus_load(frames_per_cycle: Iterable[tuple[int, float]] | FrameSet, rate_hz: float,
             bitrate: int, periodic_extra: Iterable[tuple[int, float]] = ()) -> float:
    """Bus load as a fraction (0..), worst-case stuffing.

    Args:
        frames_per_cycle: ``(dlc, count per cycle)`` pairs, or a :class:`FrameSet`
            (its ``periodic`` part is then included too).
        rate_hz: control rate, Hz (> 0).
        bitrate: bit/s (> 0).
        periodic_extra: ``(dlc, frames per second)`` pairs independent of the rate.
    """
    if not rate_hz > 0 or not bitrate > 0:
        raise SpecError(f"rate_hz and bitrate must be > 0, got {rate_hz!r}, {bitrate!r}")
    if isinstance(frames_per_cycle, FrameSet):
        cyc = frames_per_cycle.bits_per_cycle
        per = frames_per_cycle.periodic_bits_per_s
    else:
        cyc = sum(frame_bits_worst_case(d) * n for d, n in frames_per_cycle)
        per = 0.0
    per += sum(frame_bits_worst_case(d) * r for d, r in periodic_extra)
    return (cyc * rate_hz + per) / bitrate


def max_rate_hz(frame_set: FrameSet, bitrate: int, budget: float = DEFAULT_LOAD_BUDGET) -> float:
    """Highest control rate (Hz) whose load stays within ``budget`` (fraction, 0 < budget <= 1)."""
    if not 0 < budget <= 1:
        raise SpecError(f"budget must be in (0, 1], got {budget!r}")
    room = budget * bitrate - frame_set.periodic_bits_per_s
    if room <= 0 or frame_set.bits_per_cycle <= 0:
        return 0.0
    return room / frame_set.bits_per_cycle


def bus_frame_set(actuators: Sequence[ActuatorSpec],
                  drive_heartbeat_period_s: float = DRIVE_HEARTBEAT_PERIOD_S) -> FrameSet:
    """Frame set of one bus as the master runs it: per cycle SYNC, master heartbeat, one RPDO1
    per node (4 bytes CST / 6 bytes CSP), TPDO1 per node, TPDO2 per node every
    ``tpdo2_every``-th cycle; plus one drive heartbeat per node every ``drive_heartbeat_period_s``."""
    if not drive_heartbeat_period_s > 0:
        raise SpecError(f"drive_heartbeat_period_s must be > 0, got {drive_heartbeat_period_s!r}")
    per_cycle: list[tuple[str, int, float]] = [("sync", 0, 1.0), ("master_heartbeat", 1, 1.0)]
    periodic: list[tuple[str, int, float]] = []
    for a in actuators:
        per_cycle.append((f"rpdo1:{a.node_id}", 4 if a.mode == "cst" else 6, 1.0))
        per_cycle.append((f"tpdo1:{a.node_id}", 8, 1.0))
        per_cycle.append((f"tpdo2:{a.node_id}", 7, 1.0 / a.tpdo2_every))
        periodic.append((f"heartbeat:{a.node_id}", 1, 1.0 / drive_heartbeat_period_s))
    return FrameSet(tuple(per_cycle), tuple(periodic))


@dataclass(frozen=True)
class LoadReport:
    """Load figures of one bus: ``load`` (fraction) at ``rate_hz``, ``max_rate_hz`` within
    ``budget``, average frames and bits per cycle."""

    rate_hz: float
    bitrate: int
    load: float
    budget: float
    max_rate_hz: float
    frames_per_cycle: float
    bits_per_cycle: float
    peak_bits_per_cycle: int

    @property
    def ok(self) -> bool:
        """True if ``load <= budget``."""
        return self.load <= self.budget


def load_report(actuators: Sequence[ActuatorSpec], rate_hz: float, bitrate: int,
                budget: float = DEFAULT_LOAD_BUDGET,
                drive_heartbeat_period_s: float = DRIVE_HEARTBEAT_PERIOD_S) -> LoadReport:
    """Everything ``rover-hil check-config`` prints for one bus."""
    fs = bus_frame_set(actuators, drive_heartbeat_period_s)
    return LoadReport(rate_hz=rate_hz, bitrate=bitrate, load=bus_load(fs, rate_hz, bitrate),
                      budget=budget, max_rate_hz=max_rate_hz(fs, bitrate, budget),
                      frames_per_cycle=fs.frames_per_cycle, bits_per_cycle=fs.bits_per_cycle,
                      peak_bits_per_cycle=fs.peak_bits_per_cycle)
