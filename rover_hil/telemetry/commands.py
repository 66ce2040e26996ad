"""Operator commands: parse and validate raw zenoh payloads; audit a zenoh security config.

The daemon feeds every payload from its command inbox (``rover/<id>/cmd/<name>``) into
:meth:`CommandValidator.validate` together with the receive time, and acts only on the command
objects it returns. Everything else comes back as a :class:`Rejected` value, counted per
:class:`RejectReason`; nothing in here raises on bad *input* (it raises only on misuse, e.g. a
payload that is not ``bytes``). The validator is pure: no I/O, no clock, no logging; the caller
passes ``now_ns`` in.

Keys (contract), with ``<id>`` the rover id:

=========================  ==========================  =======================================
key                        returns                      effect in the daemon
=========================  ==========================  =======================================
``rover/<id>/cmd/setpoint``  :class:`SetpointCommand`   new TCP or platform target, valid for
                                                        ``ttl_s`` after ``issued_ns``
``rover/<id>/cmd/estop``     :class:`EstopCommand`      enter the latched ``safe`` state
``rover/<id>/cmd/fault_reset`` :class:`FaultResetCommand` leave ``safe`` (if the cause is gone)
``rover/<id>/cmd/mode``      :class:`ModeCommand`       switch between ``hold`` and ``track``
=========================  ==========================  =======================================

Payloads are UTF-8 JSON objects of at most ``max_payload_bytes`` bytes. The schema of each key is
a pydantic model (strict types, no extra fields, no NaN/Infinity, fixed array lengths); its JSON
Schema is in :data:`SCHEMAS` and the fields are in ``docs/commands.md``. Common fields: ``seq``
(int, 0 ≤ seq < 2**63, strictly increasing *per key*) and ``issued_ns`` (int, ns since the Unix
epoch, the sender's ``time.time_ns()``). Unknown fields, duplicate fields, wrong JSON types
(``true`` is not a number, ``1.0`` is not an integer), NaN/Infinity and numbers that overflow to
infinity are rejected. The checks that are not schema (TTL bound, quaternion norm, workspace,
mode, sequence and time rules) are the validator's own, after the model.

Time handling: ``issued_ns`` and ``now_ns`` are wall-clock ns on the same epoch (``time.time_ns()``
on both sides), so the two clocks must be synchronised (NTP/PTP) to well below the setpoint TTL.
``max_clock_skew_s`` is the tolerated clock offset for commands that look like they come from the
future: ``issued_ns > now_ns + skew`` is ``FUTURE``. Ageing gets no skew credit: a setpoint is
``EXPIRED`` once ``now_ns >= issued_ns + ttl_s``; a ``fault_reset`` or ``mode`` command older than
``max_age_s`` is ``STALE``. An E-stop is never rejected for its age (stopping late is still safer
than not stopping), but it is subject to the sequence rule like every other key.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from rover_hil.config.fields import short
from rover_hil.config.yamlio import loads_json_strict
from rover_hil.errors import ConfigError, RoverHilError

__all__ = [
    "COMMAND_NAMES",
    "MODES",
    "SCHEMAS",
    "ZENOH_CONFIG_MAX_BYTES",
    "Command",
    "CommandError",
    "CommandValidator",
    "EstopCommand",
    "FaultResetCommand",
    "ModeCommand",
    "RejectReason",
    "Rejected",
    "SetpointCommand",
    "ValidationResult",
    "check_zenoh_security",
    "command_key",
    "load_zenoh_config",
    "parse_json5",
]


class CommandError(RoverHilError):
    """Misuse of this module (wrong argument types, invalid validator settings)."""


class RejectReason(str, Enum):
    """Why a command payload was not accepted. The value is the counter name."""

    MALFORMED = "malformed"  # not UTF-8 / not JSON / not an object / duplicate field / bad value
    MISSING_FIELD = "missing_field"  # a required field is absent
    UNKNOWN_FIELD = "unknown_field"  # a field the schema of this key does not have
    WRONG_TYPE = "wrong_type"  # a field has the wrong JSON type or array length
    OVERSIZE = "oversize"  # payload longer than max_payload_bytes (or a string field too long)
    NON_FINITE = "non_finite"  # NaN, Infinity or a number overflowing a double
    STALE = "stale"  # fault_reset / mode older than max_age_s
    EXPIRED = "expired"  # setpoint whose TTL has already run out on arrival
    FUTURE = "future"  # issued_ns more than max_clock_skew_s ahead of now_ns
    DUPLICATE = "duplicate"  # seq equal to the last accepted seq on this key
    REGRESSING = "regressing"  # seq below the last accepted seq on this key
    OUT_OF_WORKSPACE = "out_of_workspace"  # target outside the workspace sphere / disc
    BAD_QUATERNION = "bad_quaternion"  # quaternion norm not within QUAT_NORM_TOL of 1
    TTL_TOO_LONG = "ttl_too_long"  # ttl_s > ttl_max_s
    UNKNOWN_MODE = "unknown_mode"  # mode not in the validator's modes
    UNKNOWN_KEY = "unknown_key"  # key is not rover/<id>/cmd/{setpoint,estop,fault_reset,mode}
    NOT_ENABLED = "not_enabled"  # commands are disabled in the config
    SEQ_JUMP = "seq_jump"  # seq more than MAX_SEQ_STEP ahead of the last accepted one on this key
    WRONG_KIND = "wrong_kind"  # a setpoint kind the daemon's controller mode does not execute


COMMAND_NAMES: tuple[str, ...] = ("setpoint", "estop", "fault_reset", "mode")
"""Last key segment of the command keys (contract)."""

MODES: tuple[str, ...] = ("hold", "track")
"""Default modes: ``hold`` keeps the current TCP/platform pose as target and ignores setpoints;
``track`` follows the setpoint stream (a setpoint whose TTL runs out means "loss of a fresh setpoint
stream", DESIGN §7)."""

QUAT_NORM_TOL = 1e-3
"""Accepted deviation of ``|quat_wxyz|`` from 1 (the accepted quaternion is re-normalised)."""

MAX_SEQ = 2**63 - 1
MAX_SEQ_STEP = 1_000_000
"""Largest forward step of ``seq`` on one key (setpoint, fault_reset, mode): a sender cannot jump
to the top of the range and lock every later command out. E-stops are never checked for ``seq``."""
MAX_REASON_CHARS = 256

SetpointKind = Literal["tcp", "platform"]


@dataclass(frozen=True)
class SetpointCommand:
    """An accepted setpoint.

    ``kind == "tcp"``: ``pos_m`` is the TCP target position p_WT (m, world frame W, shape (3,)) and
    ``quat_wxyz`` the TCP target orientation R_WT as a unit quaternion (w, x, y, z), shape (4,);
    ``xytheta`` is None.
    ``kind == "platform"``: ``xytheta`` is the planar base target (x_m, y_m, theta_rad) in W,
    shape (3,); ``pos_m`` is (x_m, y_m, 0.0) for convenience and ``quat_wxyz`` is None.
    The setpoint is valid from ``issued_ns`` (ns, Unix epoch) for ``ttl_s`` seconds, and never
    longer than the validator's ``ttl_max_s`` after its receipt: ``expires_ns``.
    """

    seq: int
    issued_ns: int
    ttl_s: float
    kind: SetpointKind
    pos_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float] | None
    xytheta: tuple[float, float, float] | None
    expires_ns: int = 0  # first time (ns, Unix epoch) at which it is expired (set by the validator)


@dataclass(frozen=True)
class EstopCommand:
    """Emergency stop: the daemon enters the latched ``safe`` state. ``reason`` is free text."""

    seq: int
    issued_ns: int
    reason: str


@dataclass(frozen=True)
class FaultResetCommand:
    """Explicit fault reset: the daemon may leave ``safe`` if the cause has cleared."""

    seq: int
    issued_ns: int


@dataclass(frozen=True)
class ModeCommand:
    """Mode switch; ``mode`` is one of the validator's modes (default :data:`MODES`)."""

    seq: int
    issued_ns: int
    mode: str


@dataclass(frozen=True)
class Rejected:
    """A payload that was not accepted. ``detail`` is human-readable; ``key`` is the zenoh key."""

    reason: RejectReason
    detail: str
    key: str


Command = SetpointCommand | EstopCommand | FaultResetCommand | ModeCommand
ValidationResult = Command | Rejected

# -- payload schema (pydantic) -------------------------------------------------------------------

_STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)
_Seq = Annotated[int, Field(ge=0, le=MAX_SEQ)]
_Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
_Vec4 = Annotated[list[float], Field(min_length=4, max_length=4)]


class _Payload(BaseModel):
    """Fields of every command payload (JSON types strictly: ``true`` is not a number, ``1.0``
    not an integer; no NaN/Infinity; no other fields)."""

    model_config = _STRICT
    seq: Annotated[_Seq, Field(description="0 <= seq < 2**63, strictly increasing per key "
                                            "(E-stops excepted)")]
    issued_ns: Annotated[_Seq, Field(description="issue time, ns since the Unix epoch (the "
                                                  "sender's time.time_ns())")]


class TcpSetpointPayload(_Payload):
    """``setpoint`` with ``kind: "tcp"``: TCP target p_WT (m, world W) and R_WT (unit quaternion
    w, x, y, z), valid ``ttl_s`` (s, > 0) after ``issued_ns``."""

    ttl_s: Annotated[float, Field(gt=0, description="validity after issued_ns, s")]
    kind: Literal["tcp"]
    pos_m: Annotated[_Vec3, Field(description="TCP target position p_WT, m, world frame W")]
    quat_wxyz: Annotated[_Vec4, Field(description="TCP target orientation R_WT, unit quaternion "
                                                  "(w, x, y, z), norm 1 within 1e-3")]


class PlatformSetpointPayload(_Payload):
    """``setpoint`` with ``kind: "platform"``: planar base target ``xytheta`` (x m, y m, theta rad)
    in W, valid ``ttl_s`` (s, > 0) after ``issued_ns``."""

    ttl_s: Annotated[float, Field(gt=0, description="validity after issued_ns, s")]
    kind: Literal["platform"]
    xytheta: Annotated[_Vec3, Field(description="planar base target (x m, y m, theta rad) in W")]


class EstopPayload(_Payload):
    """``estop``; ``reason`` is optional free text of at most :data:`MAX_REASON_CHARS`."""

    reason: Annotated[str, Field(max_length=MAX_REASON_CHARS)] = ""


class FaultResetPayload(_Payload):
    """``fault_reset``: the common fields only."""


class ModePayload(_Payload):
    """``mode``; ``mode`` is checked against the validator's modes (default :data:`MODES`)."""

    mode: str


_SETPOINT_MODELS: Mapping[str, type[TcpSetpointPayload | PlatformSetpointPayload]] = (
    MappingProxyType({"tcp": TcpSetpointPayload, "platform": PlatformSetpointPayload})
)
_SETPOINT_FIELDS = frozenset(f for m in _SETPOINT_MODELS.values() for f in m.model_fields)
_MODELS: Mapping[str, type[_Payload]] = MappingProxyType(
    {"estop": EstopPayload, "fault_reset": FaultResetPayload, "mode": ModePayload}
)

SCHEMAS: Mapping[str, Mapping[str, Any]] = MappingProxyType(
    {
        "setpoint": TypeAdapter(
            Annotated[TcpSetpointPayload | PlatformSetpointPayload, Field(discriminator="kind")]
        ).json_schema(),
        **{name: model.model_json_schema() for name, model in _MODELS.items()},
    }
)
"""JSON Schema (draft 2020-12, generated from the payload models) of each command name's payload;
``setpoint`` is a ``oneOf`` on ``kind``. The TTL bound, quaternion norm, workspace and the mode
list are the validator's settings, not in the schema. Treat the dicts as read-only."""


def command_key(rover_id: str, name: str) -> str:
    """The zenoh key of command ``name`` (one of :data:`COMMAND_NAMES`) for ``rover_id``."""
    if name not in COMMAND_NAMES:
        raise CommandError(f"unknown command {name!r}; valid: {', '.join(COMMAND_NAMES)}")
    return f"rover/{rover_id}/cmd/{name}"


class _Reject(Exception):  # noqa: N818 - internal control flow, never escapes validate()
    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def _no_constant(name: str) -> float:
    raise _Reject(RejectReason.NON_FINITE, f"non-finite JSON constant {name}")


_P = TypeVar("_P", bound=BaseModel)
_RANGE_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than", "less_than_equal"})


def _check(model: type[_P], obj: dict[str, Any]) -> _P:
    """``obj`` validated by ``model``, or the :class:`_Reject` of its first problem: unknown
    fields, then missing ones, then (in field order) wrong types and non-finite numbers, then
    value bounds (seq range, ``ttl_s > 0``, string length)."""
    try:
        return model.model_validate(obj)
    except ValidationError as err:
        errors = err.errors(include_url=False, include_context=False)
    unknown = sorted(str(e["loc"][0]) for e in errors if e["type"] == "extra_forbidden")
    if unknown:
        raise _Reject(
            RejectReason.UNKNOWN_FIELD,
            f"unknown field(s) {unknown[:4]}; valid: {', '.join(model.model_fields)}",
        )
    missing = [str(e["loc"][0]) for e in errors if e["type"] == "missing"]
    if missing:
        raise _Reject(RejectReason.MISSING_FIELD, f"missing field(s) {missing}")
    e = min(errors, key=lambda e: e["type"] in _RANGE_ERRORS or e["type"] == "string_too_long")
    field = ".".join(str(x) for x in e["loc"])
    got = e.get("input")
    if e["type"] == "float_type" and isinstance(got, int) and not isinstance(got, bool):
        # a strict float takes any int but one beyond the range of a double
        raise _Reject(RejectReason.NON_FINITE, f"{field} overflows a double")
    if e["type"] == "finite_number":
        reason = RejectReason.NON_FINITE
    elif e["type"] in _RANGE_ERRORS:
        reason = RejectReason.MALFORMED
    elif e["type"] == "string_too_long":
        reason = RejectReason.OVERSIZE
    else:  # int_type, float_type, string_type, list_type, too_short, too_long, literal_error ...
        reason = RejectReason.WRONG_TYPE
    raise _Reject(reason, f"{field}: {e['msg'][:1].lower()}{e['msg'][1:]}, got {short(got)}")


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class CommandValidator:
    """Parses and validates command payloads; keeps the per-key sequence state and the counters.

    Model (constant, from the constructor): rover id, TTL bound, workspace, size and clock limits.
    State: the last accepted ``seq`` per key and the counters. Not thread-safe: call it from one
    thread (the daemon's command stage).

    Workspace: a TCP setpoint must satisfy ``|pos_m - workspace_center_m| <= workspace_radius_m``
    (sphere in the world frame W); a platform setpoint must satisfy
    ``hypot(x - cx, y - cy) <= workspace_radius_m`` (the horizontal disc of that sphere).

    Args:
        rover_id: the ``<id>`` of ``rover/<id>/cmd/...``.
        ttl_max_s: largest accepted setpoint ``ttl_s`` (s, > 0).
        workspace_center_m: centre of the workspace sphere in W (m, shape (3,)).
        workspace_radius_m: its radius (m, > 0).
        max_payload_bytes: payloads longer than this are ``OVERSIZE`` before being parsed.
        max_clock_skew_s: tolerated sender clock lead (s, >= 0), see the module docstring.
        max_age_s: age bound of ``fault_reset`` and ``mode`` commands (s, > 0).
        modes: accepted values of ``mode`` (default :data:`MODES`).
        enabled: when False every payload is rejected as ``NOT_ENABLED`` (commands off).
        setpoint_kinds: the setpoint kinds the daemon executes (``tcp`` for the whole-body
            controller, ``platform`` for the platform one); others are ``WRONG_KIND``.
    """

    def __init__(
        self,
        *,
        rover_id: str,
        ttl_max_s: float,
        workspace_center_m: tuple[float, float, float] | Any,
        workspace_radius_m: float,
        max_payload_bytes: int = 4096,
        max_clock_skew_s: float = 0.5,
        max_age_s: float = 1.0,
        modes: tuple[str, ...] = MODES,
        enabled: bool = True,
        setpoint_kinds: tuple[str, ...] = ("tcp", "platform"),
    ) -> None:
        if not isinstance(rover_id, str) or not re.fullmatch(r"[A-Za-z0-9_\-]+", rover_id):
            raise CommandError(f"rover_id must match [A-Za-z0-9_-]+, got {rover_id!r}")
        center = tuple(float(c) for c in workspace_center_m)
        if len(center) != 3 or not all(math.isfinite(c) for c in center):
            raise CommandError(f"workspace_center_m must be 3 finite numbers, got {center!r}")
        for name, val in (
            ("ttl_max_s", ttl_max_s),
            ("workspace_radius_m", workspace_radius_m),
            ("max_age_s", max_age_s),
        ):
            if not (_is_number(val) and math.isfinite(val) and val > 0):
                raise CommandError(f"{name} must be a finite number > 0, got {val!r}")
        if not (_is_number(max_clock_skew_s) and math.isfinite(max_clock_skew_s)):
            raise CommandError(
                f"max_clock_skew_s must be a finite number >= 0, got {max_clock_skew_s!r}"
            )
        if max_clock_skew_s < 0:
            raise CommandError(f"max_clock_skew_s must be >= 0, got {max_clock_skew_s!r}")
        if not isinstance(max_payload_bytes, int) or max_payload_bytes <= 0:
            raise CommandError(f"max_payload_bytes must be an int > 0, got {max_payload_bytes!r}")
        if not modes or not all(isinstance(m, str) and m for m in modes):
            raise CommandError(f"modes must be non-empty strings, got {modes!r}")
        self.rover_id = rover_id
        self.ttl_max_s = float(ttl_max_s)
        self.workspace_center_m = center
        self.workspace_radius_m = float(workspace_radius_m)
        self.max_payload_bytes = max_payload_bytes
        self.max_clock_skew_s = float(max_clock_skew_s)
        self.max_age_s = float(max_age_s)
        self.modes = tuple(modes)
        self.enabled = bool(enabled)
        self.setpoint_kinds = tuple(setpoint_kinds)
        self._prefix = f"rover/{rover_id}/cmd/"
        self._skew_ns = round(self.max_clock_skew_s * 1e9)
        self._max_age_ns = round(self.max_age_s * 1e9)
        self._last_seq: dict[str, int] = {}
        self._now = 0
        self._counts: dict[str, int] = {"accepted": 0, **{r.value: 0 for r in RejectReason}}

    # -- public ---------------------------------------------------------------------------------

    @property
    def counters(self) -> Mapping[str, int]:
        """Read-only snapshot: ``"accepted"`` and one entry per :class:`RejectReason` value.

        The values always add up to the number of :meth:`validate` calls.
        """
        return MappingProxyType(dict(self._counts))

    def last_seq(self, key: str) -> int | None:
        """Last accepted ``seq`` on ``key``, or None if none was accepted yet."""
        return self._last_seq.get(key)

    def is_expired(self, cmd: SetpointCommand, now_ns: int) -> bool:
        """True once ``now_ns >= cmd.issued_ns + cmd.ttl_s`` (ns, Unix epoch): drop the setpoint."""
        if not isinstance(cmd, SetpointCommand):
            raise CommandError(f"is_expired takes a SetpointCommand, got {type(cmd).__name__}")
        return _as_ns(now_ns) >= cmd.expires_ns

    def validate(self, key: str, payload: bytes, now_ns: int) -> ValidationResult:
        """Parse and validate one payload received on ``key`` at ``now_ns`` (ns, Unix epoch).

        Returns the command, or a :class:`Rejected` naming the first failed check. Checks, in
        order: enabled, key, size, UTF-8/JSON, schema and types, finiteness, value ranges (TTL,
        quaternion, workspace, mode), sequence (per key), time (future / expired / stale). Only an
        accepted command advances the key's sequence number. Never raises on bad payload
        content; raises :class:`CommandError` if ``key`` is not a str, ``payload`` not bytes-like
        or ``now_ns`` not an int.
        """
        if not isinstance(key, str):
            raise CommandError(f"key must be a str, got {type(key).__name__}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise CommandError(f"payload must be bytes, got {type(payload).__name__}")
        now = _as_ns(now_ns)
        self._now = now
        try:
            cmd = self._validate(key, payload, now)
        except _Reject as r:
            self._counts[r.reason.value] += 1
            return Rejected(r.reason, r.detail, key)
        self._last_seq[key] = cmd.seq
        self._counts["accepted"] += 1
        return cmd

    # -- internals ------------------------------------------------------------------------------

    def _validate(self, key: str, payload: bytes | bytearray | memoryview, now: int) -> Command:
        if not self.enabled:
            raise _Reject(
                RejectReason.NOT_ENABLED, "commands are disabled (telemetry.commands.enabled)"
            )
        name = key[len(self._prefix) :] if key.startswith(self._prefix) else ""
        if name not in COMMAND_NAMES:
            raise _Reject(
                RejectReason.UNKNOWN_KEY,
                f"unknown key {key[:120]!r}; valid: "
                + ", ".join(self._prefix + n for n in COMMAND_NAMES),
            )
        if len(payload) > self.max_payload_bytes:
            raise _Reject(
                RejectReason.OVERSIZE,
                f"payload of {len(payload)} bytes > max_payload_bytes={self.max_payload_bytes}",
            )
        obj = _parse(bytes(payload))
        cmd: Command
        if name == "setpoint":
            cmd = self._setpoint(obj)
        else:
            m = _check(_MODELS[name], obj)
            if isinstance(m, EstopPayload):
                cmd = EstopCommand(m.seq, m.issued_ns, m.reason)
            elif isinstance(m, ModePayload):
                if m.mode not in self.modes:
                    raise _Reject(
                        RejectReason.UNKNOWN_MODE,
                        f"unknown mode {m.mode[:40]!r}; valid: {', '.join(self.modes)}",
                    )
                cmd = ModeCommand(m.seq, m.issued_ns, m.mode)
            else:
                cmd = FaultResetCommand(m.seq, m.issued_ns)
        self._check_seq(key, cmd.seq)
        self._check_time(cmd, now)
        return cmd

    def _setpoint(self, obj: dict[str, Any]) -> Command:
        kind = obj.get("kind")
        if not isinstance(kind, str):
            # unknown fields first (as for every key), then the missing / mistyped kind
            unknown = sorted(set(obj) - _SETPOINT_FIELDS)
            if unknown:
                raise _Reject(
                    RejectReason.UNKNOWN_FIELD,
                    f"unknown field(s) {unknown[:4]}; valid: {', '.join(sorted(_SETPOINT_FIELDS))}",
                )
            if "kind" not in obj:
                raise _Reject(RejectReason.MISSING_FIELD, "missing field(s) ['kind']")
            raise _Reject(RejectReason.WRONG_TYPE,
                          f"kind must be a string (tcp, platform), got {short(kind)}")
        model = _SETPOINT_MODELS.get(kind)
        if model is None:
            raise _Reject(
                RejectReason.MALFORMED, f"unknown kind {kind[:40]!r}; valid: tcp, platform"
            )
        if kind not in self.setpoint_kinds:
            raise _Reject(
                RejectReason.WRONG_KIND,
                f"a {kind} setpoint is not executed by this daemon (controller mode); valid: "
                + ", ".join(self.setpoint_kinds),
            )
        sp = _check(model, obj)
        ttl_s = sp.ttl_s  # (> 0: the model)
        if ttl_s > self.ttl_max_s:
            raise _Reject(
                RejectReason.TTL_TOO_LONG, f"ttl_s={ttl_s!r} > ttl_max_s={self.ttl_max_s}"
            )
        cx, cy, _ = self.workspace_center_m
        if isinstance(sp, TcpSetpointPayload):
            p = tuple(sp.pos_m)
            q = tuple(sp.quat_wxyz)
            norm = math.hypot(*q)
            if not math.isfinite(norm) or abs(norm - 1.0) > QUAT_NORM_TOL:
                raise _Reject(
                    RejectReason.BAD_QUATERNION,
                    f"|quat_wxyz| = {norm:.6g}, must be 1 within {QUAT_NORM_TOL}",
                )
            dist = math.dist(p, self.workspace_center_m)
            if not dist <= self.workspace_radius_m:
                raise _Reject(
                    RejectReason.OUT_OF_WORKSPACE,
                    f"pos_m is {dist:.6g} m from the workspace centre, radius {self.workspace_radius_m} m",
                )
            quat = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
            return SetpointCommand(sp.seq, sp.issued_ns, ttl_s, "tcp", p, quat, None,  # type: ignore[arg-type]
                                   self._expiry(sp.issued_ns, ttl_s))
        x, y, th = sp.xytheta
        dist = math.hypot(x - cx, y - cy)
        if not dist <= self.workspace_radius_m:
            raise _Reject(
                RejectReason.OUT_OF_WORKSPACE,
                f"xytheta is {dist:.6g} m from the workspace centre, radius {self.workspace_radius_m} m",
            )
        return SetpointCommand(
            sp.seq, sp.issued_ns, ttl_s, "platform", (x, y, 0.0), None, (x, y, th),
            self._expiry(sp.issued_ns, ttl_s),
        )

    def _expiry(self, issued_ns: int, ttl_s: float) -> int:
        """``issued + ttl``, but never beyond ``ttl_max_s`` after receipt (``_now``): a setpoint
        issued ahead of the receiver's clock does not live longer than the bound."""
        return min(issued_ns + round(ttl_s * 1e9), self._now + round(self.ttl_max_s * 1e9))

    def _check_seq(self, key: str, seq: int) -> None:
        if key.endswith("/estop"):
            return  # E-stops are idempotent: never refused for their sequence number
        last = self._last_seq.get(key)
        if last is None:
            return
        if seq == last:
            raise _Reject(RejectReason.DUPLICATE, f"seq {seq} already accepted on this key")
        if seq < last:
            raise _Reject(RejectReason.REGRESSING, f"seq {seq} < last accepted seq {last}")
        if seq - last > MAX_SEQ_STEP:
            raise _Reject(RejectReason.SEQ_JUMP,
                          f"seq {seq} is more than {MAX_SEQ_STEP} ahead of the last accepted {last}")

    def _check_time(self, cmd: Command, now: int) -> None:
        if isinstance(cmd, EstopCommand):
            return  # an E-stop is honoured whatever its sender's clock says
        if cmd.issued_ns > now + self._skew_ns:
            raise _Reject(
                RejectReason.FUTURE,
                f"issued {(cmd.issued_ns - now) / 1e9:.6g} s in the future "
                f"(max_clock_skew_s={self.max_clock_skew_s})",
            )
        if isinstance(cmd, SetpointCommand):
            if now >= cmd.expires_ns:
                raise _Reject(
                    RejectReason.EXPIRED,
                    f"expired {(now - cmd.expires_ns) / 1e9:.6g} s ago (ttl_s={cmd.ttl_s})",
                )
        elif (
            isinstance(cmd, (FaultResetCommand, ModeCommand))
            and now - cmd.issued_ns > self._max_age_ns
        ):
            raise _Reject(
                RejectReason.STALE,
                f"issued {(now - cmd.issued_ns) / 1e9:.6g} s ago > max_age_s={self.max_age_s}",
            )


def _as_ns(now_ns: object) -> int:
    if not isinstance(now_ns, int) or isinstance(now_ns, bool):
        raise CommandError(f"now_ns must be an int (ns, Unix epoch), got {type(now_ns).__name__}")
    return now_ns


def _parse(payload: bytes) -> dict[str, Any]:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as e:
        raise _Reject(RejectReason.MALFORMED, f"not UTF-8: {e.reason}") from None
    try:
        obj = loads_json_strict(text, parse_constant=_no_constant)
    except ConfigError as e:  # a field given twice
        raise _Reject(RejectReason.MALFORMED, str(e)) from None
    except ValueError as e:  # JSONDecodeError, int digit limit, deep nesting
        raise _Reject(RejectReason.MALFORMED, f"not JSON: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise _Reject(RejectReason.MALFORMED,
                      f"payload must be a JSON object {{...}}, got {type(obj).__name__}")
    return obj


# ------------------------------------------------------------------------------------------------
# zenoh security audit (pure) and config loading
# ------------------------------------------------------------------------------------------------

_SECURE_PROTOCOLS = ("tls/", "quic/", "unixsock-stream/")


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _endpoints(value: Any) -> list[str]:
    """Endpoints from a zenoh ``listen``/``connect`` value: list, {endpoints: list|{mode: list}}."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, Mapping):
        if "endpoints" in value:
            return _endpoints(value["endpoints"])
        out: list[str] = []
        for v in value.values():  # per-mode dict {router: [...], peer: [...]}
            out.extend(_endpoints(v))
        return out
    if isinstance(value, (list, tuple)):
        out = []
        for v in value:
            out.extend(_endpoints(v))
        return out
    return []


EXAMPLE_PASSWORD_PREFIX = "change-me"
"""The passwords of ``configs/zenoh/credentials.example.txt``: never accepted as real ones."""


def check_zenoh_security(telemetry_cfg: Any, zenoh_config: Mapping[str, Any] | None,
                         base_dir: str | Path | None = None) -> list[str]:
    """Security findings for ``rover-hil check-config``; an empty list means nothing to flag.

    Args:
        telemetry_cfg: a :class:`rover_hil.config.rover.TelemetryConfig` or the ``telemetry`` mapping of a
            config file (fields ``profile``, ``listen``, ``connect``, ``multicast_scouting``,
            ``commands.enabled``, ``commands.auth``).
        zenoh_config: the parsed zenoh config (:func:`load_zenoh_config`) or None if there is none.
        base_dir: where zenoh resolves relative paths (the daemon's working directory); None:
            the credentials file is not checked.

    Flags, for the ``production`` profile: any listen/connect endpoint on a plain transport (tcp,
    udp, ws ... anything but tls/quic/unixsock-stream), multicast scouting on, no zenoh config,
    ``access_control`` missing, disabled or with ``default_permission`` other than ``deny``. For any
    profile with commands enabled: auth ``none``; auth ``password`` without a
    ``transport.auth.usrpwd.dictionary_file``; auth ``mtls`` without ``transport.link.tls.enable_mtls``;
    commands on a plain transport; ``access_control`` missing, disabled or not default-deny; with
    ``base_dir`` (where zenoh resolves relative paths: the daemon's working directory), a
    credentials file (``dictionary_file``) that cannot be read or still has a shipped example
    password (``change-me-*``).
    Each finding names the field and what is expected.
    """
    findings: list[str] = []
    profile = _get(telemetry_cfg, "profile", "development")
    commands = _get(telemetry_cfg, "commands", None)
    cmd_enabled = bool(_get(commands, "enabled", False)) if commands is not None else False
    auth = _get(commands, "auth", "none") if commands is not None else "none"
    production = profile == "production"
    zc: Mapping[str, Any] = zenoh_config if isinstance(zenoh_config, Mapping) else {}

    eps = [("telemetry.listen", e) for e in _endpoints(_get(telemetry_cfg, "listen", ()))]
    eps += [("telemetry.connect", e) for e in _endpoints(_get(telemetry_cfg, "connect", ()))]
    eps += [("zenoh_config listen.endpoints", e) for e in _endpoints(zc.get("listen"))]
    eps += [("zenoh_config connect.endpoints", e) for e in _endpoints(zc.get("connect"))]
    if production or cmd_enabled:
        why = "the production profile" if production else "commands enabled"
        for field, ep in eps:
            if not ep.startswith(_SECURE_PROTOCOLS):
                findings.append(
                    f"{field}: {ep!r} is a plain (unencrypted) transport with {why}; "
                    "use tls/<host>:<port> (or quic/)"
                )
    if production:
        if zenoh_config is None:
            findings.append(
                "telemetry.zenoh_config: not set in the production profile; "
                "a zenoh config with TLS, authentication and access_control is required"
            )
        ms = _get(telemetry_cfg, "multicast_scouting", False)
        zms = ((zc.get("scouting") or {}).get("multicast") or {}).get("enabled")
        if ms or zms is True:
            findings.append(
                "multicast scouting is on in the production profile "
                "(telemetry.multicast_scouting / scouting.multicast.enabled); set it to false"
            )

    if cmd_enabled and auth == "none":
        findings.append(
            "telemetry.commands.auth: 'none' with commands enabled; valid: password, mtls"
        )
    if cmd_enabled and zenoh_config is not None:
        transport = zc.get("transport") or {}
        usrpwd = ((transport.get("auth") or {}).get("usrpwd")) or {}
        tls = ((transport.get("link") or {}).get("tls")) or {}
        if auth == "password" and not usrpwd.get("dictionary_file"):
            findings.append(
                "transport.auth.usrpwd.dictionary_file: not set but telemetry.commands.auth is "
                "'password'; point it at the user:password file"
            )
        dict_file = usrpwd.get("dictionary_file")
        if auth == "password" and isinstance(dict_file, str) and dict_file and base_dir is not None:
            findings += _example_passwords(Path(base_dir) / dict_file)
        if auth == "mtls" and tls.get("enable_mtls") is not True:
            findings.append(
                "transport.link.tls.enable_mtls: not true but telemetry.commands.auth is 'mtls'"
            )
    if cmd_enabled and zenoh_config is None:
        findings.append(
            "telemetry.zenoh_config: not set but commands are enabled; commands need a zenoh "
            "config with authentication and access_control (see configs/zenoh/)"
        )
    if (production or cmd_enabled) and zenoh_config is not None:
        acl = zc.get("access_control")
        if not isinstance(acl, Mapping):
            findings.append("access_control: missing; add one with default_permission: 'deny'")
        else:
            if acl.get("enabled") is not True:
                findings.append("access_control.enabled: not true; set it to true")
            dp = acl.get("default_permission")
            if dp != "deny":
                findings.append(
                    f"access_control.default_permission: {dp!r}; must be 'deny' (valid: allow, deny)"
                )
    return findings


def _example_passwords(path: Path) -> list[str]:
    """Findings for users of ``path`` (one ``user:password`` per line) with an example password."""
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        return [f"transport.auth.usrpwd.dictionary_file: {path} cannot be read ({err.strerror}); "
                f"it must hold one user:password per line"]
    out = []
    for line in lines:
        user, sep, pwd = line.strip().partition(":")
        if sep and pwd.startswith(EXAMPLE_PASSWORD_PREFIX):
            out.append(f"transport.auth.usrpwd.dictionary_file: {path}: user {user!r} still has the shipped "
                       f"example password ({EXAMPLE_PASSWORD_PREFIX}-*); set a real one")
    return out


ZENOH_CONFIG_MAX_BYTES = 128 * 1024
"""Largest zenoh config file :func:`load_zenoh_config` reads (bytes). zenoh's own fully commented
``DEFAULT_CONFIG.json5`` is a few tens of kB, the shipped ones 3 kB; the JSON5 parser (pure
Python) takes about 15 ms per kB, so the bound keeps a hostile file to a couple of seconds."""

_DUP_SEARCH_MAX_CHARS = 16 * 1024  # texts up to this size get the line of a duplicate key
_DUP_SEARCH_MAX_TRIES = 8  # ... found by re-parsing at most this many times


def parse_json5(text: str) -> Any:
    """Parse JSON5 text (pure) with the ``json5`` package (the JSON5 reference grammar: comments,
    unquoted keys, single-quoted strings, trailing commas, hexadecimal, ``+1``, ``.5``,
    ``Infinity``/``NaN``).

    A key given twice in one object is an error (zenoh refuses it too; JSON5 would keep the last).
    Raises :class:`ConfigError` naming the line (and column) on invalid text.
    """
    import json5  # local import: only check-config and a daemon with a zenoh config read JSON5

    try:
        value = json5.loads(text, allow_duplicate_keys=False)
        # json5 (<= 0.17 at least) leaves an escaped surrogate pair "\ud83d\ude00" as two
        # lone surrogates; JSON (and so JSON5) means the one character they encode
        return _join_surrogates(value) if _SURROGATE_ESCAPE.search(text) else value
    except RecursionError:
        raise ConfigError("not valid JSON5: nested too deeply") from None
    except ValueError as err:
        msg = str(err)
    m = re.fullmatch(r"<string>:(\d+) (.+) at column (\d+)", msg, flags=re.DOTALL)
    if m:
        what = m[2][:1].lower() + m[2][1:]
        raise ConfigError(f"not valid JSON5: line {m[1]}, column {m[3]}: {what}")
    m = re.fullmatch(r'Duplicate key "(.*)" found in object', msg, flags=re.DOTALL)
    if m:
        line = _duplicate_key_line(text, m[1])
        where = f"line {line}: " if line is not None else ""
        raise ConfigError(f"{where}duplicate key {short(m[1])}; each key may appear once in an "
                          "object")
    raise ConfigError(f"not valid JSON5: {msg[:200]}")


_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-bA-B]")


def _join_surrogates(value: Any) -> Any:
    """``value`` with every UTF-16 surrogate pair in its strings joined into its character."""
    if isinstance(value, str):
        return value.encode("utf-16-le", "surrogatepass").decode("utf-16-le", "surrogatepass")
    if isinstance(value, list):
        return [_join_surrogates(v) for v in value]
    if isinstance(value, dict):
        return {_join_surrogates(k): _join_surrogates(v) for k, v in value.items()}
    return value


def _duplicate_key_line(text: str, key: str) -> int | None:
    """The line of the second ``key`` in the object of ``text`` that has it twice (``json5`` does
    not say where): the one occurrence whose renaming makes the text parse, the later of the
    pair. None when that does not single it out (the key twice in several objects, escapes in the
    key's spelling) or the text is too large to re-parse a few times."""
    import json5

    if len(text) > _DUP_SEARCH_MAX_CHARS:
        return None
    q = re.escape(key)
    spellings = [f'"{q}"', f"'{q}'"]
    if re.fullmatch(r"[A-Za-z_$][A-Za-z0-9_$]*", key):
        spellings.append(q)
    pattern = re.compile(r"(?<![\w$])(?:" + "|".join(spellings) + r")\s*:")
    found = None
    for i, m in enumerate(pattern.finditer(text)):
        if i == _DUP_SEARCH_MAX_TRIES:
            return None
        trial = f"{text[: m.start()]}{json.dumps(key + chr(0))}:{text[m.end() :]}"
        try:
            json5.loads(trial, allow_duplicate_keys=False)
        except (ValueError, RecursionError):
            continue  # still a duplicate, or the match was inside a string
        found = text.count("\n", 0, m.start()) + 1
    return found


def load_zenoh_config(path: str | Path, *, validate_with_zenoh: bool = True) -> dict[str, Any]:
    """Read a zenoh JSON5 config file into a dict (I/O).

    With ``validate_with_zenoh`` the text is also handed to ``zenoh.Config.from_json5``, so unknown
    keys and wrongly typed values are caught the way zenoh itself would (certificate and
    dictionary files are not opened until a session starts). Raises :class:`ConfigError` naming
    the file on a missing file, one larger than :data:`ZENOH_CONFIG_MAX_BYTES`, a syntax error, a
    key given twice in one object or a config zenoh refuses.
    """
    from rover_hil.config.yamlio import read_text_file

    p = Path(path)
    text = read_text_file(p, "zenoh config")  # (a regular UTF-8 file of bounded size)
    if len(text.encode()) > ZENOH_CONFIG_MAX_BYTES:
        raise ConfigError(f"cannot read zenoh config: larger than {ZENOH_CONFIG_MAX_BYTES // 1024} "
                          "KiB; a zenoh config is a few kB of JSON5", source=str(p))
    try:
        data = parse_json5(text)
    except ConfigError as e:
        raise ConfigError(str(e), source=str(p)) from None
    if not isinstance(data, dict):
        raise ConfigError("a zenoh config must be an object at the top level", source=str(p))
    if validate_with_zenoh:
        import zenoh  # local import: the pure functions above do not need zenoh

        try:
            zenoh.Config.from_json5(text)
        except Exception as e:  # zenoh.ZError; zenoh raises its own type only  # noqa: BLE001
            raise ConfigError(f"zenoh rejects the config: {e}", source=str(p)) from None
    return data
