"""Config validation: the shipped configs load; bad values name the field and the valid choices;
the strict YAML/JSON loading and the preflight of start-up (issue 13)."""

from __future__ import annotations

import json
import math
import os
import time
import typing
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from rover_hil.config.addresses import check_can_channel, check_zenoh_endpoint
from rover_hil.config.fields import Range, short
from rover_hil.config.preflight import preflight
from rover_hil.config.rover import RoverConfig, load_config, parse_config
from rover_hil.config.scenario import Scenario, parse_scenario
from rover_hil.config.yamlio import (
    MAX_ALIASES,
    MAX_FILE_BYTES,
    load_yaml,
    loads_json_strict,
    read_text_file,
)
from rover_hil.errors import ConfigError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _sim_data() -> dict:
    return yaml.safe_load((CONFIGS / "sim.yaml").read_text())


def _sim_data_with(path: tuple, value: object) -> dict:
    """sim.yaml's data with the field at ``path`` (keys and list indices) set to ``value``."""
    data = _sim_data()
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("name", ["lru.yaml", "sim.yaml"])
def test_shipped_configs_load(name: str) -> None:
    cfg = load_config(CONFIGS / name)
    assert cfg.rover_id == "lru"
    assert [a.name for a in cfg.wheels()] == ["wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr"]
    assert [a.node for a in cfg.arm()] == [1, 2, 3, 4, 5, 6]
    assert cfg.urdf_path.exists()
    assert cfg.controller.impedance.stiffness_trans_n_m == 450.0
    assert cfg.controller.impedance.stiffness_rot_nm_rad == 12.5
    assert cfg.controller.impedance.damping_ratio == 0.5
    assert cfg.source_yaml == (CONFIGS / name).read_text()


def test_config_is_immutable() -> None:
    cfg = load_config(CONFIGS / "sim.yaml")
    with pytest.raises(ValidationError):  # frozen models
        cfg.rate_hz = 1000.0  # type: ignore[misc]
    with pytest.raises(ValidationError):
        cfg.controller.impedance.stiffness_trans_n_m = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("path", "value", "expect"),
    [
        (("controller", "allocation", "q_u"), "fast", "controller.allocation.q_u: invalid value 'fast'; allowed: 'force' or 'power'"),
        (("controller", "mode"), "arm_only", "allowed: 'whole_body' or 'platform'"),
        (("buses", "wheels", "interface"), "pcan", "'socketcan', 'rover_hil_burst', 'udp_multicast' or 'virtual'"),
        (("rate_hz",), -5, "rate_hz"),
        (("controller", "allocation", "q_r"), [1, 1], "controller.allocation.q_r"),
        (("controller", "impedance", "stiffnes_trans_n_m"), 3.0, "unknown key"),
        (("actuators", 0, "node"), 200, "actuators.0.node"),
    ],
)
def test_bad_value_names_field(path: tuple, value: object, expect: str) -> None:
    data = _sim_data_with(path, value)
    with pytest.raises(ConfigError) as info:
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS)
    assert expect in str(info.value)


def test_cross_checks() -> None:
    data = _sim_data()
    data["actuators"][1]["node"] = data["actuators"][0]["node"]
    with pytest.raises(ConfigError, match="used twice"):
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS)
    data = _sim_data()
    data["buses"]["arm"]["port"] = data["buses"]["wheels"]["port"]
    with pytest.raises(ConfigError, match="own UDP port"):
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS)
    data = _sim_data()
    data["actuators"][0]["bus"] = "can7"
    with pytest.raises(ConfigError, match=r"valid: \['arm', 'wheels'\]"):
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS)


def test_not_yaml_and_not_mapping() -> None:
    with pytest.raises(ConfigError, match="not valid YAML"):
        parse_config("a: [1, 2", base_dir=CONFIGS)
    with pytest.raises(ConfigError, match="mapping"):
        parse_config("- 1\n- 2\n", base_dir=CONFIGS)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(CONFIGS / "does-not-exist.yaml")


def test_overrides_validate_and_hash() -> None:
    cfg = load_config(CONFIGS / "sim.yaml")
    cfg2 = cfg.with_overrides({"controller.limits.arm_torque_nm": [18, 5, 18, 6.8, 6.8, 6.8]})
    assert cfg2.controller.limits.arm_torque_nm[1] == 5.0
    assert cfg.controller.limits.arm_torque_nm[1] == 18.0
    with pytest.raises(ConfigError, match="no such key"):
        cfg.with_overrides({"controller.allocation.qq": 1})
    assert len(cfg.config_hash) == 16
    # the hash names the resolved config: an override changes it, the same override gives the same
    assert cfg2.config_hash != cfg.config_hash
    assert cfg.with_overrides({"controller.limits.arm_torque_nm": [18, 5, 18, 6.8, 6.8, 6.8]}).config_hash \
        == cfg2.config_hash
    assert load_config(CONFIGS / "sim.yaml").config_hash == cfg.config_hash


def test_config_hash_names_model_files_by_content(tmp_path: Path) -> None:
    """The same URDF bytes elsewhere (a replay's extracted attachment) keep the hash; one
    changed byte changes it."""
    cfg = load_config(CONFIGS / "sim.yaml")
    data = cfg.urdf_path.read_bytes()
    (tmp_path / "same.urdf").write_bytes(data)
    (tmp_path / "other.urdf").write_bytes(data + b"\n")
    assert cfg.with_overrides({"urdf": str(tmp_path / "same.urdf")}).config_hash == cfg.config_hash
    assert cfg.with_overrides({"urdf": str(tmp_path / "other.urdf")}).config_hash != cfg.config_hash


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(["rate_hz", "rover_id", "urdf", "controller", "safety"]),
                       st.one_of(st.none(), st.integers(), st.floats(allow_nan=True), st.text(max_size=5),
                                 st.lists(st.integers(), max_size=3))))
def test_random_garbage_is_config_error_or_valid(patch: dict) -> None:
    """Whatever is thrown at the loader, it is either a valid config or a ConfigError."""
    data = _sim_data()
    data.update(patch)
    try:
        cfg = parse_config(yaml.safe_dump(data), base_dir=CONFIGS)
    except ConfigError as err:
        assert str(err)
    else:
        assert isinstance(cfg, RoverConfig)


# --- issue 13: one validation mechanism, strict YAML, the preflight of start-up -----------------
def _numbers_without_range(tp: object, where: str, out: list[str], seen: set) -> None:
    """Every float / int reachable in ``tp`` must carry a :class:`Range` (collects the ones that do not)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        if args[0] in (int, float):
            if not any(isinstance(m, Range) for m in args[1:]):
                out.append(where)
            return
        _numbers_without_range(args[0], where, out, seen)
        return
    if tp in (int, float):
        out.append(where)
        return
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        if tp in seen:
            return
        seen.add(tp)
        for name, f in tp.model_fields.items():
            if f.exclude:
                continue
            anno = f.annotation if not f.metadata else typing.Annotated[(f.annotation, *f.metadata)]
            _numbers_without_range(anno, f"{tp.__name__}.{name}", out, seen)
        return
    for a in args:
        if a is not Ellipsis:
            _numbers_without_range(a, where, out, seen)


@pytest.mark.parametrize("model", [RoverConfig, Scenario])
def test_every_number_of_the_schema_has_a_range(model: type[BaseModel]) -> None:
    missing: list[str] = []
    _numbers_without_range(model, model.__name__, missing, set())
    assert missing == []


@pytest.mark.parametrize(("path", "value", "expect"), [
    (("rate_hz",), 1e-9, "rate_hz: 1e-09 is out of range; valid: 1 to 2000 Hz"),
    (("rate_hz",), float("nan"), "rate_hz: nan is not a finite number; valid: 1 to 2000 Hz"),
    (("actuators", 4, "position_limits_rad"), [1.6, -1.6],
     "actuators.4.position_limits_rad: lower 1.6 must be below upper -1.6"),
    (("actuators", 0, "counts_per_rev"), 10**30, "actuators.0.counts_per_rev: 1000000"),
    (("loop", "timing_window"), 10**12, "loop.timing_window: 1000000000000 is out of range; valid: 10 to 1000000 cycles"),
    (("safety", "setpoint_ttl_max_s"), float("inf"), "safety.setpoint_ttl_max_s: inf is not a finite number"),
    (("controller", "platform", "damping"), [1, 1, -1], "controller.platform.damping.2: -1.0 is out of range; valid: 0 to 100000 Nms/rad"),
    (("buses", "wheels", "channel"), "239.1.2.3:4000", "give the port in 'port'"),
    (("buses", "arm", "port"), None, "buses.arm: port: rover_hil_burst needs a 'port'"),
    (("telemetry", "connect"), ["udp/host_name:1"], "telemetry.connect.0: 'udp/host_name:1': 'host_name' is not a host name"),
    (("controller", "impedance", "stiffnes_trans_n_m"), 1.0,
     "unknown key (check the spelling); valid keys here: damping_ratio, feedforward,"),
    (("actuators", 2, "joint"), "wheel_fl_joint", "actuators.2.joint: 'wheel_fl_joint' is already the joint of 'wheel_fl'"),
])
def test_numbers_and_addresses_name_the_valid_range(path: tuple, value: object, expect: str) -> None:
    data = _sim_data_with(path, value)
    with pytest.raises(ConfigError) as info:
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS, source="x.yaml")
    assert str(info.value).startswith("x.yaml: ")
    assert expect in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tls/[::1]:7447", "quic/rover.local:7447",
                                "tcp/0.0.0.0:0", "tcp/localhost:7447#iface=lo", "unixsock-stream//tmp/z.sock"])
def test_good_zenoh_endpoints(ep: str) -> None:
    assert check_zenoh_endpoint(ep) == ep


@pytest.mark.parametrize(("ep", "why"), [
    ("tcp:127.0.0.1", "no '/'"), ("tcp/127.0.0.1", "no <host>:<port>"), ("carrier/1.2.3.4:5", "unknown protocol"),
    ("tcp/127.0.0.1:99999", "port '99999'"), ("tcp/300.1.1.1:7447", "not an IPv4 address"),
    ("tls/[::g]:7447", "not an IPv6 address"), ("tcp/", "no address"), ("", "not a zenoh endpoint"),
])
def test_bad_zenoh_endpoints(ep: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        check_zenoh_endpoint(ep)


@pytest.mark.parametrize(("interface", "channel", "ok"), [
    ("udp_multicast", "239.74.163.2", True), ("rover_hil_burst", "224.0.0.1", True),
    ("udp_multicast", "10.0.0.1", False), ("udp_multicast", "ff02::1", False), ("rover_hil_burst", "can0", False),
    ("socketcan", "can0", True), ("socketcan", "vcan_long_name_x", False), ("socketcan", "can 0", False),
    ("virtual", "rover-hil-123-wheels", True),
])
def test_can_channels(interface: str, channel: str, ok: bool) -> None:
    if ok:
        assert check_can_channel(interface, channel) == channel
    else:
        with pytest.raises(ValueError, match="valid"):
            check_can_channel(interface, channel)


def test_position_limits_must_fit_the_drives_32_bit_position() -> None:
    data = _sim_data()
    data["actuators"][4].update(gear_ratio=10_000, counts_per_rev=1 << 26)
    with pytest.raises(ConfigError, match=r"actuators\.4: position_limits_rad: -1\.6 rad is beyond the "
                                          r"drive's 32-bit position .* valid: \|limit\| up to 0\.0201\d* rad"):
        parse_config(yaml.safe_dump(data), base_dir=CONFIGS)


def test_duplicate_keys_are_errors_with_their_line() -> None:
    with pytest.raises(ConfigError, match=r"^f\.yaml: line 3: duplicate key 'b' \(first at line 2\)"):
        load_yaml("a: 1\nb: 2\nb: 3\n", source="f.yaml")
    with pytest.raises(ConfigError, match=r"line 2: duplicate key 'x'"):
        load_yaml("top:\n  - {x: 1, x: 2}\n", source="f.yaml")
    with pytest.raises(ConfigError, match=r"line 3: duplicate key 'duration_s'"):
        parse_scenario("name: x\nduration_s: 1\nduration_s: 2\n", source="f.yaml")
    # a merge key is not a duplicate of the keys it merges
    assert load_yaml("a: &x {p: 1, q: 2}\nb: {<<: *x, q: 3}\n", source="f") == {"a": {"p": 1, "q": 2},
                                                                                 "b": {"p": 1, "q": 3}}


def test_alias_bombs_are_refused_fast() -> None:
    levels = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=f"more than {MAX_ALIASES} YAML aliases"):
        load_yaml("\n".join(levels), source="bomb.yaml")
    # few aliases on a large base: the expanded size is what counts
    wide = "b0: &b0 [" + ", ".join(["1"] * 5000) + "]\n"
    wide += "".join(f"b{i}: &b{i} [*b{i - 1}, *b{i - 1}, *b{i - 1}]\n" for i in range(1, 6))
    with pytest.raises(ConfigError, match="more than 100000 values once its aliases are expanded"):
        load_yaml(wide, source="wide.yaml")
    with pytest.raises(ConfigError, match="refers to the value it is in"):
        load_yaml("a: &a [1, *a]\n", source="loop.yaml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml("[" * 100_000, source="deep.yaml")
    assert time.monotonic() - t0 < 10.0
    assert load_yaml("a: &v 1\nb: *v\n", source="ok") == {"a": 1, "b": 1}  # a few aliases are fine


def test_yaml_errors_are_one_line() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config("a: [1, 2\n", source="f.yaml")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("f.yaml: not valid YAML: line ") and "column" in msg


def test_files_that_are_not_small_utf8_regular_files(tmp_path: Path) -> None:
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (MAX_FILE_BYTES + 1))
    with pytest.raises(ConfigError, match="larger than 1024 KiB"):
        load_config(big)
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"rover_id: \xe9\n")
    with pytest.raises(ConfigError, match=r"not UTF-8 text \(byte 0xe9 at offset 10\)"):
        load_config(latin)
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):  # (opening it would block)
        read_text_file(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(tmp_path)


def test_strict_json_names_the_duplicate_key_and_its_line() -> None:
    text = '{\n "a": 1,\n "b": {"a": 2, "c": [1, {"d": 1}]},\n "a": 3\n}'
    with pytest.raises(ConfigError, match=r"line 4: duplicate key 'a'"):
        loads_json_strict(text)
    with pytest.raises(ConfigError, match=r"line 3: duplicate key 'x'"):
        loads_json_strict('{"o": {\n "x": 1,\n "x": 2}}')
    ok = '{"a": [1, 2.5, "s", null, true], "b": {"c": {}}, "d": "\\"a\\": 1"}'
    assert loads_json_strict(ok) == json.loads(ok)
    with pytest.raises(ValueError):
        loads_json_strict('{"a": 1,}')


def test_short_is_bounded_on_huge_values() -> None:
    x: list = ["lol"] * 10
    for _ in range(9):
        x = [x] * 10  # 10**10 strings, shared
    t0 = time.monotonic()
    text = short(x)
    assert len(text) <= 60 and time.monotonic() - t0 < 1.0
    assert short(float("nan")) == "nan" and "..." in short("a" * 500) and len(short("a" * 500)) <= 60


def test_overrides_keep_the_source_and_show_short_values() -> None:
    cfg = load_config(CONFIGS / "sim.yaml")
    assert cfg.source.endswith("sim.yaml") and cfg.with_overrides({"rate_hz": 500}).source == cfg.source
    with pytest.raises(ConfigError) as info:
        cfg.with_overrides({"rate_hz": ["x" * 1000] * 1000})
    assert len(str(info.value)) < 400


# --- preflight: what start-up checks, in-process -----------------------------------------------
@pytest.mark.parametrize("name", ["lru.yaml", "sim.yaml"])
def test_preflight_passes_the_shipped_configs(name: str) -> None:
    warned: list[str] = []
    report = preflight(load_config(CONFIGS / name), warn=warned.append)
    assert report.findings == () and warned == []
    assert [b.name for b in report.bus_loads] == ["wheels", "arm"]
    assert all(0.0 < b.load <= b.budget for b in report.bus_loads)


def _sim_with(mutate) -> RoverConfig:
    data = _sim_data()
    mutate(data)
    return parse_config(yaml.safe_dump(data), base_dir=CONFIGS, source="x.yaml")


def _swap_arm_joints(d: dict) -> None:
    d["actuators"][8]["joint"], d["actuators"][9]["joint"] = "arm_joint_2", "arm_joint_1"


def _set_in(*path: object, value: object):
    def mutate(d: dict) -> None:
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return mutate


@pytest.mark.parametrize(("mutate", "expect"), [
    (_swap_arm_joints, "x.yaml: actuators.8.joint: 'arm_joint_2', but the controller's model drives arm_1 as 'arm_joint_1'"),
    (_set_in("actuators", 0, "joint", value="steer_fl_joint"),
     "actuators.4.joint: 'steer_fl_joint' is already the joint of 'wheel_fl'"),
    (_set_in("controller", "tcp_frame", value="tool0"), "controller.tcp_frame: 'tool0' is not a frame of urdf/lru.urdf"),
    (_set_in("actuators", 8, "max_torque_permille", value=2000),
     "actuators.8.max_torque_permille: 2000 ‰ is 36 Nm at the joint, above the URDF effort of arm_joint_1 (18 Nm); valid: up to 1000 ‰"),
    (_set_in("actuators", 8, "max_torque_permille", value=500),
     "controller.limits.arm_torque_nm.0: 18 Nm is above what arm_1's drive gives (500 ‰ = 9 Nm)"),
    (_set_in("controller", "limits", "wheel_force_n", value=400.0),
     "controller.limits.wheel_force_n: 400 N is 40 Nm at the wheel radius 0.1 m, above wheel_fl's URDF effort (30 Nm); valid: up to 300 N"),
    (_set_in("controller", "nullspace", "target_rad", value=[0, 2.5, 0, 0, 0, 0]),
     "controller.nullspace.target_rad.1: 2.5 rad is outside the URDF limits of arm_joint_2"),
    (_set_in("controller", "steering_rad", value=[1.7, 0, 0, 0]),
     "controller.steering_rad.0: 1.7 rad is outside the URDF limits of steer_fl_joint ([-1.6, 1.6] rad)"),
    (_set_in("eds", "csp", value="eds/cia402_cst.eds"), "eds.csp: "),
])
def test_preflight_names_the_field(mutate, expect: str) -> None:
    cfg = _sim_with(mutate) if "already the joint" not in expect else None
    if cfg is None:
        with pytest.raises(ConfigError, match=expect):
            _sim_with(mutate)
        return
    with pytest.raises(ConfigError) as info:
        preflight(cfg)
    assert expect in str(info.value)
    assert str(info.value).startswith("x.yaml: ")


def test_preflight_checks_steering_against_the_drive_limits() -> None:
    def mutate(d: dict) -> None:
        d["actuators"][4]["position_limits_rad"] = [-1.0, 1.0]
        d["controller"]["steering_rad"] = [1.2, 0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match=r"steering_rad\.0: 1\.2 rad is outside steer_fl's position_limits_rad"):
        preflight(_sim_with(mutate))


def test_preflight_reports_the_bus_load_as_a_finding() -> None:
    cfg = _sim_with(_set_in("rate_hz", value=1000))
    warned: list[str] = []
    report = preflight(cfg, warn=warned.append)
    assert warned == list(report.findings) and len(report.findings) == 2
    loads = {b.name: b for b in report.bus_loads}
    assert any(f.startswith("buses.wheels: the load ") and "exceeds the budget" in f for f in report.findings)
    assert math.isclose(loads["wheels"].max_rate_hz, 255, abs_tol=1) and loads["wheels"].over_budget
