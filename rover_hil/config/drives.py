"""The one conversion from the rover config to the drivers' specs (shared by daemon and emulator).

:func:`actuator_spec` and :func:`bus_spec` turn :class:`rover_hil.config.ActuatorConfig` /
:class:`rover_hil.config.BusConfig` into the frozen :class:`drivers.spec.ActuatorSpec` /
:class:`drivers.spec.BusSpec`. Pure functions, no I/O; :func:`drive_bus_factory` builds (but does
not open) the master side of each bus from them.
"""

from __future__ import annotations

from collections.abc import Callable

from drivers.master import DriveBus
from drivers.spec import MULTICAST_INTERFACES, ActuatorSpec, BusSpec
from rover_hil.config.rover import ActuatorConfig, BusConfig, RoverConfig

__all__ = ["actuator_spec", "bus_spec", "drive_bus_factory"]


def actuator_spec(a: ActuatorConfig) -> ActuatorSpec:
    """The drive spec of one actuator (node id, mode, conversions, limits, TPDO2 rate)."""
    return ActuatorSpec(
        name=a.name,
        node_id=a.node,
        mode=a.mode,
        gear_ratio=float(a.gear_ratio),
        counts_per_rev=int(a.counts_per_rev),
        rated_torque_nm=float(a.rated_torque_nm),
        max_torque_permille=int(a.max_torque_permille),
        position_limits_rad=None if a.position_limits_rad is None else
        (float(a.position_limits_rad[0]), float(a.position_limits_rad[1])),
        tpdo2_every=int(a.tpdo2_every),
    )


def bus_spec(name: str, b: BusConfig) -> BusSpec:
    """The bus spec of bus ``name``: own frames never received (udp_multicast echoes are
    filtered by the drivers' bus wrapper), port only for udp_multicast."""
    return BusSpec(
        name=name,
        interface=b.interface,
        channel=b.channel,
        port=b.port if b.interface in MULTICAST_INTERFACES else None,
        bitrate=int(b.bitrate),
        receive_own_messages=False,
    )


def drive_bus_factory(cfg: RoverConfig, *, heartbeat_timeout_ms: int | None = None,
                      receive_timeout_s: float | None = None,
                      feedback: str = "same_sync") -> Callable[[str], DriveBus]:
    """``name -> DriveBus`` for the buses of ``cfg`` (the daemon's master side of each bus).

    Timeouts default to the config (``safety.heartbeat_timeout_ms``, ``loop.receive_timeout_ms``);
    the drives' master-heartbeat time is ``safety.master_heartbeat_ms``. The EDS directory is the
    one of ``eds.cst`` (it holds ``cia402_cst.eds`` and ``cia402_csp.eds``). ``feedback``: see
    :data:`drivers.master.FEEDBACK_MODES`.
    """
    eds_dir = cfg.eds_path("cst").parent
    hb = cfg.safety.heartbeat_timeout_ms if heartbeat_timeout_ms is None else heartbeat_timeout_ms
    rx = cfg.loop.receive_timeout_ms / 1000.0 if receive_timeout_s is None else receive_timeout_s

    def factory(name: str) -> DriveBus:
        acts = [actuator_spec(a) for a in cfg.actuators if a.bus == name]
        return DriveBus(bus_spec(name, cfg.buses[name]), acts, eds_dir, heartbeat_timeout_ms=hb,
                        master_heartbeat_consumer_ms=cfg.safety.master_heartbeat_ms,
                        receive_timeout_s=rx, feedback=feedback)

    return factory
