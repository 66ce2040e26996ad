"""Message schemas, field lists and key/topic naming for telemetry and logs (DESIGN.md §6).

Everything here is constant data or a pure function: no I/O. The Foxglove schemas
(``foxglove.Log``, ``foxglove.FrameTransforms``, ``foxglove.JointStates``) are those of
:mod:`rover_hil.telemetry.foxglove_schemas`, generated from Foxglove's npm package
``@foxglove/schemas`` (:data:`FOXGLOVE_SCHEMAS_SOURCE`), not written by hand.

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
from rover_hil.telemetry import foxglove_schemas as _fx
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
    "JOINT_STATES_SCHEMA",
    "ROBOT_DESCRIPTION_SCHEMA",
    "FOXGLOVE_SCHEMAS_PACKAGE",
    "FOXGLOVE_SCHEMAS_VERSION",
    "FOXGLOVE_SCHEMAS_SOURCE",
    "TIME_METADATA_NAME",
    "SCHEMA_NAMES",
    "TOPIC_SCHEMAS",
    "schema_name_of",
    "LOG_LEVELS",
    "topic",
    "key",
    "topic_of_key",
    "key_of_topic",
    "flatten_record",
    "flat_columns",
    "log_record",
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

#: Foxglove's JSON Schemas as its npm package ``@foxglove/schemas`` publishes them (no PyPI package
#: carries them): generated by ``scripts/update-foxglove-schemas`` into the module
#: :mod:`rover_hil.telemetry.foxglove_schemas` (constant data) with their provenance, and checked
#: equal to the package in CI (``tests/test_foxglove.py``), so a log written by a pip installation
#: carries the official schemas without Node.
_FOXGLOVE: dict[str, dict[str, Any]] = _fx.SCHEMAS

#: The npm package and version the Foxglove schemas were generated from.
FOXGLOVE_SCHEMAS_PACKAGE: str = _fx.PACKAGE
FOXGLOVE_SCHEMAS_VERSION: str = _fx.VERSION
#: ``"@foxglove/schemas <version> (sha256 <digest of its dist/jsonschema/index.js>)"``.
FOXGLOVE_SCHEMAS_SOURCE = f"{FOXGLOVE_SCHEMAS_PACKAGE} {FOXGLOVE_SCHEMAS_VERSION} (sha256 {_fx.SHA256})"

#: foxglove.Log (the official JSON Schema, see :data:`FOXGLOVE_SCHEMAS_SOURCE`).
LOG_SCHEMA: dict[str, Any] = _FOXGLOVE["Log"]

#: foxglove.FrameTransforms (Foxglove's 3-D panel builds its TF tree from it).
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = _FOXGLOVE["FrameTransforms"]

#: foxglove.JointStates (all 14 joints, by URDF joint name).
JOINT_STATES_SCHEMA: dict[str, Any] = _FOXGLOVE["JointStates"]

#: The URDF as the ROS ``std_msgs/String`` message (``{"data": <URDF XML>}``), the topic source
#: Foxglove's URDF layer reads (``/rover/<id>/tlm/robot_description``, one message at the start).
ROBOT_DESCRIPTION_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "std_msgs/String",
    "description": "The rover's URDF (XML text), as ROS publishes robot_description",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "URDF XML"}},
    "required": ["data"],
}

#: Name of the MCAP metadata record with the log's time origin (``t0_unix_ns``, ``period_ns``):
#: the log time of cycle k is ``t0_unix_ns + k * period_ns`` [ns, unix epoch].
TIME_METADATA_NAME = "rover_hil.time"

#: MCAP schema names of the schemas above.
SCHEMA_NAMES: dict[str, dict[str, Any]] = {
    "rover_hil.Cycle": CYCLE_SCHEMA,
    "rover_hil.Truth": TRUTH_SCHEMA,
    "rover_hil.RawCan": RAW_CAN_SCHEMA,
    "foxglove.Log": LOG_SCHEMA,
    "foxglove.FrameTransforms": FRAME_TRANSFORMS_SCHEMA,
    "foxglove.JointStates": JOINT_STATES_SCHEMA,
    "std_msgs/String": ROBOT_DESCRIPTION_SCHEMA,
}


#: The schema of every topic (MCAP) and key (zenoh) of one rover by its part after ``rover/<id>/``
#: (``*``: any last part): the one table the recorder's channels and the zenoh encodings are
#: named from (names of :data:`SCHEMA_NAMES`).
TOPIC_SCHEMAS: dict[str, str] = {
    "tlm/cycle": "rover_hil.Cycle",
    "sim/truth": "rover_hil.Truth",
    "raw/can/*": "rover_hil.RawCan",
    "evt/*": "foxglove.Log",
    "tlm/transforms": "foxglove.FrameTransforms",
    "tlm/joint_states": "foxglove.JointStates",
    "tlm/robot_description": "std_msgs/String",
}


def schema_name_of(part: str, table: dict[str, str] | None = None) -> str | None:
    """The schema name of ``rover/<id>/<part>`` in ``table`` (default :data:`TOPIC_SCHEMAS`): its
    exact entry, else the ``<parent>/*`` one; None if neither."""
    t = TOPIC_SCHEMAS if table is None else table
    name = t.get(part)
    if name is None and "/" in part:
        name = t.get(part.rsplit("/", 1)[0] + "/*")
    return name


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
