"""Figures of a run log: the panels of the paper's Figs. 3-8 (``rover-hil plot LOG -o DIR``).

Reading (:func:`load_run`) turns a log into arrays (:class:`RunData`, I/O only); plotting
(:func:`plot_run`) draws PNGs from those arrays with matplotlib's Agg backend. The panels are
chosen by what the log holds: platform mode (base trajectory, wheel forces, planar wrench,
√J_R) or whole-body mode (TCP trajectory, arm torques and bounds, range/null-space torques,
√J_R and √J_N); wheel slip and the true base/TCP pose are drawn when the emulator's ground truth
(``/rover/<id>/sim/truth``) is in the log.

Ground truth alignment: the emulator counts every SYNC (also those of the enable sequence), the
daemon counts control cycles, so truth cycle = daemon cycle + a constant offset. The offset is
found from the data: the one at which the measured wheel speeds of the cycle records equal the
emulator's wheel speeds (they are the same numbers up to encoder quantisation).
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rover_hil.errors import RoverHilError
from rover_hil.fileio import write_bytes_atomic
from rover_hil.recorder.logtools import read_messages
from rover_hil.recorder.reading import LogError, open_log
from rover_hil.telemetry.schemas import TelemetryError, topic

__all__ = ["PlotError", "RunData", "limited_arm_joint", "load_run", "log_model", "plot_log", "plot_run",
           "truth_offset", "whole_body_torques"]

log = logging.getLogger(__name__)

#: cycle-record fields loaded as float arrays (name -> width).
CYCLE_FIELDS: dict[str, int] = {
    "t": 1, "q_arm": 6, "dq_arm": 6, "steer": 4, "wheel_vel": 4, "base_xytheta": 3, "tcp_pos": 3,
    "tcp_quat": 4, "tcp_des_pos": 3, "tcp_des_quat": 4, "F_imp": 6, "F": 6, "tau_N": 7,
    "tau_R": 7, "tau_N_des": 7, "u": 10, "u_min": 10, "u_max": 10, "J_u": 1, "J_R": 1, "J_N": 1,
}
TRUTH_FIELDS: dict[str, int] = {
    "base_xytheta": 3, "tcp_pos": 3, "wheel_omega": 4, "wheel_torque": 4, "wheel_force": 4,
    "wheel_slip": 4, "ext_wrench": 6,
}
WHEELS = ("fl", "fr", "rl", "rr")


class PlotError(RoverHilError):
    """A log cannot be plotted or analysed (missing topic, empty log). Names what is there."""


@dataclass
class RunData:
    """One run as arrays, indexed by daemon cycle (K cycles).

    ``cycle[name]``: (K,) or (K, w) arrays of the cycle record fields (units as in DESIGN.md §6:
    t s, positions m / rad, forces N, torques Nm, J_* in the cost's units). ``mode``: "platform"
    or "whole_body" (from the log's metadata; else guessed from ``base_des_xytheta``).
    ``base_des``: (K, 3) platform setpoint (x m, y m, θ rad) or None. ``truth[name]``: (K, w)
    emulator ground truth aligned to the cycles (W frame; wheel_slip m/s, wheel_force N,
    wheel_torque Nm, wheel_omega rad/s, ext_wrench [N; Nm]), or empty. ``period_s``: control
    period, s. ``meta``: the log's ``rover_hil`` metadata. ``final_mode``: the safety mode of
    the last cycle record ("running", "safe", ...). ``wheel_radius_m``: the wheel radius of the
    URDF attached to the log (m), or None without one. ``config``: the run's resolved config
    (the log's ``config`` metadata, parsed JSON; empty without one); ``urdf``: the URDF attached
    to the log (bytes) or None. ``derived``: terms computed from the run once and kept
    (:func:`whole_body_torques`).
    """

    cycle: dict[str, np.ndarray]
    mode: str
    period_s: float
    base_des: np.ndarray | None = None
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    truth_offset: int | None = None
    meta: dict[str, str] = field(default_factory=dict)
    scenario: str = ""
    final_mode: str = ""
    wheel_radius_m: float | None = None
    config: dict[str, Any] = field(default_factory=dict)
    urdf: bytes | None = None
    derived: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        """(K,) control time, s."""
        return self.cycle["t"]

    @property
    def has_truth(self) -> bool:
        """Whether the run has the emulator's ground truth (``truth`` not empty)."""
        return bool(self.truth)


def truth_offset(wheel_vel_rad_s: np.ndarray, truth_omega_rad_s: np.ndarray) -> int:
    """Index into the truth series of the first cycle record: argmin over lags of the mean
    |measured wheel speed - true wheel speed| (rad/s). Shapes (K, 4) and (L, 4), L >= K."""
    K, L = len(wheel_vel_rad_s), len(truth_omega_rad_s)
    if L < K or K == 0:
        raise PlotError(f"ground truth has {L} records for {K} cycles; cannot align")
    errs = [float(np.mean(np.abs(wheel_vel_rad_s - truth_omega_rad_s[lag:lag + K])))
            for lag in range(L - K + 1)]
    return int(np.argmin(errs))


def _stack(rows: list[dict[str, Any]], name: str, width: int) -> np.ndarray:
    a = np.array([r.get(name, [np.nan] * width if width > 1 else np.nan) for r in rows], dtype=float)
    return a.reshape(len(rows)) if width == 1 else a.reshape(len(rows), width)


def load_run(path: str | Path, rover_id: str | None = None) -> RunData:
    """Read a run log into :class:`RunData` (cycles in 'running' mode and all of them otherwise).

    The log is read through :mod:`rover_hil.recorder.reading` (bounded and checked; a truncated
    log up to its last complete record). Raises :class:`PlotError` if the log has no cycle topic
    (the message lists the topics found); :class:`rover_hil.recorder.reading.LogError` if it is
    no MCAP file, is corrupt (``DamagedLogError``) or its records are malformed.
    """
    p = Path(path)
    if not p.is_file():
        raise PlotError(f"log {p} does not exist")
    index = open_log(p, attachments=True)
    meta = dict(index.metadata.get("rover_hil", {}))
    topics = sorted(set(index.topics))
    rid = rover_id or meta.get("rover_id") or "lru"
    try:
        t_cycle, t_truth = topic(rid, "tlm", "cycle"), topic(rid, "sim", "truth")
    except TelemetryError as err:
        raise LogError(f"{p}: its rover_hil metadata's rover_id is unusable ({err})") from None
    cyc: list[dict[str, Any]] = []
    tru: list[dict[str, Any]] = []
    for name, _t, msg in read_messages(index, [t_cycle, t_truth]):
        (cyc if name == t_cycle else tru).append(msg)
    if not cyc:
        raise PlotError(f"log {p} has no messages on {t_cycle}; topics in the log: "
                        f"{topics or 'none found'}")
    try:
        d = _run_data(cyc, tru, meta)
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as err:
        raise LogError(f"{p}: the records on {t_cycle} or {t_truth} are malformed "
                       f"({type(err).__name__}: {str(err)[:80]}); is this a rover_hil log?") from None
    d.wheel_radius_m = _wheel_radius_m(index.attachments)
    d.urdf = _attached_urdf(index.attachments)
    try:
        d.config = json.loads(index.metadata.get("config", {}).get("resolved_json", "{}"))
    except ValueError:
        log.warning("%s: its config metadata is no JSON; whole-body torques not recomputable", p)
    return d


def _attached_urdf(attachments: dict[str, bytes]) -> bytes | None:
    """The first URDF attached to a log (by name), None without one."""
    return next((blob for name, blob in sorted(attachments.items()) if name.endswith(".urdf")), None)


def _wheel_radius_m(attachments: dict[str, bytes]) -> float | None:
    """The wheel radius (m) of the URDF attached to a log, None without a readable one."""
    import tempfile

    from rover_hil.config.urdf import wheel_radius_from_urdf
    from rover_hil.errors import ConfigError

    urdf = _attached_urdf(attachments)
    if urdf is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:  # (the URDF reader takes a file)
        try:
            return wheel_radius_from_urdf(write_bytes_atomic(Path(tmp) / "attached.urdf", urdf))
        except ConfigError as err:
            log.warning("the log's URDF gives no wheel radius (%s); wheel power plotted without it", err)
            return None


def _run_data(cyc: list[dict[str, Any]], tru: list[dict[str, Any]],
              meta: dict[str, str]) -> RunData:
    """:class:`RunData` of the decoded cycle and truth records (KeyError, TypeError or
    ValueError if a record lacks or mistypes a field)."""
    cyc.sort(key=lambda r: r["cycle"])
    tru.sort(key=lambda r: r["cycle"])
    cycle = {k: _stack(cyc, k, w) for k, w in CYCLE_FIELDS.items()}
    cycle["cycle"] = np.array([r["cycle"] for r in cyc], dtype=int)
    has_des = "base_des_xytheta" in cyc[-1]
    mode = meta.get("controller_mode") or ("platform" if has_des else "whole_body")
    base_des = _stack(cyc, "base_des_xytheta", 3) if has_des else None
    rate = float(meta.get("rate_hz", "0") or 0)
    period = 1.0 / rate if rate > 0 else float(np.median(np.diff(cycle["t"]))) if len(cyc) > 1 else 0.004
    truth: dict[str, np.ndarray] = {}
    off = None
    if tru:
        omega = _stack(tru, "wheel_omega", 4)
        off = truth_offset(cycle["wheel_vel"], omega)
        sel = tru[off:off + len(cyc)]
        truth = {k: _stack(sel, k, w) for k, w in TRUTH_FIELDS.items()}
    return RunData(cycle=cycle, mode=mode, period_s=period, base_des=base_des, truth=truth,
                   truth_offset=off, meta=meta, scenario=meta.get("scenario", ""),
                   final_mode=str(cyc[-1].get("mode", "")))


def log_model(d: RunData) -> Any:
    """The :class:`rover_hil.model.RoverModel` of a run, from the URDF attached to its log and its
    config's ``controller.tcp_frame`` / ``steering_rad``. Raises :class:`PlotError` if the log has
    no URDF or config metadata, or the URDF gives no model."""
    import tempfile

    from rover_hil.errors import ModelError
    from rover_hil.model import RoverModel

    ctrl = d.config.get("controller")
    if d.urdf is None or not isinstance(ctrl, dict):
        raise PlotError(f"the log of {d.scenario or 'this run'} has no URDF attachment or config "
                        "metadata: its model cannot be rebuilt")
    with tempfile.TemporaryDirectory() as tmp:  # (the URDF reader takes a file)
        try:
            return RoverModel(write_bytes_atomic(Path(tmp) / "attached.urdf", d.urdf),
                              tcp_frame=str(ctrl.get("tcp_frame", "tcp")),
                              steering_rad=tuple(ctrl.get("steering_rad", (0.0,) * 4)))
        except ModelError as err:
            raise PlotError(f"the log's URDF gives no model ({err})") from None


def whole_body_torques(d: RunData) -> dict[str, np.ndarray]:
    """Whole-body terms the cycle record does not carry, recomputed from the logged state.

    Per cycle (K cycles), with the log's own URDF and config (eqs. (10)-(12), (20)-(21)):

    - ``tau_imp`` (K, n): Jᵀ F_imp, the projected impedance torque (what a classical impedance
      controller would command, paper Fig. 8), reduced coordinates [base N; arm Nm];
    - ``N_tau_des`` (K, n): N τ_N,des, the null-space reference of (18);
    - ``tau_R_check`` (K, n): Jᵀ F of the logged F (equals the logged τ_R up to its rounding:
      the check that the recomputed J is the controller's);
    - ``g_u`` (K, 10): gravity compensation (the bound on u is [u_min − g_u, u_max − g_u] for the
      task torque B x = τ_R + τ_N);
    - ``twist`` (K, 6): TCP twist J v in W [m/s; rad/s], v from the logged estimate (odometry of
      the measured wheel speeds, arm joint speeds).

    The base twist is the least-squares odometry of the logged wheel speeds (as the daemon's
    estimator). Computed once per :class:`RunData` (kept in ``d.derived``). Raises
    :class:`PlotError` if the log has no URDF or config, or is platform mode.
    """
    if "tau_imp" in d.derived:
        return d.derived
    from rover_hil.control.nullspace import nullspace_projector
    from rover_hil.model import feasible_base_twist, update_model

    if d.mode != "whole_body":
        raise PlotError(f"whole-body torques of a {d.mode!r} run: only whole_body runs have them")
    model = log_model(d)
    ctrl = d.config["controller"]
    dynamic = ctrl.get("nullspace", {}).get("weighting", "dynamic") == "dynamic"
    st = model.create_state()
    c = d.cycle
    K = len(d.t)
    out = {"tau_imp": np.zeros((K, 0)), "N_tau_des": np.zeros((K, 0)),
           "tau_R_check": np.zeros((K, 0)), "g_u": np.zeros((K, 10)), "twist": np.zeros((K, 6))}
    for k in range(K):
        steer = c["steer"][k] if np.isfinite(c["steer"][k]).all() else np.zeros(4)
        twist_b = feasible_base_twist(model, steer, c["wheel_vel"][k] * model.wheel_radius_m)
        tm = update_model(model, st, base_xytheta=c["base_xytheta"][k], twist_base_b=twist_b,
                          q_arm=c["q_arm"][k], dq_arm=c["dq_arm"][k], steering_rad=steer)
        n = tm.n
        if out["tau_imp"].shape[1] != n:
            for key in ("tau_imp", "N_tau_des", "tau_R_check"):
                out[key] = np.full((K, n), np.nan)
        N = nullspace_projector(tm.J, tm.M_inv if dynamic else np.eye(n))
        out["tau_imp"][k] = tm.J.T @ c["F_imp"][k]
        out["tau_R_check"][k] = tm.J.T @ c["F"][k]
        out["N_tau_des"][k] = N @ c["tau_N_des"][k][-n:] if c["tau_N_des"].shape[1] >= n else np.nan
        out["g_u"][k] = tm.g_u
        out["twist"][k] = tm.tcp_twist_W
    d.derived.update(out)
    return d.derived


def limited_arm_joint(d: RunData) -> int | None:
    """The arm joint (0-based) whose bound was active in the most cycles, None if none was."""
    u, lo, hi = d.cycle["u"][:, 4:], d.cycle["u_min"][:, 4:], d.cycle["u_max"][:, 4:]
    tol = 1e-6 * (1.0 + np.abs(hi - lo))
    counts = np.sum((u <= lo + tol) | (u >= hi - tol), axis=0)
    return int(np.argmax(counts)) if counts.max() > 0 else None


# ------------------------------------------------------------------------------------ plotting
#: figure width (in), panel height (in), resolution (dots per in): 1000 px wide PNGs
FIG_WIDTH_IN, PANEL_HEIGHT_IN, FIG_DPI = 10.0, 2.2, 100
#: font sizes (pt): title, axis labels, ticks, legends
TITLE_PT, LABEL_PT, TICK_PT, LEGEND_PT = 12, 10, 9, 8


def _figure(nrows: int, title: str) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, 1, figsize=(FIG_WIDTH_IN, PANEL_HEIGHT_IN * nrows + 0.7),
                             sharex=True, squeeze=False, layout="constrained")
    fig.suptitle(title, fontsize=TITLE_PT)
    return fig, axes[:, 0]


def _save(fig: Any, path: Path) -> Path:
    """Grid, font sizes and legends of every panel, then the PNG. Each legend sits outside its
    panel, to the right (it never covers data); a panel with a twin y axis (``_twin``) has one
    legend for both, right of the twin's axis label."""
    import matplotlib.pyplot as plt

    twins = {id(getattr(ax, "_twin", None)) for ax in fig.axes}
    for ax in fig.axes:
        ax.tick_params(labelsize=TICK_PT)
        ax.yaxis.label.set_size(LABEL_PT)
        if id(ax) in twins:
            continue
        ax.grid(True, linewidth=0.3)
        handles, labels = ax.get_legend_handles_labels()
        twin = getattr(ax, "_twin", None)
        if twin is not None:
            h2, l2 = twin.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        if handles:
            ax.legend(handles, labels, fontsize=LEGEND_PT, loc="upper left", ncol=1 if len(handles) <= 7 else 2,
                      bbox_to_anchor=(1.09 if twin is not None else 1.01, 1.0), borderaxespad=0.0,
                      framealpha=0.9)
    [ax for ax in fig.axes if id(ax) not in twins][-1].set_xlabel("t [s]", fontsize=LABEL_PT)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=FIG_DPI, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
    return path


def _wheel_panels(d: RunData, out: Path, stem: str, title: str) -> Path:
    t = d.t
    n = 3 + (1 if d.has_truth else 0)
    fig, ax = _figure(n, f"{title}: wheels")
    for i, w in enumerate(WHEELS):
        ax[0].plot(t, d.cycle["wheel_vel"][:, i], lw=0.8, label=w)
        ax[1].plot(t, d.cycle["u"][:, i], lw=0.8, label=f"u_{w}")
    ax[1].plot(t, d.cycle["u_max"][:, 0], "k--", lw=0.5, label="bound")
    ax[1].plot(t, d.cycle["u_min"][:, 0], "k--", lw=0.5)
    ax[0].set_ylabel("wheel speed [rad/s]")
    ax[1].set_ylabel("wheel force u [N]")
    # the power-based norm ½ fᵀ diag(v²) f = ½ Σ (f_i v_i)² of the power-optimal Q_u: f_i v_i is
    # wheel i's power [W], so the norm is in W² (power_norm_w2, as in results.md)
    from rover_hil.experiments.run import power_norm_w2

    if d.has_truth:  # f_i v_i = τ_i ω_i: the drives' true torque and speed
        ax[2].plot(t, power_norm_w2(d.truth["wheel_torque"], d.truth["wheel_omega"]), lw=0.8,
                   color="k", label="½ Σ (τ_i ω_i)², truth")
        ax[2].set_ylabel("½ fᵀ diag(v²) f [W²]")
    elif d.wheel_radius_m is not None:  # commanded force u_i [N] at the rim speed r ω_i [m/s]
        ax[2].plot(t, power_norm_w2(d.cycle["u"][:, :4], d.wheel_radius_m * d.cycle["wheel_vel"]),
                   lw=0.8, color="k", label="½ Σ (u_i r ω_i)², commanded u")
        ax[2].set_ylabel("½ fᵀ diag(v²) f [W²]")
    else:  # no wheel radius in the log: rim speed unknown, per rad/s of wheel speed instead
        ax[2].plot(t, power_norm_w2(d.cycle["u"][:, :4], d.cycle["wheel_vel"]), lw=0.8, color="k",
                   label="½ Σ (u_i ω_i)², commanded u")
        ax[2].set_ylabel("½ Σ (u_i ω_i)² [N² rad²/s²]")
    if d.has_truth:
        for i, w in enumerate(WHEELS):
            ax[3].plot(t, d.truth["wheel_slip"][:, i], lw=0.8, label=w)
        ax[3].set_ylabel("slip (truth) [m/s]")
    return _save(fig, out / f"{stem}_wheels.png")


def _platform_panels(d: RunData, out: Path, stem: str, title: str) -> Path:
    t = d.t
    fig, ax = _figure(3, f"{title}: platform")
    ax[0].plot(t, d.cycle["base_xytheta"][:, 0], lw=0.9, label="x (estimate)")
    if d.has_truth:
        ax[0].plot(t, d.truth["base_xytheta"][:, 0], lw=0.9, ls=":", label="x (truth)")
    if d.base_des is not None:
        ax[0].plot(t, d.base_des[:, 0], "k--", lw=0.8, label="x_des")
    ax[0].set_ylabel("base x [m]")
    ax[1].plot(t, d.cycle["F_imp"][:, 0], lw=0.9, label="F_imp,x")
    ax[1].plot(t, d.cycle["F"][:, 0], lw=0.9, ls="--", label="F_x")
    ax[1].set_ylabel("planar force [N]")
    ax[2].plot(t, np.sqrt(np.maximum(d.cycle["J_R"], 0.0)), lw=0.9, label="√J_R")
    ax[2].set_ylabel("√J_R [√(Q_R) N]")
    return _save(fig, out / f"{stem}_platform.png")


def _tcp_panels(d: RunData, out: Path, stem: str, title: str) -> Path:
    t = d.t
    fig, ax = _figure(4, f"{title}: TCP and base")
    p, pd = d.cycle["tcp_pos"], d.cycle["tcp_des_pos"]
    for i, a in enumerate("xyz"):
        ax[0].plot(t, p[:, i] - pd[0, i], lw=0.9, label=f"{a}")
        ax[0].plot(t, pd[:, i] - pd[0, i], "k--", lw=0.5, label=f"{a}_des" if i == 0 else None)
    ax[0].set_ylabel("TCP - TCP_des(0) [m]")
    err = np.linalg.norm(p - pd, axis=1)
    ax[1].plot(t, err * 1e3, lw=0.9, label="|x - x_des| (estimate)")
    if d.has_truth:
        ax[1].plot(t, np.linalg.norm(d.truth["tcp_pos"] - pd, axis=1) * 1e3, lw=0.8, ls=":",
                   label="(truth)")
    ax[1].set_ylabel("TCP error [mm]")
    ax[2].plot(t, d.cycle["base_xytheta"][:, 0] * 1e3, lw=0.9, label="base x (estimate)")
    if d.has_truth:
        ax[2].plot(t, d.truth["base_xytheta"][:, 0] * 1e3, lw=0.8, ls=":", label="base x (truth)")
    ax[2].set_ylabel("base x [mm]")
    for i in range(6):
        ax[3].plot(t, d.cycle["dq_arm"][:, i], lw=0.7, label=f"q̇{i + 1}")
    ax[3].set_ylabel("arm joint speed [rad/s]")
    if d.has_truth and np.any(d.truth["ext_wrench"]):
        ax2 = ax[2].twinx()
        ax2.plot(t, d.truth["ext_wrench"][:, 0], color="grey", lw=0.6, label="ext. F_x (truth, right)")
        ax2.set_ylabel("ext. F_x [N]")
        ax[2]._twin = ax2  # (one legend for both: _save)
    return _save(fig, out / f"{stem}_tcp.png")


def _torque_panels(d: RunData, out: Path, stem: str, title: str) -> Path:
    t = d.t
    fig, ax = _figure(4, f"{title}: arm torques and allocation")
    u, lo, hi = d.cycle["u"], d.cycle["u_min"], d.cycle["u_max"]
    for j in range(6):
        line = ax[0].plot(t, u[:, 4 + j], lw=0.8, label=f"u_{j + 1}")[0]
        if j == 1:
            ax[0].plot(t, hi[:, 5], ls="--", lw=0.6, color=line.get_color(), label="±u_2,max")
            ax[0].plot(t, lo[:, 5], ls="--", lw=0.6, color=line.get_color())
    ax[0].set_ylabel("arm torque u [Nm]")
    n = d.cycle["tau_R"].shape[1]
    for j in range(n - 6, n):
        ax[1].plot(t, d.cycle["tau_R"][:, j], lw=0.7, label=f"τ_R,{j - n + 7}")
    ax[1].set_ylabel("range-space τ_R [Nm]")
    for j in range(n - 6, n):
        line = ax[2].plot(t, d.cycle["tau_N"][:, j], lw=0.7, label=f"τ_N,{j - n + 7}")[0]
        ax[2].plot(t, d.cycle["tau_N_des"][:, j], lw=0.9, ls=":", color=line.get_color(),
                   label="τ_N,des (dotted)" if j == n - 6 else None)
    ax[2].set_ylabel("null-space τ_N [Nm]")
    ax[3].plot(t, np.sqrt(np.maximum(d.cycle["J_R"], 0.0)), lw=0.9, label="√J_R")
    ax[3].plot(t, np.sqrt(np.maximum(d.cycle["J_N"], 0.0)), lw=0.9, label="√J_N")
    ax[3].set_ylabel("√J [√(Q) N, √(Q) Nm]")
    return _save(fig, out / f"{stem}_torques.png")


def _joint_torque_panel(ax: Any, d: RunData, wb: dict[str, np.ndarray], j: int, label: str) -> None:
    """One joint's torques in the layout of the paper's Fig. 8 (arm joint ``j``, 0-based)."""
    t = d.t
    n = wb["tau_imp"].shape[1]
    r = n - 6 + j  # reduced coordinate of arm joint j
    tau_R, tau_N = d.cycle["tau_R"][:, r], d.cycle["tau_N"][:, r]
    lo = d.cycle["u_min"][:, 4 + j] - wb["g_u"][:, 4 + j]
    hi = d.cycle["u_max"][:, 4 + j] - wb["g_u"][:, 4 + j]
    ax.fill_between(t, lo, hi, color="0.9", lw=0, label="admissible (u bound − gravity)")
    ax.plot(t, wb["tau_imp"][:, r], color="tab:blue", ls="-.", lw=0.9, label="Jᵀ F_imp (projected)")
    ax.plot(t, wb["N_tau_des"][:, r], color="tab:green", ls="-.", lw=0.9, label="N τ_N,des (reference)")
    ax.plot(t, tau_R, color="tab:blue", lw=0.9, label="τ_R (range space)")
    ax.plot(t, tau_N, color="tab:green", lw=0.9, label="τ_N (null space)")
    ax.plot(t, tau_R + tau_N, color="magenta", lw=1.0, label="τ_R + τ_N (command)")
    span = np.concatenate([wb["tau_imp"][:, r], tau_R + tau_N, tau_R, tau_N])
    span = span[np.isfinite(span)]
    if span.size:  # (the band can be wide: keep the torques readable)
        pad = 0.15 * (float(span.max() - span.min()) + 1.0)
        ax.set_ylim(float(span.min()) - pad, float(span.max()) + pad)
    ax.set_ylabel(f"{label} [Nm]")


def _limit_panels(d: RunData, out: Path, stem: str, title: str, joint: int) -> Path:
    """The paper's Fig. 8 layout: TCP x (commanded, measured), the torques of the limited joint and
    of its neighbour (projected impedance torque, null-space reference, range/null-space parts,
    their sum, the admissible band), √J_R and √J_N. ``joint``: the limited arm joint, 0-based."""
    wb = whole_body_torques(d)
    other = joint + 1 if joint + 1 < 6 else joint - 1
    t = d.t
    fig, ax = _figure(4, f"{title}: torque limit (paper Fig. 8 layout)")
    ax[0].plot(t, d.cycle["tcp_des_pos"][:, 0], "k--", lw=0.8, label="x_des")
    ax[0].plot(t, d.cycle["tcp_pos"][:, 0], lw=0.9, label="x (estimate)")
    if d.has_truth:
        ax[0].plot(t, d.truth["tcp_pos"][:, 0], lw=0.8, ls=":", label="x (truth)")
        fx = d.truth["ext_wrench"][:, 0]
        for sel, color, what in ((fx > 1e-9, "orange", "push (F_ext,x > 0)"),
                                 (fx < -1e-9, "tab:purple", "pull (F_ext,x < 0)")):
            if sel.any():
                ax[0].fill_between(t, 0, 1, where=sel, color=color, alpha=0.15, lw=0,
                                   transform=ax[0].get_xaxis_transform(), label=what)
    ax[0].set_ylabel("TCP x [m]")
    _joint_torque_panel(ax[1], d, wb, joint, f"joint {joint + 1} (limited)")
    _joint_torque_panel(ax[2], d, wb, other, f"joint {other + 1}")
    ax[3].plot(t, np.sqrt(np.maximum(d.cycle["J_R"], 0.0)), lw=0.9, label="√J_R")
    ax[3].plot(t, np.sqrt(np.maximum(d.cycle["J_N"], 0.0)), lw=0.9, label="√J_N")
    ax[3].set_ylabel("√J [√(Q) N, √(Q) Nm]")
    return _save(fig, out / f"{stem}_limit.png")


def plot_run(d: RunData, out_dir: str | Path, *, stem: str | None = None,
             title: str | None = None) -> list[Path]:
    """Write the PNGs of one run into ``out_dir`` (created); returns their paths.

    Platform mode: ``<stem>_platform.png`` and ``<stem>_wheels.png``; whole-body mode:
    ``<stem>_tcp.png``, ``<stem>_torques.png``, ``<stem>_wheels.png`` and, when an arm joint's
    bound was active and the log carries its URDF and config, ``<stem>_limit.png`` (the paper's
    Fig. 8 layout for the joint limited most often).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or (d.scenario or "run")
    title = title or stem
    if len(d.t) < 2:
        raise PlotError(f"run {stem} has {len(d.t)} cycles; need at least 2 to plot")
    if d.mode == "platform":
        paths = [_platform_panels(d, out, stem, title)]
    elif d.mode == "whole_body":
        paths = [_tcp_panels(d, out, stem, title), _torque_panels(d, out, stem, title)]
        joint = limited_arm_joint(d)
        if joint is not None and d.urdf is not None and d.config:
            paths.append(_limit_panels(d, out, stem, title, joint))
    else:
        raise PlotError(f"controller mode {d.mode!r} unknown; valid: ['platform', 'whole_body']")
    paths.append(_wheel_panels(d, out, stem, title))
    return paths


def plot_log(path: str | Path, out_dir: str | Path, *, stem: str | None = None) -> list[Path]:
    """``rover-hil plot LOG -o DIR``: load the log and write its PNGs; returns their paths."""
    d = load_run(path)
    return plot_run(d, out_dir, stem=stem or d.scenario or Path(path).stem)


def _names(paths: Iterable[Path]) -> str:  # for log lines
    return ", ".join(p.name for p in paths)
