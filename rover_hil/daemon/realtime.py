"""Process set-up for a control loop: single-threaded BLAS, CPU pinning, SCHED_FIFO, a quiet GC.

Everything here is optional and best-effort: what the machine does not permit is skipped and
returned as a warning, never an error.
"""

from __future__ import annotations

import ctypes
import gc
import os
from collections.abc import Iterator
from contextlib import contextmanager

_BLAS_SETTERS = ("scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                 "openblas_set_num_threads", "openblas_set_num_threads64_")


def limit_blas_threads(n: int = 1) -> list[str]:
    """Set the thread count of every loaded OpenBLAS (numpy's and scipy's are separate) to n.

    On 2 cores the control cycle's tiny LAPACK/BLAS calls are several times slower (and far
    more jittery) with OpenBLAS' thread pool than single-threaded. Same effect as
    ``OPENBLAS_NUM_THREADS=1`` before numpy is imported (what threadpoolctl does). Linux only;
    returns the libraries changed.
    """
    changed: list[str] = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        return changed
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                changed.append(path)
                break
    return changed


def apply_realtime_settings(cpu: int | None, sched_fifo: bool, priority: int) -> list[str]:
    """Optional CPU pinning and SCHED_FIFO; returns warnings for what was not permitted."""
    warnings: list[str] = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError) as err:
            warnings.append(f"CPU pinning to {cpu} skipped: {err}")
    if sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as err:
            warnings.append(f"SCHED_FIFO skipped: {err}")
    return warnings


@contextmanager
def quiet_gc() -> Iterator[None]:
    """No collector pauses inside the ``with`` block: collect and freeze what exists (start-up's
    objects are never scanned again), disable automatic collection; afterwards re-enable it (if it
    was) and unfreeze. The loop allocates little; it runs a generation-0 pass in its own slack."""
    gc.collect()
    gc.freeze()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        gc.unfreeze()


@contextmanager
def realtime_settings(cpu: int | None, sched_fifo: bool, priority: int) -> Iterator[list[str]]:
    """:func:`apply_realtime_settings` for the calling thread (and the threads it starts) for the
    duration of the ``with`` block, then the thread's CPU set and scheduling policy as they were
    (an in-process caller -- a test, ``rover-hil bench`` -- runs several loops in one thread).
    Yields the warnings."""
    try:
        cpus = os.sched_getaffinity(0)
    except (OSError, AttributeError):
        cpus = None
    saved: tuple[int, os.sched_param] | None
    try:
        saved = os.sched_getscheduler(0), os.sched_getparam(0)
    except (OSError, AttributeError):
        saved = None
    try:
        yield apply_realtime_settings(cpu, sched_fifo, priority)
    finally:
        if cpus is not None:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError:
                pass
        if saved is not None and sched_fifo:
            try:
                os.sched_setscheduler(0, *saved)
            except OSError:
                pass
