"""Config validation: the shipped configs load; bad values name the field and the valid choices."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from rover_hil.config.rover import RoverConfig, load_config, parse_config
from rover_hil.errors import ConfigError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _sim_data() -> dict:
    return yaml.safe_load((CONFIGS / "sim.yaml").read_text())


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
    data = _sim_data()
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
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
