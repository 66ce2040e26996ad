"""Test helpers for the controllers: an estimate from keyword arguments."""

from __future__ import annotations

from typing import Any

from rover_hil.control import RoverEstimate


def est(*, q_arm: Any = None, dq_arm: Any = None, wheel_rim_speed_m_s: Any = None,
        base_xytheta: Any = None, twist_base_b: Any = None) -> RoverEstimate:
    """A :class:`RoverEstimate` with the given parts (zero / rest elsewhere)."""
    return RoverEstimate.at(q_arm, dq_arm, wheel_rim_speed_m_s=wheel_rim_speed_m_s,
                            base_xytheta=base_xytheta, twist_base_b=twist_base_b)
