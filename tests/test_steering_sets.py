"""Static steering sets beyond parallel wheels (issue 16): the ICR-beside-the-rover and the
diagonal scenarios. The model (A S = 0, n = 7, S along the rotation about the ICR / the
diagonal, reduced = constrained dynamics), the emulator (true base motion along S), the
controller (TCP regulation, platform push) and the QP's wheel forces (resultant, distribution
per Q_u, one cycle against least squares) on short in-process lock-step runs."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from rover_hil.config.preflight import preflight
from rover_hil.config.rover import RoverConfig, default_config_path, load_config
from rover_hil.config.scenario import Scenario, load_scenario
from rover_hil.control.allocator import input_weights
from rover_hil.experiments.plots import RunData, load_run
from rover_hil.experiments.run import PUSH_TCP_TOL_M, push_metrics, run_scenario, tcp_metrics
from rover_hil.experiments.steering import (
    STEERING_SCENARIOS,
    _window,
    allocation_metrics,
    evaluate_steering,
    icr_steering,
    model_metrics,
    motion_metrics,
    one_cycle_check,
    steering_set,
    wheel_distribution,
)
from rover_hil.model import RoverModel, feasible_base_twist, rolling_basis

BASE = load_config(default_config_path("sim.yaml"))
ICR_B = np.array([0.2, 1.0])  # steer-icr-side's centre of rotation, base frame, m
EXPECTED_S = {  # the unit feasible base twist (vx_b, vy_b, ω) the paper's model predicts
    "steer-icr-side": np.array([1.0, -0.2, 1.0]) / math.sqrt(2.04),  # (c_y, -c_x, 1)
    "steer-diagonal": np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0),  # (cos 45°, sin 45°, 0)
}


def _setup(name: str) -> tuple[Scenario, RoverConfig, RoverModel]:
    sc = load_scenario(name)
    cfg = sc.apply(BASE)
    return sc, cfg, RoverModel.from_config(cfg)


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_scenario_loads_validates_and_steers_controller_and_emulator_alike(name: str) -> None:
    sc, cfg, model = _setup(name)
    assert sc.name == name and sc.description and sc.duration_s >= 5.0
    sc.check_against(BASE)
    assert preflight(cfg).findings == ()  # steering within the steering drives' limits
    assert cfg.controller.mode == "whole_body"
    assert sc.initial.steering_rad == cfg.controller.steering_rad  # emulator = controller's set
    phi = np.asarray(cfg.controller.steering_rad)
    if name == "steer-icr-side":
        np.testing.assert_allclose(phi, icr_steering(model.wheel_positions_m, ICR_B), rtol=0, atol=1e-15)
        assert float(np.ptp(phi)) > 0.8  # really non-parallel
    else:
        np.testing.assert_array_equal(phi, np.full(4, math.pi / 4))
    # the push acts along the feasible velocity of the base origin (S_base's xy, in W at θ = 0)
    f = np.asarray(sc.wrenches[0].force_n[:2])
    s = EXPECTED_S[name][:2]
    assert float(f @ s) == pytest.approx(np.linalg.norm(f) * np.linalg.norm(s), rel=1e-12)


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_model_reduced_system_is_7d_along_the_icr_or_the_diagonal(name: str) -> None:
    sc, cfg, model = _setup(name)
    phi = np.asarray(cfg.controller.steering_rad)
    m = model_metrics(model, phi, np.asarray(sc.initial.q_arm_rad))
    assert m["rank_A"] == 2 and m["n"] == 7 and model.n == 7  # one platform direction + 6 arm
    assert m["AS_max"] <= 1e-12
    np.testing.assert_allclose(m["S_base"], EXPECTED_S[name], rtol=0, atol=1e-12)
    assert m["S_dev"] <= 1e-12
    if name == "steer-icr-side":
        np.testing.assert_allclose(m["icr_b"], ICR_B, atol=1e-12)
    else:
        assert m["icr_b"] is None
    # the rigid base moving with S: no lateral contact velocity, rim speeds = G
    assert m["lateral_max"] <= 1e-12 and m["rim_dev"] <= 1e-12
    # B = SᵀB̄ does the wheels' and joints' power; the reduced dynamics (5) are the constrained
    # ones (1)-(2) with the multipliers eliminated
    assert m["power_dev"] <= 1e-9
    assert m["kkt_dev"] <= 1e-9
    # odometry inverts the rolling map: rim speeds of a feasible twist give the twist back
    G, s_base = rolling_basis(model.wheel_positions_m, phi)
    for alpha in (0.3, -0.7):
        np.testing.assert_allclose(feasible_base_twist(model, phi, G[:, 0] * alpha),
                                   s_base[:, 0] * alpha, atol=1e-12)
    if name == "steer-icr-side":  # rim speed ∝ distance from the ICR (rotation about c)
        dist = np.linalg.norm(model.wheel_positions_m - ICR_B, axis=1)
        np.testing.assert_allclose(np.abs(G[:, 0]) / dist, np.abs(G[0, 0]) / dist[0], rtol=1e-12)
    else:
        np.testing.assert_allclose(G[:, 0], 1.0, rtol=1e-12)
    # the same identities catch a model that kept the parallel set's S = e_x
    wrong = steering_set(model.wheel_positions_m, np.zeros(4))
    assert float(np.abs(EXPECTED_S[name] @ wrong.s_expected)) < 0.8


# ------------------------------------------------------------------------------ lock-step runs
PUSH_S = (2.2, 3.7)  # the short runs' push (the shipped files push at 3-5 s and pull at 5.5-7.5 s)


def _short(name: str) -> Scenario:
    """The scenario's TCP step (0.5-1.5 s), then its push (same peak) in 2.2-3.7 s, no pull: 3.9 s."""
    sc = load_scenario(name)
    w = sc.wrenches[0].model_copy(update={"t_s": PUSH_S})
    return sc.model_copy(update={"wrenches": (w,), "duration_s": 3.9})


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], RunData]:
    """name -> RunData of the short run, made on first use (one lock-step run per set)."""
    tmp = tmp_path_factory.mktemp("steer")
    done: dict[str, RunData] = {}

    def get(name: str) -> RunData:
        if name not in done:
            p = tmp / f"{name}.mcap"
            summary = run_scenario(name, p, scenario=_short(name))
            assert summary.final_mode == "running"
            done[name] = load_run(p)
        return done[name]

    return get


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_emulator_base_moves_along_the_models_s(name: str, runs: Callable[[str], RunData]) -> None:
    _, cfg, model = _setup(name)
    d = runs(name)
    phi = np.asarray(cfg.controller.steering_rad)
    m = motion_metrics(d, model.wheel_positions_m, phi)
    assert m["travel"] > 0.1  # the push moved the base ...
    assert m["lateral_max"] <= 0.02 * m["rim_max"]  # ... without lateral slip ...
    assert m["path_dev"] <= 0.005  # ... about the ICR / along the diagonal
    if name == "steer-icr-side":
        assert m["yaw"] > 0.05  # it turns ...
        assert m["yaw"] == pytest.approx(m["travel"] / np.linalg.norm(ICR_B), rel=0.02)  # about c
    else:
        assert m["yaw"] <= 0.005  # it translates
    # judged against the parallel set's S the same motion is far off: the check can fail
    bad = motion_metrics(d, model.wheel_positions_m, np.zeros(4))
    assert bad["lateral_max"] > 0.2 * bad["rim_max"]


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_platform_push_moves_the_base_while_the_tcp_stays(name: str, runs: Callable[[str], RunData]) -> None:
    d = runs(name)
    push = d.t >= PUSH_S[0]
    m = push_metrics(d)  # (its TCP deviation over the whole run: the step's lag included)
    assert m["tcp_dev_max"] < PUSH_TCP_TOL_M
    base = d.truth["base_xytheta"][push]
    disp = base[-1, :2] - base[0, :2]
    s_xy = EXPECTED_S[name][:2] / np.linalg.norm(EXPECTED_S[name][:2])
    assert float(disp @ s_xy) > 0.1  # pushed forward along the feasible direction (W ≈ B at θ₀ = 0)


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_qp_wheel_forces_resultant_and_distribution(name: str, runs: Callable[[str], RunData]) -> None:
    _, cfg, model = _setup(name)
    d = runs(name)
    a = allocation_metrics(d, cfg, model.wheel_positions_m, model.wheel_radius_m)
    assert a["resultant_dev"] <= 1e-4  # gᵀf = (τ_R + τ_N)_ξ, to the log's 6 decimals
    assert a["dist_cycles"] > 50
    assert a["dist_dev"] <= 1e-4  # f = Q_u⁻¹ g τ_ξ / (gᵀQ_u⁻¹g)
    if name == "steer-icr-side":  # an equal split (g ignored) is far off: the check can fail
        assert a["equal_dev"] > 100 * a["dist_dev"]
    oc = one_cycle_check(d, cfg, model)
    assert not oc["bound_active"]
    assert oc["u_dev"] <= 1e-6  # the QP = the independent least-squares optimum
    # and it is the run's cycle (the arm torques up to the null-space target, taken by the
    # daemon one cycle before the first logged arm pose: 20 Nm/rad x ~2e-4 rad)
    assert oc["f_log_dev"] <= 1e-3 * max(1.0, float(np.abs(oc["f"]).max())) and oc["u_log_dev"] <= 1e-2
    assert oc["null_tcp_acc"] <= 1e-6
    # that cycle's wheel forces follow f ∝ Q_u⁻¹ g with this set's g (power-optimal Q_u from
    # the rim speeds); with the parallel set's g (wheels ignoring the ICR) they would not
    f = oc["f"][None, :]
    q_w = input_weights(cfg.controller.allocation,
                        d.cycle["wheel_vel"][oc["k"]] * model.wheel_radius_m)[None, :4]
    g = rolling_basis(model.wheel_positions_m, np.asarray(cfg.controller.steering_rad))[0][:, 0]
    assert np.abs(wheel_distribution(g, q_w, f @ g) - f).max() <= 1e-6 * np.abs(f).max()
    if name == "steer-icr-side":
        g0 = rolling_basis(model.wheel_positions_m, np.zeros(4))[0][:, 0]
        assert np.abs(wheel_distribution(g0, q_w, f @ g0) - f).max() > 0.05 * np.abs(f).max()


@pytest.mark.parametrize("name", STEERING_SCENARIOS)
def test_tcp_regulation_settles_with_the_set(name: str, runs: Callable[[str], RunData]) -> None:
    d = runs(name)
    # the step (0.5-1.5 s) and 1 s of settling before the push
    reg = _window(d, 0.0, PUSH_S[0])
    m = tcp_metrics(reg)
    assert m["step"] == pytest.approx(0.12)
    assert m["limited_cycles"] == 0
    assert not math.isnan(m["settle_5mm"])
    assert m["ss_err"] < 0.005  # mean over 1.2-2.2 s


def test_evaluate_steering_passes_on_the_short_runs(runs: Callable[[str], RunData]) -> None:
    """The experiment's evaluation (what ``rover-hil experiments`` reports) on the short runs."""
    short = {n: runs(n) for n in STEERING_SCENARIOS}
    r = evaluate_steering(short, {n: _short(n) for n in STEERING_SCENARIOS})
    assert len(r.rows) == 2 and len(r.relations) == 12
    assert r.passed, [x for x in r.relations if not x.passed]
    # the ICR run judged as if it were the diagonal set: its motion and its wheel forces fail
    r2 = evaluate_steering({"steer-diagonal": short["steer-icr-side"]},
                           {"steer-diagonal": _short("steer-diagonal")})
    failed = [x.text for x in r2.relations if not x.passed]
    assert any("moves along S" in x for x in failed) and any("distributed" in x for x in failed), failed
