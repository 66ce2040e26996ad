"""Whole-body impedance control (paper Sec. II-B/C): impedance law, null space, QP allocator.

Pure maths, no I/O. See ``docs/control.md`` for the map from the paper's equations to functions.
"""

from __future__ import annotations

import numpy as np

from rover_hil.config.rover import ControllerConfig
from rover_hil.control.platform import PlatformController
from rover_hil.control.qp import (
    ControlError,
    DaqpSolver,
    PiqpSolver,
    QpResult,
    QpSolver,
    SolverStatus,
)
from rover_hil.control.types import (
    ControlResult,
    PlatformSetpoint,
    QpStatus,
    RoverEstimate,
    TcpSetpoint,
    gravity_hold_command,
    limits_vectors,
)
from rover_hil.control.whole_body import WholeBodyController
from rover_hil.model import RoverModel

__all__ = ["ControlError", "ControlResult", "DaqpSolver", "PiqpSolver", "PlatformController",
           "PlatformSetpoint", "QpResult", "QpSolver", "QpStatus", "RoverEstimate", "SolverStatus", "TcpSetpoint",
           "WholeBodyController", "gravity_hold_command", "limits_vectors", "make_controller"]


def make_controller(model: RoverModel, ctrl: ControllerConfig, *,
                    q_arm0: np.ndarray) -> WholeBodyController | PlatformController:
    """The controller for ``ctrl.mode`` ('whole_body' or 'platform'); q_arm0 (6,) rad is the
    null-space target / arm hold pose."""
    if ctrl.mode == "whole_body":
        return WholeBodyController(model, ctrl, q_arm_nullspace_target=q_arm0)
    if ctrl.mode == "platform":
        return PlatformController(model, ctrl, q_arm_hold=q_arm0)
    raise ControlError(f"controller.mode '{ctrl.mode}' invalid; valid: ['platform', 'whole_body']")
