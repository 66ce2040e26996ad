"""Golden logs: one short lock-step run of every shipped scenario, committed in ``logs/``.

:func:`regenerate` runs each scenario with :func:`rover_hil.sim.inproc.run_inprocess` (daemon and
pybullet emulator in one process over python-can ``virtual`` buses, ``fast`` clock: deterministic
and independent of wall-clock speed), records it with the normal recorder (zstd chunks, config /
URDF / EDS stored in the file) to ``<out>/<scenario>.mcap`` and writes a readable sidecar
``<out>/<scenario>.json``: scenario, config hash, cycles, duration, what the run shows (the
scenario's description and a few measured numbers) and the command that regenerates it.

CI (``tests/test_replay.py``) replays every golden log with ``rover-hil replay --check``. Run
``rover-hil golden`` when a change of the controller or of a scenario is intended, and commit the
new logs together with that change.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rover_hil import __version__
from rover_hil.config.rover import default_config_path, load_config
from rover_hil.config.scenario import list_scenarios, load_scenario
from rover_hil.daemon.session import open_recorder
from rover_hil.errors import ConfigError
from rover_hil.fileio import write_text_atomic
from rover_hil.provenance import source_revision
from rover_hil.recorder.logtools import read_messages
from rover_hil.sim.inproc import run_inprocess
from rover_hil.telemetry.schemas import topic

log = logging.getLogger(__name__)

#: Control time of each golden run [s]; scenarios not listed use :data:`DEFAULT_DURATION_S`.
#: The longer scenarios are cut where they have shown their effect (see each sidecar).
DEFAULT_DURATION_S = 3.0
DURATIONS_S: dict[str, float] = {
    "qr-sweep-0.1": 2.0,  # the first steep step at 1.0-1.15 s and its settling
    "qr-sweep-1": 2.0,
    "qr-sweep-1000": 2.0,
}
MAX_LOG_BYTES = 2 * 1024 * 1024  # every golden log must stay below this (compressed) [bytes]


@dataclass(frozen=True)
class GoldenResult:
    """One regenerated golden log: paths, size [bytes] and the sidecar content."""

    scenario: str
    log_path: Path
    sidecar_path: Path
    size_bytes: int
    sidecar: dict[str, Any]


def golden_duration_s(scenario: str, duration_s: float | None = None) -> float:
    """The control time [s] of the golden run of ``scenario`` (``duration_s`` overrides)."""
    if duration_s is not None:
        return float(duration_s)
    return DURATIONS_S.get(scenario, DEFAULT_DURATION_S)


def _measure(log_path: Path, rover_id: str) -> dict[str, Any]:
    """A few numbers from the cycle topic of a finished log (what the run shows)."""
    recs = [m for _t, _lt, m in read_messages(log_path, [topic(rover_id, "tlm", "cycle")])]
    recs.sort(key=lambda r: int(r["cycle"]))
    if not recs:
        return {"cycles": 0}
    u = np.array([r["u"] for r in recs], dtype=float)
    tcp = np.array([r["tcp_pos"] for r in recs], dtype=float)
    tcp_des = np.array([r["tcp_des_pos"] for r in recs], dtype=float)
    base = np.array([r["base_xytheta"] for r in recs], dtype=float)
    modes = sorted({str(r["mode"]) for r in recs})
    platform = "base_des_xytheta" in recs[-1]
    out: dict[str, Any] = {
        "cycles": int(recs[-1]["cycle"]),
        "final_mode": str(recs[-1]["mode"]),
        "modes_seen": modes,
    }
    if not platform:  # in platform mode the TCP has no setpoint of its own
        out["final_tcp_error_m"] = round(float(np.linalg.norm(tcp[-1] - tcp_des[-1])), 5)
        out["max_tcp_error_m"] = round(float(np.max(np.linalg.norm(tcp - tcp_des, axis=1))), 5)
    out.update({
        "max_abs_wheel_force_n": round(float(np.max(np.abs(u[:, :4]))), 3),
        "max_abs_arm_torque_nm": round(float(np.max(np.abs(u[:, 4:]))), 3),
        "base_travel_x_m": round(float(base[-1, 0] - base[0, 0]), 4),
        "max_sqrt_J_R": round(float(np.sqrt(max(float(r["J_R"]) for r in recs))), 4),
        "qp_not_ok_cycles": int(sum(1 for r in recs if r["qp_status"] != "ok")),
    })
    if platform:
        bdes = np.array([r["base_des_xytheta"] for r in recs], dtype=float)
        out["final_base_error_x_m"] = round(float(bdes[-1, 0] - base[-1, 0]), 5)
        out["max_abs_base_error_x_m"] = round(float(np.max(np.abs(bdes[:, 0] - base[:, 0]))), 5)
    return out


def regenerate_one(scenario: str, out_dir: str | Path, *, duration_s: float | None = None,
                   config_path: str | Path | None = None) -> GoldenResult:
    """Run ``scenario`` in process (lock-step) and write ``<out_dir>/<scenario>.mcap`` + ``.json``.

    Args:
        scenario: a shipped scenario name (``rover_hil.config.scenario.list_scenarios()``).
        out_dir: folder of the golden logs (created if missing).
        duration_s: control time [s]; default :func:`golden_duration_s`.
        config_path: base config; default the shipped ``configs/sim.yaml``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = load_config(config_path or default_config_path("sim.yaml"))
    sc = load_scenario(scenario)
    sc.check_against(base)
    cfg = sc.apply(base)
    dur = golden_duration_s(sc.name, duration_s)
    log_path = out / f"{sc.name}.mcap"
    tmp = out / f".{sc.name}.mcap.part"
    tmp.unlink(missing_ok=True)
    rec = open_recorder(cfg, tmp, sc, "fast", base.source_yaml)
    try:
        run = run_inprocess(cfg, sc, duration_s=dur, recorder=rec)
    finally:
        rec.close()
    tmp.replace(log_path)
    size = log_path.stat().st_size
    if size >= MAX_LOG_BYTES:
        log.warning("golden log %s is %d bytes (limit %d)", log_path, size, MAX_LOG_BYTES)
    measured = _measure(log_path, cfg.rover_id)
    sidecar = {
        "scenario": sc.name,
        "log": log_path.name,
        "config_hash": cfg.config_hash,
        "base_config": "configs/sim.yaml" if config_path is None else str(config_path),
        "clock": "fast",
        "rate_hz": cfg.rate_hz,
        "duration_s": dur,
        "cycles": measured.get("cycles", 0),
        "size_bytes": size,
        "rover_hil_version": __version__,
        "git_revision": source_revision(),
        "shows": " ".join(sc.description.split()),
        "measured": measured,
        "daemon_final_mode": run.summary.final_mode,
        "safety_reasons": [list(r) for r in run.summary.safety_reasons],
        "regenerate": f"rover-hil golden --out {out.as_posix()} --scenario {sc.name}"
                      + ("" if duration_s is None else f" --duration {dur:g}"),
        "check": f"rover-hil replay {log_path.as_posix()} --check",
    }
    sc_path = out / f"{sc.name}.json"
    write_text_atomic(sc_path, json.dumps(sidecar, indent=2) + "\n")
    log.info("golden %s: %d cycles, %d bytes, final mode %s", sc.name, sidecar["cycles"], size,
             run.summary.final_mode)
    return GoldenResult(sc.name, log_path, sc_path, size, sidecar)


def regenerate(out_dir: str | Path = "logs", duration_s: float | None = None, *,
               scenarios: Sequence[str] | None = None, config_path: str | Path | None = None,
               progress: Callable[[str], None] | None = None) -> list[GoldenResult]:
    """Regenerate the golden logs of ``scenarios`` (default: every shipped scenario) in ``out_dir``.

    ``duration_s`` [s] overrides the per-scenario duration of :func:`golden_duration_s`;
    ``progress(name)`` is called before each run.
    """
    names = list(scenarios) if scenarios else list_scenarios()
    known = list_scenarios()
    for n in names:
        if n not in known:
            raise ConfigError(f"unknown scenario '{n}'; valid: {', '.join(known)}")
    results = []
    for n in names:
        if progress is not None:
            progress(n)
        results.append(regenerate_one(n, out_dir, duration_s=duration_s, config_path=config_path))
    return results
