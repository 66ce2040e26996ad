"""Pure parts of the daemon: odometry, the safety supervisor, loop timing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.daemon.estimator import OdometryEstimator
from rover_hil.daemon.safety import CycleFacts, Mode, SafetySupervisor, Trigger
from rover_hil.daemon.timing import LoopTiming
from rover_hil.errors import LifecycleError

WHEELS = np.array([[0.35, 0.30], [0.35, -0.30], [-0.35, 0.30], [-0.35, -0.30]])
R = 0.1


def _run(est: OdometryEstimator, omega: np.ndarray, steer: np.ndarray, n: int, dt: float = 0.004):
    out = None
    for _ in range(n):
        out = est.update(q_arm_rad=np.zeros(6), dq_arm_rad_s=np.zeros(6), steer_rad=steer,
                         wheel_omega_rad_s=omega, dt_s=dt)
    return out


def test_straight_odometry_integrates_rim_speed() -> None:
    est = OdometryEstimator(WHEELS, R)
    out = _run(est, np.full(4, 5.0), np.zeros(4), 250)  # 0.5 m/s for 1 s
    np.testing.assert_allclose(out.base_xytheta, [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.twist_base_b, [0.5, 0.0, 0.0])


def test_spinning_rear_wheels_do_not_fool_odometry() -> None:
    """Rear wheels slipping (over-reading) -> the least-reading wheel is used."""
    est = OdometryEstimator(WHEELS, R)
    out = _run(est, np.array([2.0, 2.0, 30.0, 30.0]), np.zeros(4), 250)
    np.testing.assert_allclose(out.base_xytheta[0], 0.2, atol=1e-12)


def test_turn_in_place_steering() -> None:
    """Wheels tangent to a circle round the centre: pure rotation, ICR at the origin."""
    phi = np.arctan2(WHEELS[:, 0], -WHEELS[:, 1])  # rolling direction perpendicular to the radius
    rad = np.hypot(WHEELS[:, 0], WHEELS[:, 1])
    omega_base = 0.5  # rad/s
    est = OdometryEstimator(WHEELS, R)
    out = _run(est, rad * omega_base / R * np.ones(4), phi, 250)
    np.testing.assert_allclose(out.twist_base_b, [0.0, 0.0, omega_base], atol=1e-9)
    np.testing.assert_allclose(out.base_xytheta, [0.0, 0.0, 0.5], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.one_of(st.floats(-1e6, 1e6), st.just(float('nan')), st.just(float('inf'))), min_size=4, max_size=4))
def test_odometry_never_goes_non_finite(omega: list[float]) -> None:
    est = OdometryEstimator(WHEELS, R)
    out = _run(est, np.array(omega), np.zeros(4), 3)
    assert np.all(np.isfinite(out.base_xytheta))


def test_supervisor_lifecycle_and_latching() -> None:
    sup = SafetySupervisor(deadline_miss_limit=3)
    with pytest.raises(LifecycleError, match="allowed from init"):
        sup.advance(Mode.RUNNING)
    sup.advance(Mode.CONFIGURED)
    sup.advance(Mode.ENABLED)
    sup.advance(Mode.RUNNING)
    assert sup.evaluate(CycleFacts()) == []
    assert sup.evaluate(CycleFacts(consecutive_deadline_misses=2)) == []
    fired = sup.evaluate(CycleFacts(consecutive_deadline_misses=3, stale_nodes=("arm:2",)))
    assert {t for t, _ in fired} == {Trigger.DEADLINE_MISSES, Trigger.STALE_FEEDBACK}
    assert sup.trip(fired) is True
    assert sup.mode is Mode.SAFE
    # latched: a quiet cycle does not leave safe, and trip again is no new transition
    assert sup.trip(sup.evaluate(CycleFacts())) is False
    assert sup.mode is Mode.SAFE
    with pytest.raises(LifecycleError):
        sup.advance(Mode.RUNNING)
    assert sup.fault_reset() is True
    assert sup.mode is Mode.ENABLED
    sup.advance(Mode.RUNNING)


@pytest.mark.parametrize("facts, trig", [
    (CycleFacts(fault_nodes=("wheels:3",)), Trigger.DRIVE_FAULT),
    (CycleFacts(emcy=("arm:2 code 0x2310",)), Trigger.EMCY),
    (CycleFacts(bus_off=("wheels",)), Trigger.BUS_ERROR),
    (CycleFacts(qp_failed=True), Trigger.QP_FAILURE),
    (CycleFacts(estop=True), Trigger.ESTOP),
    (CycleFacts(setpoint_stale=True), Trigger.SETPOINT_STALE),
    (CycleFacts(non_finite_state=True), Trigger.NON_FINITE_STATE),
    (CycleFacts(not_enabled=("arm:3 switch_on_disabled",)), Trigger.DRIVE_NOT_ENABLED),
])
def test_each_trigger(facts: CycleFacts, trig: Trigger) -> None:
    sup = SafetySupervisor(deadline_miss_limit=5)
    assert [t for t, _ in sup.evaluate(facts)] == [trig]


def test_timing_counts_misses() -> None:
    t = LoopTiming(4_000_000, window=16)
    for i in range(40):
        t.add_stage("compute", 50_000 + i)
        t.add_period(4_000_000 + (100_000 if i % 2 else -100_000))
        t.end_cycle(missed_deadline=i in (10, 11, 12, 30))
    s = t.summary()
    assert s["overruns"] == 4 and s["max_consecutive_misses"] == 3
    assert s["stages"]["compute"]["max_us"] == pytest.approx(50.04)
    assert s["period_error"]["median_us"] == pytest.approx(100.0)
    assert s["late_periods"] == 0 and s["late_fraction"] == 0.0  # +2.5 % is on time


def test_timing_late_periods_and_their_distribution() -> None:
    """Late = more than +10 % of nominal, binned by the excess over the whole run (not the window)."""
    t = LoopTiming(4_000_000, window=16)
    excess = [0.0, 0.10, 0.11, 0.25, 0.26, 0.5, 0.51, 1.0, 1.01, 3.0] + [0.0] * 90
    for e in excess:
        t.add_period(round(4_000_000 * (1 + e)))
    s = t.summary()
    assert s["late_periods"] == 8 and s["late_fraction"] == pytest.approx(0.08)
    assert s["late_histogram"] == {"+10..25%": 2, "+25..50%": 2, "+50..100%": 2, ">+100%": 2}
    assert s["nominal_period_us"] == 4000.0


def test_a_realtime_run_that_did_not_hold_its_rate_says_so() -> None:
    from types import SimpleNamespace

    from rover_hil.cli.common import holding_the_rate

    ok = SimpleNamespace(timing={"late_fraction": 0.003, "overruns": 0, "nominal_period_us": 4000.0})
    assert holding_the_rate(ok) == ""
    bad = SimpleNamespace(timing={"late_fraction": 0.2, "overruns": 7, "max_consecutive_misses": 3,
                                  "nominal_period_us": 4000.0})
    msg = holding_the_rate(bad)
    assert "4.0 ms" in msg and "20.0 %" in msg and "7 deadline misses (longest run 3)" in msg


def test_loop_timing_figures_are_numpys_percentiles_to_the_bit() -> None:
    """RingStat's median and p99 equal ``np.percentile`` (linear) on the window, bit for bit,
    for windows short and full, with the oldest replaced once full."""
    from rover_hil.daemon.timing import RingStat

    rng = np.random.default_rng(11)
    for window in (1, 2, 7, 100, 1000):
        rs = RingStat(window)
        values = rng.exponential(250.0, size=window + 37)
        for k, v in enumerate(values, start=1):
            rs.add(float(v))
            if k % 13 == 0 or k in (1, window, window + 37):
                w = values[max(0, k - window):k]
                fig = rs.figures()
                assert (fig.median_us, fig.p99_us) == (float(np.percentile(w, 50.0)), float(np.percentile(w, 99.0)))
                assert fig.max_us == float(values[:k].max())
