"""The default 14-node actuator set (tests, benchmarks, stand-alone fake drives).

The rover's own configuration lives in ``configs/*.yaml``; this mirrors it so that the
drivers package can be exercised on its own. Bus ``wheels``: nodes 1-4 CST wheel drives
(gear 100, 4096 counts/rev, rated 0.1 Nm, max 3000 ‰), nodes 5-8 CSP steering (gear 150,
4096 counts/rev, rated 0.1 Nm, TPDO2 every 5th SYNC). Bus ``arm``: nodes 1-6 CST (gear 100,
4096 counts/rev, rated 0.18 Nm for 1-3 and 0.068 Nm for 4-6, max 1000 ‰).
"""

from __future__ import annotations

from drivers.spec import ActuatorSpec, BusSpec

WHEEL_NAMES = ("fl", "fr", "rl", "rr")


def wheels_actuators() -> tuple[ActuatorSpec, ...]:
    """Nodes 1-8 of bus ``wheels``."""
    drives = tuple(
        ActuatorSpec(name=f"wheel_{w}", node_id=i + 1, mode="cst", gear_ratio=100.0,
                     counts_per_rev=4096, rated_torque_nm=0.1, max_torque_permille=3000)
        for i, w in enumerate(WHEEL_NAMES))
    steer = tuple(
        ActuatorSpec(name=f"steer_{w}", node_id=i + 5, mode="csp", gear_ratio=150.0,
                     counts_per_rev=4096, rated_torque_nm=0.1, max_torque_permille=3000,
                     position_limits_rad=(-3.0, 3.0), tpdo2_every=5)
        for i, w in enumerate(WHEEL_NAMES))
    return drives + steer


def arm_actuators() -> tuple[ActuatorSpec, ...]:
    """Nodes 1-6 of bus ``arm``."""
    return tuple(
        ActuatorSpec(name=f"arm_j{i}", node_id=i, mode="cst", gear_ratio=100.0,
                     counts_per_rev=4096, rated_torque_nm=0.18 if i <= 3 else 0.068,
                     max_torque_permille=1000)
        for i in range(1, 7))


def udp_buses(group: str = "239.74.163.2") -> tuple[BusSpec, BusSpec]:
    """``wheels`` on port 43113 and ``arm`` on 43114 (DESIGN.md §3 defaults)."""
    return (BusSpec("wheels", "udp_multicast", group, port=43113),
            BusSpec("arm", "udp_multicast", group, port=43114))
