"""The cycle's update step: estimate, model terms, setpoint, controller -- the paper in order.

:class:`ControlUpdate` owns what changes with the rover's state and nothing that talks to a bus:

1. :meth:`ControlUpdate.estimate` -- the state from the feedback (arm from the encoders, base by
   slip-aware odometry, :class:`~rover_hil.daemon.estimator.OdometryEstimator`) under the
   paper's static steering (Sec. II-A): model and odometry use the commanded set; the measured
   angles are only checked against it.
2. :meth:`ControlUpdate.control` -- the model terms at the estimate (eqs. 1-11,
   :func:`rover_hil.model.update_model`), the setpoint at control time
   (:class:`~rover_hil.daemon.setpoints.SetpointSource`) and the controller (eqs. 12-28,
   :mod:`rover_hil.control`), returned as one :class:`ControlStep`.

:meth:`ControlUpdate.start` anchors the setpoints at the first estimate and builds the
controller there. The daemon reads the operator's commands between the two steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rover_hil.config.rover import RoverConfig
from rover_hil.control import QpStatus, make_controller
from rover_hil.control.types import ControlResult, PlatformSetpoint, RoverEstimate, TcpSetpoint
from rover_hil.daemon.estimator import OdometryEstimator
from rover_hil.daemon.feedback import Feedback
from rover_hil.daemon.setpoints import SetpointSource
from rover_hil.errors import ControlError
from rover_hil.model import ModelTerms, RoverModel, update_model

STEER_TOLERANCE_RAD = 0.05  # measured steering this far from the static set is counted


@dataclass(frozen=True, slots=True)
class ControlStep:
    """One cycle's update, as values.

    ``terms`` are views into the model state (valid until the next update); ``tcp_des_pos``
    (3,) [m] and ``tcp_des_R`` (3, 3) are the desired TCP pose in W as the record shows it
    (in platform mode the arm's anchor), ``base_des`` the desired base (x, y, θ) or None;
    ``model_ns`` and ``compute_ns`` the wall time of the model terms and of model + controller.
    """

    terms: ModelTerms
    setpoint: TcpSetpoint | PlatformSetpoint
    result: ControlResult
    tcp_des_pos: np.ndarray
    tcp_des_R: np.ndarray
    base_des: np.ndarray | None
    model_ns: int
    compute_ns: int

    def stages_ns(self) -> dict[str, int]:
        """Wall time [ns] of the loop-timing stages this step covers: ``model``, ``impedance``,
        ``allocation`` (setpoint + allocation QP) and ``compute`` (all of them)."""
        imp_ns = int(self.result.stage_us.get("impedance", 0.0) * 1000)
        return {"model": self.model_ns, "impedance": imp_ns,
                "allocation": max(0, self.compute_ns - self.model_ns - imp_ns), "compute": self.compute_ns}

    @property
    def tcp_error_m(self) -> float:
        """|TCP position - desired| [m] of this cycle."""
        d = self.terms.tcp_pos_W - self.tcp_des_pos
        return math.sqrt(float(d @ d))  # (what np.linalg.norm computes for a vector)


class ControlUpdate:
    """Estimate -> model terms -> setpoint -> controller, one cycle at a time.

    Args:
        model: the rover model (constant); its state is owned here.
        cfg: the rover config (``controller``: mode, static steering, null-space target).
        setpoints: the setpoint source (the operator changes it between the two steps).
        base_xytheta0: the base pose (x [m], y [m], θ [rad]) in W that odometry starts from.
        controller_factory: ``qp_controller -> controller`` applied once the controller is
            built (e.g. the plain transposed-Jacobian baseline of ``rover-hil experiments``).
    """

    def __init__(self, model: RoverModel, cfg: RoverConfig, setpoints: SetpointSource,
                 base_xytheta0: np.ndarray, controller_factory: Callable[..., Any] | None = None) -> None:
        self.model, self.setpoints = model, setpoints
        self._ctrl_cfg = cfg.controller
        self._state = model.create_state()
        self._factory = controller_factory
        self._steer_static = np.asarray(cfg.controller.steering_rad, dtype=float)
        self._steer_list = self._steer_static.tolist()
        self.estimator = OdometryEstimator(model.wheel_positions_m, model.wheel_radius_m, base_xytheta0)
        self.controller: Any = None
        self.counters: dict[str, int] = {"qp_fallbacks": 0, "steering_off": 0}

    def estimate(self, fb: Feedback, dt_s: float) -> RoverEstimate:
        """The state estimate from this cycle's feedback; ``dt_s`` [s] is the period it covers."""
        est = self.estimator.update(q_arm_rad=fb.q_arm_rad, dq_arm_rad_s=fb.dq_arm_rad_s,
                                    steer_rad=self._steer_static, wheel_omega_rad_s=fb.wheel_omega_rad_s,
                                    dt_s=dt_s)
        if any(abs(m - c) > STEER_TOLERANCE_RAD for m, c in zip(fb.steer_rad.tolist(), self._steer_list, strict=True)):
            self.counters["steering_off"] += 1
        return est

    def terms(self, est: RoverEstimate) -> ModelTerms:
        """Eqs. (1)-(11) at the estimate (views into the model state, valid for this cycle)."""
        return update_model(self.model, self._state, base_xytheta=est.base_xytheta,
                            twist_base_b=est.twist_base_b, q_arm=est.q_arm_rad,
                            dq_arm=est.dq_arm_rad_s, steering_rad=est.steer_rad)

    def start(self, fb: Feedback) -> ModelTerms:
        """The first estimate (no time elapsed): anchor the setpoints there and build the
        controller (its null-space target is the config's or this arm pose). Returns the terms."""
        est = self.estimate(fb, 0.0)
        terms = self.terms(est)
        self.setpoints.anchor(terms.tcp_pos_W, terms.R_WT, est.base_xytheta)
        target = self._ctrl_cfg.nullspace.target_rad
        q0 = np.asarray(target, dtype=float) if target is not None else est.q_arm_rad.copy()
        self.controller = make_controller(self.model, self._ctrl_cfg, q_arm0=q0)
        if self._factory is not None:
            self.controller = self._factory(self.controller)
        return terms

    def control(self, est: RoverEstimate, t_s: float, clock_ns: Callable[[], int]) -> ControlStep:
        """Model terms, setpoint at control time ``t_s`` [s] and the controller's command.

        ``clock_ns`` times the stages (the daemon's monotonic clock). Counts a QP fallback that
        still gave a command (``qp_fallbacks``); a failure without one is the supervisor's.
        """
        if self.controller is None:
            raise ControlError("ControlUpdate.control() before start()")
        t0 = clock_ns()
        terms = self.terms(est)
        t1 = clock_ns()
        setpoint = self.setpoints.at(t_s)
        result = self.controller.step(terms, setpoint, est)
        t2 = clock_ns()
        if result.status is not QpStatus.OK and result.status is not QpStatus.FAILED_SAFE_COMMAND:
            self.counters["qp_fallbacks"] += 1
        pos, R, base = self.setpoints.desired_pose(setpoint)
        return ControlStep(terms, setpoint, result, pos, R, base, model_ns=t1 - t0, compute_ns=t2 - t0)
