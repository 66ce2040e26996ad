"""The daemon's outputs: cycle records, raw frames, transforms and events to the recorder and zenoh.

:class:`CycleOutput` registers the daemon's MCAP topics once and writes what each cycle produced;
it is the only place that knows topic names and record layouts on the daemon's side (the names
and schemas themselves are :mod:`rover_hil.telemetry.schemas`). Nothing here decides anything.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import pinocchio as pin

from rover_hil.daemon.feedback import Note
from rover_hil.recorder.writer import register_rover_topics
from rover_hil.telemetry import schemas
from rover_hil.telemetry.records import CycleRecord, RawCanRecord

if TYPE_CHECKING:  # (the record only reads the step's fields)
    from rover_hil.daemon.update import ControlStep

log = logging.getLogger(__name__)

#: The daemon's event topics (``/rover/<id>/evt/<name>``).
EVENT_NAMES = ("lifecycle", "safety", "bus", "command")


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

    def publish(self, kind_and_name: str, record: dict[str, Any] | bytes) -> None:
        """One message on ``rover/<id>/<kind>/<name>`` (never blocks)."""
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

    Args:
        rover_id: the rover id of every key/topic.
        period_ns: control period [ns] (log time of cycle k is ``k * period_ns``).
        buses: bus names (one raw-CAN topic each).
        recorder: ``register(topic, schema_name, schema)`` / ``record(topic, t_ns, msg)``, or None.
        telemetry: ``publish(key_part, rec)`` / ``publish_cycle(k, data)``, or None.
        record_raw: record the raw frames of every cycle (the input of replay regression).
        base_height_m: base origin above ground [m] (the world -> base_link transform).
    """

    def __init__(self, rover_id: str, period_ns: int, buses: tuple[str, ...], *, recorder: RecordSink | None,
                 telemetry: TelemetrySink | None, record_raw: bool, base_height_m: float) -> None:
        self.rover_id = rover_id
        self.period_ns = int(period_ns)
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

    def register(self) -> None:
        """Declare every topic of the daemon on the recorder (once)."""
        if self._registered or self.recorder is None:
            self._registered = True
            return
        register_rover_topics(self.recorder, self.rover_id, buses=self.buses, events=EVENT_NAMES)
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
        self.recorder.record_many((self._topic("raw", "can", name), t_ns, RawCanRecord(cycle, snap.frames))
                                  for name, snap in snaps.items())

    def raw_frames(self, cycle: int, frames: Mapping[str, Any]) -> None:
        """Frames sent outside an exchange (``bus -> [RawFrame]``, e.g. the NMT of the orderly stop)."""
        if self.recorder is None or not self.record_raw:
            return
        t_ns = cycle * self.period_ns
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
        self.cycle(cycle_record(**p, u_sent=u_sent, withheld=withheld), snaps, p["est"])
        return time.monotonic_ns() - t0

    def cycle(self, rec: CycleRecord, snaps: Mapping[str, Any], est: Any) -> None:
        """The cycle record, its raw frames and every 10th cycle the transforms and joint
        states: one batch to the recorder (encoded by its writer thread), the record to zenoh
        (decimated and encoded by the telemetry's worker)."""
        k = int(rec.cycle)
        t_ns = k * self.period_ns
        if self.recorder is not None:
            batch: list[tuple[str, int, Any]] = [(self._cycle_topic, t_ns, rec)]
            if self.record_raw:
                batch += [(self._raw_topics[name], t_ns, RawCanRecord(k, snap.frames))
                          for name, snap in snaps.items()]
            if k % 10 == 0:
                batch += self._transforms(t_ns, est)
            self.recorder.record_many(batch)
        if self.telemetry is not None:
            self.telemetry.publish_cycle(k, rec)

    def _transforms(self, t_ns: int, est: Any) -> list[tuple[str, int, Any]]:
        sec, nsec = divmod(t_ns, 1_000_000_000)
        x, y, th = (float(v) for v in est.base_xytheta)
        q = pin.Quaternion(pin.rpy.rpyToMatrix(0.0, 0.0, th))
        tf = {"transforms": [{
            "timestamp": {"sec": sec, "nsec": nsec}, "parent_frame_id": "world", "child_frame_id": "base_link",
            "translation": {"x": x, "y": y, "z": self._base_h},
            "rotation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w}}]}
        names = [f"arm_joint_{i + 1}" for i in range(6)]
        js = {"timestamp": {"sec": sec, "nsec": nsec}, "name": names,
              "position": np.round(est.q_arm_rad, 6).tolist(), "velocity": np.round(est.dq_arm_rad_s, 6).tolist()}
        return [(self._topic("tlm", "transforms"), t_ns, tf), (self._topic("tlm", "joint_states"), t_ns, js)]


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
    q = pin.Quaternion(np.asarray(R))
    return np.array([q.w, q.x, q.y, q.z])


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
