"""The daemon's drive buses: their lifecycle and the exchange of one cycle (all the I/O, no maths).

:class:`DriveSet` owns one :class:`drivers.master.DriveBus` per configured bus and does, on all
of them at once, what the daemon's lifecycle needs (ros2_control's hardware interface):
open + SDO configuration (concurrently: a bus left without master heartbeats while another is
set up would trip its drives' watchdogs), the enable sequence (in lock-step across buses),
the cycle's ``write`` (encode every bus's RPDOs, keep what each frame carries) and ``exchange``
(RPDOs + SYNC + heartbeat out, then the snapshots in), quick stop, the orderly stop's steps,
closing. Errors of the start-up phase are :class:`rover_hil.errors.StartupError` naming the bus.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol, cast

from drivers.master import (
    BusSnapshot,
    DriveBus,
    NodeCommand,
    SentCommand,
    enable_buses,
    exchange_all,
)
from rover_hil.errors import StartupError

log = logging.getLogger(__name__)

#: wall clock: window of start-up and shutdown exchanges [ns]
PATIENT_WINDOW_NS = 250_000_000


class DriveBusLike(Protocol):
    """What the daemon uses of :class:`drivers.master.DriveBus` (also the replay's buses)."""

    def configure(self) -> None:
        """SDO-configure every node and NMT-start them; raises on failure."""
        ...
    def write(self, commands: Mapping[int, NodeCommand], *, armed: bool = True) -> Mapping[int, SentCommand]:
        """Encode every node's RPDO1 for the next exchange; per node, what the frame carries."""
        ...
    def quick_stop(self, node_ids: list[int] | None = None) -> None:
        """Quick stop (controlword 0x0002) for every node, or ``node_ids``, from the next write."""
        ...
    def disable(self) -> None:
        """Shutdown (controlword 0x0006, power stage off) for every node from the next write."""
        ...
    def pre_operational(self) -> list[Any]:
        """NMT pre-operational to every node now; the frames that went out."""
        ...
    def close(self) -> None:
        """Release the bus (idempotent)."""
        ...


class DriveSet:
    """Every drive bus of one daemon (see the module docstring).

    Args:
        names: bus names in config order.
        factory: ``name -> DriveBus`` (the config's buses, or a test's / replay's).
        receive_timeout_ns: wall clock: how long a cycle waits for its SYNC's answers.
    """

    def __init__(self, names: tuple[str, ...], factory: Callable[[str], Any], receive_timeout_ns: int) -> None:
        self.names = names
        self._factory = factory
        self._receive_timeout_ns = int(receive_timeout_ns)
        self.buses: dict[str, DriveBusLike] = {}
        self.sent: dict[str, Mapping[int, SentCommand]] = {}  # bus -> node -> what the last write encoded

    @property
    def sync_count(self) -> int:
        """SYNCs sent so far on the first bus (start-up included; 0 before opening)."""
        first = next(iter(self.buses.values()), None)
        return int(getattr(first, "cycle", 0))

    # --- lifecycle ---------------------------------------------------------------------------
    def open_and_configure(self) -> None:
        """Open every bus, SDO-configure all of them concurrently; StartupError names the bus."""
        for name in self.names:
            self.buses[name] = self._factory(name)
        if len(self.buses) == 1:
            next(iter(self.buses.values())).configure()
            return
        with ThreadPoolExecutor(max_workers=len(self.buses), thread_name_prefix="rover_hil-configure") as pool:
            futures = {name: pool.submit(bus.configure) for name, bus in self.buses.items()}
        for name, fut in futures.items():
            err = fut.exception()
            if err is not None:
                raise StartupError(f"bus {name}: configure failed: {err}") from err
            log.info("bus %s: configure done", name)

    def enable(self) -> None:
        """The enable sequence on all buses in lock-step (the same SYNC count on every bus);
        faulted drives are fault-reset first."""
        try:
            enable_buses(self._drive_buses())
        except Exception as err:
            raise StartupError(f"enable failed: {err}") from err

    def _drive_buses(self) -> list[DriveBus]:
        # (the drivers' functions are typed on DriveBus; DriveBusLike is the part of it used here)
        return cast("list[DriveBus]", list(self.buses.values()))

    def close(self) -> None:
        """Close every bus and forget it (idempotent; a failing one is logged, the others still
        close): after a failed start-up the orderly stop finds no bus left to exchange on."""
        for name, bus in self.buses.items():
            try:
                bus.close()
            except Exception as err:  # noqa: BLE001 - shutdown goes on for the other buses
                log.warning("bus %s: close failed: %s", name, err)
        self.buses.clear()

    # --- the cycle ---------------------------------------------------------------------------
    def write(self, commands: Mapping[str, Mapping[int, NodeCommand]] | None, *, armed: bool = True) -> None:
        """Encode every bus's RPDOs for the next exchange (None: torque 0, unarmed) and keep
        what each frame carries (:attr:`sent`)."""
        for name, bus in self.buses.items():
            self.sent[name] = bus.write({} if commands is None else commands.get(name, {}), armed=armed)

    def exchange(self, *, patient: bool = False, between: Callable[[], None] | None = None
                 ) -> dict[str, BusSnapshot]:
        """What the last write encoded + SYNC + heartbeat on all buses, then every snapshot.
        ``patient``: a start-up or shutdown exchange (on the wall clock it waits for this
        SYNC's answers; in lock-step every exchange does); ``between``: called once every SYNC
        is on the wire, while the drives answer."""
        window = PATIENT_WINDOW_NS if patient else self._receive_timeout_ns
        snaps = exchange_all(self._drive_buses(), wait=patient,
                             deadline_ns=time.monotonic_ns() + window, between=between)
        return dict(zip(self.buses, snaps, strict=True))

    def first_complete(self, reader: Any, notes: Callable[[Any], None], tries: int
                       ) -> tuple[dict[str, BusSnapshot], Any, int]:
        """Unarmed exchanges until one snapshot is complete (a controller is never built on a
        partial first state): (snapshots, their :class:`~rover_hil.daemon.feedback.FeedbackRead`
        by ``reader``, exchanges used); ``notes`` gets each reading's notes. StartupError after
        ``tries``."""
        for n in range(1, tries + 1):
            self.write(None, armed=False)
            snaps = self.exchange(patient=True)
            read = reader.read(snaps, running=False)
            notes(read.notes)
            if read.feedback.complete:
                return snaps, read, n
        raise StartupError(f"no complete feedback snapshot in {tries} cycles after enable "
                           f"(stale: {', '.join(read.facts.stale_nodes) or 'none'})")

    def quick_stop(self, nodes: Mapping[str, list[int]]) -> None:
        """Controlword quick stop for these nodes (bus -> node ids) from the next write on."""
        for bus, ids in nodes.items():
            self.buses[bus].quick_stop(ids)

    def stop_steps(self, on_step: Callable[[str], None],
                   on_exchange: Callable[[Mapping[str, BusSnapshot]], None],
                   on_frames: Callable[[Mapping[str, list[Any]]], None]) -> None:
        """The orderly stop: quick stop, then disable, each followed by two exchanges (the
        drives apply controlwords at SYNC; the master heartbeat keeps flowing), then NMT
        pre-operational (``on_step`` names each step once it is set, ``on_exchange`` sees every
        exchange, ``on_frames`` the NMT frames). A bus that fails a step is logged; the others
        go on."""
        for step in ("quick_stop", "disable"):
            for name, bus in self.buses.items():
                try:
                    getattr(bus, step)()
                except Exception as err:  # noqa: BLE001 - shutdown must go on for the other buses
                    log.warning("bus %s: %s failed: %s", name, step, err)
            on_step(step)
            for _ in range(2):
                try:
                    self.write(None, armed=False)
                    on_exchange(self.exchange(patient=True))
                except Exception as err:  # noqa: BLE001
                    log.warning("exchange during %s failed: %s", step, err)
                    break
        frames = {}
        for name, bus in self.buses.items():
            try:
                frames[name] = bus.pre_operational()
            except Exception as err:  # noqa: BLE001
                log.warning("bus %s: pre_operational failed: %s", name, err)
        on_step("pre_operational")
        on_frames(frames)
