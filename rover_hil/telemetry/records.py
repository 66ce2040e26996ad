"""The record types of the logs and telemetry, each defined once (DESIGN.md section 6).

A record is a plain value the loop fills with numbers (numpy arrays, ints, floats, strings); it
is encoded to JSON *later*, by whoever writes or sends it (the recorder's writer thread, the
telemetry worker), with :meth:`to_json` / :meth:`to_dict`. Field names, kinds, lengths, units
and whether a field is contract are the dataclass fields' metadata: the JSON Schemas of
:mod:`rover_hil.telemetry.schemas` and every reader (plots, CSV export, replay) are derived from
them.

Kinds: ``int``, ``float``, ``str``, ``bool``, ``float[]`` (a fixed length, or any length where
it is 0), ``object`` (a JSON object; its layout in the field's doc).
"""

from __future__ import annotations

import json
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple

import numpy as np

_JSON = (",", ":")


def _f(kind: str, length: int = 0, doc: str = "", *, contract: bool = True, digits: int | None = 6,
       optional: bool = False) -> Any:
    meta = {"kind": kind, "length": length, "doc": doc, "contract": contract, "digits": digits,
            "optional": optional}
    return field(default=None, metadata=meta) if optional else field(metadata=meta)


class FieldSpec(NamedTuple):
    """One record field: ``name``, ``kind``, ``length`` (0: any, for ``float[]``), ``doc`` (units,
    frame), ``contract`` (DESIGN.md section 6 names it), ``digits`` (JSON rounding, None: none),
    ``optional`` (may be absent)."""

    name: str
    kind: str
    length: int
    doc: str
    contract: bool
    digits: int | None
    optional: bool


def field_specs(cls: type) -> tuple[FieldSpec, ...]:
    """The :class:`FieldSpec` of every field of a record class, in order."""
    return tuple(FieldSpec(f.name, f.metadata["kind"], f.metadata["length"], f.metadata["doc"],
                           f.metadata["contract"], f.metadata["digits"], f.metadata["optional"])
                 for f in fields(cls))


def _floats(a: Any, digits: int | None) -> list[float]:
    arr = np.asarray(a, dtype=float)
    return (np.round(arr, digits) if digits is not None else arr).tolist()


def _number(x: Any, digits: int | None) -> float:
    v = float(x)
    return round(v, digits) if digits is not None and math.isfinite(v) else v


_K_ARRAY, _K_FLOAT, _K_INT, _K_OTHER = range(4)

#: one C encoder, made once (``json.dumps`` makes a new one for every call; the same bytes)
_ENCODE = json.encoder.c_make_encoder(  # type: ignore[attr-defined]
    None, None, json.encoder.encode_basestring_ascii, None, ":", ",", False, False, True
) if getattr(json.encoder, "c_make_encoder", None) is not None else None


def _dumps(value: Any) -> str:
    """``json.dumps(value, separators=(",", ":"))`` (NaN and inf as ``NaN`` / ``Infinity``)."""
    if _ENCODE is None:  # pragma: no cover - a Python without the C accelerator
        return json.dumps(value, separators=_JSON)
    return "".join(_ENCODE(value, 0))


class _Plan(NamedTuple):
    """How :meth:`_Record.to_dict` walks a record class (made once per class)."""

    get: Callable[[Any], tuple[Any, ...]]  # the record -> every field's value, in order
    fields: tuple[tuple[str, int, int | None, bool], ...]  # name, kind code, digits, optional
    arrays: tuple[tuple[int | None, tuple[int, ...]], ...]  # digits -> indices of its float[] fields


def _plan(specs: tuple[FieldSpec, ...]) -> _Plan:
    kinds = {"float[]": _K_ARRAY, "float": _K_FLOAT, "int": _K_INT}
    groups: dict[int | None, list[int]] = {}
    for i, s in enumerate(specs):
        if s.kind == "float[]":
            groups.setdefault(s.digits, []).append(i)
    names = tuple(s.name for s in specs)
    get = operator.attrgetter(*names) if len(names) > 1 else (lambda r: (getattr(r, names[0]),))
    return _Plan(get,
                 tuple((s.name, kinds.get(s.kind, _K_OTHER), s.digits, s.optional) for s in specs),
                 tuple((d, tuple(ix)) for d, ix in groups.items()))


class _Record:
    """JSON encoding shared by the record types (``__slots__`` dataclasses below)."""

    __slots__ = ()
    _specs: tuple[FieldSpec, ...] = ()
    _plan: _Plan = _Plan(lambda r: (), (), ())

    def to_dict(self) -> dict[str, Any]:
        """The record as plain JSON values (arrays rounded to their field's digits)."""
        plan = self._plan
        values = plan.get(self)
        # every float array rounded at once (one numpy call per digits value, not per field)
        arrays: dict[int, list[float]] = {}
        for digits, group in plan.arrays:
            idx = [i for i in group if values[i] is not None]
            if not idx:
                continue
            raw = [values[i] for i in idx]
            try:  # 1-D float arrays (what the loop gives) are joined as they are
                flat = np.concatenate(raw)
                sizes = [len(v) for v in raw]
            except (ValueError, TypeError):
                flat = None
            if flat is None or flat.ndim != 1 or flat.dtype != np.float64:
                parts = [np.asarray(v, dtype=float).ravel() for v in raw]
                flat = np.concatenate(parts)
                sizes = [part.size for part in parts]
            flat_l = (np.round(flat, digits) if digits is not None else flat).tolist()
            at = 0
            for i, n in zip(idx, sizes, strict=True):
                arrays[i] = flat_l[at:at + n]
                at += n
        out: dict[str, Any] = {}
        for i, (name, kind, digits, optional) in enumerate(plan.fields):
            v = values[i]
            if v is None and optional:
                continue
            if kind == _K_ARRAY:
                out[name] = arrays[i]
            elif kind == _K_FLOAT:
                out[name] = _number(v, digits)
            elif kind == _K_INT:
                out[name] = int(v)
            else:
                out[name] = v
        return out

    def to_json(self) -> bytes:
        """:meth:`to_dict` as compact JSON bytes (what the log and zenoh carry)."""
        return _dumps(self.to_dict()).encode()


@dataclass(slots=True)
class CycleRecord(_Record):
    """One control cycle on ``/rover/<id>/tlm/cycle`` (key ``rover/<id>/tlm/cycle``)."""

    cycle: int = _f("int", doc="control cycle counter since start")
    t: float = _f("float", doc="control time since start [s]")
    mode: str = _f("str", doc="daemon lifecycle / safety state (running, safe, ...)")
    q_arm: Any = _f("float[]", 6, "arm joint positions eta [rad]")
    dq_arm: Any = _f("float[]", 6, "arm joint velocities [rad/s]")
    steer: Any = _f("float[]", 4, "measured steering angles phi of wheels 1-4 [rad]")
    wheel_vel: Any = _f("float[]", 4, "wheel angular velocities [rad/s]")
    base_xytheta: Any = _f("float[]", 3, "estimated planar base pose (x [m], y [m], theta [rad]) in W")
    tcp_pos: Any = _f("float[]", 3, "TCP position in the world frame W [m]")
    tcp_quat: Any = _f("float[]", 4, "TCP orientation in W, quaternion (w, x, y, z)")
    tcp_des_pos: Any = _f("float[]", 3, "desired TCP position in W [m]")
    tcp_des_quat: Any = _f("float[]", 4, "desired TCP orientation in W, quaternion (w, x, y, z)")
    F_imp: Any = _f("float[]", 6, "impedance wrench at the TCP in W (force [N] x3, torque [Nm] x3); "
                                  "platform mode: (Fx, Fy, 0, 0, 0, Mz) in the base frame")
    F: Any = _f("float[]", 6, "wrench achieved by the allocated command, same frame as F_imp")
    tau_N: Any = _f("float[]", 0, "null-space torque N B u in reduced coordinates (n: 1 base [N], 6 arm [Nm] "
                                  "with parallel wheels)")
    u: Any = _f("float[]", 10, "total actuator command of the controller: 4 wheel forces [N], 6 arm torques [Nm]")
    u_min: Any = _f("float[]", 10, "lower actuator bound, same layout as u")
    u_max: Any = _f("float[]", 10, "upper actuator bound, same layout as u")
    J_u: float = _f("float", doc="QP cost term of the actuator effort (16)", digits=None)
    J_R: float = _f("float", doc="QP cost term of the task-space wrench error (17)", digits=None)
    J_N: float = _f("float", doc="QP cost term of the null-space error (18)", digits=None)
    qp_status: str = _f("str", doc="allocation status: ok, ok_fallback, failed_safe_command")
    qp_iter: int = _f("int", doc="solver iterations")
    qp_us: float = _f("float", doc="QP solve time [us]", digits=2)
    compute_us: float = _f("float", doc="model + impedance + allocation time of the cycle [us]", digits=2)
    period_us: float = _f("float", doc="period since the previous cycle [us] (lock-step: the nominal one)", digits=2)
    u_sent: Any = _f("float[]", 10, "what each drive's RPDO carried, in the units of u (wheel torque / r "
                                    "[N], arm torque [Nm]), after quantisation and clamping; 0 where "
                                    "the command was withheld (see withheld)")
    tau_R: Any = _f("float[]", 0, "range-space torque J^T F (reduced coordinates)", contract=False)
    tau_N_des: Any = _f("float[]", 0, "desired null-space torque (reduced coordinates)", contract=False)
    overruns: int = _f("int", doc="deadline overruns so far", contract=False)
    drives: Any = _f("object", doc="actuator -> {state: CiA 402 state, fresh: its TPDO1 answered "
                                   "this cycle's SYNC, age: cycles since its last TPDO1}", contract=False)
    withheld: Any = _f("object", doc="actuator -> why its RPDO did not carry the controller's "
                                     "command (not_armed, controlword, unarmed_exchange); only "
                                     "actuators that were withheld", contract=False)
    base_des_xytheta: Any = _f("float[]", 3, "desired base pose (platform mode) in W", contract=False,
                               optional=True)


@dataclass(slots=True)
class TruthRecord(_Record):
    """The emulator's ground truth of one cycle on ``/rover/<id>/sim/truth`` (pybullet, W)."""

    cycle: int = _f("int", doc="control cycle counter since start")
    t: float = _f("float", doc="control time since start [s]", digits=None)
    base_xytheta: Any = _f("float[]", 3, "true planar base pose (x [m], y [m], theta [rad]) in W", digits=None)
    tcp_pos: Any = _f("float[]", 3, "true TCP position in W [m]", digits=None)
    wheel_omega: Any = _f("float[]", 4, "wheel angular velocities [rad/s]", digits=None)
    wheel_torque: Any = _f("float[]", 4, "wheel torque applied by the drive [Nm]", digits=None)
    wheel_force: Any = _f("float[]", 4, "longitudinal contact force [N]", digits=None)
    wheel_slip: Any = _f("float[]", 4, "rim speed minus ground speed [m/s]", digits=None)
    ext_wrench: Any = _f("float[]", 6, "external wrench applied by the scenario in W (force [N] x3, "
                                       "torque [Nm] x3)", digits=None)
    base_z: float = _f("float", doc="base origin height [m]", contract=False, digits=None)
    tcp_quat: Any = _f("float[]", 4, "true TCP orientation in W, quaternion (w, x, y, z)", contract=False, digits=None)
    wheel_normal: Any = _f("float[]", 4, "wheel normal forces [N]", contract=False, digits=None)
    wheel_friction: Any = _f("float[]", 4, "friction coefficient under each wheel", contract=False, digits=None)
    ext_wrench_tcp: Any = _f("float[]", 6, "external wrench on the TCP", contract=False, digits=None)
    ext_wrench_base: Any = _f("float[]", 6, "external wrench on the base", contract=False, digits=None)
    free_run: bool = _f("bool", doc="a physics step without a SYNC (wall clock, the master silent): "
                                    "cycle is the last SYNC's", contract=False, optional=True)


_RAW_FRAME_JSON = '{"t_ns":%d,"dir":"%s","id":%d,"dlc":%d,"data":"%s"}'
_DIRS = {"rx": "rx", "tx": "tx"}  # (a direction that is neither fails loudly, not as bad JSON)


@dataclass(slots=True)
class RawCanRecord:
    """All frames of one bus in one cycle, wire order, on ``/rover/<id>/raw/can/<bus>``."""

    cycle: int
    frames: tuple[Any, ...]  # drivers.master.RawFrame: (t_ns, dir, id, dlc, data)

    def to_dict(self) -> dict[str, Any]:
        """The record as plain JSON values (``data`` as hex)."""
        return {"cycle": int(self.cycle),
                "frames": [{"t_ns": int(f[0]), "dir": f[1], "id": int(f[2]), "dlc": int(f[3]),
                            "data": bytes(f[4]).hex()} for f in self.frames]}

    def to_json(self) -> bytes:
        """:meth:`to_dict` as compact JSON, formatted directly (the same bytes as ``json.dumps``
        of it: every value is an int, a hex string or ``rx``/``tx``)."""
        frames = ",".join(_RAW_FRAME_JSON % (f[0], _DIRS[f[1]], f[2], f[3], bytes(f[4]).hex())
                          for f in self.frames)
        return b'{"cycle":%d,"frames":[%s]}' % (int(self.cycle), frames.encode())


for _cls in (CycleRecord, TruthRecord):
    _cls._specs = field_specs(_cls)
    _cls._plan = _plan(_cls._specs)



@dataclass(slots=True)
class FrameTransformsRecord:
    """The TF tree of one cycle, ``foxglove.FrameTransforms`` on ``/rover/<id>/tlm/transforms``.

    ``stamp_ns`` [ns, unix epoch] stamps every transform; ``parents`` / ``children`` are frame
    names, ``poses`` ``(n, 7)`` rows ``(x, y, z [m], qx, qy, qz, qw)``: the child frame in its
    parent frame (:func:`rover_hil.telemetry.tree.frame_transforms` plus the TCP setpoint).
    Translations and quaternions are written with 6 decimals. A transform with a non-finite
    number (a diverged estimate) is left out: JSON has no NaN, and no viewer can place it."""

    stamp_ns: int
    parents: tuple[str, ...]
    children: tuple[str, ...]
    poses: Any

    def _rows(self) -> list[tuple[str, str, list[float]]]:
        poses = np.round(np.asarray(self.poses, dtype=float), 6)
        keep = [bool(k) for k in np.isfinite(poses).all(axis=1).reshape(-1)]
        return [(p, c, r) for p, c, r, k in zip(self.parents, self.children, poses.tolist(), keep, strict=True) if k]

    def to_dict(self) -> dict[str, Any]:
        """The record as plain JSON values (Foxglove's field names)."""
        sec, nsec = divmod(int(self.stamp_ns), 1_000_000_000)
        stamp = {"sec": sec, "nsec": nsec}
        return {"transforms": [
            {"timestamp": stamp, "parent_frame_id": p, "child_frame_id": c,
             "translation": {"x": r[0], "y": r[1], "z": r[2]},
             "rotation": {"x": r[3], "y": r[4], "z": r[5], "w": r[6]}}
            for p, c, r in self._rows()]}

    def to_json(self) -> bytes:
        """:meth:`to_dict` as compact JSON, formatted directly (the same bytes as ``json.dumps``
        of it: names JSON-escaped, every number a finite float)."""
        sec, nsec = divmod(int(self.stamp_ns), 1_000_000_000)
        stamp = f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},'
        esc = json.encoder.encode_basestring_ascii
        body = ",".join(stamp + _TRANSFORM_JSON % (esc(p), esc(c), *r) for p, c, r in self._rows())
        return b'{"transforms":[%s]}' % body.encode()


_TRANSFORM_JSON = ('"parent_frame_id":%s,"child_frame_id":%s,"translation":{"x":%r,"y":%r,"z":%r},'
                   '"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}')


@dataclass(slots=True)
class JointStatesRecord:
    """The joint states of one cycle, ``foxglove.JointStates`` on ``/rover/<id>/tlm/joint_states``.

    ``stamp_ns`` [ns, unix epoch]; ``names`` URDF joint names; ``position`` [rad], ``velocity``
    [rad/s], ``effort`` [Nm] as long as ``names`` (6 decimals). A value that is not finite (not
    measured: e.g. a drive not heard of yet) is left out of its joint, as the schema allows."""

    stamp_ns: int
    names: tuple[str, ...]
    position: Any
    velocity: Any
    effort: Any

    def to_dict(self) -> dict[str, Any]:
        """The record as plain JSON values (Foxglove's field names)."""
        sec, nsec = divmod(int(self.stamp_ns), 1_000_000_000)
        cols = np.round(np.array([self.position, self.velocity, self.effort], dtype=float), 6)
        finite = np.isfinite(cols).tolist()
        vals = cols.tolist()
        joints = []
        for i, name in enumerate(self.names):
            j: dict[str, Any] = {"name": name}
            for row, key in enumerate(("position", "velocity", "effort")):
                if finite[row][i]:
                    j[key] = vals[row][i]
            joints.append(j)
        return {"timestamp": {"sec": sec, "nsec": nsec}, "joints": joints}

    def to_json(self) -> bytes:
        """:meth:`to_dict` as compact JSON bytes."""
        return _dumps(self.to_dict()).encode()
