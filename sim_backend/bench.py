"""Emulator cost per control period (benchmark, never asserted).

``python -m sim_backend.bench [--cycles N] [--substeps S]`` steps the rover at the config's rate
(default ``configs/sim.yaml``: 250 Hz) with a varying torque pattern and prints median / p99 /
max of (a) the physics step alone and (b) step + joint feedback + ground truth, in µs per cycle,
and the real-time factor (period / median); and (c) the drive side of one lock-step cycle on every
bus of the config (:func:`measure_drives`: the master's heartbeat, RPDO1s and SYNC handled, the
drives' timers, the TPDO answer closed by its TIME frame), on in-memory buses (no I/O).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import can
import numpy as np

from drivers import codec
from drivers.drive import DriveFeedback, DriveNode, DriveServer
from rover_hil.config.drives import actuator_spec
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

    out: dict[str, Any] = {"rate_hz": cfg.rate_hz, "substeps": substeps, "cycles": cycles,
           "physics": _stats(phys), "physics_feedback_truth": _stats(full)}
    out["realtime_factor_median"] = 1e6 / cfg.rate_hz / out["physics_feedback_truth"]["median_us"]
    return out


def _stats(a: list[float]) -> dict[str, float]:
    x = np.asarray(a)
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)),
            "max_us": float(x.max())}


class _CountingBus:
    """The sending side of a bus that keeps nothing (what a :class:`DriveServer` sends, counted)."""

    def __init__(self) -> None:
        self.sent = 0

    def send(self, msg: can.Message) -> bool:
        self.sent += 1
        return True

    def send_frames(self, frames: list[tuple[int, bytes]]) -> list[bool]:
        self.sent += len(frames)
        return [True] * len(frames)

    def flush(self) -> bool:
        return True


def _frame(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def measure_drives(cycles: int = 2500) -> dict[str, Any]:
    """Per-cycle cost in µs of the drive side of a lock-step cycle, every bus of the config
    (``drives``: median, p99, max): per bus the master's heartbeat, one RPDO1 per node (torque /
    position varying) and the SYNC through :meth:`DriveServer.handle`, the drives' timers
    (:meth:`DriveServer.tick`) and the answer (:meth:`DriveServer.answer_sync` closed by the TIME
    frame). The frames the master sends are made before the clock runs; heartbeats every 20 ms,
    the master's watched with 100 ms."""
    cfg = load_config(default_config_path())
    period_ns = cfg.period_ns
    acts = {name: [a for a in cfg.actuators if a.bus == name] for name in cfg.buses}
    servers = {name: DriveServer(_CountingBus(), [DriveNode(actuator_spec(a), cfg.eds_path(a.mode))  # type: ignore[arg-type]
                                                  for a in acts[name]]) for name in cfg.buses}
    for name, srv in servers.items():  # start-up: boot, NMT start, heartbeat periods by SDO
        srv.boot(0)
        srv.handle(_frame(codec.COB_NMT, codec.encode_nmt(codec.NMT_START, 0)), 0)
        for a in acts[name]:
            for index, sub, value, size in ((0x1017, 0, 20, 2), (0x1016, 1, (codec.MASTER_NODE_ID << 16) | 100, 4)):
                srv.handle(_frame(codec.cob_id(codec.FrameKind.SDO_RX, a.node), codec.encode_sdo_download_request(
                    index, sub, value.to_bytes(size, "little"))), 0)
    heartbeat = _frame(codec.cob_id(codec.FrameKind.HEARTBEAT, codec.MASTER_NODE_ID),
                       codec.encode_heartbeat(codec.HB_OPERATIONAL))
    sync = _frame(codec.COB_SYNC)

    def rpdo1(a: Any, cw: int, k: int, i: int) -> can.Message:
        if a.mode == "cst":
            data = codec.encode_rpdo1_cst(cw, int(200 * math.sin(0.05 * k + i)))
        else:
            data = codec.encode_rpdo1_csp(cw, int(500 * math.sin(0.03 * k + i)))
        return _frame(codec.cob_id(codec.FrameKind.RPDO1, a.node), data)

    costs: list[float] = []
    for k in range(cycles + 3):
        cw = 0x0006 if k < 1 else 0x0007 if k < 2 else 0x000F  # shutdown, switch on, enable
        frames = {name: [heartbeat, *(rpdo1(a, cw, k, i) for i, a in enumerate(acts[name])), sync]
                  for name in servers}
        feedback = {name: {a.node: DriveFeedback(0.3 * math.sin(0.01 * k + i), 2.0 * math.sin(0.02 * k + i),
                                                 1.5 * math.sin(0.07 * k + i))  # (floats, as pybullet's)
                           for i, a in enumerate(acts[name])} for name in servers}
        now = k * period_ns
        t0 = time.perf_counter_ns()
        for name, srv in servers.items():
            for m in frames[name]:
                srv.handle(m, now)
            srv.tick(now)
            srv.answer_sync(feedback[name], now, close_ns=now)
        if k >= 3:
            costs.append((time.perf_counter_ns() - t0) / 1e3)
    return {"buses": {name: len(acts[name]) for name in servers}, "cycles": cycles,
            "drives": _stats(costs)}


def main() -> None:  # pragma: no cover - CLI
    """Command line: :func:`measure` with ``--cycles`` and ``--substeps``, and
    :func:`measure_drives`; prints their figures as JSON."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=2500)
    ap.add_argument("--substeps", type=int, default=4)
    args = ap.parse_args()
    out = measure(args.cycles, args.substeps)
    out["drive_side"] = measure_drives(args.cycles)
    print(json.dumps(out, indent=2))  # noqa: T201 - CLI output


if __name__ == "__main__":  # pragma: no cover
    main()
