"""The emulator as a process (``rover-hil emulator``): signals, the ground-truth log, exit code.

Wiring only: :class:`sim_backend.emulator.Emulator` does the drive side and the physics; this
module gives it the config's buses, records its ground truth to an MCAP side file with the
normal recorder (:class:`TruthLog`: never in the drive side's way, drops are counted) and stops
it in order on SIGTERM/SIGINT.

It also holds the host-wide claim on a run's network endpoints (:func:`claim_endpoints`): two
runs on the same multicast groups and ports (``sim --no-isolate`` twice, or beside a leftover
emulator) would hear each other's frames. A ``sim`` claims its buses and its telemetry port
before it starts, its emulator (any emulator) marks the buses it answers on as in use.
"""

from __future__ import annotations

import fcntl
import logging
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rover_hil.config.rover import RoverConfig, load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.daemon.realtime import apply_realtime_settings, limit_blas_threads
from rover_hil.recorder.writer import Recorder
from rover_hil.sim import netns
from rover_hil.telemetry.records import TruthRecord
from rover_hil.telemetry.schemas import TRUTH_SCHEMA, topic

if TYPE_CHECKING:
    from sim_backend.emulator import TruthSink

log = logging.getLogger(__name__)

#: truth records handed to the recorder's thread at once (0.1 s of control time at 250 Hz)
TRUTH_BATCH = 25
#: the line pybullet's C module prints to stderr when it is imported
PYBULLET_BANNER = "pybullet build time:"


def import_pybullet_quietly() -> None:
    """Import pybullet without its build-time banner (idempotent).

    pybullet's C module writes ``pybullet build time: ...`` to file descriptor 2 when it is
    imported, where it lands in the middle of ``sim``'s progress bar. During the import, fd 2
    goes to a temporary file; afterwards everything written there except the banner is passed
    on to stderr (a real message of the import stays visible), and an import error raises as
    usual.
    """
    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    with tempfile.TemporaryFile() as captured:
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            import pybullet  # noqa: F401  (the module: cached in sys.modules for the emulator)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            rest = [line for line in captured.read().decode(errors="replace").splitlines(keepends=True)
                    if not line.startswith(PYBULLET_BANNER)]
            if rest:
                sys.stderr.write("".join(rest))
                sys.stderr.flush()


class TruthLog:
    """The emulator's ground truth to an MCAP file, never in the drive side's way.

    :meth:`sink` (the emulator's ``truth_sink``, called on its loop thread) collects records and
    hands them to the recorder's writer thread every :data:`TRUTH_BATCH` cycles without waiting
    (:meth:`Recorder.record_many`). A batch the recorder cannot take (its queue full: the disk
    stalls; or it stopped writing: disk full, write error) is dropped and counted (``dropped``),
    said once when the first is dropped and once more in :meth:`close`; the drive side goes on
    at its own pace. The recorder's statistics metadata in the file counts them too.
    """

    def __init__(self, path: str | Path, cfg: RoverConfig, scenario_name: str) -> None:
        self.rec = Recorder(path, metadata={"rover_hil": {"rover_id": cfg.rover_id, "source": "emulator",
                                                         "scenario": scenario_name}},
                            chunk_size_bytes=cfg.recorder.chunk_size_bytes,
                            max_chunk_duration_ns=int(cfg.recorder.max_chunk_duration_s * 1e9),
                            queue_size=max(cfg.recorder.queue_size, 16))
        self.topic = topic(cfg.rover_id, "sim", "truth")
        self.rec.register(self.topic, "rover_hil.Truth", TRUTH_SCHEMA)
        self._batch: list[tuple[str, int, TruthRecord]] = []
        #: truth records offered to the recorder / dropped (never written)
        self.offered = 0
        self.dropped = 0

    def sink(self, cycle: int, t_ns: int, truth: dict[str, Any]) -> None:
        """One cycle's truth (encoded later, on the writer thread); never blocks."""
        del cycle
        self._batch.append((self.topic, t_ns, TruthRecord(**truth)))
        if len(self._batch) >= TRUTH_BATCH:
            self.hand_over()

    def hand_over(self) -> None:
        """Hand the collected records to the writer thread, or drop and count them."""
        batch = self._batch
        if not batch:
            return
        self.offered += len(batch)
        if not self.rec.record_many(batch):
            if self.dropped == 0:
                log.warning("truth: dropping records from cycle %d on (%s); the emulator goes on "
                            "without waiting for its log", batch[0][2].cycle, self._why())
            self.dropped += len(batch)
        self._batch = []

    def _why(self) -> str:
        return "its recorder stopped writing" if self.rec.stats.write_errors else "its recorder's queue is full"

    def close(self) -> None:
        """Hand over the rest, finish the file, say what was dropped (idempotent)."""
        self.hand_over()
        self.rec.close()
        if self.dropped:
            log.warning("truth: %d of %d records dropped (%s): %s lacks them",
                        self.dropped, self.offered, self._why(), self.rec.path)


def run_emulator_process(config_path: str, scenario_name: str, *, truth_log: str | None = None,
                         watchdog: str = "quick_stop", idle_timeout_s: float = 30.0,
                         max_cycles: int | None = None, clock: str = "sync",
                         cpu: int | None = None) -> int:
    """Entry point of ``rover-hil emulator``: run until SIGTERM/SIGINT or idle; 0 on success.

    The ground truth goes to ``truth_log`` (MCAP, topic ``/rover/<id>/sim/truth``, log time =
    the cycle's control time ``cycle * period_ns``) through :class:`TruthLog`.
    ``clock``: ``sync`` (lock-step) or ``wall`` (see :class:`sim_backend.emulator.Emulator`);
    ``cpu``: pin the process to this CPU where permitted. Its buses are marked as in use
    (:func:`claim_endpoints`) while it runs.
    """
    import_pybullet_quietly()  # (its banner would print over sim's progress bar)
    from sim_backend.emulator import Emulator  # (pybullet: not in the daemon's process)

    cfg = load_config(config_path)
    sc = load_scenario(scenario_name)
    limit_blas_threads(1)
    for w in apply_realtime_settings(cpu, False, 1):
        log.warning(w)
    stop = threading.Event()
    # the truth recorder's thread must not hold the GIL for long when a SYNC comes in
    sys.setswitchinterval(2e-4)

    def _on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, _on_signal)
    claim = claim_endpoints(run_endpoints(cfg, telemetry=False), exclusive=False)
    if isinstance(claim, str):  # (a sim claiming the buses just now: answer anyway, as before)
        log.warning(claim)
        claim = EndpointClaim([])
    truth = TruthLog(truth_log, cfg, sc.name) if truth_log is not None else None
    sink: TruthSink | None = truth.sink if truth is not None else None
    try:
        emu = Emulator(cfg, sc, truth_sink=sink, watchdog=watchdog, clock=clock)  # type: ignore[arg-type]
    except Exception:
        if truth is not None:
            truth.close()
        claim.release()
        raise
    try:
        stats = emu.run(stop=stop, max_cycles=max_cycles, idle_timeout_s=idle_timeout_s)
        cost = stats.summary()
        log.info("emulator: %d cycles (%s), cost median %.0f us p99 %.0f us, faults %d",
                 stats.cycles, stats.exit_reason, cost["median_us"], cost["p99_us"], len(stats.faults))
    finally:
        emu.close()
        if truth is not None:
            truth.close()
        claim.release()
    return 0


# ----------------------------------------------------------------------------- endpoint claims
@dataclass(frozen=True)
class Endpoint:
    """A network endpoint a run uses that another run on the host would share: ``what`` names it
    for a person, ``key`` names its lock file, ``bus``: a CAN bus (the emulator uses it too),
    else the daemon's telemetry listener."""

    what: str
    key: str
    bus: bool


def run_endpoints(cfg: RoverConfig, *, telemetry: bool) -> list[Endpoint]:
    """The endpoints of ``cfg`` two runs must not share: every multicast bus (group and port) and,
    with ``telemetry`` (and telemetry enabled), every zenoh listen port."""
    out = [Endpoint(f"bus {name} ({b.channel}:{b.port})", f"udp-{b.channel}-{b.port}", True)
           for name, b in cfg.buses.items() if b.port is not None]
    if telemetry and cfg.telemetry.enabled:
        for ep in cfg.telemetry.listen:
            proto, _, addr = ep.partition("/")
            port = addr.rpartition(":")[2].split("#")[0]
            if port.isdigit() and int(port) > 0:
                out.append(Endpoint(f"telemetry listen port {ep}", f"{proto}-{int(port)}", False))
    return out


class EndpointClaim:
    """Held locks of :func:`claim_endpoints`; :meth:`release` (or the process's end, however it
    ends: the kernel drops ``flock`` locks with the last descriptor) gives them up."""

    def __init__(self, fds: Sequence[int]) -> None:
        self._fds = list(fds)

    def release(self) -> None:
        """Give up every lock (idempotent)."""
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds.clear()


def lock_path(ep: Endpoint) -> Path:
    """The lock file of ``ep``: in the temporary folder (``TMPDIR``, ``/tmp``), one per network
    namespace (endpoints of different namespaces never collide)."""
    try:
        ns = str(os.stat("/proc/self/ns/net").st_ino)
    except OSError:
        ns = "host"
    return Path(tempfile.gettempdir()) / f"rover-hil-net{ns}-{ep.key}.lock"


def claim_endpoints(endpoints: Sequence[Endpoint], *, exclusive: bool) -> EndpointClaim | str:
    """Claim ``endpoints`` for this process, or say in one line which one another run holds.

    ``exclusive`` (a ``sim``): no other sim or emulator may hold any of them; the buses' claims
    are then shared with this sim's own emulator (which claims them ``exclusive=False``), the
    telemetry port stays exclusive. Nothing is claimed inside a namespace made by
    :func:`rover_hil.sim.netns.wrap` (nobody else is there). An endpoint whose lock file cannot
    be opened is not checked (a warning says so).
    """
    if netns.inside() or not endpoints:
        return EndpointClaim([])
    fds: list[int] = []
    shared: list[tuple[int, Endpoint]] = []
    for ep in endpoints:
        path = lock_path(ep)
        try:
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
        except OSError as err:
            log.warning("cannot check whether %s is used by another run (%s: %s)", ep.what, path, err)
            continue
        fds.append(fd)
        try:
            fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            EndpointClaim(fds).release()
            return _in_use(ep)
        except OSError as err:
            log.warning("cannot check whether %s is used by another run (%s: %s)", ep.what, path, err)
            continue
        if exclusive and ep.bus:
            shared.append((fd, ep))
    for fd, ep in shared:  # (not atomic: another sim may take the lock in between, then it wins)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            EndpointClaim(fds).release()
            return _in_use(ep)
    return EndpointClaim(fds)


def _in_use(ep: Endpoint) -> str:
    return (f"{ep.what} is in use by another rover-hil sim or emulator in this network namespace "
            "(a killed sim's emulator exits 10 s after its last SYNC): run with isolation "
            "(--isolate, the default) or give each run its own bus ports and telemetry port")
