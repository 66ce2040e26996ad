"""The one conversion from the rover config to the drivers' specs (shared by daemon and emulator).

:func:`actuator_spec` and :func:`bus_spec` turn :class:`rover_hil.config.rover.ActuatorConfig` /
:class:`rover_hil.config.rover.BusConfig` into the frozen :class:`drivers.spec.ActuatorSpec` /
:class:`drivers.spec.BusSpec`. Pure functions, no I/O; :func:`drive_bus_factory` builds (but does
not open) the master side of each bus from them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import can

from drivers.bus import DriveCanBus
from drivers.master import DriveBus
from drivers.spec import MULTICAST_INTERFACES, ActuatorSpec, BusSpec
from rover_hil.config.rover import ActuatorConfig, BusConfig, RoverConfig
from rover_hil.config.urdf import wheel_radius_from_urdf

__all__ = ["actuator_spec", "bus_spec", "command_limits_nm", "drive_bus_factory", "drive_specs",
           "eds_folder", "wheel_radius_from_urdf"]


@functools.lru_cache(maxsize=16)
def _wheel_radius_cached(path: str) -> float:
    return wheel_radius_from_urdf(Path(path))


def command_limits_nm(cfg: RoverConfig) -> dict[str, float]:
    """Output-side torque bound of every torque-commanded actuator [Nm], by actuator name: the
    controller's bounds (``controller.limits``): wheel force times wheel radius, arm torques."""
    lim = cfg.controller.limits
    r = _wheel_radius_cached(str(cfg.urdf_path))
    out = {a.name: float(lim.wheel_force_n) * r for a in cfg.wheels()}
    out.update({a.name: float(t) for a, t in zip(cfg.arm(), lim.arm_torque_nm, strict=True)})
    return out


def drive_specs(cfg: RoverConfig) -> dict[str, list[ActuatorSpec]]:
    """The drive specs of each bus, by bus name, as the master's side of the bus gets them (torque
    commands bounded by :func:`command_limits_nm`)."""
    limits = command_limits_nm(cfg)
    return {name: [actuator_spec(a, limits.get(a.name)) for a in cfg.actuators if a.bus == name]
            for name in cfg.buses}


def eds_folder(cfg: RoverConfig) -> Path:
    """The folder start-up reads the EDS files from: that of ``eds.cst``; each drive's file in
    it is ``cia402_<mode>.eds`` (:class:`drivers.master.DriveBus` picks it by the drive's mode)."""
    return cfg.eds_path("cst").parent


def actuator_spec(a: ActuatorConfig, command_limit_nm: float | None = None) -> ActuatorSpec:
    """The drive spec of one actuator (node id, mode, conversions, limits, TPDO2 rate);
    ``command_limit_nm``: the master's bound of its torque command (see :func:`command_limits_nm`)."""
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
        command_limit_nm=command_limit_nm,
        quick_stop_decel_rad_s2=float(a.quick_stop_decel_rad_s2),
        brake_torque_permille=int(a.brake_torque_permille),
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
                      receive_timeout_s: float | None = None, feedback: str = "same_sync",
                      lockstep: bool = False,
                      open_raw: Callable[[str], can.BusABC] | None = None) -> Callable[[str], DriveBus]:
    """``name -> DriveBus`` for the buses of ``cfg`` (the daemon's master side of each bus).

    Timeouts default to the config (``safety.heartbeat_timeout_ms``, ``loop.receive_timeout_ms``);
    the drives' master-heartbeat time is ``safety.master_heartbeat_ms``. The EDS directory is the
    one of ``eds.cst`` (it holds ``cia402_cst.eds`` and ``cia402_csp.eds``). ``feedback``: see
    :data:`drivers.master.FEEDBACK_MODES`. ``lockstep``: time is the SYNC count times the period
    (against an emulator), with ``loop.lockstep_hang_guard_s`` as the only wall-clock bound.
    Torque commands are bounded by :func:`command_limits_nm`. ``open_raw(name)``: the python-can
    bus to talk through instead of opening the config's (e.g. the replay's player).
    """
    eds_dir = eds_folder(cfg)
    hb = cfg.safety.heartbeat_timeout_ms if heartbeat_timeout_ms is None else heartbeat_timeout_ms
    rx = cfg.loop.receive_timeout_ms / 1000.0 if receive_timeout_s is None else receive_timeout_s

    specs = drive_specs(cfg)

    def factory(name: str) -> DriveBus:
        acts = specs[name]
        spec = bus_spec(name, cfg.buses[name])
        raw = None if open_raw is None else DriveCanBus(spec, open_raw(name))
        return DriveBus(spec, acts, eds_dir, bus=raw, heartbeat_timeout_ms=hb,
                        master_heartbeat_consumer_ms=cfg.safety.master_heartbeat_ms,
                        receive_timeout_s=rx, feedback=feedback,
                        lockstep_period_ns=cfg.period_ns if lockstep else None,
                        hang_guard_s=cfg.loop.lockstep_hang_guard_s)

    return factory
