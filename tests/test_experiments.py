"""The paper's headline relations on runs through the real chain (daemon ↔ CAN ↔ pybullet).

The QP runs are the committed golden logs (``logs/``: each a whole scenario run with the
emulator's ground truth): ``tests/test_replay.py`` holds the current code to reproducing every
golden's commands cycle for cycle, so a relation shown by a golden is shown by the code, and a
regression in control fails there. The plain baseline (no golden) and the experiments' own
runner (``run_scenario``, ``run_all``) run here, shortened. Plus property tests of the metric
maths and the plain baseline's allocation.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rover_hil.config.scenario import Waypoint, load_scenario
from rover_hil.experiments.baseline import clipped_allocation
from rover_hil.experiments.plots import load_run, plot_run, whole_body_torques
from rover_hil.experiments.run import (
    BASELINE_SCENARIOS,
    EXPERIMENTS,
    PUSH_TCP_TOL_M,
    RunProgress,
    energy_j,
    evaluate_platform_push,
    evaluate_tcp_regulation,
    evaluate_torque_limit,
    interaction_phases,
    limit_metrics,
    limit_phase_metrics,
    movement_windows,
    planned_runs,
    power_norm_w2,
    push_metrics,
    qr_metrics,
    results_markdown,
    run_all,
    run_scenario,
    settle_time_s,
    slip_stats,
    tcp_metrics,
    wheel_metrics,
)

LOGS = Path(__file__).resolve().parent.parent / "logs"


def _golden(name: str):
    """The golden log of scenario ``name`` (RunData) and the final mode its sidecar records."""
    side = json.loads((LOGS / f"{name}.json").read_text())
    return load_run(LOGS / f"{name}.mcap"), side["measured"]["final_mode"]


def _shortened_platform(name: str, waypoints: list[tuple[float, float]], duration_s: float):
    sc = load_scenario(name)
    wps = tuple(Waypoint(t_s=t, xytheta=(x, 0.0, 0.0)) for t, x in waypoints)
    return sc.model_copy(update={"setpoint": sc.setpoint.model_copy(update={"waypoints": wps}),
                                 "duration_s": duration_s})


def _run(name: str, tmp: Path, *, duration_s: float | None = None, scenario=None,
         controller: str = "qp"):
    p = tmp / f"{name}-{controller}.mcap"
    summary = run_scenario(name, p, controller=controller, duration_s=duration_s, scenario=scenario)
    return load_run(p), summary


# ------------------------------------------------------------------------------ wheel distribution
def test_power_optimal_uses_less_energy_and_slips_less() -> None:
    runs = {}
    for q in ("power", "force"):
        runs[q], mode = _golden(f"wheel-distribution-{q}")
        assert mode == "running"
    steep = 5.0  # the steep trapezoid, 5-10 s
    mp, mf = wheel_metrics(runs["power"], steep), wheel_metrics(runs["force"], steep)
    assert mf["rear_slip_peak"] > 0.5  # the rear wheels spin with the force-optimal split
    assert mp["energy"] < mf["energy"]
    assert mp["rear_slip_peak"] < mf["rear_slip_peak"]
    assert mp["front_share"] > mf["front_share"]  # force moved to the front wheels
    assert mp["force_err_rms"] < 5.0  # and the resultant is kept (Q_R = 1000)


def test_power_optimal_slips_less_through_the_chain_now(tmp_path: Path) -> None:
    """The same relation on fresh runs of the emulator (test_replay replays only the daemon: a
    change of the emulator's wheel-ground physics shows here): the steep step moved to 0.3 s."""
    steep = [(0.0, 0.0), (0.3, 0.0), (0.45, 0.2), (1.3, 0.2), (1.45, 0.0)]
    m = {}
    for q in ("power", "force"):
        name = f"wheel-distribution-{q}"
        d, s = _run(name, tmp_path, scenario=_shortened_platform(name, steep, 2.2))
        assert s.final_mode == "running"
        m[q] = wheel_metrics(d, 0.3)
    assert m["force"]["rear_slip_peak"] > 0.5  # the rear wheels spin with the force-optimal split
    assert m["power"]["rear_slip_peak"] < m["force"]["rear_slip_peak"]
    assert m["power"]["energy"] < m["force"]["energy"]


# ------------------------------------------------------------------------------ qr sweep
def test_energy_falls_with_q_r_and_the_goal_is_reached() -> None:
    m = {q: qr_metrics(_golden(f"qr-sweep-{q}")[0]) for q in ("0.1", "1000")}
    assert m["0.1"]["energy_per_move"] < m["1000"]["energy_per_move"]
    assert m["0.1"]["force_err_max"] > m["1000"]["force_err_max"]  # the price: force error
    assert all(not math.isnan(x["t_goal_max"]) for x in m.values())  # goal reached (odometry)
    # the force error is the QP's closed form 1/(1 + Q_R Σ 1/v²)-like trade-off at the logged
    # wheel speeds (platform_force_error), wherever no wheel bound is active
    assert all(x["closed_form_dev"] < 2.0 for x in m.values())
    assert m["0.1"]["force_err_max"] > 10.0  # (so the identity is not 0 = 0)


# ------------------------------------------------------------------------------ whole body
def test_tcp_regulation_converges_with_zero_costs() -> None:
    d, mode = _golden("tcp-regulation")
    assert mode == "running"
    m = tcp_metrics(d)
    assert m["limited_cycles"] == 0
    assert not math.isnan(m["settle_5mm"])  # settles to 5 mm after the ramp
    assert m["ss_err"] < 0.005
    r = evaluate_tcp_regulation(d)
    assert r.passed, [x for x in r.relations if not x.passed]
    assert "PASS" in results_markdown([r])


@pytest.fixture(scope="module")
def torque_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    tmp = tmp_path_factory.mktemp("torque")
    return {"qp": _golden("torque-limit")[0],
            "plain": _run("torque-limit", tmp, duration_s=3.1, controller="plain")[0]}


def test_torque_limit_bound_holds_and_is_active(torque_runs: dict) -> None:
    d = torque_runs["qp"]
    m = limit_metrics(d)
    assert m["u2_max"] <= 5.0 + 1e-6  # |u_2| <= 5 Nm throughout
    assert m["bound"] == pytest.approx(5.0)
    assert m["active_cycles"] > 0  # the push drives it into the bound
    r = evaluate_torque_limit(d)
    assert r.relations[0].passed and r.relations[1].passed


def test_recomputed_jacobian_is_the_controllers_and_phases_come_from_the_truth(
        torque_runs: dict, tmp_path: Path) -> None:
    """whole_body_torques rebuilds J and N from the logged state: Jᵀ F of the logged F equals the
    logged τ_R = Jᵀ F of the controller (up to the record's rounding), and while no bound is
    active the QP's τ_N equals the recomputed N τ_N,des (J_N ≈ 0). The phases are the signs of
    the true external force."""
    d = torque_runs["qp"]
    wb = whole_body_torques(d)
    scale = float(np.abs(d.cycle["tau_R"]).max())
    assert scale > 1.0
    np.testing.assert_allclose(wb["tau_R_check"], d.cycle["tau_R"], atol=1e-3 * scale)
    phases = interaction_phases(d)
    assert [p[0] for p in phases] == ["push", "pull", "after"]  # push 1-4 s, pull 4-6 s
    assert phases[0][1] == pytest.approx(1.0, abs=0.01)
    before = limit_phase_metrics(d, 0.0, 1.0)
    assert before["active_s"] == 0.0 and before["null_dev"] < 0.05  # free: τ_N = N τ_N,des
    push = limit_phase_metrics(d, phases[0][1], phases[0][2])
    assert push["active_s"] > 0.2 and push["tau_imp_max_active"] > 5.0  # the bound is met
    names = [p.name for p in plot_run(d, tmp_path, stem="tl")]
    assert "tl_limit.png" in names  # the paper's Fig. 8 layout is drawn for the limited joint


def test_plain_baseline_clips_at_the_bound(torque_runs: dict) -> None:
    mb = limit_metrics(torque_runs["plain"])
    assert mb["u2_max"] <= 5.0 + 1e-6
    assert mb["active_cycles"] > 0


def test_qp_keeps_the_wrench_better_than_clipping(torque_runs: dict) -> None:
    mq, mb = limit_metrics(torque_runs["qp"]), limit_metrics(torque_runs["plain"])
    assert mb["sqrtJR_max"] > 2 * mq["sqrtJR_max"]
    assert mb["tcp_err_max"] > 2 * mq["tcp_err_max"]


def test_platform_push_keeps_the_tcp() -> None:
    d, _ = _golden("platform-push")
    r = evaluate_platform_push(d)  # both phases: the push moves the base, the pull brings it back
    assert r.passed and len(r.relations) == 4, [x for x in r.relations if not x.passed]
    m = push_metrics(d)
    assert m["base_max"] > 0.2  # the base is pushed away ...
    assert m["tcp_dev_max"] < PUSH_TCP_TOL_M  # ... while the TCP stays


# ------------------------------------------------------------------------------ metric maths
finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(arrays(float, (20, 4), elements=finite), arrays(float, (20, 4), elements=finite),
       st.floats(1e-4, 0.1), st.floats(0.1, 10))
def test_energy_properties(tau: np.ndarray, om: np.ndarray, dt: float, c: float) -> None:
    e = energy_j(tau, om, dt)
    assert e >= 0.0
    assert abs(energy_j(tau, om, dt, absolute=False)) <= e + 1e-9
    assert energy_j(c * tau, om, dt) == pytest.approx(c * e, rel=1e-9, abs=1e-9)
    assert energy_j(tau[:10], om[:10], dt) + energy_j(tau[10:], om[10:], dt) == pytest.approx(e, abs=1e-9)
    assert np.all(power_norm_w2(tau, om) >= 0)


@settings(max_examples=60, deadline=None)
@given(arrays(float, (30, 2), elements=finite))
def test_slip_stats_peak_bounds_rms(s: np.ndarray) -> None:
    peak, rms = slip_stats(s)
    assert 0.0 <= rms <= peak + 1e-12
    assert peak == pytest.approx(float(np.max(np.abs(s))))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 90), st.floats(0.01, 1.0))
def test_settle_time_finds_the_last_crossing(k: int, tol: float) -> None:
    t = np.arange(100) * 0.01
    err = np.where(np.arange(100) < k, 2.0 * tol, 0.5 * tol)
    assert settle_time_s(t, err, tol, 0.0) == pytest.approx(t[k])
    assert math.isnan(settle_time_s(t, np.full(100, 2 * tol), tol, 0.0))


def test_movement_windows_of_the_qr_setpoint() -> None:
    t = np.arange(0, 6.0, 0.004)
    x = np.interp(t, [0, 1.0, 1.15, 2.5, 2.65, 4.0, 4.15], [0, 0, 0.3, 0.3, 0, 0, 0.3])
    w = movement_windows(t, x)
    assert len(w) == 3
    assert [round(a, 2) for a, _, _ in w] == [1.0, 2.5, 4.0]
    assert [round(b, 2) for _, b, _ in w] == [1.15, 2.65, 4.15]
    assert w[0][2] == pytest.approx(w[1][0])


@settings(max_examples=60, deadline=None)
@given(arrays(float, (7,), elements=st.floats(-30, 30)), arrays(float, (10,), elements=st.floats(-5, 5)),
       st.floats(1.0, 100.0))
def test_clipped_allocation_in_bounds_and_exact_when_unclipped(tau: np.ndarray, g: np.ndarray,
                                                               lim: float) -> None:
    B = np.zeros((7, 10))
    B[0, :4] = 1.0  # base: four parallel wheels
    B[1:, 4:] = np.eye(6)  # arm joints one to one
    lo, hi = -np.full(10, lim), np.full(10, lim)
    u, x = clipped_allocation(B, tau, g, lo, hi)
    assert np.all(u >= lo) and np.all(u <= hi)
    np.testing.assert_allclose(u - g, x)
    if np.all(np.abs(np.linalg.pinv(B) @ tau + g) < lim - 1e-9):
        np.testing.assert_allclose(B @ x, tau, atol=1e-9)
        np.testing.assert_allclose(x[:4], tau[0] / 4, atol=1e-9)  # equal split over the wheels


def test_cli_experiments_writes_results_and_figures(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from rover_hil.cli.app import main

    res = CliRunner().invoke(main, ["experiments", "--out", str(tmp_path), "--only", "tcp-regulation",
                                    "--duration-scale", "0.25", "--no-baseline"])
    assert res.exit_code in (0, 1), res.output  # 1: a relation failed on the shortened run
    md = (tmp_path / "results.md").read_text()
    assert "## TCP regulation" in md and "| expected relation |" in md
    assert ("PASS" in md) or ("FAIL" in md)
    figs = sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert figs == ["tcp-regulation_tcp.png", "tcp-regulation_torques.png", "tcp-regulation_wheels.png"]
    assert (tmp_path / "logs" / "tcp-regulation.mcap").stat().st_size > 10_000
    assert "running tcp-regulation (qp) [1/1]" in res.stderr  # no terminal: a line per run, no bar
    assert "cycles" not in res.output
    bad = CliRunner().invoke(main, ["experiments", "--out", str(tmp_path), "--only", "nope"])
    assert bad.exit_code == 2 and "valid" in bad.output


def test_every_number_of_results_md_has_a_committed_log() -> None:
    """Every run results.md evaluates is committed: a golden per QP run (logs/), a baseline log
    per plain run (logs/baseline/), each with its truth."""
    for sc, ctrl, _v in planned_runs(list(EXPERIMENTS), True):
        p = LOGS / f"{sc}.mcap" if ctrl == "qp" else LOGS / "baseline" / f"{sc}-plain.mcap"
        assert p.is_file(), p
    for p in sorted((LOGS / "baseline").glob("*.mcap")):
        d = load_run(p)
        assert d.has_truth and len(d.t) == int(round(load_scenario(p.stem.removesuffix("-plain")).duration_s * 250))


def test_planned_runs_are_the_runs_run_all_makes_each_once() -> None:
    every = planned_runs(list(EXPERIMENTS), True)
    keys = [(v or sc, c) for sc, c, v in every]
    assert len(keys) == len(set(keys)) == 18
    assert {(sc, c) for sc, c, v in every if v is None and c == "plain"} == {(b, "plain") for b in BASELINE_SCENARIOS}
    assert [r for r in every if r[2] is not None] == []  # every run is a shipped scenario
    assert ("torque-limit-paper-weights", "qp", None) in every
    assert all(c == "qp" for _, c, _ in planned_runs(list(EXPERIMENTS), False))
    assert planned_runs(["qr-sweep"], True) == [(sc, "qp", None) for sc in EXPERIMENTS["qr-sweep"]]


def test_run_all_tells_its_progress_run_by_run_and_cycle_by_cycle(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """What the progress bar is drawn from: the plan (runs, cycles in all), each run as it
    starts, each of its cycles; a reused log is said as such and runs no cycle. (Figures are
    not drawn here: test_cli_experiments_writes_results_and_figures draws them.)"""
    monkeypatch.setattr("rover_hil.experiments.run.plot_run", lambda *a, **k: [])
    seen: list[tuple] = []

    class Record(RunProgress):
        def planned(self, runs: int, cycles: int) -> None:
            seen.append(("planned", runs, cycles))

        def run_started(self, label: str, index: int, cycles: int, *, reused: bool) -> None:
            seen.append(("run", label, index, cycles, reused))

        def cycle(self, k: int) -> None:
            seen.append(("cycle", k))

    run_all(tmp_path, only=["tcp-regulation"], duration_scale=0.1, baseline=False, progress=Record())
    n = int(round(load_scenario("tcp-regulation").duration_s * 0.1 * 250))
    assert seen[:2] == [("planned", 1, n), ("run", "tcp-regulation (qp)", 1, n, False)]
    assert [e[1] for e in seen[2:]] == list(range(1, n + 1))  # every cycle, once, in order
    seen.clear()
    run_all(tmp_path, only=["tcp-regulation"], duration_scale=0.1, baseline=False, progress=Record(),
            reuse_logs=True)
    assert seen == [("planned", 1, n), ("run", "tcp-regulation (qp)", 1, n, True)]


def test_experiments_bar_on_a_terminal_prints_run_lines_above_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a terminal: a bar over all cycles; each run's line (and a log message) printed through the
    bar's console, so above the bar and never over it."""
    import io
    import logging

    from rich.console import Console

    import rover_hil.cli.experiments as cli_exp

    buf, own = io.StringIO(), io.StringIO()
    monkeypatch.setattr(cli_exp, "console", Console(file=buf, force_terminal=True, width=100))
    handler = logging.StreamHandler(own)
    logging.getLogger().addHandler(handler)
    try:
        with cli_exp.experiments_progress() as p:
            assert type(p).__name__ == "Bar"
            p.planned(2, 100)
            p.run_started("a (qp)", 1, 50, reused=False)
            assert handler.stream is sys.stderr  # (the bar's stderr, printed above the bar)
            logging.getLogger("rover_hil.test").warning("a warning during the bar")
            for k in range(1, 51):
                p.cycle(k)
            p.run_started("b (plain)", 2, 50, reused=True)
            bar = p.bar.tasks[0]
            assert (bar.completed, bar.total) == (100, 100)
        assert handler.stream is own  # given back
    finally:
        logging.getLogger().removeHandler(handler)
    out = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", buf.getvalue())  # (no colours)
    assert "running a (qp) [1/2]" in out and "reusing the log of b (plain) [2/2]" in out
    assert "a warning during the bar" in out and "cycles" in out  # the line, and the bar drawn
