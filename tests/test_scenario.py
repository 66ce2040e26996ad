"""Scenario files: schema, loader, shipped scenarios, and the pure helpers (property tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rover_hil.config.rover import load_config
from rover_hil.config.scenario import (
    DEFAULT_SCENARIO,
    TerrainPatch,
    TerrainSpec,
    WrenchSpec,
    list_scenarios,
    load_scenario,
    parse_scenario,
)
from rover_hil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ["wheel-distribution-force", "wheel-distribution-power", "qr-sweep-0.1", "qr-sweep-1",
           "qr-sweep-1000", "tcp-regulation", "platform-push", "torque-limit"]


@pytest.fixture(scope="module")
def cfg():
    return load_config(ROOT / "configs" / "sim.yaml")


def test_shipped_names_are_the_contract() -> None:
    assert set(SHIPPED) <= set(list_scenarios())
    assert DEFAULT_SCENARIO == "tcp-regulation"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_applies_to_the_sim_config(name: str, cfg) -> None:
    sc = load_scenario(name)
    assert sc.name == name and sc.description
    sc.check_against(cfg)
    c2 = sc.apply(cfg)
    assert c2.controller.mode == ("platform" if sc.setpoint.kind == "platform" else "whole_body")
    assert sc.duration_s >= 5.0  # long enough for a 5 s golden run


def test_paper_parameters(cfg) -> None:
    for qr in ("0.1", "1", "1000"):
        c = load_scenario(f"qr-sweep-{qr}").apply(cfg)
        assert c.controller.allocation.q_r_platform[0] == float(qr)
        assert c.controller.allocation.q_u == "power"
    for q in ("force", "power"):
        sc = load_scenario(f"wheel-distribution-{q}")
        c = sc.apply(cfg)
        assert c.controller.allocation.q_u == q
        assert c.controller.platform.stiffness[0] == 1500.0 and c.controller.limits.wheel_force_n == 100.0
        # rear wheels (x = -0.35 m) on low friction, front ones (x = +0.35 m) on 1.0
        assert sc.terrain.friction_at(-0.35, 0.3) < 0.5 and sc.terrain.friction_at(0.35, 0.3) == 1.0
        xs = [sc.platform_setpoint(t)[0] for t in np.linspace(0, sc.duration_s, 200)]
        assert max(abs(x) for x in xs) < 0.35  # no wheel crosses the patch edge
    tl = load_scenario("torque-limit").apply(cfg)
    assert tl.controller.limits.arm_torque_nm[1] == 5.0
    assert tl.controller.allocation.q_n[1:] == (0.1,) * 6
    push = load_scenario("platform-push")
    assert {w.body for w in push.wrenches} == {"base"}
    assert push.setpoint_offset(3.0)[0].tolist() == [0.0, 0.0, 0.0]


def test_bad_files_name_field_and_choices(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"wrenches\.0\.body.*'tcp' or 'base'"):
        parse_scenario("name: x\nwrenches: [{body: arm, t_s: [0, 1]}]")
    with pytest.raises(ConfigError, match=r"faults\.0.*node_silent"):
        parse_scenario("name: x\nfaults: [{kind: nope, bus: arm}]")
    with pytest.raises(ConfigError, match="unknown key"):
        parse_scenario("name: x\nterrian: {}")
    with pytest.raises(ConfigError, match="strictly increasing"):
        parse_scenario("name: x\nsetpoint: {kind: tcp, waypoints: [{t_s: 1, pos_m: [0,0,0]}, {t_s: 1, pos_m: [0,0,0]}]}")
    with pytest.raises(ConfigError, match="xytheta"):
        parse_scenario("name: x\nsetpoint: {kind: platform, waypoints: [{t_s: 0, pos_m: [0,0,0]}]}")
    with pytest.raises(ConfigError, match="valid: .*tcp-regulation"):
        load_scenario("no-such-scenario")
    p = tmp_path / "other-name.yaml"
    p.write_text("name: mismatch\n")
    with pytest.raises(ConfigError, match="file stem"):
        load_scenario(p)


def test_fault_bus_and_node_checked_against_config(cfg) -> None:
    with pytest.raises(ConfigError, match=r"faults\.0\.bus.*valid: \['arm', 'wheels'\]"):
        parse_scenario("name: x\nfaults: [{kind: bus_off, bus: can7, t_s: 1}]").check_against(cfg)
    with pytest.raises(ConfigError, match=r"faults\.0\.node: 9"):
        parse_scenario("name: x\nfaults: [{kind: node_silent, bus: arm, node: 9, t_s: 1}]").check_against(cfg)
    with pytest.raises(ConfigError, match="config_overrides"):
        parse_scenario("name: x\nconfig_overrides: {controller.nope: 1}").apply(cfg)


times = st.floats(min_value=0.0, max_value=20.0, allow_nan=False)
vec = st.tuples(*[st.floats(-2.0, 2.0, allow_nan=False)] * 3)


@settings(max_examples=60, deadline=None)
@given(ts=st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=6, unique=True),
       data=st.data())
def test_setpoint_interpolation_properties(ts: list[float], data: st.DataObject) -> None:
    ts = sorted(ts)
    if any(b - a < 1e-3 for a, b in zip(ts, ts[1:], strict=False)):
        return
    pos = [data.draw(vec) for _ in ts]
    wps = ", ".join(f"{{t_s: {t!r}, pos_m: {list(p)!r}}}" for t, p in zip(ts, pos, strict=True))
    sc = parse_scenario(f"name: x\nsetpoint: {{kind: tcp, waypoints: [{wps}]}}")
    for t, p in zip(ts, pos, strict=True):  # passes through every waypoint
        np.testing.assert_allclose(sc.setpoint_offset(t)[0], p, atol=1e-9)
    np.testing.assert_allclose(sc.setpoint_offset(ts[-1] + 5.0)[0], pos[-1])  # held after the last
    np.testing.assert_allclose(sc.setpoint_offset(0.0)[0], pos[0])  # held before the first
    t = data.draw(times)
    got = sc.setpoint_offset(t)[0]
    lo, hi = np.min(pos, axis=0), np.max(pos, axis=0)
    assert np.all(got >= lo - 1e-9) and np.all(got <= hi + 1e-9)  # never overshoots
    np.testing.assert_allclose(sc.setpoint_offset(t)[1], 0.0)


@settings(max_examples=100, deadline=None)
@given(a=st.floats(0.0, 10.0), d=st.floats(0.01, 5.0), t=times,
       profile=st.sampled_from(["constant", "ramp", "half_sine"]))
def test_wrench_profile_bounded_and_zero_outside(a: float, d: float, t: float, profile: str) -> None:
    w = WrenchSpec(body="tcp", t_s=(a, a + d), force_n=(10.0, 0.0, 0.0), profile=profile)
    s = w.scale_at(t)
    assert 0.0 <= s <= 1.0
    if not a <= t < a + d:
        assert s == 0.0


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(-20, 20), mu1=st.floats(0, 2), mu2=st.floats(0, 2))
def test_terrain_last_patch_wins(x: float, y: float, mu1: float, mu2: float) -> None:
    terr = TerrainSpec(default_friction=0.7, patches=(
        TerrainPatch(x_m=(-5, 5), y_m=(-5, 5), friction=mu1),
        TerrainPatch(x_m=(0, 10), y_m=(-1, 1), friction=mu2)))
    want = mu2 if (0 <= x < 10 and -1 <= y < 1) else mu1 if (-5 <= x < 5 and -5 <= y < 5) else 0.7
    assert terr.friction_at(x, y) == want


def test_wrenches_sum_per_body() -> None:
    sc = parse_scenario("""name: x
wrenches:
  - {body: base, t_s: [0, 2], force_n: [10, 0, 0]}
  - {body: base, t_s: [1, 3], force_n: [0, 5, 0], torque_nm: [0, 0, 1], profile: ramp}
  - {body: tcp, t_s: [0, 1], force_n: [0, 0, -3]}
""")
    w = sc.wrenches_at(1.5)
    np.testing.assert_allclose(w["base"], [10, 1.25, 0, 0, 0, 0.25])
    np.testing.assert_allclose(w["tcp"], 0.0)
