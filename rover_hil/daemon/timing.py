"""Loop timing statistics, like ros2_control's: per-stage execution time and the period.

Pure bookkeeping, no clock of its own: the loop passes durations in ns. Windows are fixed-size
ring buffers (no allocation per cycle); figures are median / p99 over the window and the max
since the start of the run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

#: the loop's clock: ``realtime`` (absolute deadlines on the wall clock) or ``fast`` (lock-step)
Clock = Literal["realtime", "fast"]

#: A period this much longer than nominal is *late* (the figure of issue 11 and `bench --loop`).
LATE_FRACTION = 0.10
#: Upper edges of the late-period histogram, as the excess over the nominal period (the last bin
#: is open): +10..25 %, +25..50 %, +50..100 %, > +100 % (a whole period lost or more).
LATE_BIN_EDGES = (0.25, 0.50, 1.00)
LATE_BIN_NAMES = ("+10..25%", "+25..50%", "+50..100%", ">+100%")

STAGES = ("read", "estimate", "model", "impedance", "allocation", "write", "record", "compute", "cycle")


@dataclass(frozen=True, slots=True)
class StageFigures:
    """Median and p99 over the window, and the maximum since the start, of durations [µs]."""

    median_us: float
    p99_us: float
    max_us: float


class RingStat:
    """Fixed window of durations (us)."""

    def __init__(self, window: int) -> None:
        self._size = int(window)
        self._buf = [0.0] * self._size  # (a list: one store per add, no numpy scalar)
        self._n = 0
        self._i = 0
        self.max_us = 0.0

    def add(self, us: float) -> None:
        """Add one duration [µs]; once the window is full it replaces the oldest."""
        i = self._i
        self._buf[i] = us
        i += 1
        self._i = 0 if i == self._size else i
        if self._n < self._size:
            self._n += 1
        if us > self.max_us:
            self.max_us = us

    def figures(self) -> StageFigures:
        """Median and p99 over the window, the maximum since the start [µs]; zeros if empty."""
        if self._n == 0:
            return StageFigures(0.0, 0.0, 0.0)
        w = np.sort(np.asarray(self._buf[: self._n] if self._n < self._size else self._buf, dtype=float))
        return StageFigures(_percentile_sorted(w, 50.0), _percentile_sorted(w, 99.0), float(self.max_us))


def _percentile_sorted(w: np.ndarray, q: float) -> float:
    """``np.percentile(w, q)`` (its default, linear method) of a sorted, non-empty ``w``, with
    numpy's interpolation written out -- ``a + (b - a) t``, from above when t >= 0.5 -- so the
    same bits, without the import of ``numpy.ma`` that ``np.percentile`` costs a short process."""
    pos = (w.size - 1) * (q / 100.0)
    i = math.floor(pos)
    t = pos - i
    a = float(w[i])
    if t == 0.0:
        return a
    b = float(w[i + 1])
    return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t


class LoopTiming:
    """Stage times, the measured period, deadline overruns and consecutive misses."""

    def __init__(self, period_ns: int, window: int = 1000) -> None:
        self.period_ns = int(period_ns)
        self.stages = {name: RingStat(window) for name in STAGES}
        self.period = RingStat(window)
        self.period_error = RingStat(window)
        self.overruns = 0
        self.consecutive_misses = 0
        self.max_consecutive_misses = 0
        self.cycles = 0
        self.periods = 0  # periods measured over the whole run
        self.late_bins = [0] * len(LATE_BIN_NAMES)  # late periods by excess, the whole run
        self._late_ns = self.period_ns + self.period_ns * LATE_FRACTION

    def add_stage(self, name: str, ns: int) -> None:
        """Add one execution time [ns] of stage ``name`` (one of :data:`STAGES`)."""
        self.stages[name].add(ns / 1000.0)

    def add_period(self, period_ns: int) -> None:
        """Add one measured period [ns] and its absolute error from the nominal period."""
        self.period.add(period_ns / 1000.0)
        self.period_error.add(abs(period_ns - self.period_ns) / 1000.0)
        self.periods += 1
        if period_ns > self._late_ns:
            excess = (period_ns - self.period_ns) / self.period_ns
            i = 0
            while i < len(LATE_BIN_EDGES) and excess > LATE_BIN_EDGES[i]:
                i += 1
            self.late_bins[i] += 1

    @property
    def late_periods(self) -> int:
        """Periods longer than nominal by more than :data:`LATE_FRACTION`, the whole run."""
        return sum(self.late_bins)

    def end_cycle(self, *, missed_deadline: int | bool) -> None:
        """Count a cycle and the deadlines it missed (:meth:`Pacer.end`; a bool counts as 0 / 1):
        each is an overrun and extends the run of consecutive misses; a cycle on time ends it."""
        self.cycles += 1
        if missed_deadline:
            self.overruns += int(missed_deadline)
            self.consecutive_misses += int(missed_deadline)
            self.max_consecutive_misses = max(self.max_consecutive_misses, self.consecutive_misses)
        else:
            self.consecutive_misses = 0

    def summary(self) -> dict:
        """Plain dict of all figures (JSON-able)."""
        out = {name: vars_(st.figures()) for name, st in self.stages.items()}
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "max_consecutive_misses": self.max_consecutive_misses,
            "nominal_period_us": self.period_ns / 1000.0,
            "late_periods": self.late_periods,
            "late_fraction": self.late_periods / self.periods if self.periods else 0.0,
            "late_histogram": dict(zip(LATE_BIN_NAMES, self.late_bins, strict=True)),
            "period": vars_(self.period.figures()),
            "period_error": vars_(self.period_error.figures()),
            "stages": out,
        }


def vars_(f: StageFigures) -> dict[str, float]:
    """Figures as a plain dict (``median_us``, ``p99_us``, ``max_us``), rounded to 0.01 µs."""
    return {"median_us": round(f.median_us, 2), "p99_us": round(f.p99_us, 2), "max_us": round(f.max_us, 2)}


class PeriodMeter:
    """The period [ns] each cycle covers: measured between cycle starts on the wall clock
    (``realtime``), nominal in lock-step (``fast``: simulated time only), or given per cycle
    (``period_source``: ``k -> ns``, the replay of a real-time log)."""

    def __init__(self, clock: Clock, period_ns: int,
                 period_source: Callable[[int], int] | None = None) -> None:
        self.clock, self.period_ns, self.period_source = clock, int(period_ns), period_source
        self._last_ns: int | None = None

    def period(self, k: int, start_ns: int) -> int:
        """The period of cycle ``k``, which started at ``start_ns`` (monotonic) [ns]. The first
        measured cycle of a real-time run counts one nominal period."""
        last, self._last_ns = self._last_ns, start_ns
        if self.period_source is not None:
            return int(self.period_source(k))
        if self.clock == "fast" or last is None:
            return self.period_ns
        return start_ns - last

    def restart(self, now_ns: int) -> None:
        """The loop starts (or resumes) at ``now_ns``: the next period is measured from it."""
        self._last_ns = now_ns


class Pacer:
    """Absolute deadlines of a real-time loop on ``time.monotonic_ns`` (no drift, no spinning).

    The loop's slots are ``[D, D + period)`` on a fixed grid. :meth:`wait` sleeps until
    ``early_ns`` before the next slot (the cycle's blocking receive covers the rest); :meth:`end`
    judges the cycle that just ran: it missed as many deadlines as slots went by before it ended
    (0: it ended within the next slot's start). Missed slots are *skipped*, never made up in a
    burst of back-to-back cycles: after a stall the loop is on the grid again at once, so one
    hiccup counts as the periods it lost, not as a run of late catch-up cycles.
    """

    def __init__(self, period_ns: int, *, early_ns: int = 200_000) -> None:
        self.period_ns = int(period_ns)
        self.early_ns = int(early_ns)
        self.next_deadline_ns = time.monotonic_ns() + self.period_ns

    def wait(self) -> None:
        """Sleep until ``early_ns`` before the next deadline (no sleep if that has passed)."""
        remaining = self.next_deadline_ns - time.monotonic_ns() - self.early_ns
        if remaining > 0:
            time.sleep(remaining / 1e9)

    def end(self, now_ns: int | None = None) -> int:
        """After a cycle that started at slot ``D``: the deadlines it missed -- 0 if it ended by
        ``D + period``, else the slots that went by -- and the next slot: the first one after now."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        slot_end = self.next_deadline_ns + self.period_ns
        if now <= slot_end:
            self.next_deadline_ns = slot_end
            return 0
        missed = (now - self.next_deadline_ns) // self.period_ns  # >= 1
        self.next_deadline_ns += (missed + 1) * self.period_ns
        return int(missed)
