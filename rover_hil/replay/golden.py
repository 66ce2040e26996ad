"""Golden logs: one lock-step run of every shipped scenario, committed in ``logs/``.

:func:`regenerate` runs each scenario for its whole ``duration_s`` (so every experiment's decisive
phase is in its log) with :func:`rover_hil.sim.inproc.run_inprocess` (daemon and pybullet emulator in
one process over python-can ``virtual`` buses, ``fast`` clock: deterministic and independent of
wall-clock speed), with the drives' master-heartbeat watchdog off as in ``rover-hil experiments``
(a wall-clock stall of a loaded machine must not quick-stop a lock-step run). The config is the
one replay rebuilds from the log (``configs/sim.yaml`` + the scenario's overrides; the
experiments add only wall-clock timeouts, which do not enter the commands, so the cycle records
are the experiments' own and their evaluation functions can be run on a golden log). It records
it with the normal recorder (zstd chunks, config / URDF / EDS stored in the file) plus the emulator's ground
truth on ``/rover/<id>/sim/truth`` (:func:`rover_hil.replay.truth_record.truth_sink`: every cycle,
floats to :data:`TRUTH_DIGITS` decimals; decimated only if a log would not fit in
:data:`MAX_LOG_BYTES`) to ``<out>/<scenario>.mcap`` and writes a readable sidecar
``<out>/<scenario>.json``: scenario, config hash, cycles, duration, the truth channel's rate,
what the run shows (the scenario's description and a few measured numbers) and the command that
regenerates it.

CI (``tests/test_replay.py``) replays every golden log with ``rover-hil replay --check`` (replay
reads only the raw CAN, cycle and event topics; the truth is there for a reader to re-check the
physics). Run ``rover-hil golden`` when a change of the controller or of a scenario is intended,
and commit the new logs together with that change.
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
from rover_hil.replay.truth_record import TRUTH_DIGITS, truth_rate_hz, truth_sink, truth_topic
from rover_hil.sim.inproc import run_inprocess
from rover_hil.telemetry.schemas import topic

log = logging.getLogger(__name__)

MAX_LOG_BYTES = 2 * 1024 * 1024  # every golden log must stay below this (compressed) [bytes]
#: truth decimations tried in order (keep every n-th cycle) until the log fits in MAX_LOG_BYTES
TRUTH_EVERY = (1, 2, 5, 10)


@dataclass(frozen=True)
class GoldenResult:
    """One regenerated golden log: paths, size [bytes] and the sidecar content."""

    scenario: str
    log_path: Path
    sidecar_path: Path
    size_bytes: int
    sidecar: dict[str, Any]


def golden_duration_s(scenario: Any, duration_s: float | None = None) -> float:
    """The control time [s] of the golden run of ``scenario`` (a
    :class:`rover_hil.config.scenario.Scenario`): its whole ``duration_s``, unless ``duration_s``
    overrides it."""
    return float(scenario.duration_s if duration_s is None else duration_s)


def _measure(log_path: Path, rover_id: str) -> dict[str, Any]:
    """A few numbers from the cycle and truth topics of a finished log (what the run shows)."""
    cyc_t, tru_t = topic(rover_id, "tlm", "cycle"), truth_topic(rover_id)
    recs: list[dict[str, Any]] = []
    truth: dict[int, dict[str, Any]] = {}
    for name, _lt, m in read_messages(log_path, [cyc_t, tru_t]):
        if name == cyc_t:
            recs.append(m)
        else:
            truth[int(m["cycle"])] = m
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
    # cycle record k measured the state of truth record k - 1 (rover_hil.replay.truth_record)
    both = [(r, truth[int(r["cycle"]) - 1]) for r in recs if int(r["cycle"]) - 1 in truth]
    if both:  # the estimate (forward kinematics of the measured joints, odometry) vs the truth
        d_tcp = [float(np.linalg.norm(np.subtract(r["tcp_pos"], tr["tcp_pos"]))) for r, tr in both]
        d_x = [abs(float(r["base_xytheta"][0]) - float(tr["base_xytheta"][0])) for r, tr in both]
        out["truth_records_on_cycles"] = len(both)
        out["max_tcp_estimate_minus_truth_m"] = round(max(d_tcp), 5)
        out["max_base_x_odometry_minus_truth_m"] = round(max(d_x), 5)
        out["truth_base_travel_x_m"] = round(float(both[-1][1]["base_xytheta"][0])
                                             - float(both[0][1]["base_xytheta"][0]), 4)
    return out


def _record_run(cfg: Any, sc: Any, base_yaml: str, path: Path, dur: float, every: int) -> Any:
    """One lock-step run of ``sc`` recorded to ``path`` with its truth (every ``every``-th cycle)."""
    path.unlink(missing_ok=True)
    rec = open_recorder(cfg, path, sc, "fast", base_yaml)
    try:
        sink = truth_sink(rec, cfg.rover_id, cfg.rate_hz, every=every, digits=TRUTH_DIGITS)
        return run_inprocess(cfg, sc, duration_s=dur, recorder=rec, truth_sink=sink, watchdog="off")
    finally:
        rec.close()


def regenerate_one(scenario: str, out_dir: str | Path, *, duration_s: float | None = None,
                   config_path: str | Path | None = None) -> GoldenResult:
    """Run ``scenario`` in process (lock-step) and write ``<out_dir>/<scenario>.mcap`` + ``.json``.

    Args:
        scenario: a shipped scenario name (``rover_hil.config.scenario.list_scenarios()``).
        out_dir: folder of the golden logs (created if missing).
        duration_s: control time [s]; default the scenario's whole ``duration_s``.
        config_path: base config; default the shipped ``configs/sim.yaml``.

    The truth is kept on every cycle; if the log is then :data:`MAX_LOG_BYTES` or more, the run is
    repeated with the next decimation of :data:`TRUTH_EVERY` (the sidecar and the log's
    ``rover_hil.truth`` metadata say which).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = load_config(config_path or default_config_path("sim.yaml"))
    sc = load_scenario(scenario)
    sc.check_against(base)
    cfg = sc.apply(base)  # what replay rebuilds from the log (its stored base config + scenario)
    dur = golden_duration_s(sc, duration_s)
    log_path = out / f"{sc.name}.mcap"
    tmp = out / f".{sc.name}.mcap.part"
    every, size = TRUTH_EVERY[0], 0
    try:
        for every in TRUTH_EVERY:
            run = _record_run(cfg, sc, base.source_yaml, tmp, dur, every)
            size = tmp.stat().st_size
            if size < MAX_LOG_BYTES:
                break
            log.warning("golden log %s is %d bytes (limit %d) with truth on every %d. cycle",
                        log_path, size, MAX_LOG_BYTES, every)
        tmp.replace(log_path)
    finally:
        tmp.unlink(missing_ok=True)  # (a run that raised leaves no half-written log behind)
    measured = _measure(log_path, cfg.rover_id)
    sidecar = {
        "scenario": sc.name,
        "log": log_path.name,
        "config_hash": cfg.config_hash,
        "base_config": "configs/sim.yaml" if config_path is None else str(config_path),
        "clock": "fast",
        "rate_hz": cfg.rate_hz,
        "duration_s": dur,
        "scenario_duration_s": sc.duration_s,
        "cycles": measured.get("cycles", 0),
        "size_bytes": size,
        "truth": {"topic": truth_topic(cfg.rover_id), "every_n_cycles": every,
                  "rate_hz": truth_rate_hz(cfg.rate_hz, every), "digits": TRUTH_DIGITS,
                  "numbering": "the daemon's cycles from 0, every every_n_cycles-th; cycle record "
                               "k measured the state of truth record k - 1"},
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

    ``duration_s`` [s] overrides every scenario's own duration (:func:`golden_duration_s`);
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
