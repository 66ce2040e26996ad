"""Message schemas, field lists and key/topic naming for telemetry and logs (DESIGN.md §6).

Everything here is constant data or a pure function: no I/O.

* Zenoh keys are ``rover/<id>/<kind>/<part>/...`` (:func:`key`), the MCAP topic of a key is
  ``"/" + key`` (:func:`topic`).
* Every schema is a JSON Schema (draft 2020-12) given as a ``dict``; messages are JSON
  (``message_encoding="json"``, ``schema_encoding="jsonschema"`` in MCAP) so that Foxglove and the
  official ``mcap`` tools open the files.
* Field lists (:data:`CYCLE_FIELDS`, :data:`TRUTH_FIELDS`) are ``(name, kind, length)`` tuples, where
  ``kind`` is ``"int"``, ``"float"``, ``"str"`` or ``"float[]"`` and ``length`` is the array length
  (0 for scalars). Units and frames are in :data:`FIELD_DOCS`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rover_hil.errors import RoverHilError
from rover_hil.telemetry.records import CycleRecord, FieldSpec, TruthRecord, field_specs

__all__ = [
    "TelemetryError",
    "KINDS",
    "CYCLE_FIELDS",
    "TRUTH_FIELDS",
    "FIELD_DOCS",
    "CYCLE_SCHEMA",
    "TRUTH_SCHEMA",
    "RAW_CAN_SCHEMA",
    "LOG_SCHEMA",
    "FRAME_TRANSFORMS_SCHEMA",
    "JOINT_STATE_SCHEMA",
    "SCHEMA_NAMES",
    "LOG_LEVELS",
    "topic",
    "key",
    "topic_of_key",
    "key_of_topic",
    "flatten_record",
    "flat_columns",
    "log_record",
    "frame_transforms_record",
    "joint_state_record",
]


class TelemetryError(RoverHilError, ValueError):
    """Base error of the telemetry, recorder and log-tool modules (misuse, bad arguments)."""


#: Valid second-level kinds of a key/topic (contract: tlm, evt, cmd; raw and sim for logs).
KINDS: tuple[str, ...] = ("tlm", "evt", "cmd", "raw", "sim")

#: Fields of one control cycle record on ``/rover/<id>/tlm/cycle``: ``(name, kind, length)`` of
#: the contract fields of :class:`~rover_hil.telemetry.records.CycleRecord` (DESIGN.md §6).
CYCLE_FIELDS: tuple[tuple[str, str, int], ...] = tuple(
    (f.name, f.kind, f.length) for f in field_specs(CycleRecord) if f.contract)

#: Fields of the emulator's ground truth on ``/rover/<id>/sim/truth`` (contract, DESIGN.md §6).
TRUTH_FIELDS: tuple[tuple[str, str, int], ...] = tuple(
    (f.name, f.kind, f.length) for f in field_specs(TruthRecord) if f.contract)

#: Units and frames of every record field (the JSON Schema descriptions).
FIELD_DOCS: dict[str, str] = {f.name: f.doc for cls in (TruthRecord, CycleRecord) for f in field_specs(cls)}

#: foxglove.Log severity levels (name -> int).
LOG_LEVELS: dict[str, int] = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def _field_schema(spec: FieldSpec) -> dict[str, Any]:
    doc = spec.doc
    if spec.kind == "int":
        return {"type": "integer", "description": doc}
    if spec.kind == "float":
        return {"type": "number", "description": doc}
    if spec.kind == "str":
        return {"type": "string", "description": doc}
    if spec.kind == "object":
        return {"type": "object", "description": doc}
    if spec.kind == "bool":
        return {"type": "boolean", "description": doc}
    out: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": doc}
    if spec.length:
        out["minItems"] = out["maxItems"] = spec.length
    return out


def _object_schema(title: str, description: str, specs: Sequence[FieldSpec]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {f.name: _field_schema(f) for f in specs},
        "required": [f.name for f in specs if f.contract and not f.optional],
        "additionalProperties": True,
    }


CYCLE_SCHEMA: dict[str, Any] = _object_schema(
    "rover_hil.Cycle",
    "One control cycle of the rover_hil daemon (DESIGN.md section 6). Extra fields allowed.",
    field_specs(CycleRecord),
)

TRUTH_SCHEMA: dict[str, Any] = _object_schema(
    "rover_hil.Truth",
    "Emulator ground truth of one control cycle (pybullet, world frame W).",
    field_specs(TruthRecord),
)

RAW_CAN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "rover_hil.RawCan",
    "description": "All CAN frames of one bus in one control cycle, in wire order.",
    "type": "object",
    "properties": {
        "cycle": {"type": "integer", "description": "control cycle counter"},
        "frames": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "t_ns": {"type": "integer", "description": "frame time [ns, unix epoch]"},
                    "dir": {"type": "string", "enum": ["rx", "tx"]},
                    "id": {"type": "integer", "description": "11-bit arbitration id"},
                    "dlc": {"type": "integer", "minimum": 0, "maximum": 8},
                    "data": {"type": "string", "description": "payload as lowercase hex"},
                },
                "required": ["t_ns", "dir", "id", "dlc", "data"],
            },
        },
    },
    "required": ["cycle", "frames"],
    "additionalProperties": True,
}

_TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

#: foxglove.Log (JSON Schema as published in foxglove's schemas).
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "$comment": "Generated by https://github.com/foxglove/schemas",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "DEBUG", "const": 1},
                {"title": "INFO", "const": 2},
                {"title": "WARNING", "const": 3},
                {"title": "ERROR", "const": 4},
                {"title": "FATAL", "const": 5},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}

_FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {
            "title": "foxglove.Vector3",
            "description": "Translation component of the transform [m]",
            "type": "object",
            "properties": {c: {"type": "number"} for c in ("x", "y", "z")},
        },
        "rotation": {
            "title": "foxglove.Quaternion",
            "description": "Rotation component of the transform",
            "type": "object",
            "properties": {c: {"type": "number"} for c in ("x", "y", "z", "w")},
        },
    },
}

#: foxglove.FrameTransforms (well-known: Foxglove's 3-D panel builds its TF tree from it).
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "$comment": "Generated by https://github.com/foxglove/schemas",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM_SCHEMA}},
}

#: rover_hil.JointState (Foxglove has no well-known JSON joint state; shaped like
#: sensor_msgs/JointState so Foxglove's plots and user scripts can read it).
JOINT_STATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "rover_hil.JointState",
    "description": "Joint positions [rad], velocities [rad/s] and efforts [Nm] by URDF joint name",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "name": {"type": "array", "items": {"type": "string"}},
        "position": {"type": "array", "items": {"type": "number"}},
        "velocity": {"type": "array", "items": {"type": "number"}},
        "effort": {"type": "array", "items": {"type": "number"}},
    },
    "required": ["name", "position"],
    "additionalProperties": True,
}

#: MCAP schema names of the schemas above.
SCHEMA_NAMES: dict[str, dict[str, Any]] = {
    "rover_hil.Cycle": CYCLE_SCHEMA,
    "rover_hil.Truth": TRUTH_SCHEMA,
    "rover_hil.RawCan": RAW_CAN_SCHEMA,
    "foxglove.Log": LOG_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
    "rover_hil.JointState": JOINT_STATE_SCHEMA,
}


def _check_part(what: str, value: str) -> None:
    if not isinstance(value, str) or not value or "/" in value or any(c in value for c in "*$?#"):
        raise TelemetryError(
            f"{what} {value!r} is not a valid key segment: use a non-empty string without "
            "'/', '*', '$', '?', '#'"
        )


def key(rover_id: str, kind: str, *parts: str) -> str:
    """Zenoh key of ``rover/<rover_id>/<kind>/<parts...>``.

    ``kind`` is one of :data:`KINDS`; each part is one key segment (no ``/``).
    ``key("lru", "tlm", "cycle") == "rover/lru/tlm/cycle"``.
    """
    _check_part("rover_id", rover_id)
    if kind not in KINDS:
        raise TelemetryError(f"kind {kind!r} is not valid: choose one of {', '.join(KINDS)}")
    for p in parts:
        _check_part("key part", p)
    return "/".join(("rover", rover_id, kind, *parts))


def topic(rover_id: str, kind: str, *parts: str) -> str:
    """MCAP topic of a key: ``"/" + key(...)``, e.g. ``"/rover/lru/tlm/cycle"``."""
    return "/" + key(rover_id, kind, *parts)


def topic_of_key(zenoh_key: str) -> str:
    """MCAP topic of a zenoh key (``"rover/lru/tlm/cycle"`` -> ``"/rover/lru/tlm/cycle"``)."""
    return "/" + zenoh_key.lstrip("/")


def key_of_topic(mcap_topic: str) -> str:
    """Zenoh key of an MCAP topic (inverse of :func:`topic_of_key`)."""
    return mcap_topic.lstrip("/")


def flat_columns(record: dict[str, Any]) -> list[str]:
    """Column names of :func:`flatten_record` for ``record`` (arrays become ``name_0..name_k``)."""
    return list(flatten_record(record).keys())


def flatten_record(record: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested lists/dicts of a JSON record: ``u[10]`` -> ``u_0 .. u_9``,
    ``{"stage_us": {"qp": 1}}`` -> ``stage_us_qp``. Scalars are kept as they are.
    """
    out: dict[str, Any] = {}
    for name, value in record.items():
        col = f"{prefix}{name}"
        if isinstance(value, dict):
            out.update(flatten_record(value, prefix=f"{col}_"))
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                if isinstance(v, dict):
                    out.update(flatten_record(v, prefix=f"{col}_{i}_"))
                elif isinstance(v, (list, tuple)):
                    out.update(flatten_record({str(i): v}, prefix=f"{col}_"))
                else:
                    out[f"{col}_{i}"] = v
        else:
            out[col] = value
    return out


def log_record(
    time_ns: int, level: str | int, message: str, *, name: str = "rover_hil", file: str = "",
    line: int = 0,
) -> dict[str, Any]:
    """A ``foxglove.Log`` event record. ``level`` is a name of :data:`LOG_LEVELS` or its int."""
    if isinstance(level, str):
        if level not in LOG_LEVELS:
            raise TelemetryError(
                f"log level {level!r} is not valid: choose one of {', '.join(LOG_LEVELS)}"
            )
        level_i = LOG_LEVELS[level]
    else:
        level_i = int(level)
        if level_i not in LOG_LEVELS.values():
            raise TelemetryError(f"log level {level!r} is not valid: choose an int 0..5")
    return {
        "timestamp": _stamp(time_ns),
        "level": level_i,
        "message": message,
        "name": name,
        "file": file,
        "line": int(line),
    }


def _stamp(time_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def frame_transforms_record(
    time_ns: int,
    transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]],
) -> dict[str, Any]:
    """A ``foxglove.FrameTransforms`` record.

    :param time_ns: stamp [ns, unix epoch].
    :param transforms: ``(parent_frame, child_frame, p_PC[3] [m], quat_PC (w, x, y, z))`` each:
        the pose of the child frame C in the parent frame P (X_PC). Quaternions are given in our
        (w, x, y, z) order and written in Foxglove's {x, y, z, w} fields.
    """
    stamp = _stamp(time_ns)
    out = []
    for parent, child, p, q in transforms:
        if len(p) != 3 or len(q) != 4:
            raise TelemetryError(
                f"transform {parent}->{child}: need p[3] and quat[4] (w, x, y, z), got "
                f"{len(p)} and {len(q)}"
            )
        out.append({
            "timestamp": stamp,
            "parent_frame_id": parent,
            "child_frame_id": child,
            "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "rotation": {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])},
        })
    return {"transforms": out}


def joint_state_record(
    time_ns: int,
    names: Sequence[str],
    position: Sequence[float],
    velocity: Sequence[float] | None = None,
    effort: Sequence[float] | None = None,
) -> dict[str, Any]:
    """A ``rover_hil.JointState`` record: URDF joint ``names``, ``position`` [rad],
    ``velocity`` [rad/s], ``effort`` [Nm] (each as long as ``names``; optional ones may be
    ``None``), stamped ``time_ns`` [ns, unix epoch]."""
    rec: dict[str, Any] = {"timestamp": _stamp(time_ns), "name": list(names)}
    for fname, vals in (("position", position), ("velocity", velocity), ("effort", effort)):
        if vals is None:
            rec[fname] = []
            continue
        if len(vals) != len(names):
            raise TelemetryError(
                f"joint state {fname} has {len(vals)} values for {len(names)} joint names"
            )
        rec[fname] = [float(v) for v in vals]
    return rec
