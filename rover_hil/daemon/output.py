"""The daemon's outputs: cycle records, raw frames, transforms and events to the recorder and zenoh.

:class:`CycleOutput` registers the daemon's MCAP topics once and writes what each cycle produced;
it is the only place that knows topic names and record layouts on the daemon's side (the names
and schemas themselves are :mod:`rover_hil.telemetry.schemas`). Nothing here decides anything.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
import pinocchio as pin

from rover_hil.telemetry import schemas

log = logging.getLogger(__name__)


def _fl(a: Any) -> list[float]:
    return [round(float(x), 6) for x in a]


class CycleOutput:
    """Recorder + telemetry sinks of one daemon (either may be None).

    Args:
        rover_id: the rover id of every key/topic.
        period_ns: control period [ns] (log time of cycle k is ``k * period_ns``).
        buses: bus names (one raw-CAN topic each).
        recorder: ``register(topic, schema_name, schema)`` / ``record(topic, t_ns, msg)``, or None.
        telemetry: ``publish(key_part, rec)`` / ``publish_cycle(k, data)``, or None.
        record_raw: record the raw frames of every cycle (the input of replay regression).
        base_height_m: base origin above ground [m] (the world -> base_link transform).
    """

    def __init__(self, rover_id: str, period_ns: int, buses: tuple[str, ...], *, recorder: Any | None,
                 telemetry: Any | None, record_raw: bool, base_height_m: float) -> None:
        self.rover_id = rover_id
        self.period_ns = int(period_ns)
        self.buses = buses
        self.recorder = recorder
        self.telemetry = telemetry
        self.record_raw = record_raw
        self._base_h = float(base_height_m)
        self._registered = False
        self.events = 0

    def _topic(self, kind: str, *parts: str) -> str:
        return schemas.topic(self.rover_id, kind, *parts)

    def register(self) -> None:
        """Declare every topic of the daemon on the recorder (once)."""
        if self._registered or self.recorder is None:
            self._registered = True
            return
        r = self.recorder
        r.register(self._topic("tlm", "cycle"), "rover_hil.Cycle", schemas.CYCLE_SCHEMA)
        r.register(self._topic("tlm", "transforms"), "foxglove.FrameTransforms",
                   schemas.FRAME_TRANSFORMS_SCHEMA)
        r.register(self._topic("tlm", "joint_states"), "rover_hil.JointState", schemas.JOINT_STATE_SCHEMA)
        for name in self.buses:
            r.register(self._topic("raw", "can", name), "rover_hil.RawCan", schemas.RAW_CAN_SCHEMA)
        for ev in ("lifecycle", "safety", "bus", "command"):
            r.register(self._topic("evt", ev), "foxglove.Log", schemas.LOG_SCHEMA)
        self._registered = True

    def event(self, cycle: int, level: str, name: str, message: str) -> None:
        """One event on ``/rover/<id>/evt/<name>`` (foxglove.Log fields + ``cycle``)."""
        t_ns = cycle * self.period_ns
        rec = schemas.log_record(t_ns, level, message, name=f"rover_hil.{name}")
        rec["cycle"] = cycle
        self.events += 1
        if self.recorder is not None:
            self.register()
            self.recorder.record(self._topic("evt", name), t_ns, rec)
        if self.telemetry is not None:
            self.telemetry.publish(f"evt/{name}", rec)
        log.log(logging.INFO if level == "info" else logging.WARNING, "[%s] %s", name, message)

    def raw(self, cycle: int, snaps: Mapping[str, Any]) -> None:
        """Raw frames of cycle ``cycle`` per bus, wire order (the input of replay regression)."""
        if self.recorder is None or not self.record_raw:
            return
        t_ns = cycle * self.period_ns
        for name, snap in snaps.items():
            frames = [{"t_ns": f.t_ns, "dir": f.dir, "id": f.id, "dlc": f.dlc, "data": bytes(f.data).hex()}
                      for f in snap.frames]
            self.recorder.record(self._topic("raw", "can", name), t_ns, {"cycle": cycle, "frames": frames})

    def cycle(self, rec: dict[str, Any], snaps: Mapping[str, Any], est: Any) -> None:
        """The cycle record ``rec`` (JSON-able dict), its raw frames and every 10th cycle the
        transforms and joint states."""
        if self.recorder is None and self.telemetry is None:
            return
        k = int(rec["cycle"])
        t_ns = k * self.period_ns
        data = json.dumps(rec, separators=(",", ":")).encode()  # serialised once for log and network
        if self.recorder is not None:
            self.recorder.record(self._topic("tlm", "cycle"), t_ns, data)
            self.raw(k, snaps)
            if k % 10 == 0:
                self._transforms(t_ns, est)
        if self.telemetry is not None:
            self.telemetry.publish_cycle(k, data)

    def _transforms(self, t_ns: int, est: Any) -> None:
        sec, nsec = divmod(t_ns, 1_000_000_000)
        x, y, th = (float(v) for v in est.base_xytheta)
        q = pin.Quaternion(pin.rpy.rpyToMatrix(0.0, 0.0, th))
        tf = {"transforms": [{
            "timestamp": {"sec": sec, "nsec": nsec}, "parent_frame_id": "world", "child_frame_id": "base_link",
            "translation": {"x": x, "y": y, "z": self._base_h},
            "rotation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w}}]}
        self.recorder.record(self._topic("tlm", "transforms"), t_ns, tf)  # type: ignore[union-attr]
        names = [f"arm_joint_{i + 1}" for i in range(6)]
        js = {"timestamp": {"sec": sec, "nsec": nsec}, "name": names,
              "position": _fl(est.q_arm_rad), "velocity": _fl(est.dq_arm_rad_s)}
        self.recorder.record(self._topic("tlm", "joint_states"), t_ns, js)  # type: ignore[union-attr]


def cycle_record(*, k: int, t_s: float, mode: str, est: Any, fb: Any, terms: Any, result: Any,
                 tcp_des_pos: np.ndarray, tcp_des_R: np.ndarray | None, base_des: np.ndarray | None,
                 compute_us: float, period_us: float, overruns: int) -> dict[str, Any]:
    """The ``/rover/<id>/tlm/cycle`` record of one cycle (DESIGN.md section 6 fields + extras)."""
    qt = pin.Quaternion(terms.R_WT)
    if tcp_des_R is not None:
        qd = pin.Quaternion(np.asarray(tcp_des_R))
        des_quat = [qd.w, qd.x, qd.y, qd.z]
    else:
        des_quat = [1.0, 0.0, 0.0, 0.0]
    drives = {n: f"{d.state}{'' if d.fresh else '*'}" for n, d in fb.drives.items()}
    rec = {
        "cycle": k, "t": round(t_s, 6), "mode": mode,
        "q_arm": _fl(est.q_arm_rad), "dq_arm": _fl(est.dq_arm_rad_s), "steer": _fl(fb.steer_rad),
        "wheel_vel": _fl(est.wheel_omega_rad_s), "base_xytheta": _fl(est.base_xytheta),
        "tcp_pos": _fl(terms.tcp_pos_W), "tcp_quat": _fl([qt.w, qt.x, qt.y, qt.z]),
        "tcp_des_pos": _fl(tcp_des_pos), "tcp_des_quat": _fl(des_quat),
        "F_imp": _fl(result.F_imp), "F": _fl(result.F), "tau_N": _fl(result.tau_N),
        "tau_R": _fl(result.tau_R), "tau_N_des": _fl(result.tau_N_des),
        "u": _fl(result.u), "u_min": _fl(result.u_min), "u_max": _fl(result.u_max),
        "J_u": float(result.J_u), "J_R": float(result.J_R), "J_N": float(result.J_N),
        "qp_status": str(getattr(result.status, "value", result.status)),
        "qp_iter": int(result.iterations), "qp_us": round(float(result.solve_us), 2),
        "compute_us": round(compute_us, 2), "period_us": round(period_us, 2),
        "overruns": overruns, "drives": drives,
    }
    if base_des is not None:
        rec["base_des_xytheta"] = _fl(base_des)
    return rec
