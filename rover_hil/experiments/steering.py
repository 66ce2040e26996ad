"""Static steering sets beyond parallel wheels (issue 16): model, emulator and controller agree.

The paper's model (Sec. II-A) holds for any static steering set φ whose wheel axles meet in a
common instantaneous centre of rotation (ICR), finite or at infinity. For this rover (four wheels
at (±0.35, ±0.30) m) such a set always has rank(A) = 2: two independent rolling constraints on
the planar base twist ξ̇ = (vx_b, vy_b, ω) (base frame, m/s, m/s, rad/s), one feasible platform
direction S_base (3, 1), so n = 1 + 6 = 7 and m = 10, exactly as for parallel wheels. What
changes is the direction:

* ICR c = (c_x, c_y) in the base frame (m): rotation about c, S_base ∝ (c_y, -c_x, 1);
* all wheels at the same angle φ (ICR at infinity): translation, S_base = (cos φ, sin φ, 0).

A set without a common ICR has rank(A) = 3 and locks the base (n = 6).

Layers, as in :mod:`rover_hil.experiments.run`: pure maths on the model (:func:`icr_steering`,
:func:`model_metrics`), pure maths on a run's arrays (:func:`motion_metrics`,
:func:`allocation_metrics`, :func:`one_cycle_check`), and :func:`evaluate_steering`, which turns
the runs of :data:`STEERING_SCENARIOS` (made by :func:`rover_hil.experiments.run.run_scenario`)
into one :class:`rover_hil.experiments.run.ExperimentResult`. The scenario and config of a run
are loaded by its name (``configs/scenarios/<name>.yaml`` on ``configs/sim.yaml``, as
``run_scenario`` does).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pinocchio as pin

from rover_hil.config.rover import N_ARM, N_WHEELS, RoverConfig, default_config_path, load_config
from rover_hil.config.scenario import Scenario, load_scenario
from rover_hil.control import RoverEstimate, TcpSetpoint, WholeBodyController, make_controller
from rover_hil.control.allocator import input_weights, q_n_weights
from rover_hil.daemon.estimator import OdometryEstimator
from rover_hil.experiments.plots import PlotError, RunData
from rover_hil.experiments.run import (
    EXPERIMENTS,
    PUSH_TCP_TOL_M,
    TCP_SS_TOL_M,
    ExperimentResult,
    Relation,
    _f,
    push_metrics,
    tcp_metrics,
)
from rover_hil.model import (
    N_BASE,
    ModelTerms,
    RoverModel,
    constraint_matrix,
    forward_tcp,
    input_matrix_bar,
    null_space_basis,
    rolling_basis,
    update_model,
)

__all__ = [
    "STEERING_EXPERIMENT", "STEERING_SCENARIOS", "SteeringSet", "allocation_metrics",
    "evaluate_steering", "icr_steering", "model_metrics", "motion_metrics", "one_cycle_check",
    "steering_set", "wheel_distribution",
]

#: the experiment's name in ``rover-hil experiments`` and the scenarios it runs (QP only).
STEERING_EXPERIMENT = "steering"
STEERING_SCENARIOS = EXPERIMENTS[STEERING_EXPERIMENT]

AS_TOL = 1e-12  # |A S| of a set written to full precision
DYN_TOL = 1e-9  # reduced vs constrained (KKT) accelerations, relative to their size
LATERAL_TOL = 0.02  # true lateral contact speed / largest rim speed
PATH_TOL_M = 0.01  # drift of the true ICR (or of the base off its line) during the run, m
YAW_TOL_RAD = 0.01  # heading change of a translating set, rad
PUSH_MIN_M = 0.1  # the push moves the base origin by at least this, m
LOG_TOL = 1e-4  # identities on logged numbers (6 decimals in the cycle records), N
LSQ_TOL = 1e-6  # QP vs independent least squares on one cycle, N / Nm
F_MIN_N = 0.05  # cycles whose wheel resultant along S is smaller than this are not compared, N


# ------------------------------------------------------------------------------ the sets
@dataclass(frozen=True)
class SteeringSet:
    """A static steering set and the platform motion it allows.

    ``steering_rad`` (4,) fl, fr, rl, rr (rad); ``icr_b`` the ICR (2,) in the base frame (m), or
    None for a translation; ``s_expected`` (3,) the unit feasible base twist the paper's model
    predicts ((c_y, -c_x, 1) or (cos φ, sin φ, 0) normalised, sign as ``null_space_basis``).
    """

    steering_rad: np.ndarray
    icr_b: np.ndarray | None
    s_expected: np.ndarray


def icr_steering(wheel_positions_m: np.ndarray, icr_b: np.ndarray) -> np.ndarray:
    """Steering angles (4,) rad whose rolling directions are perpendicular to p_i - c.

    ``wheel_positions_m`` (4, 2) contact points (a_i, b_i), ``icr_b`` (2,) the ICR, both in the
    base frame (m). φ_i = atan2(a_i - c_x, c_y - b_i), wrapped into [-π/2, π/2) (a wheel rolls
    both ways, so φ and φ ± π are the same constraint).
    """
    d = np.asarray(wheel_positions_m, float) - np.asarray(icr_b, float)
    phi = np.arctan2(d[:, 0], -d[:, 1])
    return np.asarray((phi + math.pi / 2) % math.pi - math.pi / 2, dtype=float)


def steering_set(wheel_positions_m: np.ndarray, steering_rad: np.ndarray | tuple[float, ...]) -> SteeringSet:
    """The :class:`SteeringSet` of the angles (4,) rad: the common ICR (least squares on the
    wheel axle lines, base frame, m) or None when all wheels are parallel, and the expected S."""
    phi = np.asarray(steering_rad, dtype=float)
    if float(np.ptp(np.mod(phi, math.pi))) < 1e-12:
        s = np.array([math.cos(phi[0]), math.sin(phi[0]), 0.0])
        icr = None
    else:  # c on every axle line: (c - p_i) · e_i = 0, e_i = (cos φ_i, sin φ_i)
        e = np.column_stack((np.cos(phi), np.sin(phi)))
        rhs = np.sum(e * np.asarray(wheel_positions_m, float), axis=1)
        icr = np.linalg.lstsq(e, rhs, rcond=None)[0]
        s = np.array([icr[1], -icr[0], 1.0])
    s /= np.linalg.norm(s)
    if s[int(np.argmax(np.abs(s)))] < 0.0:
        s = -s
    return SteeringSet(phi, icr, s)


# ------------------------------------------------------------------------------ model
def model_metrics(model: RoverModel, steering_rad: np.ndarray, q_arm_rad: np.ndarray, *,
                  seed: int = 0) -> dict[str, Any]:
    """The reduced model (eqs. 2-11) of a steering set against the paper's relations.

    At base pose 0, arm pose ``q_arm_rad`` (6,) rad and a random feasible velocity and input u
    (``seed``): ``rank_A``, ``n``; ``AS_max`` = max |A S|; ``S_dev`` = 1 - |S_baseᵀ s_expected|;
    ``icr_b``; ``G`` (4,) rim speed per unit feasible twist (m/s); ``rim_dev``: max |rim speed -
    e_iᵀ (contact velocity)| (m/s) and ``lateral_max``: max |lateral contact velocity| (m/s) of the
    rigid base moving with S_base; ``power_dev``: |vᵀ B u - Σ f_i rim_i - τᵀη̇| (W), rim_i from the
    base's kinematics; ``kkt_dev``: max |S v̇ - z̈_KKT| / max |z̈_KKT|, the reduced dynamics (5)
    against the constrained ones (1)-(2) solved with the multipliers λ. (That the controller's
    null-space torque does not accelerate the TCP is checked on a logged cycle with the
    controller's own projector: :func:`one_cycle_check`'s ``null_tcp_acc``.)
    """
    phi = np.asarray(steering_rad, dtype=float)
    ss = steering_set(model.wheel_positions_m, phi)
    rng = np.random.default_rng(seed)
    state = model.create_state()
    a_full = constraint_matrix(model.wheel_positions_m, phi)
    _, s_base = null_space_basis(a_full)
    twist = s_base @ rng.uniform(-0.5, 0.5, s_base.shape[1])
    dq = rng.uniform(-0.5, 0.5, N_ARM)
    t = update_model(model, state, base_xytheta=np.zeros(3), twist_base_b=twist,
                     q_arm=np.asarray(q_arm_rad, float), dq_arm=dq, steering_rad=phi)
    out: dict[str, Any] = {"rank_A": int(np.linalg.matrix_rank(a_full, tol=1e-9)), "n": t.n,
                           "AS_max": float(np.abs(t.A @ t.S).max()), "icr_b": ss.icr_b,
                           "S_base": s_base[:, 0].copy() if s_base.shape[1] else np.zeros(3)}
    out["S_dev"] = float(1.0 - abs(out["S_base"] @ ss.s_expected)) if s_base.shape[1] == 1 else math.nan
    G, _ = rolling_basis(model.wheel_positions_m, phi)
    out["G"] = G[:, 0].copy() if G.shape[1] else np.zeros(N_WHEELS)
    a, b = model.wheel_positions_m.T
    tw = out["S_base"]
    v_contact = np.column_stack((tw[0] - tw[2] * b, tw[1] + tw[2] * a))
    e = np.column_stack((np.cos(phi), np.sin(phi)))
    lat = np.column_stack((-np.sin(phi), np.cos(phi)))
    out["rim_dev"] = float(np.abs(np.sum(e * v_contact, axis=1) - out["G"]).max())
    out["lateral_max"] = float(np.abs(np.sum(lat * v_contact, axis=1)).max())
    u = rng.uniform(-20.0, 20.0, 10)
    zd = t.S @ t.v
    # rim speeds from the kinematics of the rigid base (not from B̄): e_iᵀ (contact velocity)
    rim = np.sum(e * np.column_stack((zd[0] - zd[2] * b, zd[1] + zd[2] * a)), axis=1)
    out["power_dev"] = float(abs(t.v @ (t.B @ u) - u[:N_WHEELS] @ rim - u[N_WHEELS:] @ zd[N_BASE:]))
    # (1)-(2) with the multipliers: [M̄ Aᵀ; A 0] [z̈; -λ] = [B̄u - C̄ż - ḡ; 0] (Ȧ = 0: A is constant
    # in base-frame velocity coordinates)
    h = t.Cv + t.g  # Sᵀ (C̄ż + ḡ)
    nle = pin.nonLinearEffects(model.pin_model, model.pin_model.createData(), t.q, zd)
    r = t.A.shape[0]
    kkt = np.zeros((9 + r, 9 + r))
    kkt[:9, :9] = t.M_bar
    kkt[:9, 9:] = t.A.T
    kkt[9:, :9] = t.A
    rhs = np.concatenate((t.B_bar @ u - nle, np.zeros(r)))
    zdd = np.linalg.solve(kkt, rhs)[:9]
    vdot = np.linalg.solve(t.M, t.B @ u - h)
    out["kkt_dev"] = float(np.abs(t.S @ vdot - zdd).max() / max(np.abs(zdd).max(), 1e-300))
    return out


# ------------------------------------------------------------------------------ emulator
def _window(d: RunData, t0: float, t1: float) -> RunData:
    """The cycles with t0 ≤ t < t1 (s) of a run (cycle and truth arrays sliced alike)."""
    m = (d.t >= t0) & (d.t < t1)
    if not m.any():
        raise PlotError(f"{d.scenario or 'run'}: no cycles in [{t0:g}, {t1:g}) s")
    return replace(d, cycle={k: v[m] for k, v in d.cycle.items()},
                   truth={k: v[m] for k, v in d.truth.items()},
                   base_des=None if d.base_des is None else d.base_des[m],
                   derived={})  # (the parent's cache holds whole-run arrays)


def _true_twist_b(d: RunData) -> np.ndarray:
    """(K, 3) true base twist in the base frame (vx_b, vy_b m/s, ω rad/s): central differences
    of the truth pose."""
    pose = d.truth["base_xytheta"]
    v = np.gradient(pose, d.period_s, axis=0)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return np.column_stack((c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]))


def motion_metrics(d: RunData, wheel_positions_m: np.ndarray,
                   steering_rad: np.ndarray) -> dict[str, float]:
    """How the emulator's true base motion agrees with the model's S(φ) (truth required).

    ``lateral_max`` (m/s): max over cycles and wheels of the lateral contact velocity A ξ̇ of
    the true base twist; ``rim_max`` (m/s): max rim speed e_iᵀ v_contact of the same twist;
    ``path_dev`` (m): for an ICR set, the drift of the world point the body's ICR occupies
    (p + R c_b, fixed if the base turns about c); for a translation, the largest distance of the
    base origin from the line through its start along S; ``yaw`` (rad): largest heading change;
    ``travel`` (m): largest displacement of the base origin from its start; ``slip_max``: largest
    |wheel_slip| of the truth (m/s, rim minus ground speed at the wheel centre).
    """
    if not d.has_truth:
        raise PlotError(f"steering metrics: the log of {d.scenario or 'this run'} has no ground truth")
    ss = steering_set(wheel_positions_m, steering_rad)
    tw = _true_twist_b(d)
    a_full = constraint_matrix(wheel_positions_m, ss.steering_rad)
    G, s_base = rolling_basis(wheel_positions_m, ss.steering_rad)
    lateral = tw @ a_full.T
    rim = tw @ input_matrix_bar(wheel_positions_m, ss.steering_rad)[:N_BASE, :N_WHEELS]
    pose = d.truth["base_xytheta"]
    p, th = pose[:, :2], pose[:, 2]
    if ss.icr_b is not None:
        cx, cy = ss.icr_b
        cw = p + np.column_stack((np.cos(th) * cx - np.sin(th) * cy, np.sin(th) * cx + np.cos(th) * cy))
        path = float(np.linalg.norm(cw - cw[0], axis=1).max())
    else:
        c0, s0 = math.cos(th[0]), math.sin(th[0])
        dirw = np.array([c0 * s_base[0, 0] - s0 * s_base[1, 0], s0 * s_base[0, 0] + c0 * s_base[1, 0]])
        dirw /= np.linalg.norm(dirw)
        dp = p - p[0]
        path = float(np.abs(dp[:, 0] * -dirw[1] + dp[:, 1] * dirw[0]).max())
    return {"lateral_max": float(np.abs(lateral).max()), "rim_max": float(np.abs(rim).max()),
            "path_dev": path, "yaw": float(np.abs(th - th[0]).max()),
            "travel": float(np.linalg.norm(p - p[0], axis=1).max()),
            "slip_max": float(np.abs(d.truth["wheel_slip"]).max()), "G_min": float(np.abs(G).min())}


# ------------------------------------------------------------------------------ allocation
def wheel_distribution(g: np.ndarray, q_w: np.ndarray, tau_xi: np.ndarray) -> np.ndarray:
    """The wheel forces (K, 4) N of least ½ fᵀ diag(q_w) f that give the platform force τ_ξ.

    In B = SᵀB̄ the wheels enter only through one row, gᵀ f (g (4,) = rim speed per unit
    feasible twist, :func:`rover_hil.model.rolling_basis`), so every optimum of (15)-(25)
    without an active wheel bound has f = Q_w⁻¹ g τ_ξ / (gᵀ Q_w⁻¹ g). ``q_w`` (K, 4) the wheel
    entries of diag(Q_u), ``tau_xi`` (K,) N (per unit feasible twist).
    """
    w = np.asarray(g, float)[None, :] / np.asarray(q_w, float)
    return w * (np.asarray(tau_xi, float) / np.sum(w * np.asarray(g, float)[None, :], axis=1))[:, None]


def allocation_metrics(d: RunData, cfg: RoverConfig, wheel_positions_m: np.ndarray,
                       wheel_radius_m: float) -> dict[str, float]:
    """The QP's wheel forces of a run against the model's S(φ) and the chosen Q_u.

    ``resultant_dev`` (N): max |gᵀ f - (τ_R + τ_N)_ξ| (the wheels' resultant along S equals the
    platform entry of the QP's generalised force, eqs. 23-24); ``dist_dev`` (N): max |f -
    :func:`wheel_distribution`| over the ``dist_cycles`` cycles without an active wheel bound and
    |τ_ξ| ≥ :data:`F_MIN_N`; ``equal_dev`` (N): the same against an equal split (what a
    distribution that ignored g would give); ``f_max`` (N): largest |f|; ``tau_xi_max`` (N).
    """
    phi = np.asarray(cfg.controller.steering_rad, float)
    G, _ = rolling_basis(wheel_positions_m, phi)
    g = G[:, 0]
    f = d.cycle["u"][:, :N_WHEELS]
    tau_xi = f @ g
    res = np.abs(tau_xi - (d.cycle["tau_R"][:, 0] + d.cycle["tau_N"][:, 0]))
    rim = d.cycle["wheel_vel"] * wheel_radius_m
    q_w = np.stack([input_weights(cfg.controller.allocation, r)[:N_WHEELS] for r in rim])
    lo, hi = d.cycle["u_min"][:, :N_WHEELS], d.cycle["u_max"][:, :N_WHEELS]
    free = ~np.any((f <= lo + 1e-6) | (f >= hi - 1e-6), axis=1) & (np.abs(tau_xi) >= F_MIN_N)
    out = {"resultant_dev": float(res.max()), "f_max": float(np.abs(f).max()),
           "tau_xi_max": float(np.abs(tau_xi).max()), "dist_cycles": int(free.sum()),
           "dist_dev": math.nan, "equal_dev": math.nan}
    if free.any():
        fs = wheel_distribution(g, q_w[free], tau_xi[free])
        eq = np.repeat((tau_xi[free] / g.sum())[:, None], N_WHEELS, axis=1)
        out["dist_dev"] = float(np.abs(f[free] - fs).max())
        out["equal_dev"] = float(np.abs(f[free] - eq).max())
    return out


def _terms_at(model: RoverModel, d: RunData, k: int, steering_rad: np.ndarray) -> tuple[ModelTerms, RoverEstimate]:
    """Model terms and estimate at logged cycle ``k``: the daemon's own odometry rule
    (:class:`rover_hil.daemon.estimator.OdometryEstimator`, zero time step) on the logged wheel
    speeds and arm state, at the logged base pose."""
    odo = OdometryEstimator(model.wheel_positions_m, model.wheel_radius_m, d.cycle["base_xytheta"][k])
    est = odo.update(q_arm_rad=d.cycle["q_arm"][k], dq_arm_rad_s=d.cycle["dq_arm"][k],
                     steer_rad=steering_rad, wheel_omega_rad_s=d.cycle["wheel_vel"][k], dt_s=0.0)
    t = update_model(model, model.create_state(), base_xytheta=est.base_xytheta,
                     twist_base_b=est.twist_base_b, q_arm=est.q_arm_rad, dq_arm=est.dq_arm_rad_s,
                     steering_rad=steering_rad)
    return t, est


def one_cycle_check(d: RunData, cfg: RoverConfig, model: RoverModel,
                    k: int | None = None) -> dict[str, Any]:
    """One cycle of the whole-body QP against an independent least-squares solution.

    At logged cycle ``k`` (default: the one with the largest wheel resultant along S), the
    controller (built as the daemon builds it: null-space target = the first logged arm pose,
    TCP setpoint = the logged one with the anchored start orientation) solves (15)-(25); the same
    cost, ½‖√Q_u x‖² + ½‖√Q_R (G_R x - F_imp)‖² + ½‖√Q_N (G_N x - N τ_N,des)‖² with
    G_R = Λ J M⁻¹ B and G_N = (I - Jᵀ Λ J M⁻¹) B built here with numpy inverses, is solved as one
    stacked least-squares problem (numpy lstsq; no bound may be active at that cycle).

    Returns ``k``, ``t`` (s), ``u_dev`` (max |u_QP - u_LSQ|, N / Nm), ``u_log_dev`` (max |u_QP -
    logged u|: the recomputed cycle is the run's, up to the 6-decimal rounding of the logged
    state and the null-space target, which the daemon took one cycle before the first logged
    one), ``f_log_dev`` (the same for the wheel forces, N), ``bound_active`` (0/1), ``null_tcp_acc`` (|J M⁻¹ τ_N| / |J M⁻¹ τ|, m/s² per m/s²:
    the null-space torque does not accelerate the TCP), ``f_share`` (4,) the wheel forces'
    shares of Σ|f| and ``f`` (4,) the wheel forces (N).
    """
    phi = np.asarray(cfg.controller.steering_rad, float)
    G, _ = rolling_basis(model.wheel_positions_m, phi)
    if k is None:
        k = int(np.argmax(np.abs(d.cycle["u"][:, :N_WHEELS] @ G[:, 0])))
    _, quat0 = forward_tcp(model, d.cycle["base_xytheta"][0], d.cycle["q_arm"][0])
    setpoint = TcpSetpoint.from_quat(d.cycle["tcp_des_pos"][k], quat0)
    ctrl = make_controller(model, cfg.controller, q_arm0=d.cycle["q_arm"][0].copy())
    if not isinstance(ctrl, WholeBodyController):
        raise PlotError(f"one_cycle_check needs controller.mode 'whole_body', it is '{cfg.controller.mode}'")
    t, est = _terms_at(model, d, k, phi)
    res = ctrl.step(t, setpoint, est)
    alloc = cfg.controller.allocation
    q_u = input_weights(alloc, est.wheel_rim_speed_m_s)
    q_r = np.asarray(alloc.q_r, float)
    q_n = q_n_weights(alloc.q_n, t.n)
    m_inv = np.linalg.inv(t.M)
    lam = np.linalg.inv(t.J @ m_inv @ t.J.T)
    T = lam @ t.J @ m_inv
    N = np.eye(t.n) - t.J.T @ T
    tau_des = np.zeros(t.n)
    tau_des[t.n - N_ARM:] = (cfg.controller.nullspace.stiffness_nm_rad * (d.cycle["q_arm"][0] - est.q_arm_rad)
                             - cfg.controller.nullspace.damping_nms_rad * est.dq_arm_rad_s)
    a = np.vstack((np.diag(np.sqrt(q_u)), np.sqrt(q_r)[:, None] * (T @ t.B),
                   np.sqrt(q_n)[:, None] * (N @ t.B)))
    b = np.concatenate((np.zeros(10), np.sqrt(q_r) * res.F_imp, np.sqrt(q_n) * (N @ tau_des)))
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    u_lsq = x + t.g_u
    f = res.u[:N_WHEELS]
    return {"k": k, "t": float(d.t[k]), "u_dev": float(np.abs(res.u - u_lsq).max()),
            "u_log_dev": float(np.abs(res.u - d.cycle["u"][k]).max()),
            "f_log_dev": float(np.abs(f - d.cycle["u"][k, :N_WHEELS]).max()),
            "bound_active": int(bool(np.any(res.active))),
            "null_tcp_acc": float(np.linalg.norm(t.J @ m_inv @ res.tau_N)
                                  / max(np.linalg.norm(t.J @ m_inv @ (res.tau_R + res.tau_N)), 1e-300)),
            "f_share": np.abs(f) / max(float(np.abs(f).sum()), 1e-300), "f": f.copy()}


# ------------------------------------------------------------------------------ evaluation
def _scenario_and_config(name: str, sc: Scenario | None = None) -> tuple[Scenario, RoverConfig]:
    """The scenario (``sc``, else loaded by ``name``) and the config a run of it used."""
    sc = load_scenario(name) if sc is None else sc
    return sc, sc.apply(load_config(default_config_path("sim.yaml")))


def _push_start(sc: Scenario) -> float:
    """Start (s) of the first base push of a steering scenario."""
    starts = [w.t_s[0] for w in sc.wrenches if w.body == "base"]
    if not starts:
        raise PlotError(f"scenario '{sc.name}' has no base push (wrenches on 'base')")
    return min(starts)


def evaluate_steering(runs: Mapping[str, RunData],
                      scenarios: Mapping[str, Scenario] | None = None) -> ExperimentResult:
    """Issue 16: non-parallel static steering sets, scenario name -> run (with ground truth).

    ``scenarios``: the scenario each run was made from where it is not the shipped file of that
    name (e.g. a shortened copy); the regulation window ends where its first base push starts.

    Per set: the model (rank A, n, |A S|, S against the ICR / diagonal, KKT consistency), the
    emulator's true motion against S (lateral contact speed, ICR drift or line deviation), the
    controller (TCP regulation before the push: settling and error; the push: base travel and
    TCP deviation, :func:`rover_hil.experiments.run.push_metrics`) and the QP's wheel forces
    (resultant, distribution per Q_u, one cycle against least squares).
    """
    header = ["set", "φ [rad]", "rank A / n", "S_base", "max |A S|", "KKT dev [-]",
              "max lateral / max rim speed [-]", "ICR drift or line dev. [mm]", "TCP error before push [mm]",
              "settle to 5 mm [s]", "base travel [m]", "max TCP dev. in push [mm]",
              "max |f − f*(Q_u)| [N]", "max |f| [N]", "QP − LSQ one cycle [N]"]
    rows: list[list[str]] = []
    rel: list[Relation] = []
    notes: list[str] = []
    for name, d in runs.items():
        sc, cfg = _scenario_and_config(name, (scenarios or {}).get(name))
        model = RoverModel.from_config(cfg)
        phi = np.asarray(cfg.controller.steering_rad, float)
        mm = model_metrics(model, phi, np.asarray(sc.initial.q_arm_rad, float))
        t_push = _push_start(sc)
        reg, push = _window(d, 0.0, t_push), _window(d, t_push, float(d.t[-1]) + 1.0)
        mo = motion_metrics(d, model.wheel_positions_m, phi)
        tm = tcp_metrics(reg)
        pm = push_metrics(push)
        am = allocation_metrics(d, cfg, model.wheel_positions_m, model.wheel_radius_m)
        oc = one_cycle_check(d, cfg, model)
        icr = mm["icr_b"]
        kind = (f"ICR ({icr[0]:.2f}, {icr[1]:.2f}) m" if icr is not None else "translation")
        rows.append([f"{name}: {kind}", ", ".join(f"{p:.4f}" for p in phi), f"{mm['rank_A']} / {mm['n']}",
                     "(" + ", ".join(f"{s:.4f}" for s in mm["S_base"]) + ")", f"{mm['AS_max']:.1e}",
                     f"{mm['kkt_dev']:.1e}", _f(mo["lateral_max"] / mo["rim_max"], 4),
                     _f(mo["path_dev"] * 1e3, 2), _f(tm["ss_err"] * 1e3, 2), _f(tm["settle_5mm"], 2),
                     _f(mo["travel"], 3), _f(pm["tcp_dev_max"] * 1e3, 1), f"{am['dist_dev']:.1e}",
                     _f(am["f_max"], 2), f"{oc['u_dev']:.1e}"])
        rel += [
            Relation(f"{name}: rank A = 2, n = 7, A S = 0 (≤ {AS_TOL:g}), S_base along the "
                     + ("rotation about the ICR" if icr is not None else "diagonal translation"),
                     bool(mm["rank_A"] == 2 and mm["n"] == 7 and mm["AS_max"] <= AS_TOL
                          and mm["S_dev"] <= 1e-12),
                     f"rank {mm['rank_A']}, n {mm['n']}, |A S| {mm['AS_max']:.1e}, "
                     f"1 − |Sᵀs| {mm['S_dev']:.1e}"),
            Relation(f"{name}: reduced dynamics (5) = constrained (1)-(2); null-space torque does not "
                     "accelerate the TCP (W = M)",
                     bool(mm["kkt_dev"] <= DYN_TOL and oc["null_tcp_acc"] <= 1e-6),
                     f"KKT {mm['kkt_dev']:.1e}, |J M⁻¹ τ_N| / |J M⁻¹ τ| of the controller's τ_N in the run "
                     f"{oc['null_tcp_acc']:.1e}"),
            Relation(f"{name}: the emulator's base moves along S (lateral contact speed ≤ "
                     f"{LATERAL_TOL:.0%} of the rim speed, path ≤ {PATH_TOL_M * 1e3:.0f} mm off"
                     + (")" if icr is not None else f", yaw ≤ {YAW_TOL_RAD} rad)"),
                     bool(mo["lateral_max"] <= LATERAL_TOL * mo["rim_max"] and mo["path_dev"] <= PATH_TOL_M
                          and (icr is not None or mo["yaw"] <= YAW_TOL_RAD)),
                     f"lateral {mo['lateral_max'] * 1e3:.2f} mm/s of {mo['rim_max']:.3f} m/s, path "
                     f"{mo['path_dev'] * 1e3:.2f} mm, yaw {mo['yaw']:.4f} rad"),
            Relation(f"{name}: TCP regulation settles to 5 mm; error before the push < "
                     f"{TCP_SS_TOL_M * 1e3:.0f} mm",
                     bool(not math.isnan(tm["settle_5mm"]) and tm["ss_err"] < TCP_SS_TOL_M),
                     f"{tm['settle_5mm']:.2f} s after the ramp, {tm['ss_err'] * 1e3:.2f} mm"),
            Relation(f"{name}: the push moves the base (≥ {PUSH_MIN_M} m) while the TCP stays "
                     f"(< {PUSH_TCP_TOL_M * 1e3:.0f} mm)",
                     bool(mo["travel"] >= PUSH_MIN_M and pm["tcp_dev_max"] < PUSH_TCP_TOL_M),
                     f"base {mo['travel']:.3f} m, yaw {mo['yaw']:.3f} rad, TCP {pm['tcp_dev_max'] * 1e3:.1f} mm"),
            Relation(f"{name}: wheel resultant along S = platform force of the QP; forces distributed "
                     f"as Q_u says (f ∝ Q_u⁻¹ g); one cycle = least squares (≤ {LSQ_TOL:g})",
                     bool(am["resultant_dev"] <= LOG_TOL and am["dist_cycles"] > 0
                          and am["dist_dev"] <= LOG_TOL and oc["u_dev"] <= LSQ_TOL
                          and not oc["bound_active"]),
                     f"resultant {am['resultant_dev']:.1e} N, distribution {am['dist_dev']:.1e} N "
                     f"over {am['dist_cycles']} cycles (equal split would be {am['equal_dev']:.2f} N off), "
                     f"QP − LSQ {oc['u_dev']:.1e} at t = {oc['t']:.2f} s"),
        ]
        if mo["slip_max"] > 0.002:
            notes.append(f"{name}: the truth's wheel slip (rim minus ground speed at the wheel "
                         f"centre) reaches {mo['slip_max'] * 1e3:.1f} mm/s; see docs/steering.md.")
    return ExperimentResult(STEERING_EXPERIMENT, "Static steering sets beyond parallel wheels (issue 16)",
                            header, rows, rel, notes=notes)
