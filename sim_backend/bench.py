"""Emulator cost per control period (benchmark, never asserted).

``python -m sim_backend.bench [--cycles N] [--substeps S]`` steps the rover at the config's rate
(default ``configs/sim.yaml``: 250 Hz) with a varying torque pattern and prints median / p99 /
max of (a) the physics step alone and (b) step + joint feedback + ground truth, in µs per cycle,
and the real-time factor (period / median).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from rover_hil.config.rover import default_config_path, load_config
from rover_hil.config.scenario import load_scenario
from sim_backend.emulator import sim_params_from_config
from sim_backend.physics import ExternalWrench, RoverSim


def measure(cycles: int = 2500, substeps: int = 4, scenario: str = "wheel-distribution-power") -> dict:
    """Per-cycle cost in µs (``physics`` and ``physics_feedback_truth``: median, p99, max)."""
    cfg = load_config(default_config_path())
    sc = load_scenario(scenario)
    sim = RoverSim(cfg.urdf_path, period_s=cfg.period_s, substeps=substeps, terrain=sc.terrain,
                   initial=sc.initial, params=sim_params_from_config(cfg))
    phys, full = [], []
    try:
        for k in range(cycles):
            wt = np.full(4, 4.0 * np.sin(0.01 * k))
            at = np.array([0.0, -1.5, -4.6, 0.0, 0.2, 0.0]) * (1.0 + 0.05 * np.sin(0.02 * k))
            ext = [ExternalWrench("tcp", (5.0 * np.sin(0.005 * k), 0.0, 0.0))]
            t0 = time.perf_counter_ns()
            sim.step(wt, at, None, ext)
            t1 = time.perf_counter_ns()
            sim.joint_feedback()
            sim.truth()
            t2 = time.perf_counter_ns()
            phys.append((t1 - t0) / 1e3)
            full.append((t2 - t0) / 1e3)
    finally:
        sim.close()

    def stats(a: list[float]) -> dict[str, float]:
        x = np.asarray(a)
        return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)),
                "max_us": float(x.max())}

    out: dict[str, Any] = {"rate_hz": cfg.rate_hz, "substeps": substeps, "cycles": cycles,
           "physics": stats(phys), "physics_feedback_truth": stats(full)}
    out["realtime_factor_median"] = 1e6 / cfg.rate_hz / out["physics_feedback_truth"]["median_us"]
    return out


def main() -> None:  # pragma: no cover - CLI
    """Command line: :func:`measure` with ``--cycles`` and ``--substeps``; prints its figures
    as JSON."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=2500)
    ap.add_argument("--substeps", type=int, default=4)
    args = ap.parse_args()
    print(json.dumps(measure(args.cycles, args.substeps), indent=2))  # noqa: T201 - CLI output


if __name__ == "__main__":  # pragma: no cover
    main()
