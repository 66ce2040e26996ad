"""Bad-input table, configs (issue 13): every hostile config ends in exit 2 and one stderr line
naming the file, the field and what would be valid -- never a traceback, never a hang.

Each row writes a config derived from ``configs/sim.yaml`` into the test's folder, with the URDF
and EDS paths made absolute (or pointing at a broken copy in the folder), and runs
``rover-hil check-config`` on it in a fresh process. ``check-config`` runs the same preflight as
the daemon's start-up (``rover_hil.config.preflight``); the ``run-*`` row shows start-up refusing
the same config before any bus or log exists.
"""

from __future__ import annotations

import copy
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from badinput import CONFIGS, Bad, check_row, run_cli

from rover_hil.errors import EXIT_USAGE

BAD = "{tmp}/bad.yaml"
_BASE = yaml.safe_load((CONFIGS / "sim.yaml").read_text())


def _doc() -> dict[str, Any]:
    doc = copy.deepcopy(_BASE)
    doc["urdf"] = str(CONFIGS / doc["urdf"])
    doc["eds"] = {k: str(CONFIGS / v) for k, v in doc["eds"].items()}
    return doc


def _config(mutate: Callable[[dict[str, Any], Path], None]) -> Callable[[Path], None]:
    """``prepare``: ``bad.yaml`` = sim.yaml with absolute model paths, then ``mutate(doc, tmp)``."""
    def prepare(tmp: Path) -> None:
        doc = _doc()
        mutate(doc, tmp)
        (tmp / "bad.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return prepare


def _text(edit: Callable[[str], str]) -> Callable[[Path], None]:
    """``prepare``: ``bad.yaml`` = the YAML text of :func:`_doc` edited as text."""
    def prepare(tmp: Path) -> None:
        (tmp / "bad.yaml").write_text(edit(yaml.safe_dump(_doc(), sort_keys=False)))
    return prepare


def _set(path: tuple[Any, ...], value: Any) -> Callable[[dict[str, Any], Path], None]:
    def mutate(doc: dict[str, Any], _tmp: Path) -> None:
        node = doc
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return mutate


def _alias_bomb(text: str) -> str:
    """Nine levels of ten aliases each (10**9 values once expanded) as ``controller.mode``."""
    anchors = ["b0: &b0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    anchors += [f"b{i}: &b{i} [{', '.join([f'*b{i - 1}'] * 10)}]" for i in range(1, 9)]
    bomb = "[" + ", ".join(["*b7"] * 10) + "]"
    return "\n".join(anchors) + "\n" + text.replace("  mode: whole_body", f"  mode: &b8 {bomb}")


def _urdf_file(name: str, content: str) -> Callable[[dict[str, Any], Path], None]:
    def mutate(doc: dict[str, Any], tmp: Path) -> None:
        (tmp / name).write_text(content)
        doc["urdf"] = str(tmp / name)
    return mutate


def _garbage_cst_eds(doc: dict[str, Any], tmp: Path) -> None:
    (tmp / "eds").mkdir()
    shutil.copy(CONFIGS / "eds" / "cia402_csp.eds", tmp / "eds")
    (tmp / "eds" / "cia402_cst.eds").write_text("garbage\n")
    doc["eds"] = {"cst": str(tmp / "eds" / "cia402_cst.eds"), "csp": str(tmp / "eds" / "cia402_csp.eds")}


def _dup_scenario(tmp: Path) -> None:
    text = (CONFIGS / "scenarios" / "tcp-regulation.yaml").read_text()
    text = text.replace("name: tcp-regulation", "name: dup-scenario")
    (tmp / "dup-scenario.yaml").write_text(text + "duration_s: 1.0\n")


def _not_created(name: str) -> Callable[[Path], None]:
    def after(tmp: Path) -> None:
        assert not (tmp / name).exists(), f"{name} was created"
    return after


_NOT_XML = "<robot name='x'><link name="
_BAD_LIMIT = ("<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
              "<child link='b'/><limit lower='nan' upper='x' effort='1' velocity='1'/></joint>"
              "<link name='b'/></robot>")
_CHECK = ["check-config", BAD]
_FILE = r"bad\.yaml: "

_DUP_MODE = '{\n  mode: "peer",\n  mode: "client",\n}\n'


def _zenoh_config(text: str) -> Callable[[Path], None]:
    """``prepare``: sim.yaml with ``telemetry.zenoh_config`` = a zenoh JSON5 file of ``text``."""
    def mutate(doc: dict[str, Any], tmp: Path) -> None:
        (tmp / "zenoh.json5").write_text(text)
        doc["telemetry"]["zenoh_config"] = str(tmp / "zenoh.json5")
    return _config(mutate)


ROWS = [
    # --- item 1: an alias bomb is refused while the YAML is read ------------------------------
    Bad("alias-bomb", _CHECK, EXIT_USAGE, _FILE + r"line \d+: more than 20 YAML aliases",
        prepare=_text(_alias_bomb), timeout_s=60),
    # --- item 2: duplicate keys -----------------------------------------------------------------
    Bad("duplicate-key", _CHECK, EXIT_USAGE,
        _FILE + r"line 3: duplicate key 'rate_hz' \(first at line 2\); each key may appear once",
        prepare=_text(lambda t: t.replace("rate_hz: 250\n", "rate_hz: 250\nrate_hz: 500\n"))),
    Bad("duplicate-key-nested", _CHECK, EXIT_USAGE, _FILE + r"line \d+: duplicate key 'node'",
        prepare=_text(lambda t: t.replace("  node: 1\n", "  node: 1\n  node: 9\n", 1))),
    Bad("duplicate-key-scenario",
        ["sim", "--no-isolate", "--scenario", "{tmp}/dup-scenario.yaml", "--log", "{tmp}/x.mcap"],
        EXIT_USAGE, r"dup-scenario\.yaml: line \d+: duplicate key 'duration_s' \(first at line \d+\)",
        prepare=_dup_scenario, after=_not_created("x.mcap")),
    # --- item 3: finite, in-range numbers ---------------------------------------------------------
    Bad("position-limits-nan", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.4\.position_limits_rad\.0: nan is not a finite number; valid: -100 to 100 rad",
        prepare=_config(_set(("actuators", 4, "position_limits_rad"), [float("nan"), float("nan")]))),
    Bad("position-limits-swapped", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.4\.position_limits_rad: lower 1\.6 must be below upper -1\.6",
        prepare=_config(_set(("actuators", 4, "position_limits_rad"), [1.6, -1.6]))),
    Bad("rated-torque-inf", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.8\.rated_torque_nm: inf is not a finite number; valid: 0\.001 to 1000 Nm",
        prepare=_config(_set(("actuators", 8, "rated_torque_nm"), float("inf")))),
    Bad("steering-nan", _CHECK, EXIT_USAGE,
        _FILE + r"controller\.steering_rad\.0: nan is not a finite number; valid: -3\.14159 to 3\.14159 rad",
        prepare=_config(_set(("controller", "steering_rad"), [float("nan"), 0.0, 0.0, 0.0]))),
    Bad("rate-tiny", _CHECK, EXIT_USAGE, _FILE + r"rate_hz: 1e-09 is out of range; valid: 1 to 2000 Hz",
        prepare=_config(_set(("rate_hz",), 1e-9))),
    Bad("receive-timeout-inf", _CHECK, EXIT_USAGE,
        _FILE + r"loop\.receive_timeout_ms: inf is not a finite number; valid: above 0 up to 10000 ms",
        prepare=_config(_set(("loop", "receive_timeout_ms"), float("inf")))),
    Bad("torque-limit-inf", _CHECK, EXIT_USAGE,
        _FILE + r"controller\.limits\.arm_torque_nm\.0: inf is not a finite number; valid: above 0 up to 1000 Nm",
        prepare=_config(_set(("controller", "limits", "arm_torque_nm"), [float("inf"), 18, 18, 6.8, 6.8, 6.8]))),
    Bad("gear-ratio-huge", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.0\.gear_ratio: 1e\+308 is out of range; valid: 0\.1 to 10000",
        prepare=_config(_set(("actuators", 0, "gear_ratio"), 1e308))),
    # --- item 4: what start-up checks before the first frame ---------------------------------
    Bad("joint-not-in-urdf", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.13\.joint: 'arm_joint_7' is not a joint of .*lru\.urdf; valid for arm_6: 'arm_joint_6'",
        prepare=_config(_set(("actuators", 13, "joint"), "arm_joint_7"))),
    Bad("torque-limit-above-urdf-effort", _CHECK, EXIT_USAGE,
        _FILE + r"controller\.limits\.arm_torque_nm\.0: 50 Nm is above the URDF effort of arm_joint_1 \(18 Nm\)",
        prepare=_config(_set(("controller", "limits", "arm_torque_nm"), [50.0, 18, 18, 6.8, 6.8, 6.8]))),
    Bad("position-limits-beyond-urdf", _CHECK, EXIT_USAGE,
        _FILE + r"actuators\.4\.position_limits_rad: \[-2, 2\] rad is beyond the URDF limits of "
                r"steer_fl_joint \(\[-1\.6, 1\.6\] rad\)",
        prepare=_config(_set(("actuators", 4, "position_limits_rad"), [-2.0, 2.0]))),
    Bad("steering-beyond-urdf", _CHECK, EXIT_USAGE,
        _FILE + r"controller\.steering_rad\.0: 2 rad is outside the URDF limits of steer_fl_joint",
        prepare=_config(_set(("controller", "steering_rad"), [2.0, 0.0, 0.0, 0.0]))),
    Bad("urdf-missing", _CHECK, EXIT_USAGE, _FILE + r"urdf: .*missing\.urdf: URDF file not found",
        prepare=_config(lambda d, tmp: d.update(urdf=str(tmp / "missing.urdf")))),
    Bad("urdf-not-xml", _CHECK, EXIT_USAGE, _FILE + r"urdf: .*garbage\.urdf: not a URDF: not valid XML",
        prepare=_config(_urdf_file("garbage.urdf", _NOT_XML))),
    Bad("urdf-refused-by-pinocchio", _CHECK, EXIT_USAGE,
        _FILE + r"urdf: .*limit\.urdf: not a URDF pinocchio can load",
        prepare=_config(_urdf_file("limit.urdf", _BAD_LIMIT))),
    Bad("eds-missing", _CHECK, EXIT_USAGE, _FILE + r"eds\.cst: .*missing\.eds: EDS file not found",
        prepare=_config(lambda d, tmp: d["eds"].update(cst=str(tmp / "missing.eds")))),
    Bad("eds-garbage", _CHECK, EXIT_USAGE, _FILE + r"eds\.cst: .*cia402_cst\.eds is not an EDS canopen can read",
        prepare=_config(_garbage_cst_eds)),
    Bad("zenoh-endpoint", _CHECK, EXIT_USAGE,
        _FILE + r"telemetry\.listen\.0: 'tcp:127\.0\.0\.1' is not a zenoh endpoint.*valid: <protocol>/<host>:<port>",
        prepare=_config(_set(("telemetry", "listen"), ["tcp:127.0.0.1"]))),
    Bad("zenoh-endpoint-port", _CHECK, EXIT_USAGE,
        _FILE + r"telemetry\.listen\.0: 'tcp/127\.0\.0\.1:99999': port '99999' is not 0\.\.65535",
        prepare=_config(_set(("telemetry", "listen"), ["tcp/127.0.0.1:99999"]))),
    Bad("udp-multicast-unicast-channel", _CHECK, EXIT_USAGE,
        _FILE + r"buses\.wheels\.channel: '10\.0\.0\.1' is not an IPv4 multicast group; valid for "
                r"udp_multicast: 224\.0\.0\.0 to 239\.255\.255\.255",
        prepare=_config(_set(("buses", "wheels"), {"interface": "udp_multicast", "channel": "10.0.0.1",
                                                  "port": 43113}))),
    # --- the file itself ---------------------------------------------------------------------
    Bad("not-a-regular-file", ["check-config", "/dev/zero"], EXIT_USAGE,
        r"/dev/zero: cannot read config: not a regular file"),
    Bad("not-utf8", _CHECK, EXIT_USAGE, _FILE + r"cannot read config: not UTF-8 text \(byte 0xff at offset 0\)",
        prepare=lambda tmp: (tmp / "bad.yaml").write_bytes(b"\xff\xfe rate_hz: 250\n")),
    # --- start-up refuses the same config, before any bus or log ------------------------------
    Bad("run-joint-not-in-urdf", ["run", "--config", BAD, "--fast", "--duration", "1", "--log", "{tmp}/x.mcap"],
        EXIT_USAGE, _FILE + r"actuators\.13\.joint: 'arm_joint_7' is not a joint",
        prepare=_config(_set(("actuators", 13, "joint"), "arm_joint_7")), after=_not_created("x.mcap")),
    Bad("zenoh-config-duplicate-key", _CHECK, EXIT_USAGE,
        r"^config error: .*zenoh\.json5: line 3: duplicate key 'mode'", prepare=_zenoh_config(_DUP_MODE)),
    Bad("run-zenoh-config-duplicate-key", ["run", "--config", BAD, "--fast", "--duration", "1", "--log", "{tmp}/x.mcap"],
        EXIT_USAGE, r"^config error: .*zenoh\.json5: line 3: duplicate key 'mode'",
        prepare=_zenoh_config(_DUP_MODE), after=_not_created("x.mcap")),
]


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.id)
def test_bad_config(row: Bad, tmp_path: Path) -> None:
    check_row(row, tmp_path)


def test_shipped_configs_pass_check_config(tmp_path: Path) -> None:
    for name in ("sim.yaml", "lru.yaml"):
        p = run_cli(["check-config", str(CONFIGS / name)], tmp_path)
        assert p.returncode == 0, (name, p.stderr)
        assert "Traceback" not in p.stderr and "config ok" in p.stdout, (name, p.stderr, p.stdout)
