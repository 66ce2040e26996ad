"""The daemon's outputs: cycle records, raw frames, transforms and events to the recorder and zenoh.

:class:`CycleOutput` registers the daemon's MCAP topics once and writes what each cycle produced;
it is the only place that knows topic names and record layouts on the daemon's side (the names
and schemas themselves are :mod:`rover_hil.telemetry.schemas`). Nothing here decides anything.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from rover_hil.config.rover import N_ARM, N_WHEELS, WHEEL_KEYS
from rover_hil.daemon.feedback import Note
from rover_hil.telemetry import schemas, tree
from rover_hil.telemetry.records import (
    CycleRecord,
    FrameTransformsRecord,
    JointStatesRecord,
    RawCanRecord,
)

if TYPE_CHECKING:  # (the record only reads the step's fields)
    from rover_hil.daemon.update import ControlStep

log = logging.getLogger(__name__)

#: The daemon's event topics (``/rover/<id>/evt/<name>``).
EVENT_NAMES = ("lifecycle", "safety", "bus", "command")

#: Transforms and joint states go out every this many cycles (25 Hz at 250 Hz), recorded and on zenoh.
TREE_DECIMATION = 10

#: The TCP setpoint's frame (a child of ``world``) in the transforms.
TCP_SETPOINT_FRAME = "tcp_des"

_NAN4 = (math.nan,) * N_WHEELS


@runtime_checkable
class RecordSink(Protocol):
    """What the daemon uses of a recorder (:class:`rover_hil.recorder.writer.Recorder`, the
    in-memory :class:`rover_hil.recorder.memory.MemoryRecorder`)."""

    def register(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> None:
        """Declare ``topic`` with its schema."""
        ...

    def record(self, topic: str, log_time_ns: int, message: Any) -> bool:
        """Keep one message (a record, a dict or JSON bytes); False if it was dropped."""
        ...

    def record_many(self, items: Any) -> bool:
        """Keep several ``(topic, log_time_ns, message)``; False if they were dropped."""
        ...


@runtime_checkable
class TelemetrySink(Protocol):
    """What the daemon uses of the zenoh link (:class:`rover_hil.telemetry.link.TelemetryPublisher`)."""

    def publish(self, kind_and_name: str, record: Any) -> None:
        """One message on ``rover/<id>/<kind>/<name>`` (a dict, JSON bytes or a record with
        ``to_json()``, which the sink encodes off the caller's thread; never blocks)."""
        ...

    def publish_cycle(self, cycle: int, record: Any) -> None:
        """The cycle record (decimated)."""
        ...

    def subscribe_commands(self, queue_size: int = 64) -> Any:
        """The operator command inbox."""
        ...

    def subscribe_estop(self) -> Any:
        """The E-stop's own latch."""
        ...

    @property
    def stats(self) -> Mapping[str, int]:
        """Counters of the link."""
        ...


class CycleOutput:
    """Recorder + telemetry sinks of one daemon (either may be None).

    Every cycle ``TREE_DECIMATION``-th cycle also gives the TF tree (``tlm/transforms``: every URDF
    link in its parent link, ``world -> base_link`` and ``world -> tcp_des``) and the joint
    states of the 14 joints (``tlm/joint_states``), recorded and published on zenoh alike.

    Args:
        rover_id: the rover id of every key/topic.
        period_ns: control period [ns].
        buses: bus names (one raw-CAN topic each).
        recorder: ``register(topic, schema_name, schema)`` / ``record(topic, t_ns, msg)``, or None.
        telemetry: ``publish(key_part, rec)`` / ``publish_cycle(k, data)``, or None.
        record_raw: record the raw frames of every cycle (the input of replay regression).
        base_height_m: base origin above ground [m] (the world -> base_link transform).
        urdf_path: the rover's URDF (the TF tree of every link, and ``tlm/robot_description``);
            None: the transforms are ``world -> base_link`` and ``tcp_des`` alone.
        t0_unix_ns: the log's time origin [ns, unix epoch]; default: now. The log time of cycle k
            is ``t0_unix_ns + k * period_ns`` (:meth:`log_time_ns`), in lock-step and in real time.
    """

    def __init__(self, rover_id: str, period_ns: int, buses: tuple[str, ...], *, recorder: RecordSink | None,
                 telemetry: TelemetrySink | None, record_raw: bool, base_height_m: float,
                 urdf_path: str | Path | None = None, t0_unix_ns: int | None = None) -> None:
        self.rover_id = rover_id
        self.period_ns = int(period_ns)
        self.t0_unix_ns = time.time_ns() if t0_unix_ns is None else int(t0_unix_ns)
        self.urdf_path = None if urdf_path is None else Path(urdf_path)
        self._tree = None if urdf_path is None else tree.tree_model(urdf_path, base_height_m)
        self._tree_data = None if self._tree is None else self._tree.create_data()
        self._tf_topic = self._topic("tlm", "transforms")
        self._js_topic = self._topic("tlm", "joint_states")
        self.buses = buses
        self.recorder = recorder
        self.telemetry = telemetry
        self.record_raw = record_raw
        self._base_h = float(base_height_m)
        self._registered = False
        self.events = 0
        self._cycle_topic = self._topic("tlm", "cycle")
        self._kept: tuple[dict[str, Any], Mapping[str, Any]] | None = None
        self._raw_topics = {name: self._topic("raw", "can", name) for name in buses}

    def _topic(self, kind: str, *parts: str) -> str:
        return schemas.topic(self.rover_id, kind, *parts)

    def log_time_ns(self, cycle: int) -> int:
        """Log time of cycle ``cycle`` [ns, unix epoch]: ``t0_unix_ns + cycle * period_ns``."""
        return self.t0_unix_ns + cycle * self.period_ns

    def register(self) -> None:
        """Declare every topic of the daemon on the recorder (once), write the log's time origin
        (metadata :data:`rover_hil.telemetry.schemas.TIME_METADATA_NAME`) and the URDF on
        ``tlm/robot_description`` (one message at cycle 0's log time)."""
        if self._registered or self.recorder is None:
            self._registered = True
            return
        # (the MCAP writer is imported only where there is a recorder)
        from rover_hil.recorder.writer import register_rover_topics

        topics = register_rover_topics(self.recorder, self.rover_id, buses=self.buses, events=EVENT_NAMES,
                                       robot_description=self.urdf_path is not None)
        self._registered = True
        origin = {"t0_unix_ns": str(self.t0_unix_ns), "period_ns": str(self.period_ns),
                  "log_time": "t0_unix_ns + cycle * period_ns [ns, unix epoch]; the records' t is control time"}
        write = getattr(self.recorder, "write_metadata", None) or getattr(self.recorder, "add_metadata", None)
        if write is not None:
            write(schemas.TIME_METADATA_NAME, origin)
        if self.urdf_path is not None:
            urdf = self.urdf_path.read_text(encoding="utf-8")
            self.recorder.record(topics["robot_description"], self.t0_unix_ns, {"data": urdf})

    def event(self, cycle: int, level: str, name: str, message: str) -> None:
        """One event on ``/rover/<id>/evt/<name>`` (foxglove.Log fields + ``cycle``)."""
        t_ns = self.log_time_ns(cycle)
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
        t_ns = self.log_time_ns(cycle)
        self.recorder.record_many((self._topic("raw", "can", name), t_ns, RawCanRecord(cycle, snap.frames))
                                  for name, snap in snaps.items())

    def raw_frames(self, cycle: int, frames: Mapping[str, Any]) -> None:
        """Frames sent outside an exchange (``bus -> [RawFrame]``, e.g. the NMT of the orderly stop)."""
        if self.recorder is None or not self.record_raw:
            return
        t_ns = self.log_time_ns(cycle)
        self.recorder.record_many((self._raw_topics[name], t_ns, RawCanRecord(cycle, tuple(f)))
                                  for name, f in frames.items() if f)

    @property
    def active(self) -> bool:
        """Something listens (a recorder or telemetry): build the cycle record at all."""
        return self.recorder is not None or self.telemetry is not None

    def keep(self, parts: dict[str, Any], snaps: Mapping[str, Any]) -> None:
        """Keep what a cycle's record is built from (:func:`cycle_record`'s arguments, with
        ``sent`` -- bus -> node -> SentCommand -- for ``u_sent``) and its snapshots, until
        :meth:`hand_over` (nothing is kept when nobody listens)."""
        if self.active:
            self._kept = (parts, snaps)

    def hand_over(self, sent_as_u: Callable[[Any], tuple[np.ndarray, Mapping[str, str]]]) -> int:
        """Build the kept cycle's record and write it (:meth:`cycle`); returns the time it took
        [ns] (0: nothing kept). The daemon calls it once the next SYNC is on the wire, so the
        building and the encoding threads overlap the drives' answer; what the record refers
        to (model terms are views) is unchanged until the next model update."""
        if self._kept is None:
            return 0
        t0 = time.monotonic_ns()
        (p, snaps), self._kept = self._kept, None
        u_sent, withheld = sent_as_u(p.pop("sent"))
        self.cycle(cycle_record(**p, u_sent=u_sent, withheld=withheld), snaps, p["est"], p.get("fb"))
        return time.monotonic_ns() - t0

    def cycle(self, rec: CycleRecord, snaps: Mapping[str, Any], est: Any, fb: Any = None) -> None:
        """The cycle record, its raw frames and every ``TREE_DECIMATION``-th cycle the transforms
        and joint states: one batch to the recorder (encoded by its writer thread); to zenoh the
        record (decimated) and the transforms and joint states, all encoded by the telemetry's
        worker thread (the loop hands plain numbers to both)."""
        k = int(rec.cycle)
        t_ns = self.log_time_ns(k)
        tree_recs = self.tree_records(t_ns, rec, est, fb) if k % TREE_DECIMATION == 0 else ()
        if self.recorder is not None:
            batch: list[tuple[str, int, Any]] = [(self._cycle_topic, t_ns, rec)]
            if self.record_raw:
                batch += [(self._raw_topics[name], t_ns, RawCanRecord(k, snap.frames))
                          for name, snap in snaps.items()]
            batch += [(topic, t_ns, r) for topic, r in tree_recs]
            self.recorder.record_many(batch)
        if self.telemetry is not None:
            self.telemetry.publish_cycle(k, rec)
            for topic, r in tree_recs:
                self.telemetry.publish(topic[len(f"/rover/{self.rover_id}/"):], r)  # (JSON: its worker)

    def tree_records(self, t_ns: int, rec: CycleRecord, est: Any, fb: Any
                     ) -> tuple[tuple[str, FrameTransformsRecord], tuple[str, JointStatesRecord]]:
        """The transforms and joint states of one cycle (plain numbers, stamped ``t_ns``): the TF
        tree from the estimate (base pose, arm), the measured steering and wheel angles; effort
        is the measured drive torque (TPDO1) [Nm]; a value no drive reported is NaN (left out)."""
        drives = getattr(fb, "drives", None) or {}
        tau = getattr(fb, "torque_nm", None)
        steer = getattr(fb, "steer_rad", None)
        steer = _NAN4 if steer is None else steer

        def per_drive(prefix: str, attr: str) -> list[float]:
            out = []
            for key in WHEEL_KEYS:
                d = drives.get(f"{prefix}_{key}")
                out.append(math.nan if d is None else float(getattr(d, attr)))
            return out

        wheel_angle = per_drive("wheel", "position_rad")
        position = tree.joints_of(est.q_arm_rad, steer, wheel_angle)
        velocity = tree.joints_of(est.dq_arm_rad_s, per_drive("steer", "velocity_rad_s"), est.wheel_omega_rad_s)
        if tau is None:
            tau = np.full(N_WHEELS + N_ARM, math.nan)
        effort = tree.joints_of(tau[N_WHEELS:N_WHEELS + N_ARM], per_drive("steer", "torque_nm"), tau[:N_WHEELS])
        js = JointStatesRecord(t_ns, tree.JOINT_NAMES, position, velocity, effort)
        des = (*rec.tcp_des_pos, *rec.tcp_des_quat[1:], rec.tcp_des_quat[0])  # (x, y, z, qx, qy, qz, qw)
        if self._tree is not None:
            q = tree.joint_positions(self._tree, est.base_xytheta, np.nan_to_num(position))
            poses = np.vstack((tree.frame_transforms(self._tree, self._tree_data, q), des))
            tf = FrameTransformsRecord(t_ns, (*self._tree.parents, tree.WORLD_FRAME),
                                       (*self._tree.children, TCP_SETPOINT_FRAME), poses)
        else:
            x, y, th = (float(v) for v in est.base_xytheta)
            base = (x, y, self._base_h, 0.0, 0.0, math.sin(th / 2.0), math.cos(th / 2.0))
            tf = FrameTransformsRecord(t_ns, (tree.WORLD_FRAME, tree.WORLD_FRAME), ("base_link", TCP_SETPOINT_FRAME),
                                       np.array((base, des), dtype=float))
        return (self._tf_topic, tf), (self._js_topic, js)


_STOP_STEP_NAMES = {"quick_stop": "quick stop", "disable": "disable", "pre_operational": "NMT pre-operational"}


class StopLog:
    """The orderly stop in the log (:meth:`rover_hil.daemon.drives.DriveSet.stop_steps`'s three
    callbacks): a lifecycle event per step, the raw frames of every exchange numbered on from the
    last control cycle, and the NMT frames after them -- so a log alone shows the drives ended safe.

    Args:
        out: where the frames go. last_cycle: the last control cycle's number.
        note: the daemon's event sink (events carry the last control cycle's number).
    """

    def __init__(self, out: CycleOutput, last_cycle: int, note: Callable[[Note], None]) -> None:
        self._out, self._note = out, note
        self.cycle = int(last_cycle)

    def step(self, step: str) -> None:
        """A step of the stop is set (``quick_stop``, ``disable`` or ``pre_operational``)."""
        self._note(Note("info", "lifecycle", f"orderly stop: {_STOP_STEP_NAMES[step]}"))

    def exchanged(self, snaps: Mapping[str, Any]) -> None:
        """One exchange of the stop: its raw frames as the next cycle."""
        self.cycle += 1
        self._out.raw(self.cycle, snaps)

    def frames(self, frames: Mapping[str, Any]) -> None:
        """Frames sent outside an exchange (the NMT), after the last exchange."""
        self._out.raw_frames(self.cycle + 1, frames)


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix R (3, 3): Eigen's algorithm (what
    ``pinocchio.Quaternion(R)`` computes), in the same operation order, so the same bits, on
    plain floats (no Eigen object per call)."""
    m = R.tolist()
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    t = m00 + (m11 + m22)  # (Eigen's trace, summed in this order)
    if t > 0.0:
        t = math.sqrt(t + 1.0)
        w = 0.5 * t
        t = 0.5 / t
        return np.array((w, (m21 - m12) * t, (m02 - m20) * t, (m10 - m01) * t))
    i = 1 if m11 > m00 else 0
    if m22 > m[i][i]:
        i = 2
    j = (i + 1) % 3
    k = (j + 1) % 3
    t = math.sqrt(m[i][i] - m[j][j] - m[k][k] + 1.0)
    xyz = [0.0, 0.0, 0.0]
    xyz[i] = 0.5 * t
    t = 0.5 / t
    xyz[j] = (m[j][i] + m[i][j]) * t
    xyz[k] = (m[k][i] + m[i][k]) * t
    return np.array(((m[k][j] - m[j][k]) * t, *xyz))


def cycle_record(*, k: int, t_s: float, mode: str, est: Any, fb: Any, step: ControlStep, period_us: float,
                 overruns: int, u_sent: np.ndarray, withheld: Mapping[str, str]) -> CycleRecord:
    """The ``/rover/<id>/tlm/cycle`` record of one cycle (plain values; encoded later).

    ``step``: the cycle's update (model terms, controller result, desired pose, compute time);
    ``u_sent`` (10,): what the RPDOs carry, in the units of ``u``; ``withheld``: actuator -> reason."""
    terms, result, compute_us = step.terms, step.result, step.compute_ns / 1000.0
    return CycleRecord(
        cycle=k, t=t_s, mode=mode, q_arm=est.q_arm_rad, dq_arm=est.dq_arm_rad_s, steer=fb.steer_rad,
        wheel_vel=est.wheel_omega_rad_s, base_xytheta=est.base_xytheta, tcp_pos=terms.tcp_pos_W.copy(),
        tcp_quat=_quat_wxyz(terms.R_WT), tcp_des_pos=np.array(step.tcp_des_pos, dtype=float),
        tcp_des_quat=_quat_wxyz(step.tcp_des_R), F_imp=result.F_imp, F=result.F, tau_N=result.tau_N,
        u=result.u, u_min=result.u_min, u_max=result.u_max, J_u=result.J_u, J_R=result.J_R,
        J_N=result.J_N, qp_status=result.status.value, qp_iter=int(result.iterations),
        qp_us=result.solve_us, compute_us=compute_us, period_us=period_us, u_sent=u_sent,
        tau_R=result.tau_R, tau_N_des=result.tau_N_des, overruns=overruns,
        drives={n: {"state": d.state.value, "fresh": d.fresh, "age": d.age_cycles} for n, d in fb.drives.items()},
        withheld=dict(withheld), base_des_xytheta=None if step.base_des is None else np.array(step.base_des, dtype=float))
