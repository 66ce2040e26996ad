"""Item 10: every invalid field of the config and of scenarios.

Every leaf of ``configs/sim.yaml`` and of a scenario that uses every section (wrenches, terrain
patches, all four fault kinds) is replaced, one at a time, by a value of the wrong type; every
mapping gets an unknown key. Pass: ``rover-hil check-config`` (config) and the CLI's scenario
loading (``sim``/``emulator`` path, stopped before any bus is opened) exit with code 2 and a message
naming the field. A bad config given to ``rover-hil run`` exits 2 before a bus exists (no drive
can be enabled: the config is the first thing the command reads).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml
from click.testing import CliRunner
from daemonkit import CONFIGS

from rover_hil.cli import app as cli
from rover_hil.cli import common
from rover_hil.cli.boundary import exit_code_of
from rover_hil.config.rover import load_config
from rover_hil.errors import ConfigError

BAD_SCALAR = "#not-valid#"


def _leaves(node: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(node, dict):
        out = []
        for k, v in node.items():
            out += _leaves(v, (*path, k))
        return out
    if isinstance(node, list) and node and isinstance(node[0], dict):
        out = []
        for i, v in enumerate(node):
            out += _leaves(v, (*path, i))
        return out
    return [path]


def _maps(node: Any, path: tuple = ()) -> list[tuple]:
    out = [path] if isinstance(node, dict) else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _maps(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _maps(v, (*path, i))
    return out


def _get(d: Any, path: tuple) -> Any:
    for p in path:
        d = d[p]
    return d


def _wrong(v: Any) -> Any:
    """A value of another type than ``v``."""
    if isinstance(v, str):
        return [1, 2, 3]
    return BAD_SCALAR


def _mutations(base: dict) -> list[tuple[str, dict, str]]:
    """(id, mutated document, field name the message must contain)."""
    out = []
    for path in _leaves(base):
        doc = copy.deepcopy(base)
        parent = _get(doc, path[:-1])
        parent[path[-1]] = _wrong(parent[path[-1]])
        out.append((".".join(map(str, path)), doc, str(path[-1])))
    for path in _maps(base):
        doc = copy.deepcopy(base)
        _get(doc, path)["bogus_field"] = 1
        out.append((".".join(map(str, (*path, "bogus_field"))), doc, "bogus_field"))
    return out


def _base_config() -> dict:
    doc = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    doc["urdf"] = str(CONFIGS / doc["urdf"])
    doc["eds"] = {k: str(CONFIGS / v) for k, v in doc["eds"].items()}
    return doc


CONFIG_CASES = _mutations(_base_config())


def _base_scenario() -> dict:
    doc = yaml.safe_load((CONFIGS / "scenarios" / "platform-push.yaml").read_text())
    doc["faults"] = [
        {"kind": "node_silent", "bus": "wheels", "node": 3, "t_s": 0.6},
        {"kind": "drop_frames", "bus": "arm", "node": 2, "t_s": [0.1, 0.2], "probability": 0.5, "seed": 1,
         "delay_ms": 5.0},
        {"kind": "drive_fault", "bus": "arm", "node": 2, "t_s": 0.4, "error_code": 0x2310},
        {"kind": "bus_off", "bus": "arm", "t_s": 0.9},
    ]
    return doc


SCENARIO_CASES = [c for c in _mutations(_base_scenario())
                  if c[0] not in ("name", "description")]  # free text: any string is fine


def test_bases_are_valid(tmp_path: Path) -> None:
    p = tmp_path / "ok.yaml"
    p.write_text(yaml.safe_dump(_base_config()))
    load_config(p)
    s = tmp_path / "platform-push.yaml"  # a scenario's name is its file's stem
    s.write_text(yaml.safe_dump(_base_scenario()))
    common.scenario_option(str(s), load_config(p))  # no exit


_results: dict[str, list[str]] = {"config": [], "scenario": []}


@pytest.mark.parametrize("case", CONFIG_CASES, ids=[c[0] for c in CONFIG_CASES])
def test_invalid_config_field_exit_2_naming_it(tmp_path: Path, case: tuple) -> None:
    cid, doc, field = case
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    r = CliRunner().invoke(cli.main, ["check-config", str(p)])
    assert r.exit_code == 2, (cid, r.output)
    assert field in r.output, (cid, r.output)
    _results["config"].append(cid)


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_invalid_scenario_field_exit_2_naming_it(tmp_path: Path, case: tuple) -> None:
    cid, doc, field = case
    p = tmp_path / "platform-push.yaml"
    p.write_text(yaml.safe_dump(doc))
    cfg = load_config(CONFIGS / "sim.yaml")
    with pytest.raises(ConfigError) as exc:  # the CLI boundary's exit 2
        common.scenario_option(str(p), cfg)
    assert exit_code_of(exc.value) == 2, cid
    assert field in str(exc.value), (cid, str(exc.value))
    _results["scenario"].append(cid)


def test_run_with_bad_config_exits_2_before_any_bus(tmp_path: Path, figures: Any) -> None:
    doc = _base_config()
    doc["buses"]["wheels"]["interface"] = "carrier-pigeon"
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    r = CliRunner().invoke(cli.main, ["run", "--config", str(p)])
    assert r.exit_code == 2 and "interface" in r.output, r.output
    figures("10", {
        "title": "Invalid config and scenario fields",
        "injected": f"{len(CONFIG_CASES)} config mutations (every leaf of sim.yaml with a wrong type, an unknown "
                    f"key in every mapping); {len(SCENARIO_CASES)} scenario mutations (platform-push + all 4 fault "
                    "kinds, same rule)",
        "daemon": f"exit code 2 with the field named: {len(_results['config'])}/{len(CONFIG_CASES)} config, "
                  f"{len(_results['scenario'])}/{len(SCENARIO_CASES)} scenario (in this run); "
                  "`run` with a bad bus interface: exit 2 naming `interface`, before any bus is opened",
        "lost": "nothing: no bus opened, no drive enabled",
    })
