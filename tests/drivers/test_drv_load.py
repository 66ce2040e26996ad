from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.demo import arm_actuators, wheels_actuators
from drivers.errors import SpecError
from drivers.load import (
    bus_frame_set,
    bus_load,
    frame_bits_worst_case,
    load_report,
    max_rate_hz,
)


def test_frame_bits_known_values():
    assert frame_bits_worst_case(8) == 135  # textbook worst case, 11-bit ID
    assert frame_bits_worst_case(0) == 55
    assert frame_bits_worst_case(1) == 65
    with pytest.raises(SpecError, match="0..8"):
        frame_bits_worst_case(9)


@given(st.integers(0, 7))
def test_frame_bits_monotone(d):
    assert 8 <= frame_bits_worst_case(d + 1) - frame_bits_worst_case(d) <= 10


def test_default_wheels_bus_fits_budget_at_250hz():
    r = load_report(wheels_actuators(), 250.0, 1_000_000)
    assert r.ok and r.load <= 0.70
    assert r.load == pytest.approx((2640 * 250 + 8 * 50 * 65) / 1e6)
    assert r.max_rate_hz >= 250.0
    # at the highest feasible rate the load equals the budget
    assert bus_load(bus_frame_set(wheels_actuators()), r.max_rate_hz, 1_000_000) == pytest.approx(0.70)


def test_tpdo2_every_cycle_would_exceed_budget():
    import dataclasses
    acts = [dataclasses.replace(a, tpdo2_every=1) for a in wheels_actuators()]
    r = load_report(acts, 250.0, 1_000_000)
    assert not r.ok
    assert r.max_rate_hz < 250.0


def test_arm_bus_load():
    r = load_report(arm_actuators(), 250.0, 1_000_000)
    assert r.load == pytest.approx((2250 * 250 + 6 * 50 * 65) / 1e6)


@given(st.floats(1, 5000), st.sampled_from([125_000, 250_000, 500_000, 1_000_000]))
def test_load_linear_in_rate(rate, bitrate):
    fs = bus_frame_set(arm_actuators())
    l1 = bus_load(fs, rate, bitrate)
    l2 = bus_load(fs, 2 * rate, bitrate)
    per = fs.periodic_bits_per_s / bitrate
    assert l2 - per == pytest.approx(2 * (l1 - per))
    assert max_rate_hz(fs, bitrate, 0.7) * fs.bits_per_cycle + fs.periodic_bits_per_s <= (
        0.7 * bitrate + 1e-6)


def test_plain_pairs_api():
    assert bus_load([(8, 2)], 1000, 1_000_000, periodic_extra=[(0, 100)]) == pytest.approx(
        (270_000 + 5500) / 1e6)
