"""The paper's experiments (Sec. III) end to end: ``rover-hil experiments [--out DIR]``.

Each shipped scenario runs through the real chain (daemon ↔ python-can ``virtual`` buses ↔
pybullet emulator, lock-step, :func:`rover_hil.sim.inproc.run_inprocess`) into one MCAP log that also
holds the emulator's ground truth (``/rover/<id>/sim/truth``). The numbers are then measured from
the logs only (:func:`rover_hil.experiments.plots.load_run`), compared with the relation the paper reports,
and written to ``DIR/results.md`` with the figures in ``DIR/figures``.

Layers: :func:`run_scenario` does I/O (runs, writes a log); the metric functions
(``energy_j``, ``wheel_metrics``, ...) are pure maths on arrays; the ``evaluate_*`` functions turn
:class:`RunData` into an :class:`ExperimentResult` (values + PASS/FAIL relations);
:func:`results_markdown` formats; :func:`run_all` wires it together.

The comparison "what the QP buys" runs the same scenarios with the plain baseline
(:mod:`rover_hil.experiments.baseline`: Jᵀ F_imp + N τ_N,des mapped by B⁺ and clipped), swapped into the daemon
after it built its own controller.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rover_hil.config.rover import default_config_path, load_config
from rover_hil.config.scenario import load_scenario
from rover_hil.daemon.session import open_recorder
from rover_hil.errors import ControlError, StartupError
from rover_hil.experiments.baseline import make_plain_controller
from rover_hil.experiments.plots import (
    PlotError,
    RunData,
    load_run,
    plot_run,
    whole_body_torques,
)
from rover_hil.fileio import write_text_atomic
from rover_hil.replay.truth_record import TRUTH_DIGITS, truth_sink
from rover_hil.sim.inproc import run_inprocess

__all__ = [
    "CONTROLLERS", "EXPERIMENTS", "ExperimentResult", "Relation", "energy_j", "evaluate_platform_push",
    "evaluate_qr_sweep", "evaluate_tcp_regulation", "evaluate_torque_limit",
    "evaluate_wheel_distribution", "interaction_phases", "platform_force_error", "limit_metrics", "limit_phase_metrics",
    "movement_windows", "power_norm_w2",
    "push_metrics", "qr_metrics", "results_markdown", "tcp_metrics", "wheel_metrics",
    "RunProgress", "planned_runs", "run_all", "run_scenario", "settle_time_s", "slip_stats",
]

log = logging.getLogger(__name__)

#: controller variants of :func:`run_scenario`.
CONTROLLERS = ("qp", "plain")
#: experiment name -> scenarios it needs (QP controller), in run order.
EXPERIMENTS: dict[str, tuple[str, ...]] = {
    "wheel-distribution": ("wheel-distribution-power", "wheel-distribution-force"),
    "qr-sweep": ("qr-sweep-0.1", "qr-sweep-1", "qr-sweep-1000"),
    "qr-sweep-gentle": ("qr-sweep-gentle-0.1", "qr-sweep-gentle-1", "qr-sweep-gentle-1000"),
    "tcp-regulation": ("tcp-regulation",),
    "platform-push": ("platform-push",),
    "torque-limit": ("torque-limit", "torque-limit-paper-weights"),
    "steering": ("steer-icr-side", "steer-diagonal"),  # (rover_hil.experiments.steering)
}
#: diagnostic variants: experiment -> (scenario, extra config overrides), runs that are no
#: shipped scenario (none at present: every number of results.md is from a scenario with a golden
#: log in logs/).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {}
#: Q_R sweeps: experiment -> Q_R,x of each of its scenarios (same order as EXPERIMENTS).
QR_SWEEPS: dict[str, tuple[float, ...]] = {"qr-sweep": (0.1, 1.0, 1000.0),
                                           "qr-sweep-gentle": (0.1, 1.0, 1000.0)}
#: scenarios also run with the plain baseline.
BASELINE_SCENARIOS = ("wheel-distribution-power", "tcp-regulation", "platform-push", "torque-limit")

GOAL_TOL_M = 0.01  # platform goal reached: |x - x_des| below this, m
TCP_SS_TOL_M = 0.005  # tcp-regulation steady-state error bound, m
J_ZERO_ABS = 0.05  # √J_R, √J_N "≈ 0": below this (√(Q) N, √(Q) Nm)
PUSH_TCP_TOL_M = 0.05  # platform-push: max TCP deviation, m
#: config overrides of every experiment run (lock-step: wait for the emulator, never time out on a
#: loaded machine's scheduling)
LOCKSTEP_OVERRIDES: dict[str, Any] = {"loop.receive_timeout_ms": 1000.0,
                                      "safety.heartbeat_timeout_ms": 2000}
STARTUP_ATTEMPTS = 3  # run_scenario: fresh starts when the enable sequence times out
LIMIT_TOL_NM = 1e-6  # torque-limit: |u_2| <= 5 Nm + this
DIVERGED_TCP_M = 0.1  # torque-limit: the TCP error (truth) past which a run is reported as run away, m


# ------------------------------------------------------------------------------ value types
@dataclass(frozen=True)
class Relation:
    """One checked claim: ``text`` (the paper's expected relation), ``passed``, ``detail``
    (the measured numbers it was decided on)."""

    text: str
    passed: bool
    detail: str = ""


@dataclass
class ExperimentResult:
    """Measured numbers of one experiment.

    ``table``: column header + rows (strings, units in the header); ``relations``: checked
    claims; ``figures``: PNG paths; ``logs``: MCAP paths; ``notes``: free text (deviations).
    """

    name: str
    title: str
    header: list[str]
    rows: list[list[str]]
    relations: list[Relation]
    figures: list[Path] = field(default_factory=list)
    logs: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """Whether every checked relation holds (True when there are none)."""
        return all(r.passed for r in self.relations)


# ------------------------------------------------------------------------------ pure metrics
def energy_j(torque_nm: np.ndarray, omega_rad_s: np.ndarray, dt_s: float, *,
             absolute: bool = True) -> float:
    """E = Σ_k Σ_i |τ_i ω_i| dt (J); ``absolute=False``: the signed Σ τ_i ω_i dt (recuperation
    counted). Shapes (K, W) each (W wheels), dt_s the sample period, s."""
    p = np.asarray(torque_nm, float) * np.asarray(omega_rad_s, float)
    return float((np.abs(p) if absolute else p).sum() * dt_s)


def power_norm_w2(torque_nm: np.ndarray, omega_rad_s: np.ndarray) -> np.ndarray:
    """The power-based norm ½ fᵀ diag(v²) f per sample (W²): with f_i v_i = τ_i ω_i the wheel
    power, it is ½ Σ_i (τ_i ω_i)². Shapes (K, W) -> (K,)."""
    p = np.asarray(torque_nm, float) * np.asarray(omega_rad_s, float)
    return 0.5 * np.sum(p * p, axis=1)


def slip_stats(slip_m_s: np.ndarray) -> tuple[float, float]:
    """(peak |slip|, RMS slip) in m/s over all samples and the given wheels; shape (K,) or (K, W)."""
    s = np.abs(np.asarray(slip_m_s, float))
    if s.size == 0:
        return 0.0, 0.0
    return float(s.max()), float(np.sqrt(np.mean(s * s)))


def settle_time_s(t_s: np.ndarray, err: np.ndarray, tol: float, t_from_s: float) -> float:
    """Time after ``t_from_s`` from which |err| stays below ``tol`` to the end (s); NaN if never.

    t_s (K,) s ascending, err (K,) (any unit, same as tol)."""
    t = np.asarray(t_s, float)
    e = np.abs(np.asarray(err, float))
    idx = np.nonzero(t >= t_from_s)[0]
    if idx.size == 0:
        return math.nan
    bad = idx[e[idx] >= tol]
    if bad.size == 0:
        return 0.0
    last = bad[-1]
    if last + 1 >= len(t):
        return math.nan
    return float(t[last + 1] - t_from_s)


def movement_windows(t_s: np.ndarray, x_des: np.ndarray, eps: float = 1e-9
                     ) -> list[tuple[float, float, float]]:
    """Rapid movements of a setpoint: (ramp start s, ramp end s, window end s) per movement; the
    window of a movement ends where the next one starts (or at the end). t_s, x_des (K,)."""
    t = np.asarray(t_s, float)
    moving = np.abs(np.diff(np.asarray(x_des, float))) > eps
    out: list[tuple[float, float, float]] = []
    k = 0
    starts: list[tuple[int, int]] = []
    while k < len(moving):
        if moving[k]:
            j = k
            while j < len(moving) and moving[j]:
                j += 1
            starts.append((k, j))
            k = j
        else:
            k += 1
    for i, (a, b) in enumerate(starts):
        end = t[starts[i + 1][0]] if i + 1 < len(starts) else t[-1]
        out.append((float(t[a]), float(t[min(b, len(t) - 1)]), float(end)))
    return out


def _mask(t: np.ndarray, a: float, b: float) -> np.ndarray:
    return (t >= a) & (t < b)


def _f(x: float, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{x:.{nd}f}"


def _active(d: RunData, j: int, rel: float = 1e-6) -> np.ndarray:
    u, lo, hi = d.cycle["u"][:, j], d.cycle["u_min"][:, j], d.cycle["u_max"][:, j]
    tol = rel * (1.0 + np.abs(hi - lo))
    return (u <= lo + tol) | (u >= hi - tol)


def _need_truth(d: RunData, what: str) -> None:
    if not d.has_truth:
        raise PlotError(f"{what}: the log of {d.scenario or 'this run'} has no ground truth "
                        "topic /rover/<id>/sim/truth (run it with the emulator's truth recorded)")


# ------------------------------------------------------------------------------ per experiment
def wheel_metrics(d: RunData, t_from_s: float = 0.0) -> dict[str, float]:
    """Wheel-distribution numbers of one platform run (truth where it applies); the front share
    of Σ|f| is averaged over the cycles from ``t_from_s`` (s) on that push with |Σf| > 5 N."""
    _need_truth(d, "wheel metrics")
    t, dt = d.t, d.period_s
    tr = d.truth
    peak, rms = slip_stats(tr["wheel_slip"][:, 2:4])
    peak_f, _ = slip_stats(tr["wheel_slip"][:, 0:2])
    x_des = d.base_des[:, 0] if d.base_des is not None else np.zeros_like(t)
    ex = tr["base_xytheta"][:, 0] - x_des
    f = d.cycle["u"][:, :4]
    push = (np.abs(f.sum(axis=1)) > 5.0) & (t >= t_from_s)
    front = np.abs(f[:, :2]).sum(axis=1)
    total = np.abs(f).sum(axis=1)
    share = float(np.mean(front[push] / total[push])) if push.any() else math.nan
    dF = d.cycle["F_imp"][:, 0] - d.cycle["F"][:, 0]
    return {
        "rear_slip_peak": peak, "rear_slip_rms": rms, "front_slip_peak": peak_f,
        "energy": energy_j(tr["wheel_torque"], tr["wheel_omega"], dt),
        "energy_signed": energy_j(tr["wheel_torque"], tr["wheel_omega"], dt, absolute=False),
        "power_norm_mean": float(np.mean(power_norm_w2(tr["wheel_torque"], tr["wheel_omega"]))),
        "track_max": float(np.max(np.abs(ex))), "track_rms": float(np.sqrt(np.mean(ex * ex))),
        "front_share": share, "force_err_rms": float(np.sqrt(np.mean(dF * dF))),
        "force_err_max": float(np.max(np.abs(dF))),
        "front_force_max": float(np.max(np.abs(f[:, :2]))),
    }


def _phase_split(d: RunData) -> float:
    """Start of the steep phase (s): the second-to-last ramp group starts after the gentle one.
    Taken as the start of the first ramp shorter than 0.5 s (NaN if none)."""
    if d.base_des is None:
        return math.nan
    for a, b, _ in movement_windows(d.t, d.base_des[:, 0]):
        if b - a < 0.5:
            return a
    return math.nan


def evaluate_wheel_distribution(power: RunData, force: RunData,
                                plain: RunData | None = None) -> ExperimentResult:
    """Fig. 3: force- vs power-optimal Q_u on the rear low-friction patch."""
    t_steep = _phase_split(power)
    t0 = 0.0 if math.isnan(t_steep) else t_steep
    mp, mf = wheel_metrics(power, t0), wheel_metrics(force, t0)
    runs = [("power-optimal (QP)", mp), ("force-optimal (QP)", mf)]
    mb = None
    if plain is not None:
        mb = wheel_metrics(plain, t0)
        runs.append(("plain Jᵀ, equal split, clipped", mb))
    header = ["run", "rear slip peak [m/s]", "rear slip RMS [m/s]", "front slip peak [m/s]",
              "E = ∫Σ|τω|dt [J]", "∫Στω dt [J]", "mean ½fᵀQ_u^v f [W²]", "base error max [m]",
              "base error RMS [m]", "front share of Σ|f|, steep phase [-]", "RMS F_imp,x−F_x [N]"]
    rows = [[name, _f(m["rear_slip_peak"]), _f(m["rear_slip_rms"], 3), _f(m["front_slip_peak"]),
             _f(m["energy"], 1), _f(m["energy_signed"], 1), _f(m["power_norm_mean"], 1),
             _f(m["track_max"], 3), _f(m["track_rms"], 3), _f(m["front_share"], 3),
             _f(m["force_err_rms"], 1)] for name, m in runs]
    gentle = power.t < (t_steep if not math.isnan(t_steep) else power.t[-1] + 1)
    n = min(len(power.t), len(force.t))
    g = gentle[:n]
    du = np.abs(power.cycle["u"][:n, :4] - force.cycle["u"][:n, :4])[g]
    du_max = float(du.max()) if du.size else math.nan
    peak_gentle = float(np.abs(force.cycle["u"][:n, :4][g]).max()) if g.any() else math.nan
    rel = [
        Relation("no slip (gentle phase): near-identical wheel forces, max |f_power − f_force| "
                 "≤ 10 % of the peak force",
                 bool(du_max <= 0.1 * peak_gentle + 1.0),
                 f"max diff {du_max:.1f} N, peak {peak_gentle:.1f} N (t < {t_steep:.2f} s)"),
        Relation("rear wheels spin (steep phase): power-optimal moves force to the front wheels "
                 "(front share higher)",
                 mp["front_share"] > mf["front_share"],
                 f"{mp['front_share']:.3f} vs {mf['front_share']:.3f}"),
        Relation("power-optimal: less rear slip (peak)", mp["rear_slip_peak"] < mf["rear_slip_peak"],
                 f"{mp['rear_slip_peak']:.2f} vs {mf['rear_slip_peak']:.2f} m/s"),
        Relation("power-optimal keeps the resultant: RMS F_imp,x − F_x ≤ 5 N",
                 mp["force_err_rms"] <= 5.0, f"{mp['force_err_rms']:.2f} N"),
        Relation("power-optimal uses less energy", mp["energy"] < mf["energy"],
                 f"{mp['energy']:.1f} J vs {mf['energy']:.1f} J"),
    ]
    if mb is not None:
        rel.append(Relation("what the QP buys: the plain equal split uses more energy than "
                            "power-optimal", mb["energy"] > mp["energy"],
                            f"{mb['energy']:.1f} J vs {mp['energy']:.1f} J"))
    return ExperimentResult("wheel-distribution", "Wheel force distribution (paper Fig. 3)",
                            header, rows, rel)


def qr_metrics(d: RunData) -> dict[str, Any]:
    """qr-sweep numbers: max force error, energy per movement, time to goal per movement."""
    _need_truth(d, "qr-sweep metrics")
    t, dt, tr = d.t, d.period_s, d.truth
    x_des = d.base_des[:, 0] if d.base_des is not None else np.zeros_like(t)
    wins = movement_windows(t, x_des)
    e_mov, t_goal = [], []
    err = d.cycle["base_xytheta"][:, 0] - x_des  # the controller's own (odometry) view
    err_true = tr["base_xytheta"][:, 0] - x_des
    for a, b, end in wins:
        m = _mask(t, a, end) if end > a else t >= a
        e_mov.append(energy_j(tr["wheel_torque"][m], tr["wheel_omega"][m], dt))
        mm = _mask(t, b, end + 1e-9)
        ok = np.nonzero(np.abs(err[mm]) < GOAL_TOL_M)[0]
        t_goal.append(float(t[mm][ok[0]] - b) if ok.size else math.nan)
    dF = d.cycle["F_imp"][:, 0] - d.cycle["F"][:, 0]
    peak, rms = slip_stats(tr["wheel_slip"])
    s_pred = platform_force_error(d)
    free = ~np.any(np.stack([_active(d, j) for j in range(4)], axis=1), axis=1)
    k = int(np.argmax(np.abs(dF)))
    rim = d.cycle["wheel_vel"] * (d.wheel_radius_m or math.nan)
    return {"force_err_max": float(np.max(np.abs(dF))),
            "F_imp_max": float(np.max(np.abs(d.cycle["F_imp"][:, 0]))),
            "rim_speed_max": float(np.max(np.abs(rim))),
            "F_imp_at_err_max": float(d.cycle["F_imp"][k, 0]),
            "err_frac_at_max": float(dF[k] / d.cycle["F_imp"][k, 0]) if d.cycle["F_imp"][k, 0] else math.nan,
            "closed_form_dev": float(np.max(np.abs(dF + s_pred[:, 0])[free])) if free.any() else math.nan, "energy": energy_j(tr["wheel_torque"], tr["wheel_omega"], dt),
            "energy_per_move": float(np.mean(e_mov)) if e_mov else math.nan, "moves": len(wins),
            "t_goal_max": float(np.max(t_goal)) if t_goal else math.nan, "t_goal": t_goal,
            "slip_peak": peak, "slip_rms": rms, "final_err": float(abs(err[-1])),
            "final_err_true": float(abs(err_true[-1]))}


def platform_force_error(d: RunData) -> np.ndarray:
    """The force error s = B̃ f* − F̃_imp (K, 3) [N, N, Nm] the unbounded QP (26)-(27) gives at
    each logged cycle: f* = (Q̃_u + B̃ᵀQ̃_R B̃)⁻¹ B̃ᵀ Q̃_R F̃_imp with Q̃_u = diag(v_i² + ε) from the
    logged wheel speeds (v_i = r ω_i, m/s) and Q̃_R, ε from the log's config; B̃ (3, 4) the base
    rows of B̄ at the logged steering of the first cycle (static steering, the paper's assumption).
    Equal to the logged F_imp − F on every cycle where no wheel bound is active; per wheel and
    axis it scales as 1/(1 + Q_R Σ 1/v_i²): slow wheels make force errors expensive."""
    from rover_hil.config.rover import AllocationConfig
    from rover_hil.control.allocator import input_weights
    from rover_hil.experiments.plots import log_model
    from rover_hil.model import update_model

    model = log_model(d)
    alloc = AllocationConfig.model_validate(d.config["controller"]["allocation"])
    q_r = np.asarray(alloc.q_r_platform, dtype=float)
    c = d.cycle
    steer = c["steer"][0] if np.isfinite(c["steer"][0]).all() else np.zeros(4)
    tm = update_model(model, model.create_state(), base_xytheta=np.zeros(3), twist_base_b=np.zeros(3),
                      q_arm=c["q_arm"][0], dq_arm=np.zeros(6), steering_rad=steer)
    B = np.array(tm.B_bar[:3, :4])
    F_t = c["F_imp"][:, [0, 1, 5]]
    v = c["wheel_vel"] * model.wheel_radius_m
    out = np.zeros((len(d.t), 3))
    for k in range(len(d.t)):
        q_u = input_weights(alloc, v[k])[:4]  # the controller's own diag(Q_u) of the wheels
        P = np.diag(q_u) + B.T @ (q_r[:, None] * B)
        f = np.linalg.solve(P, B.T @ (q_r * F_t[k]))
        out[k] = B @ f - F_t[k]
    return out


def evaluate_qr_sweep(runs: dict[float, RunData], name: str = "qr-sweep") -> ExperimentResult:
    """Figs. 4-5: power-optimal Q_u, Q_R(x) swept. ``runs``: Q_R,x -> run; ``name``: the
    experiment ('qr-sweep': 0.3 m steps in 0.15 s; 'qr-sweep-gentle': in 0.4 s)."""
    qs = sorted(runs)
    ms = {q: qr_metrics(runs[q]) for q in qs}
    header = ["Q_R,x", "max F_imp,x − F_x [N]", "F_imp,x there [N]", "max |F_imp,x| [N]",
              "max rim speed [m/s]", "max |s − s_closed form|, no bound active [N]",
              "energy per rapid movement [J]", "total energy [J]",
              "time to goal (odometry, max over movements) [s]", "final error, truth [m]",
              "slip peak [m/s]", "slip RMS [m/s]"]
    rows = [[f"{q:g}", _f(m["force_err_max"], 1), _f(m["F_imp_at_err_max"], 1), _f(m["F_imp_max"], 1),
             _f(m["rim_speed_max"]), _f(m["closed_form_dev"], 2), _f(m["energy_per_move"], 2),
             _f(m["energy"], 1), _f(m["t_goal_max"], 2), _f(m["final_err_true"], 3),
             _f(m["slip_peak"]), _f(m["slip_rms"], 3)] for q, m in ms.items()]
    e = [ms[q]["energy_per_move"] for q in qs]
    rel = [Relation("energy per rapid movement falls as Q_R falls",
                    all(e[i] < e[i + 1] for i in range(len(e) - 1)),
                    ", ".join(f"Q_R={q:g}: {ms[q]['energy_per_move']:.2f} J" for q in qs))]
    if len(qs) >= 2:
        saved = {q: ms[qs[-1]]["energy_per_move"] - ms[q]["energy_per_move"] for q in qs[:-1]}
        rel.append(Relation(f"energy saved per movement vs Q_R={qs[-1]:g} is positive (paper: ≈1 J "
                            "at Q_R=1, up to 4 J at 0.1)", all(v > 0 for v in saved.values()),
                            ", ".join(f"Q_R={q:g}: {v:.2f} J" for q, v in saved.items())))
        rel.append(Relation("lower Q_R allows a larger force error (paper: up to 20 N)",
                            ms[qs[0]]["force_err_max"] > ms[qs[-1]]["force_err_max"],
                            ", ".join(f"{q:g}: {ms[q]['force_err_max']:.1f} N" for q in qs)))
    rel.append(Relation(f"the goal is still reached (odometry |x − x_des| < {GOAL_TOL_M * 100:.0f} cm "
                        "after every movement)",
                        all(not math.isnan(ms[q]["t_goal_max"]) for q in qs),
                        ", ".join(f"{q:g}: {ms[q]['t_goal_max']:.2f} s" for q in qs)))
    rel.append(Relation("the force error is the QP's own trade-off (26)-(27): s = B̃f* − F̃_imp of "
                        "the unbounded QP at the logged wheel speeds, within 2 N where no wheel "
                        "bound is active",
                        all(ms[q]["closed_form_dev"] <= 2.0 for q in qs),
                        ", ".join(f"{q:g}: {ms[q]['closed_form_dev']:.2f} N" for q in qs)))
    title = ("Q_R sweep, power-optimal (paper Figs. 4–5)" if name == "qr-sweep" else
             "Q_R sweep, gentle steps (0.3 m in 0.4 s), power-optimal (paper Figs. 4–5)")
    return ExperimentResult(name, title, header, rows, rel)


def _arm(a: np.ndarray) -> np.ndarray:
    return a[:, a.shape[1] - 6:]


def tcp_metrics(d: RunData) -> dict[str, float]:
    """TCP step response numbers (truth TCP where present, else the estimate)."""
    t = d.t
    p = d.truth["tcp_pos"] if d.has_truth else d.cycle["tcp_pos"]
    pd = d.cycle["tcp_des_pos"]
    err = np.linalg.norm(p - pd, axis=1)
    step = pd[-1, 0] - pd[0, 0]
    moving = np.nonzero(np.abs(np.diff(pd[:, 0])) > 1e-12)[0]
    t_end = float(t[moving[-1] + 1]) if moving.size else 0.0
    x = p[:, 0] - p[0, 0]
    over = float((np.max(x) - step) / step * 100.0) if abs(step) > 1e-9 else math.nan
    last = t >= t[-1] - 1.0
    no_lim = ~np.any(np.stack([_active(d, j) for j in range(10)], axis=1), axis=1)
    sjr = np.sqrt(np.maximum(d.cycle["J_R"], 0.0))
    sjn = np.sqrt(np.maximum(d.cycle["J_N"], 0.0))
    base = d.truth["base_xytheta"][:, 0] if d.has_truth else d.cycle["base_xytheta"][:, 0]
    return {
        "step": float(step), "overshoot_pct": over,
        "settle_5mm": settle_time_s(t, err, 0.005, t_end),
        "ss_err": float(np.mean(err[last])), "err_max": float(np.max(err)),
        "tau_R_max": float(np.max(np.abs(_arm(d.cycle["tau_R"])))),
        "tau_N_max": float(np.max(np.abs(_arm(d.cycle["tau_N"])))),
        "F_imp_max": float(np.max(np.linalg.norm(d.cycle["F_imp"], axis=1))),
        "sqrtJR_free": float(np.max(sjr[no_lim])) if no_lim.any() else math.nan,
        "sqrtJN_free": float(np.max(sjn[no_lim])) if no_lim.any() else math.nan,
        "limited_cycles": int(np.sum(~no_lim)), "base_travel": float(base[-1] - base[0]),
        "t_ramp_end": t_end,
    }


def evaluate_tcp_regulation(d: RunData, plain: RunData | None = None) -> ExperimentResult:
    """Fig. 6: TCP step response with the paper's gains."""
    m = tcp_metrics(d)
    header = ["run", "step [m]", "overshoot [%]", "settling to 5 mm after the ramp [s]",
              "steady-state error (last 1 s) [mm]", "max |τ_R| arm [Nm]", "max |τ_N| arm [Nm]",
              "max √J_R, no bound active", "max √J_N, no bound active", "cycles with a bound active",
              "base travel [m]"]

    def row(name: str, m: dict[str, float]) -> list[str]:
        return [name, _f(m["step"], 3), _f(m["overshoot_pct"], 1), _f(m["settle_5mm"], 2),
                _f(m["ss_err"] * 1e3, 2), _f(m["tau_R_max"], 2), _f(m["tau_N_max"], 2),
                f"{m['sqrtJR_free']:.2e}", f"{m['sqrtJN_free']:.2e}", str(m["limited_cycles"]),
                _f(m["base_travel"], 3)]

    rows = [row("QP", m)]
    rel = [
        Relation("the TCP reaches the goal: settles to 5 mm", not math.isnan(m["settle_5mm"]),
                 f"{m['settle_5mm']:.2f} s after the ramp end at {m['t_ramp_end']:.2f} s"),
        Relation(f"steady-state error < {TCP_SS_TOL_M * 1e3:.0f} mm", m["ss_err"] < TCP_SS_TOL_M,
                 f"{m['ss_err'] * 1e3:.2f} mm"),
        Relation(f"√J_R ≈ 0 and √J_N ≈ 0 (< {J_ZERO_ABS:g}) while no limit is active (the Q_u "
                 "term keeps them from being exactly 0)",
                 bool(m["sqrtJR_free"] < J_ZERO_ABS and m["sqrtJN_free"] < J_ZERO_ABS),
                 f"√J_R {m['sqrtJR_free']:.2e} (max |F_imp| {m['F_imp_max']:.1f}), "
                 f"√J_N {m['sqrtJN_free']:.2e} (max |τ_R| {m['tau_R_max']:.1f})"),
    ]
    if plain is not None:
        mb = tcp_metrics(plain)
        rows.append(row("plain Jᵀ, clipped", mb))
    return ExperimentResult("tcp-regulation", "TCP regulation (paper Fig. 6)", header, rows, rel)


def push_metrics(d: RunData) -> dict[str, float]:
    """platform-push: base displacement (truth), TCP deviation (truth), arm joint speeds."""
    _need_truth(d, "platform-push metrics")
    base = d.truth["base_xytheta"][:, 0] - d.truth["base_xytheta"][0, 0]
    err = np.linalg.norm(d.truth["tcp_pos"] - d.cycle["tcp_des_pos"], axis=1)
    return {"base_max": float(np.max(base)), "base_min": float(np.min(base)),
            "base_final": float(base[-1]), "tcp_dev_max": float(np.max(err)),
            "tcp_dev_final": float(err[-1]), "dq_max": float(np.max(np.abs(d.cycle["dq_arm"]))),
            "ext_max": float(np.max(np.abs(d.truth["ext_wrench"][:, 0])))}


def push_phase_metrics(d: RunData, t0: float, t1: float) -> dict[str, float]:
    """platform-push numbers of one interaction phase [t0, t1) s (truth): base displacement from
    the start of the run (max, min, at the phase's end) [m]; TCP deviation (max, at the end) [m]."""
    _need_truth(d, "platform-push phase metrics")
    sel = _mask(d.t, t0, t1)
    base = d.truth["base_xytheta"][:, 0] - d.truth["base_xytheta"][0, 0]
    err = np.linalg.norm(d.truth["tcp_pos"] - d.cycle["tcp_des_pos"], axis=1)
    idx = np.nonzero(sel)[0]
    return {"t0": t0, "t1": t1, "base_max": float(np.max(base[sel])), "base_min": float(np.min(base[sel])),
            "base_end": float(base[idx[-1]]), "tcp_dev_max": float(np.max(err[sel])),
            "tcp_dev_end": float(err[idx[-1]])}


def evaluate_platform_push(d: RunData, plain: RunData | None = None) -> ExperimentResult:
    """Fig. 7: a user pushes the base, then pulls it back; the TCP stays. Phases from the truth's
    external force (:func:`interaction_phases`)."""
    m = push_metrics(d)
    header = ["run", "phase", "window [s]", "max base displacement [m]", "min base displacement [m]",
              "base at the phase's end [m]", "max TCP deviation [mm]", "TCP deviation at the end [mm]",
              "max |q̇_arm| [rad/s]", "max |F_ext,x| [N]"]

    def row(name: str, m: dict[str, float], run: RunData = d) -> list[str]:
        return [name, "whole run", f"{run.t[0]:.2f}–{run.t[-1]:.2f}", _f(m["base_max"], 3), _f(m["base_min"], 3),
                _f(m["base_final"], 3), _f(m["tcp_dev_max"] * 1e3, 1), _f(m["tcp_dev_final"] * 1e3, 1),
                _f(m["dq_max"], 2), _f(m["ext_max"], 1)]

    rows = [row("QP", m)]
    # the base rolls on after a push ends: phase 1 runs from the push to the pull, phase 2 from the
    # pull to the end of the run (the force's own windows are interaction_phases')
    force = {name: (a, b) for name, a, b in interaction_phases(d)}
    end = float(d.t[-1]) + d.period_s
    phases: dict[str, dict[str, float]] = {}
    if "push" in force:
        phases["push"] = push_phase_metrics(d, force["push"][0], force["pull"][0] if "pull" in force else end)
    if "pull" in force:
        phases["pull"] = push_phase_metrics(d, force["pull"][0], end)
    for name, p in phases.items():
        rows.append(["QP", name, f"{p['t0']:.2f}–{p['t1']:.2f}", _f(p["base_max"], 3), _f(p["base_min"], 3),
                     _f(p["base_end"], 3), _f(p["tcp_dev_max"] * 1e3, 1), _f(p["tcp_dev_end"] * 1e3, 1), "", ""])
    rel = [
        Relation("the base is displaced by about 0.5 m (0.3–0.8 m)", 0.3 <= m["base_max"] <= 0.8,
                 f"{m['base_max']:.3f} m"),
        Relation(f"the TCP stays: max deviation < {PUSH_TCP_TOL_M * 1e3:.0f} mm",
                 m["tcp_dev_max"] < PUSH_TCP_TOL_M, f"{m['tcp_dev_max'] * 1e3:.1f} mm"),
    ]
    push, pull = phases.get("push"), phases.get("pull")
    if push is not None:
        rel.append(Relation(f"phase 1 (push, until the pull): the base gives way (≥ 0.3 m) while the "
                            f"TCP stays (< {PUSH_TCP_TOL_M * 1e3:.0f} mm)",
                            push["base_max"] >= 0.3 and push["tcp_dev_max"] < PUSH_TCP_TOL_M,
                            f"base {push['base_max']:.3f} m, TCP {push['tcp_dev_max'] * 1e3:.1f} mm"))
    if push is not None and pull is not None:
        rel.append(Relation("phase 2 (pull, to the end): the base comes back (at the end less than "
                            "a quarter of its push displacement from the start) while the TCP stays "
                            f"(< {PUSH_TCP_TOL_M * 1e3:.0f} mm) and ends on its setpoint (< 5 mm)",
                            abs(pull["base_end"]) < 0.25 * push["base_max"]
                            and pull["tcp_dev_max"] < PUSH_TCP_TOL_M and pull["tcp_dev_end"] < 0.005,
                            f"base {pull['base_end']:.3f} m of {push['base_max']:.3f} m, TCP max "
                            f"{pull['tcp_dev_max'] * 1e3:.1f} mm, at the end {pull['tcp_dev_end'] * 1e3:.1f} mm"))
    if plain is not None:
        mb = push_metrics(plain)
        rows.append(row("plain Jᵀ, clipped", mb, plain))
    return ExperimentResult("platform-push", "Platform push in the null space (paper Fig. 7)",
                            header, rows, rel)


def limit_metrics(d: RunData, joint_u: int = 5) -> dict[str, float]:
    """torque-limit numbers over the whole run: bound on u[joint_u], J_R/J_N while it is active,
    convergence (TCP error from the truth where present)."""
    t = d.t
    act = _active(d, joint_u)
    u = d.cycle["u"][:, joint_u]
    bound = float(np.min(d.cycle["u_max"][:, joint_u]))
    sjr = np.sqrt(np.maximum(d.cycle["J_R"], 0.0))
    sjn = np.sqrt(np.maximum(d.cycle["J_N"], 0.0))
    p = d.truth["tcp_pos"] if d.has_truth else d.cycle["tcp_pos"]
    err = np.linalg.norm(p - d.cycle["tcp_des_pos"], axis=1)
    last = t >= t[-1] - 0.5
    dtn = _arm(d.cycle["tau_N"]) - _arm(d.cycle["tau_N_des"])
    over = np.nonzero(err > DIVERGED_TCP_M)[0]
    return {"u2_max": float(np.max(np.abs(u))), "bound": bound, "active_cycles": int(act.sum()),
            "active_s": float(act.sum() * d.period_s),
            "sqrtJR_active": float(np.max(sjr[act])) if act.any() else math.nan,
            "sqrtJN_active": float(np.max(sjn[act])) if act.any() else math.nan,
            "sqrtJR_max": float(np.max(sjr)), "tau_N_dev_max": float(np.max(np.abs(dtn))),
            "F_imp_max": float(np.max(np.linalg.norm(d.cycle["F_imp"][:, :3], axis=1))),
            "tcp_err_max": float(np.max(err)), "tcp_err_final": float(np.mean(err[last])),
            "t_diverged": float(t[over[0]]) if over.size else math.nan,
            "safe_cycles": int(np.sum(~np.isfinite(d.cycle["J_R"])))}


def interaction_phases(d: RunData) -> list[tuple[str, float, float]]:
    """The phases of the paper's Fig. 8 from the truth's external force at the TCP (W x): 'push'
    (F_ext,x > 0), 'pull' (F_ext,x < 0) and 'after' (from the end of the last one to the end of
    the run), each (name, start s, end s); a phase the run does not have is left out."""
    _need_truth(d, "torque-limit phases")
    t, fx = d.t, d.truth["ext_wrench"][:, 0]
    out: list[tuple[str, float, float]] = []
    for name, sel in (("push", fx > 1e-9), ("pull", fx < -1e-9)):
        idx = np.nonzero(sel)[0]
        if idx.size:
            out.append((name, float(t[idx[0]]), float(t[min(idx[-1] + 1, len(t) - 1)])))
    end = max((b for _n, _a, b in out), default=float(t[0]))
    if end < t[-1]:
        out.append(("after", end, float(t[-1]) + d.period_s))
    return out


def _intervals(sel: np.ndarray) -> int:
    """Number of separate runs of True in ``sel`` (K,)."""
    s = np.asarray(sel, dtype=bool).astype(int)
    return int(np.sum(np.diff(np.concatenate([[0], s])) == 1))


def _rot_err_rad(q_wxyz: np.ndarray, qd_wxyz: np.ndarray) -> np.ndarray:
    """Angle (K,) rad between two orientations given as unit quaternions (K, 4) (w, x, y, z)."""
    dot = np.abs(np.sum(q_wxyz * qd_wxyz, axis=1))
    n = np.linalg.norm(q_wxyz, axis=1) * np.linalg.norm(qd_wxyz, axis=1)
    return 2.0 * np.arccos(np.clip(dot / np.where(n > 0, n, 1.0), 0.0, 1.0))


#: names of the actuator entries of u (for the tables)
_U_NAMES = ("f_fl", "f_fr", "f_rl", "f_rr", "u_1", "u_2", "u_3", "u_4", "u_5", "u_6")


def limit_phase_metrics(d: RunData, t0: float, t1: float, joint: int = 1) -> dict[str, Any]:
    """Fig. 8 numbers of one interaction phase [t0, t1) s.

    For the limited arm joint ``joint`` (0-based; u index 4 + joint) and its neighbour
    ``joint + 1`` (unconstrained), torques in Nm (reduced coordinates,
    :func:`rover_hil.experiments.plots.whole_body_torques`):

    bound active time (s) and number of separate intervals; max |J_jᵀF_imp| (the projected
    impedance torque); while active, max |τ_R,j − J_jᵀF_imp| (how far the range-space torque is
    from its reference) and the wrench error max ‖δf‖ (N), ‖δm‖ (Nm) with δF = F − F_imp; over
    the phase, the other bounds that were active (``other_active``: "u_5 0.93 s; ..."),
    max |τ_N − N τ_N,des| of both joints (the null space giving way), max √J_R, √J_N,
    the energy the wrench error fed in, ∫ẋᵀδf dt and ∫ωᵀδm dt (J, TCP twist from the logged
    estimate), the max TCP position error (truth, m), orientation error (rad) and base
    displacement (truth, m).
    """
    _need_truth(d, "torque-limit phase metrics")
    wb = whole_body_torques(d)
    t, c = d.t, d.cycle
    sel = _mask(t, t0, t1)
    n = wb["tau_imp"].shape[1]
    r, r3 = n - 6 + joint, n - 6 + min(joint + 1, 5)
    act = _active(d, 4 + joint) & sel
    dF = c["F"] - c["F_imp"]
    tw = wb["twist"]
    dev_R = np.abs(c["tau_R"][:, r] - wb["tau_imp"][:, r])
    dev_N = np.abs(c["tau_N"] - wb["N_tau_des"])
    sjr = np.sqrt(np.maximum(c["J_R"], 0.0))
    sjn = np.sqrt(np.maximum(c["J_N"], 0.0))
    p = d.truth["tcp_pos"]
    err = np.linalg.norm(p - c["tcp_des_pos"], axis=1)
    rot = _rot_err_rad(c["tcp_quat"], c["tcp_des_quat"])
    base = np.abs(d.truth["base_xytheta"][:, 0] - d.truth["base_xytheta"][0, 0])

    def mx(a: np.ndarray, m: np.ndarray) -> float:
        return float(np.nanmax(a[m])) if m.any() else math.nan

    others = {j: float(np.sum(_active(d, j) & sel) * d.period_s) for j in range(10) if j != 4 + joint}
    return {
        "other_active": "; ".join(f"{_U_NAMES[j]} {v:.2f} s" for j, v in others.items() if v > 0)
        or "none",
        "t0": t0, "t1": t1, "active_s": float(act.sum() * d.period_s), "active_n": _intervals(act),
        "tau_imp_max": mx(np.abs(wb["tau_imp"][:, r]), sel),
        "tau_imp_max_active": mx(np.abs(wb["tau_imp"][:, r]), act),
        "range_dev_active": mx(dev_R, act),
        "null_dev": mx(dev_N[:, r], sel), "null_dev_next": mx(dev_N[:, r3], sel),
        "tau_imp_next_max": mx(np.abs(wb["tau_imp"][:, r3]), sel),
        "df_active": mx(np.linalg.norm(dF[:, :3], axis=1), act),
        "dm_active": mx(np.linalg.norm(dF[:, 3:], axis=1), act),
        "sqrtJR_max": mx(sjr, sel), "sqrtJN_max": mx(sjn, sel), "sqrtJR_active": mx(sjr, act),
        "E_trans": float(np.sum(np.sum(tw[:, :3] * dF[:, :3], axis=1)[sel]) * d.period_s),
        "E_rot": float(np.sum(np.sum(tw[:, 3:] * dF[:, 3:], axis=1)[sel]) * d.period_s),
        "tcp_err_max": mx(err, sel), "rot_err_max": mx(rot, sel), "base_max": mx(base, sel),
    }


def evaluate_torque_limit(d: RunData, plain: RunData | None = None,
                          final_mode: str | None = None, *, paper: RunData | None = None,
                          paper_final_mode: str | None = None) -> ExperimentResult:
    """Fig. 8: joint 2 bounded to 5 Nm while a user pushes (phase 1) and pulls (phase 2) the TCP.

    ``d``: the scenario ``torque-limit`` (Q_R = diag(1, 1, 1, 36, 36, 36), the stiffness-
    consistent weights); ``paper``: ``torque-limit-paper-weights`` (the paper's Q_R = I), both
    evaluated phase by phase as the paper describes them; ``plain``: the clipped baseline.
    """
    runs = [("QP, Q_R = diag(1,1,1,36,36,36)", d, final_mode)]
    if paper is not None:
        runs.append(("QP, paper's Q_R = I", paper, paper_final_mode))
    header = ["run", "phase", "window [s]", "bound active [s] (intervals)", "max |J₂ᵀF_imp| [Nm]",
              "max |τ_R,2 − J₂ᵀF_imp|, active [Nm]", "max |τ_N,2 − (Nτ_N,des)₂| [Nm]",
              "max |τ_N,3 − (Nτ_N,des)₃| [Nm]", "max ‖δf‖, active [N]", "max ‖δm‖, active [Nm]",
              "max √J_R", "max √J_N", "∫ẋᵀδf dt [J]", "∫ωᵀδm dt [J]", "max TCP error, truth [mm]",
              "max TCP rotation error [rad]", "max base displacement, truth [m]",
              "other bounds active"]
    rows: list[list[str]] = []
    rel: list[Relation] = []
    for label, run, mode in runs:
        m = limit_metrics(run)
        ph = {name: limit_phase_metrics(run, a, b) for name, a, b in interaction_phases(run)}
        for name, pm in ph.items():
            rows.append([label, name, f"{pm['t0']:.2f}–{pm['t1']:.2f}",
                         f"{pm['active_s']:.2f} ({pm['active_n']})", _f(pm["tau_imp_max"], 2),
                         _f(pm["range_dev_active"], 2), _f(pm["null_dev"], 3),
                         _f(pm["null_dev_next"], 3), _f(pm["df_active"], 1), _f(pm["dm_active"], 2),
                         _f(pm["sqrtJR_max"], 2), _f(pm["sqrtJN_max"], 2), _f(pm["E_trans"], 2),
                         _f(pm["E_rot"], 2), _f(pm["tcp_err_max"] * 1e3, 1), _f(pm["rot_err_max"], 2),
                         _f(pm["base_max"], 3), str(pm["other_active"])])
        p1, p2 = ph.get("push"), ph.get("pull")
        tag = f"[{label}] "
        rel.append(Relation(tag + "|u_2| ≤ 5 Nm throughout", m["u2_max"] <= m["bound"] + LIMIT_TOL_NM,
                            f"{m['u2_max']:.4f} Nm ≤ {m['bound']:.2f} Nm"))
        if p1 is not None:
            rel.append(Relation(tag + "phase 1 (push): the bound becomes active", p1["active_s"] > 0,
                                f"{p1['active_s']:.2f} s in {p1['active_n']} interval(s)"))
            kept = p1["active_s"] > 0 and p1["range_dev_active"] <= 0.2 * p1["tau_imp_max_active"]
            rel.append(Relation(
                tag + "phase 1: the null space gives way and the range-space torque stays close to "
                "its reference: max |τ_R,2 − J₂ᵀF_imp| ≤ 20 % of max |J₂ᵀF_imp| while active",
                bool(kept), f"{_f(p1['range_dev_active'])} Nm of {_f(p1['tau_imp_max_active'])} Nm; "
                f"null-space deviation of joint 2 {_f(p1['null_dev'], 3)} Nm"))
            rel.append(Relation(
                tag + "phase 1: joint 3 (unconstrained) shows a null-space deviation: max |τ_N,3 − "
                "(Nτ_N,des)₃| ≥ 10 % of max |J₃ᵀF_imp|",
                bool(p1["null_dev_next"] >= 0.1 * p1["tau_imp_next_max"]),
                f"{_f(p1['null_dev_next'], 3)} Nm vs {_f(p1['tau_imp_next_max'])} Nm"))
        if p2 is not None:
            rel.append(Relation(tag + "phase 2 (pull): the bound becomes active (paper: twice)",
                                p2["active_s"] > 0,
                                f"{p2['active_s']:.2f} s in {p2['active_n']} interval(s)"))
            rel.append(Relation(
                tag + "phase 2: the range-space error rises while the bound is active (max √J_R "
                "over the pull's cycles at the joint-2 bound > 1; ≈ 0 while no bound is active)",
                bool(p2["active_s"] > 0 and p2["sqrtJR_active"] > 1.0),
                (f"{_f(p2['sqrtJR_active'])} at the bound" if p2["active_s"] > 0 else
                 "the joint-2 bound is not reached in the pull")
                + f"; max √J_R in the pull {_f(p2['sqrtJR_max'])}, other bounds active: {p2['other_active']}"))
        rel.append(Relation(
            tag + "stays stable and converges after the interaction: TCP error (truth) < 10 mm in "
            "the last 0.5 s", m["tcp_err_final"] < 0.01,
            f"{m['tcp_err_final'] * 1e3:.1f} mm; TCP error first > {DIVERGED_TCP_M * 1e3:.0f} mm: "
            + (f"{m['t_diverged']:.2f} s" if not math.isnan(m["t_diverged"]) else "never")
            + (f"; run ended in mode {mode}" if mode else "")))
    if plain is not None:
        mq, mb = limit_metrics(d), limit_metrics(plain)
        rel.append(Relation("what the QP buys: with plain clipping the range-space wrench error "
                            "while limited is larger", bool(mb["sqrtJR_active"] > mq["sqrtJR_active"]),
                            f"max √J_R plain {mb['sqrtJR_active']:.2f} vs QP {mq['sqrtJR_active']:.2f}"))
        rows.append(["plain Jᵀ, clipped", "whole run", f"{plain.t[0]:.2f}–{plain.t[-1]:.2f}",
                     f"{mb['active_s']:.2f}", "", "", "", "", "", "", _f(mb["sqrtJR_max"], 2), "",
                     "", "", _f(mb["tcp_err_max"] * 1e3, 1), "", "", ""])
    return ExperimentResult("torque-limit", "Torque limit on joint 2 (paper Fig. 8)", header, rows, rel)


# ------------------------------------------------------------------------------ running
def _plain(qp_controller: Any) -> Any:
    """The daemon's controller factory for the plain baseline (same gains, no QP)."""
    return make_plain_controller(qp_controller)


def run_scenario(name: str, log_path: str | Path, *, controller: str = "qp",
                 duration_s: float | None = None, scenario: Any | None = None,
                 config_path: str | Path | None = None,
                 progress: Callable[[int], None] | None = None,
                 truth_digits: int | None = TRUTH_DIGITS) -> Any:
    """Run one scenario in-process (lock-step) into ``log_path`` (MCAP with the ground truth).

    ``controller``: 'qp' (the daemon's own) or 'plain' (:mod:`rover_hil.experiments.baseline`);
    ``scenario``: a :class:`rover_hil.config.scenario.Scenario` to use instead of loading ``name``
    (e.g. a shortened copy); ``progress(k)``: called after every control cycle ``k`` (from 1; a
    start-up retried from scratch counts from 1 again); ``truth_digits``: decimals the truth's
    floats keep (default that of the golden logs, so a fresh run's numbers equal a golden's; None:
    full precision). Returns the daemon's run summary. The emulated drives' master-
    heartbeat watchdog is off: the run is lock-step (physics only advances on SYNC), so a wall-clock
    stall of a loaded machine must not end an experiment in a quick stop. For the same reason
    the daemon waits up to 1 s for a cycle's TPDOs and 2 s for drive heartbeats
    (:data:`LOCKSTEP_OVERRIDES`): a complete snapshot arrives as soon as the emulator answered, so
    this only matters on a loaded machine, where a 3 ms deadline made cycles use stale
    feedback, which made runs irreproducible and could end them in ``safe``.
    """
    if controller not in CONTROLLERS:

        raise ControlError(f"controller {controller!r} invalid; valid: {list(CONTROLLERS)}")
    base = load_config(Path(config_path) if config_path else default_config_path("sim.yaml"))
    sc = scenario if scenario is not None else load_scenario(name)
    cfg = sc.apply(base).with_overrides(LOCKSTEP_OVERRIDES)
    p = Path(log_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.exists():
        p.unlink()
    for attempt in range(1, STARTUP_ATTEMPTS + 1):
        rec = open_recorder(cfg, p, sc, "fast", base.source_yaml)
        record_truth = truth_sink(rec, cfg.rover_id, cfg.rate_hz, digits=truth_digits)
        try:
            run = run_inprocess(cfg, sc, duration_s=duration_s, recorder=rec, truth_sink=record_truth,
                                controller_factory=_plain if controller == "plain" else None,
                                watchdog="off", progress=progress)
            break
        except StartupError as err:  # the enable sequence is bounded in wall time; a loaded
            if attempt == STARTUP_ATTEMPTS:  # machine can miss it: start the run afresh
                raise
            log.warning("%s: start-up failed (%s), attempt %d of %d", name, err, attempt,
                        STARTUP_ATTEMPTS)
        finally:
            rec.close()
    log.info("%s (%s): %d cycles, final mode %s -> %s", name, controller, run.summary.cycles,
             run.summary.final_mode, p)
    return run.summary


def _cell(x: str) -> str:
    return x.replace("|", "\\|")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(map(_cell, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(_cell, r)) + " |" for r in rows]
    return "\n".join(lines)


def results_markdown(results: Sequence[ExperimentResult], *, figures_rel: Path | None = None,
                     preamble: str = "") -> str:
    """``results.md``: one section per experiment with its table, relations and figures."""
    out = ["# Results: the paper's experiments through the real chain", ""]
    if preamble:
        out += [preamble, ""]
    n_pass = sum(r.passed for r in results)
    out += [f"{n_pass} of {len(results)} experiments pass all their relations.", ""]
    for r in results:
        out += [f"## {r.title} — `{r.name}`", "", _table(r.header, r.rows), "",
                "| expected relation | measured | result |", "|---|---|---|"]
        out += [f"| {_cell(x.text)} | {_cell(x.detail)} | {'PASS' if x.passed else '**FAIL**'} |"
                for x in r.relations]
        out.append("")
        for note in r.notes:
            out += [note, ""]
        for fig in r.figures:
            rel = (figures_rel / fig.name) if figures_rel is not None else fig
            out += [f"![{fig.stem}]({rel.as_posix()})", ""]
    return "\n".join(out)


class RunProgress:
    """What :func:`run_all` says while it works (the CLI draws its progress bar from it); every
    method does nothing here, a subclass overrides what it shows."""

    def planned(self, runs: int, cycles: int) -> None:
        """Before the first run: ``runs`` runs of ``cycles`` control cycles in all."""

    def run_started(self, label: str, index: int, cycles: int, *, reused: bool) -> None:
        """Run ``index`` (from 1) ``label`` of ``cycles`` cycles starts; ``reused``: its log is
        evaluated as it is (``reuse_logs``), it does not run."""

    def cycle(self, k: int) -> None:
        """Cycle ``k`` (from 1) of the current run is done."""


#: one run of :func:`run_all`: (scenario, controller, variant of :data:`VARIANTS` or None)
PlannedRun = tuple[str, str, str | None]


def planned_runs(names: Sequence[str], baseline: bool) -> list[PlannedRun]:
    """The runs :func:`run_all` makes for the experiments ``names``, in its order, each once."""
    plan: list[PlannedRun] = []
    for name in names:
        if name == "wheel-distribution":
            plan += [("wheel-distribution-power", "qp", None), ("wheel-distribution-force", "qp", None)]
            plan += [("wheel-distribution-power", "plain", None)] if baseline else []
        elif name in QR_SWEEPS or name == "steering":
            plan += [(sc, "qp", None) for sc in EXPERIMENTS[name]]
        elif name == "torque-limit":
            plan += [(sc, "qp", None) for sc in EXPERIMENTS[name]]
            plan += [(name, "plain", None)] if baseline else []
        elif name in VARIANTS:
            plan.append((VARIANTS[name][0], "qp", name))
        else:
            plan += [(name, "qp", None)] + ([(name, "plain", None)] if baseline else [])
    once: dict[tuple[str, str], PlannedRun] = {}
    for r in plan:
        once.setdefault((r[2] or r[0], r[1]), r)  # (the key run_all caches a run under)
    return list(once.values())


def run_all(out_dir: str | Path, *, duration_scale: float = 1.0, baseline: bool = True,
            logs_dir: str | Path | None = None, only: Sequence[str] | None = None,
            progress: RunProgress | None = None,
            reuse_logs: bool = False) -> list[ExperimentResult]:
    """Run every experiment (or ``only`` those names), write logs, figures and ``results.md``.

    Layout: ``out_dir/results.md``, ``out_dir/figures/*.png``, logs in ``logs_dir``
    (default ``out_dir/logs``). ``duration_scale`` multiplies each scenario's duration.
    ``reuse_logs``: evaluate logs already in ``logs_dir`` instead of running them again.
    ``progress``: told the plan (:func:`planned_runs`), each run and each cycle.
    """
    if duration_scale <= 0:
        raise PlotError(f"duration_scale must be > 0, got {duration_scale}")
    names = list(EXPERIMENTS) if only is None else list(only)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise PlotError(f"unknown experiment(s) {unknown}; valid: {list(EXPERIMENTS)}")
    out = Path(out_dir)
    figs = out / "figures"
    logs = Path(logs_dir) if logs_dir is not None else out / "logs"
    figs.mkdir(parents=True, exist_ok=True)
    runs: dict[tuple[str, str], RunData] = {}
    modes: dict[tuple[str, str], str] = {}
    log_paths: dict[tuple[str, str], Path] = {}
    hooks = progress if progress is not None else RunProgress()
    base_rate_hz = load_config(default_config_path("sim.yaml")).rate_hz
    started = [0]

    def scenario_of(sc_name: str, variant: str | None) -> Any:
        sc = load_scenario(sc_name)
        if variant is not None:
            ov = dict(sc.config_overrides)
            ov.update(VARIANTS[variant][1])
            sc = sc.model_copy(update={"config_overrides": ov})
        return sc

    def cycles_of(sc: Any) -> int:
        rate = float(sc.config_overrides.get("rate_hz", base_rate_hz))
        return int(round(sc.duration_s * duration_scale * rate))

    plan = planned_runs(names, baseline)
    hooks.planned(len(plan), sum(cycles_of(scenario_of(sc, v)) for sc, _c, v in plan))

    planned = {(v or sc, c) for sc, c, v in plan}

    def go(sc_name: str, ctrl: str, variant: str | None = None) -> RunData:
        key = (variant or sc_name, ctrl)
        if key not in planned:  # (the evaluation below and planned_runs must name the same runs)
            raise PlotError(f"run {key} is not in planned_runs(): add it there (the progress totals "
                            "are made from that plan)")
        if key not in runs:
            sc = scenario_of(sc_name, variant)
            p = logs / f"{key[0]}{'' if ctrl == 'qp' else '-plain'}.mcap"
            reused = reuse_logs and p.is_file()
            started[0] += 1
            hooks.run_started(f"{key[0]} ({ctrl})", started[0], cycles_of(sc), reused=reused)
            if not reused:
                run_scenario(sc_name, p, controller=ctrl, duration_s=sc.duration_s * duration_scale,
                             scenario=sc, progress=hooks.cycle)
            runs[key] = load_run(p)
            modes[key] = runs[key].final_mode
            log_paths[key] = p
        return runs[key]

    def fig(r: ExperimentResult, key: tuple[str, str], title: str) -> None:
        stem = key[0] + ("" if key[1] == "qp" else "-plain")
        r.figures += plot_run(runs[key], figs, stem=stem, title=title)
        r.logs.append(log_paths[key])

    def mode_note(r: ExperimentResult, keys: Sequence[tuple[str, str]]) -> None:
        for k in keys:
            if modes.get(k) != "running":
                r.notes.append(f"Note: the {k[0]} run ({k[1]}) ended in mode `{modes.get(k)}` "
                               "(see the log's /evt/safety topic).")

    for sc_name, ctrl, variant in plan:  # (all runs first, in plan order; the loop below reads them)
        go(sc_name, ctrl, variant)
    results: list[ExperimentResult] = []
    for name in names:
        plain = baseline
        if name == "wheel-distribution":
            p, f = go("wheel-distribution-power", "qp"), go("wheel-distribution-force", "qp")
            b = go("wheel-distribution-power", "plain") if plain else None
            r = evaluate_wheel_distribution(p, f, b)
            keys = [("wheel-distribution-power", "qp"), ("wheel-distribution-force", "qp")]
            keys += [("wheel-distribution-power", "plain")] if plain else []
        elif name in QR_SWEEPS:
            qr = {q: go(sc, "qp") for q, sc in zip(QR_SWEEPS[name], EXPERIMENTS[name], strict=True)}
            r = evaluate_qr_sweep(qr, name=name)
            keys = [(sc, "qp") for sc in EXPERIMENTS[name]]
        elif name == "steering":
            from rover_hil.experiments.steering import evaluate_steering  # (it imports this module)
            r = evaluate_steering({sc: go(sc, "qp") for sc in EXPERIMENTS[name]})
            keys = [(sc, "qp") for sc in EXPERIMENTS[name]]
        elif name in VARIANTS:
            d = go(VARIANTS[name][0], "qp", name)
            keys = [(name, "qp")]
            r = evaluate_torque_limit(d, None, final_mode=modes[(name, "qp")])
            r.name = name
            r.title = f"Diagnosis: {VARIANTS[name][0]} with {VARIANTS[name][1]}"
        elif name == "torque-limit":
            d, pw = go(name, "qp"), go("torque-limit-paper-weights", "qp")
            b = go(name, "plain") if plain else None
            keys = [(name, "qp"), ("torque-limit-paper-weights", "qp")]
            keys += [(name, "plain")] if plain else []
            r = evaluate_torque_limit(d, b, final_mode=modes[(name, "qp")], paper=pw,
                                      paper_final_mode=modes[("torque-limit-paper-weights", "qp")])
        else:
            d = go(name, "qp")
            b = go(name, "plain") if plain else None
            keys = [(name, "qp")] + ([(name, "plain")] if plain else [])
            if name == "tcp-regulation":
                r = evaluate_tcp_regulation(d, b)
            else:
                r = evaluate_platform_push(d, b)
        for k in keys:
            fig(r, k, f"{k[0]} ({'QP' if k[1] == 'qp' else 'plain baseline'})")
        mode_note(r, keys)
        if not r.passed:
            r.notes.append("Some relations fail: why, and what the diagnostic runs show, is in "
                           "[experiments.md](experiments.md#findings-what-the-runs-show-and-why-"
                           "some-relations-fail).")
        results.append(r)
    md = results_markdown(results, figures_rel=Path("figures"),
                          preamble=(f"Generated by `rover-hil experiments` (in-process, lock-step, "
                                    f"duration scale {duration_scale:g}). Numbers are measured from "
                                    "the MCAP logs; slip, energy and true poses from the emulator's "
                                    "ground truth. Method and differences from the LRU: "
                                    "[experiments.md](experiments.md)."))
    write_text_atomic(out / "results.md", md)
    return results
