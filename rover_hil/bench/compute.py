"""Benchmark of the control core (``rover-hil bench``): model, impedance, allocation per cycle.

:func:`run_bench` drives the controller over a synthetic but realistic trajectory (base rolling
back and forth, arm moving, a TCP step, a slipping rear wheel, and the paper's Fig. 8 joint-2
limit of 5 Nm for the middle third, so bounds are sometimes active), times each stage with
``time.perf_counter_ns`` and records the QP of every cycle. Then, in the same process and on the
same problem sequence, it solves every QP again with qpsolvers' ``solve_qp`` (dense matrices, one
call per cycle, default settings: the way a typical user calls it) for each available backend,
and with our own daqp / piqp seams, and reports per-solve timing and the largest deviation
from our solution.

No printing: the CLI formats the returned dict (DESIGN.md §5 JSON shape).
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from rover_hil.config.rover import N_U, RoverConfig
from rover_hil.control import RoverEstimate, TcpSetpoint, WholeBodyController
from rover_hil.control.qp import DaqpSolver, PiqpSolver
from rover_hil.daemon.realtime import limit_blas_threads
from rover_hil.model import RoverModel, forward_tcp, update_model

__all__ = ["QPSOLVERS_BACKENDS", "run_bench", "stats_us"]

QPSOLVERS_BACKENDS = ("quadprog", "daqp", "proxqp", "osqp", "piqp")




def stats_us(samples_us: np.ndarray | list[float]) -> dict[str, float]:
    """median, p99 and max of a sample in µs."""
    a = np.asarray(samples_us, dtype=float)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)),
            "max_us": float(a.max())}


def _trajectory(cfg: RoverConfig, model: RoverModel, cycles: int, seed: int) -> dict[str, Any]:
    """States and setpoints: the TCP setpoint follows the arm's own pose 0.1 s ahead (a tracking
    error of a few cm), plus a 5 cm TCP step for a while; the base rolls back and forth."""
    rng = np.random.default_rng(seed)
    dt = cfg.period_s
    t = np.arange(cycles) * dt
    q0 = np.array([0.0, -0.2, 1.4, 0.0, -0.6, 0.0])
    amp = np.array([0.3, 0.15, 0.2, 0.4, 0.3, 0.5])
    freq = np.array([0.05, 0.07, 0.06, 0.09, 0.08, 0.11]) * 2 * np.pi
    lead_s = 0.1

    def arm(tt: np.ndarray) -> np.ndarray:
        return q0 + amp * np.sin(freq * tt[:, None])

    q = arm(t)
    dq = amp * freq * np.cos(freq * t[:, None]) + 0.005 * rng.standard_normal((cycles, 6))
    x = 0.3 * np.sin(0.1 * 2 * np.pi * t)
    vx = 0.3 * 0.1 * 2 * np.pi * np.cos(0.1 * 2 * np.pi * t)
    rim = np.repeat(vx[:, None], 4, axis=1) + 0.01 * rng.standard_normal((cycles, 4))
    slip = (t > 0.25 * t[-1]) & (t < 0.6 * t[-1])
    rim[slip, 2] += 1.5 * np.abs(np.sin(3.0 * t[slip]))  # rear-left wheel slips
    base = np.column_stack([x, np.zeros(cycles), np.zeros(cycles)])
    twist = np.column_stack([vx, np.zeros(cycles), np.zeros(cycles)])
    q_ahead = arm(t + lead_s)
    x_ahead = 0.3 * np.sin(0.1 * 2 * np.pi * (t + lead_s))
    setpoints = []
    step_on = (t > 0.1 * t[-1]) & (t < 0.45 * t[-1])
    for k in range(cycles):
        p, quat = forward_tcp(model, np.array([x_ahead[k], 0.0, 0.0]), q_ahead[k])
        if step_on[k]:
            p = p + np.array([0.05, 0.0, 0.0])  # the TCP step
        setpoints.append(TcpSetpoint.from_quat(p, quat))
    lim2 = (t > 0.33 * t[-1]) & (t < 0.66 * t[-1])
    return {"q": q, "dq": dq, "rim": rim, "base": base, "twist": twist, "setpoints": setpoints,
            "lim2": lim2, "q0": q0}


def run_bench(cfg: RoverConfig, *, cycles: int = 3000, seed: int = 0,
              baselines: bool = True, blas_threads: int | None = 1, pause_s: float = 0.0) -> dict[str, Any]:
    """Time model / impedance / allocation over ``cycles`` cycles; compare QP backends.

    Returns the DESIGN.md §5 dict: ``rate_hz``, ``cycles``, ``stages`` ({model, impedance,
    allocation, compute}: median_us, p99_us, max_us; plus ``allocation_qp``, the allocation
    stage without the diagnostics), ``baselines`` ({name: median_us, p99_us,
    max_us, max_dev}) plus ``solver`` (the default), ``status_counts``, ``active_fraction``,
    ``iterations_median``, ``sqrt_refreshes``, ``fastest_accurate_qpsolvers`` (max_dev < 1e-6)
    and the speed-ups ``speedup_solve_vs_fastest_qpsolvers``,
    ``speedup_allocation_vs_fastest_qpsolvers_with_assembly``.
    ``blas_threads``: OpenBLAS threads for the run (None leaves them; see
    :func:`limit_blas_threads`). ``pause_s``: sleep this long before each cycle (a loop that
    sleeps between cycles finds its caches cold; 0: back to back).
    """
    blas = limit_blas_threads(blas_threads) if blas_threads is not None else []
    model = RoverModel.from_config(cfg)
    state = model.create_state()
    tr = _trajectory(cfg, model, cycles, seed)
    ctrl = WholeBodyController(model, cfg.controller, q_arm_nullspace_target=tr["q0"])
    u_min0, u_max0 = ctrl.u_min.copy(), ctrl.u_max.copy()
    u_max5 = u_max0.copy()
    u_max5[5] = 5.0
    u_min5 = -u_max5
    steer = np.asarray(cfg.controller.steering_rad, dtype=float)
    t_model = np.empty(cycles)
    t_imp = np.empty(cycles)
    t_alloc = np.empty(cycles)
    t_qp = np.empty(cycles)
    qps: list[BoxQp] = []
    raw: list[RawQp] = []  # J, M⁻¹, Λ, B, τ_des, F_imp, diag Q_u, diag Q_N
    ours = np.empty((cycles, N_U))
    statuses: dict[str, int] = {}
    active = 0
    iters = np.empty(cycles)
    limited = False
    for k in range(cycles):
        if tr["lim2"][k] != limited:
            limited = bool(tr["lim2"][k])
            ctrl.set_limits(*((u_min5, u_max5) if limited else (u_min0, u_max0)))
        sp = tr["setpoints"][k]
        q, dq = tr["q"][k], tr["dq"][k]
        est = RoverEstimate.at(q, dq, wheel_rim_speed_m_s=tr["rim"][k], base_xytheta=tr["base"][k],
                               twist_base_b=tr["twist"][k], steer_rad=steer)
        if pause_s > 0:
            time.sleep(pause_s)
        t0 = time.perf_counter_ns()
        terms = update_model(model, state, base_xytheta=tr["base"][k], twist_base_b=tr["twist"][k],
                             q_arm=q, dq_arm=dq, steering_rad=steer)
        t1 = time.perf_counter_ns()
        r = ctrl.step(terms, sp, est)
        t_model[k] = (t1 - t0) * 1e-3
        t_imp[k] = r.stage_us["impedance"]
        t_alloc[k] = r.stage_us["allocation"]
        t_qp[k] = r.stage_us.get("qp", np.nan)
        statuses[r.status.value] = statuses.get(r.status.value, 0) + 1
        active += bool(r.active.any())
        iters[k] = r.iterations
        b = ctrl._buf[terms.n]
        qps.append((b.P.copy(), b.p.copy(), ctrl._lb.copy(), ctrl._ub.copy()))
        raw.append((terms.J.copy(), terms.M_inv.copy(), b.Lam.copy(), terms.B.copy(),
                    b.tau_des.copy(), r.F_imp, ctrl._qu.copy(), b.q_n.copy()))
        ours[k] = r.u - terms.g_u
    compute = t_model + t_imp + t_alloc
    out: dict[str, Any] = {
        "rate_hz": cfg.rate_hz,
        "cycles": cycles,
        "solver": cfg.controller.allocation.solver,
        "fallback": cfg.controller.allocation.fallback,
        "stages": {"model": stats_us(t_model), "impedance": stats_us(t_imp),
                   "allocation": stats_us(t_alloc), "compute": stats_us(compute),
                   "allocation_qp": stats_us(t_qp)},
        "status_counts": statuses,
        "active_fraction": active / cycles,
        "iterations_median": float(np.median(iters)),
        "sqrt_refreshes": ctrl.damping.sqrt.refreshes,
        "blas_threads": blas_threads if blas else None,
        "baselines": {},
    }
    if baselines:
        out["baselines"] = _baselines(qps, ours, raw, np.asarray(cfg.controller.allocation.q_r))
        ok = {k: v for k, v in out["baselines"].items()
              if k.startswith("qpsolvers_") and "error" not in v and v["max_dev"] < 1e-6}
        if ok:
            fastest = min(ok, key=lambda k: ok[k]["median_us"])
            alloc = out["stages"]["allocation_qp"]["median_us"]
            out["fastest_accurate_qpsolvers"] = fastest
            # speed-up of our solve alone and of our projector + QP assembly + solve
            # ("allocation_qp", i.e. the allocation stage without the per-cycle diagnostics)
            # vs. that backend's solve alone and with a typical assembly from the same inputs
            out["speedup_solve_vs_fastest_qpsolvers"] = (
                ok[fastest]["median_us"] / out["baselines"]["ours_daqp"]["median_us"])
            out["speedup_allocation_vs_fastest_qpsolvers_with_assembly"] = (
                ok[fastest]["with_assembly"]["median_us"] / alloc)
    return out


#: one QP of the sequence: P, q, lb, ub
BoxQp = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
#: its inputs: J, M⁻¹, Λ, B, τ_N,des, F_imp, diag Q_u, diag Q_N
RawQp = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _assemble_typical(J: np.ndarray, M_inv: np.ndarray, Lam: np.ndarray, B: np.ndarray,
                      tau_des: np.ndarray, F_imp: np.ndarray, qu: np.ndarray, qn: np.ndarray,
                      qr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P, q of the condensed QP written the plain numpy way, from the same inputs as our
    allocation stage (J, M⁻¹, Λ from the impedance stage, B, τ_N,des, F_imp, weights)."""
    T = Lam @ J @ M_inv  # (J^{M+})ᵀ
    N = np.eye(J.shape[1]) - J.T @ T
    G_R, G_N = T @ B, N @ B
    Q_R, Q_N = np.diag(qr), np.diag(qn)
    P = np.diag(qu) + G_R.T @ Q_R @ G_R + G_N.T @ Q_N @ G_N
    q = -(G_R.T @ Q_R @ F_imp + G_N.T @ Q_N @ (N @ tau_des))
    return P, q


def _baselines(qps: list[BoxQp], ours: np.ndarray,
               raw: list[RawQp], q_r: np.ndarray) -> dict[str, dict[str, Any]]:
    res: dict[str, dict[str, Any]] = {}
    for name, solver in (("ours_daqp", DaqpSolver()), ("ours_piqp", PiqpSolver())):
        times, dev = [], 0.0
        for (P, q, lb, ub), x_ref in zip(qps, ours, strict=True):
            r = solver.solve(P, q, lb, ub)
            times.append(r.solve_us)
            dev = max(dev, float(np.abs(r.x - x_ref).max()))
        res[name] = {**stats_us(times), "max_dev": dev}
    try:
        import qpsolvers
    except ImportError as err:  # optional extra [bench]
        res["qpsolvers"] = {"error": f"qpsolvers not installed: {err}"}
        return res
    available = set(qpsolvers.available_solvers)
    with warnings.catch_warnings():  # qpsolvers warns per call that OSQP wants sparse matrices
        warnings.simplefilter("ignore")
        _qpsolvers_runs(qpsolvers, available, qps, ours, raw, q_r, res)
    return res


def _qpsolvers_runs(qpsolvers: Any, available: set[str], qps: list[BoxQp],
                    ours: np.ndarray, raw: list[RawQp], q_r: np.ndarray,
                    res: dict[str, dict[str, Any]]) -> None:
    for backend in QPSOLVERS_BACKENDS:
        key = f"qpsolvers_{backend}"
        if backend not in available:
            res[key] = {"error": "backend not installed"}
            continue
        times, times_asm, dev, fails = [], [], 0.0, 0
        for (_P, _q, lb, ub), x_ref, rw in zip(qps, ours, raw, strict=True):
            t0 = time.perf_counter_ns()
            P, q = _assemble_typical(*rw, q_r)  # what a typical user writes around the call
            t1 = time.perf_counter_ns()
            x = qpsolvers.solve_qp(P, q, lb=lb, ub=ub, solver=backend)
            t2 = time.perf_counter_ns()
            times.append((t2 - t1) * 1e-3)
            times_asm.append((t2 - t0) * 1e-3)
            if x is None:
                fails += 1
                continue
            dev = max(dev, float(np.abs(x - x_ref).max()))
        res[key] = {**stats_us(times), "max_dev": dev, "failures": fails,
                    "with_assembly": stats_us(times_asm)}
