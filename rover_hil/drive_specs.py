"""The one conversion from the rover config to the drivers' specs (shared by daemon and emulator).

:func:`actuator_spec` and :func:`bus_spec` turn :class:`rover_hil.config.ActuatorConfig` /
:class:`rover_hil.config.BusConfig` into the frozen :class:`drivers.spec.ActuatorSpec` /
:class:`drivers.spec.BusSpec`. Pure functions, no I/O.
"""

from __future__ import annotations

from drivers.spec import ActuatorSpec, BusSpec
from rover_hil.config import ActuatorConfig, BusConfig

__all__ = ["actuator_spec", "bus_spec"]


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
        port=b.port if b.interface == "udp_multicast" else None,
        bitrate=int(b.bitrate),
        receive_own_messages=False,
    )
