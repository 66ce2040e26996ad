"""A stand-alone fake drive set: the drive side of a bus with trivial "physics".

CST nodes report the torque they were commanded (and integrate it into a velocity and an
angle with a unit inertia, or, with ``hold``, stay where they are: the lightest responder, for
benchmarks of the master); CSP nodes report their target as the actual position. Used by the
tests and benchmarks, and runnable as a process::

    python -m drivers.fake --bus wheels --interface udp_multicast --channel 239.74.163.2 \
        --port 43113 --duration 10

(inside a loopback-only network namespace for udp_multicast; see tests/netns.py).
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from drivers.bus import DriveCanBus, open_bus
from drivers.demo import arm_actuators, wheels_actuators
from drivers.drive import DriveFeedback, DriveNode, DriveServer, WatchdogReaction
from drivers.errors import SpecError
from drivers.spec import INTERFACES, MULTICAST_INTERFACES, ActuatorSpec, BusSpec

log = logging.getLogger(__name__)

EDS_DIR = Path(__file__).resolve().parent.parent / "configs" / "eds"


def eds_for(a: ActuatorSpec, eds_dir: Path = EDS_DIR) -> Path:
    """The EDS file of an actuator's mode in ``eds_dir``."""
    return eds_dir / f"cia402_{a.mode}.eds"


class FakeDrives:
    """Drive nodes of one bus plus a loop (``run`` or a background ``start``).

    Args:
        start_rad: node id -> start angle [rad] (default 0).
        period_s: the integration step of the CST nodes' unit inertia [s].
        lockstep_period_ns: None -- the drives' clock is ``time.monotonic_ns`` (heartbeats,
            watchdog); a period [ns] -- **lock-step** like the emulator's: the clock is the
            number of SYNCs answered times the period, and every answer ends with the TIME frame
            (0x100) that closes the master's window, so the frames do not depend on machine load.
    """

    def __init__(self, bus: DriveCanBus, actuators: Sequence[ActuatorSpec], *,
                 eds_dir: Path = EDS_DIR, watchdog: WatchdogReaction = "quick_stop",
                 period_s: float = 0.004, hold: bool = False,
                 start_rad: Mapping[int, float] | None = None,
                 lockstep_period_ns: int | None = None) -> None:
        if lockstep_period_ns is not None and not (isinstance(lockstep_period_ns, int) and lockstep_period_ns > 0):
            raise SpecError(f"lockstep_period_ns={lockstep_period_ns!r}: give the SYNC period in ns (> 0) or None")
        self.lockstep_period_ns = lockstep_period_ns
        self.hold = hold
        self.nodes = [DriveNode(a, eds_for(a, eds_dir), watchdog=watchdog) for a in actuators]
        self.server = DriveServer(bus, self.nodes)
        self.period_s = period_s
        self.silent: set[int] = set()  # node ids that stop answering SYNC (tests)
        self.syncs = 0
        self._q = {n.node_id: float((start_rad or {}).get(n.node_id, 0.0)) for n in self.nodes}
        self._v = {n.node_id: 0.0 for n in self.nodes}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._faults: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()

    def inject_fault(self, node_id: int, error_code: int) -> None:
        """Fault ``node_id`` with ``error_code`` from the serving thread (EMCY is sent)."""
        self._faults.put((node_id, error_code))

    def _feedback(self) -> dict[int, DriveFeedback]:
        fb = {}
        for n in self.nodes:
            c = n.command
            i = n.node_id
            if n.spec.mode == "csp":
                if c.position_rad is not None:
                    self._q[i] = c.position_rad
                fb[i] = DriveFeedback(self._q[i], 0.0, 0.0)
            elif self.hold:
                fb[i] = DriveFeedback(self._q[i], 0.0, c.torque_nm)
            else:
                self._v[i] += c.torque_nm * self.period_s
                self._q[i] += self._v[i] * self.period_s
                fb[i] = DriveFeedback(self._q[i], self._v[i], c.torque_nm)
        return {i: f for i, f in fb.items() if i not in self.silent}

    def now_ns(self) -> int:
        """The drives' clock [ns]: wall (``time.monotonic_ns``), or in lock-step the simulated
        time of the next SYNC (SYNCs answered times the period)."""
        if self.lockstep_period_ns is None:
            return time.monotonic_ns()
        return self.syncs * self.lockstep_period_ns

    def _apply_faults(self) -> None:
        while not self._faults.empty():
            node_id, code = self._faults.get()
            for m in self.server.nodes[node_id].inject_fault(code, self.now_ns()):
                self.server.bus.send(m)

    def step(self, timeout_s: float) -> bool:
        """Serve until one SYNC was answered (True) or ``timeout_s`` passed (False).

        A fault injected before a SYNC was sent is in that SYNC's answer (faults are applied
        before waiting and again once the SYNC came), whenever this thread got to run.
        """
        self._apply_faults()
        ev = self.server.poll(timeout_s, self.now_ns)
        if ev is None:
            return False
        self._apply_faults()
        now = self.now_ns()
        self.server.answer_sync(self._feedback(), now)
        if self.lockstep_period_ns is not None:
            self.server.close_answer(now)
        self.syncs += 1
        return True

    def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` or ``duration_s`` elapsed."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            self.step(0.005)

    def start(self) -> FakeDrives:
        """Run in a daemon thread (in-process tests)."""
        self._thread = threading.Thread(target=self.run, daemon=True, name="fake-drives")
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ask :meth:`run` to return and join the thread of :meth:`start`, if any (at most 5 s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: serve one bus (``--bus wheels|arm``) with fake drives; returns 0."""
    p = argparse.ArgumentParser(prog="python -m drivers.fake", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bus", choices=("wheels", "arm"), required=True)
    p.add_argument("--interface", choices=INTERFACES, default="udp_multicast")
    p.add_argument("--channel", default="239.74.163.2")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: forever)")
    p.add_argument("--watchdog", choices=("off", "quick_stop", "brake"), default="quick_stop")
    p.add_argument("--ready-file", default=None, help="touch this file once the bus is open")
    p.add_argument("--hold", action="store_true",
                   help="CST joints stay where they are (report the commanded torque only)")
    p.add_argument("--start-rad", default=None, metavar="Q1,Q2,...",
                   help="start angles [rad] of the bus's nodes in node-id order (default: all 0; "
                        "e.g. a non-singular arm pose, so a controller can run against --hold)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    acts = wheels_actuators() if args.bus == "wheels" else arm_actuators()
    multicast = args.interface in MULTICAST_INTERFACES
    port = args.port
    if multicast and port is None:
        port = 43113 if args.bus == "wheels" else 43114
    spec = BusSpec(args.bus, args.interface, args.channel, port=port if multicast else None)
    start = None
    if args.start_rad is not None:
        try:
            values = [float(x) for x in args.start_rad.split(",")]
        except ValueError:
            p.error(f"--start-rad {args.start_rad!r}: give {len(acts)} comma-separated angles [rad]")
        if len(values) != len(acts) or not all(math.isfinite(v) for v in values):
            p.error(f"--start-rad {args.start_rad!r}: give {len(acts)} finite comma-separated angles [rad]")
        start = dict(zip(sorted(a.node_id for a in acts), values, strict=True))
    with open_bus(spec) as bus:
        fake = FakeDrives(bus, acts, watchdog=args.watchdog, hold=args.hold, start_rad=start)
        if args.ready_file:
            Path(args.ready_file).touch()
        try:
            fake.run(args.duration)
        except KeyboardInterrupt:
            pass
        log.info("bus %s: answered %d SYNCs, %d bad frames", args.bus, fake.syncs,
                 fake.server.bad_frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
