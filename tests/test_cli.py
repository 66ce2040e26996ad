"""The command line: exit codes (DESIGN.md section 5), messages that name fields, check-config's load model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from rover_hil.cli.app import main

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _write_cfg(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    mutate(data)
    data["urdf"] = str(CONFIGS / "urdf" / "lru.urdf")
    data["eds"] = {"cst": str(CONFIGS / "eds" / "cia402_cst.eds"), "csp": str(CONFIGS / "eds" / "cia402_csp.eds")}
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize("cmd", [[], ["sim"], ["run"], ["emulator"], ["monitor"], ["check-config"], ["bench"],
                                 ["log"], ["log", "info"], ["log", "recover"], ["log", "export"]])
def test_help_works(cmd: list[str]) -> None:
    r = CliRunner().invoke(main, [*cmd, "--help"])
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output


def test_check_config_ok_prints_load_and_highest_rate() -> None:
    r = CliRunner().invoke(main, ["check-config", str(CONFIGS / "lru.yaml")])
    assert r.exit_code == 0, r.output
    assert "wheels" in r.output and "arm" in r.output and "Hz" in r.output and "config ok" in r.output


def test_check_config_refuses_a_rate_over_the_budget(tmp_path: Path) -> None:
    p = _write_cfg(tmp_path, lambda d: d.update(rate_hz=1000))
    r = CliRunner().invoke(main, ["check-config", str(p)])
    assert r.exit_code == 2
    assert "exceeds the budget" in r.output


def test_bad_config_exits_2_naming_the_field(tmp_path: Path) -> None:
    p = _write_cfg(tmp_path, lambda d: d["controller"]["allocation"].update(q_u="fastest"))
    r = CliRunner().invoke(main, ["check-config", str(p)])
    assert r.exit_code == 2
    assert "controller.allocation.q_u" in r.output and "'force' or 'power'" in r.output


def test_unknown_scenario_exits_2(tmp_path: Path) -> None:
    r = CliRunner().invoke(main, ["sim", "--no-isolate", "--scenario", "no-such-scenario", "--fast"])
    assert r.exit_code == 2
    assert "tcp-regulation" in r.output  # the message lists the valid names


def test_bench_json_shape(tmp_path: Path) -> None:
    out = tmp_path / "b.json"
    r = CliRunner().invoke(main, ["bench", "--cycles", "200", "--no-baselines", "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["cycles"] == 200 and data["rate_hz"] > 0
    for stage in ("model", "impedance", "allocation", "compute"):
        assert set(data["stages"][stage]) >= {"median_us", "p99_us", "max_us"}
    assert data["stages"]["compute"]["median_us"] > 0
