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

Payloads are UTF-8 JSON objects of at most ``max_payload_bytes`` bytes; the schema of each key is
in :data:`SCHEMAS` and ``docs/commands.md``. Common fields: ``seq`` (int, 0 ≤ seq < 2**63,
strictly increasing *per key*) and ``issued_ns`` (int, ns since the Unix epoch, the sender's
``time.time_ns()``). Unknown fields, duplicate fields, wrong JSON types (``true`` is not a number),
NaN/Infinity and numbers that overflow to infinity are rejected.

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
from typing import Any, Literal

from rover_hil.errors import ConfigError, RoverHilError

__all__ = [
    "COMMAND_NAMES",
    "MODES",
    "SCHEMAS",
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

# field name -> JSON type tag; "int", "num", "str", "vecN" (array of N numbers)
_COMMON = {"seq": "int", "issued_ns": "int"}
SCHEMAS: Mapping[str, Mapping[str, Mapping[str, str]]] = MappingProxyType(
    {
        "setpoint": MappingProxyType(
            {
                "required": MappingProxyType({**_COMMON, "ttl_s": "num", "kind": "str"}),
                "tcp": MappingProxyType({"pos_m": "vec3", "quat_wxyz": "vec4"}),
                "platform": MappingProxyType({"xytheta": "vec3"}),
            }
        ),
        "estop": MappingProxyType(
            {"required": MappingProxyType(_COMMON), "optional": MappingProxyType({"reason": "str"})}
        ),
        "fault_reset": MappingProxyType({"required": MappingProxyType(_COMMON)}),
        "mode": MappingProxyType({"required": MappingProxyType({**_COMMON, "mode": "str"})}),
    }
)
"""Payload schema per command name: ``required`` / ``optional`` fields and, for ``setpoint``, the
extra required fields of each ``kind``. Type tags: ``int`` (JSON integer), ``num`` (JSON number),
``str``, ``vecN`` (array of exactly N numbers)."""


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


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Reject(RejectReason.MALFORMED, f"duplicate field {k!r}")
        out[k] = v
    return out


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_type(name: str, tag: str, v: object) -> None:
    if tag == "int":
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif tag == "num":
        ok = _is_number(v)
    elif tag == "str":
        ok = isinstance(v, str)
    else:  # vecN
        n = int(tag[3:])
        ok = isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)
        if ok:
            for x in v:  # type: ignore[attr-defined]  # (a list: checked just above)
                _finite(name, x)
            return
    if not ok:
        raise _Reject(
            RejectReason.WRONG_TYPE, f"{name} must be {_TYPE_WORDS.get(tag, tag)}, got {_jtype(v)}"
        )
    if tag == "num":
        _finite(name, v)


def _finite(name: str, v: Any) -> float:
    """``float(v)``; a NaN/inf or an integer too large for a double is NON_FINITE."""
    try:
        f = float(v)
    except OverflowError:
        raise _Reject(RejectReason.NON_FINITE, f"{name} overflows a double") from None
    if not math.isfinite(f):
        raise _Reject(RejectReason.NON_FINITE, f"{name} is not finite")
    return f


_TYPE_WORDS = {
    "int": "an integer",
    "num": "a number",
    "str": "a string",
    "vec3": "an array of 3 numbers",
    "vec4": "an array of 4 numbers",
}


def _jtype(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return f"array of {len(v)}"
    return "object"


def _check_fields(
    obj: dict[str, Any],
    required: Mapping[str, str],
    optional: Mapping[str, str],
    *,
    check_types: bool = True,
) -> None:
    unknown = sorted(set(obj) - set(required) - set(optional))
    if unknown:
        raise _Reject(
            RejectReason.UNKNOWN_FIELD,
            f"unknown field(s) {unknown[:4]}; valid: {', '.join([*required, *optional])}",
        )
    missing = [k for k in required if k not in obj]
    if missing:
        raise _Reject(RejectReason.MISSING_FIELD, f"missing field(s) {missing}")
    if not check_types:
        return
    for k, tag in {**required, **optional}.items():
        if k in obj:
            _check_type(k, tag, obj[k])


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
        schema = SCHEMAS[name]
        if name == "setpoint":
            cmd: Command = self._setpoint(obj, schema)
        else:
            _check_fields(obj, schema["required"], schema.get("optional", {}))
            _check_seq_range(obj)
            if name == "estop":
                reason = obj.get("reason", "")
                if len(reason) > MAX_REASON_CHARS:
                    raise _Reject(
                        RejectReason.OVERSIZE, f"reason longer than {MAX_REASON_CHARS} characters"
                    )
                cmd = EstopCommand(obj["seq"], obj["issued_ns"], reason)
            elif name == "fault_reset":
                cmd = FaultResetCommand(obj["seq"], obj["issued_ns"])
            else:
                if obj["mode"] not in self.modes:
                    raise _Reject(
                        RejectReason.UNKNOWN_MODE,
                        f"unknown mode {obj['mode'][:40]!r}; valid: {', '.join(self.modes)}",
                    )
                cmd = ModeCommand(obj["seq"], obj["issued_ns"], obj["mode"])
        self._check_seq(key, cmd.seq)
        self._check_time(cmd, now)
        return cmd

    def _setpoint(self, obj: dict[str, Any], schema: Mapping[str, Mapping[str, str]]) -> Command:
        kind = obj.get("kind")
        if not isinstance(kind, str):
            # unknown fields first (as for every key), then the missing / mistyped kind
            allowed = {**schema["required"], **schema["tcp"], **schema["platform"]}
            _check_fields(obj, {}, allowed, check_types=False)
            if "kind" not in obj:
                raise _Reject(RejectReason.MISSING_FIELD, "missing field(s) ['kind']")
            raise _Reject(RejectReason.WRONG_TYPE, f"kind must be a string, got {_jtype(kind)}")
        if kind not in ("tcp", "platform"):
            raise _Reject(
                RejectReason.MALFORMED, f"unknown kind {kind[:40]!r}; valid: tcp, platform"
            )
        if kind not in self.setpoint_kinds:
            raise _Reject(
                RejectReason.WRONG_KIND,
                f"a {kind} setpoint is not executed by this daemon (controller mode); valid: "
                + ", ".join(self.setpoint_kinds),
            )
        _check_fields(obj, {**schema["required"], **schema[kind]}, {})
        _check_seq_range(obj)
        ttl_s = float(obj["ttl_s"])
        if ttl_s <= 0.0:
            raise _Reject(RejectReason.MALFORMED, f"ttl_s must be > 0, got {ttl_s!r}")
        if ttl_s > self.ttl_max_s:
            raise _Reject(
                RejectReason.TTL_TOO_LONG, f"ttl_s={ttl_s!r} > ttl_max_s={self.ttl_max_s}"
            )
        cx, cy, _ = self.workspace_center_m
        if kind == "tcp":
            p = tuple(float(v) for v in obj["pos_m"])
            q = tuple(float(v) for v in obj["quat_wxyz"])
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
            return SetpointCommand(obj["seq"], obj["issued_ns"], ttl_s, "tcp", p, quat, None,  # type: ignore[arg-type]
                                   self._expiry(obj["issued_ns"], ttl_s))
        x, y, th = (float(v) for v in obj["xytheta"])
        dist = math.hypot(x - cx, y - cy)
        if not dist <= self.workspace_radius_m:
            raise _Reject(
                RejectReason.OUT_OF_WORKSPACE,
                f"xytheta is {dist:.6g} m from the workspace centre, radius {self.workspace_radius_m} m",
            )
        return SetpointCommand(
            obj["seq"], obj["issued_ns"], ttl_s, "platform", (x, y, 0.0), None, (x, y, th),
            self._expiry(obj["issued_ns"], ttl_s),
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


def _check_seq_range(obj: dict[str, Any]) -> None:
    seq, issued = obj["seq"], obj["issued_ns"]
    if not 0 <= seq <= MAX_SEQ:
        raise _Reject(RejectReason.MALFORMED, f"seq must be in [0, 2**63), got {seq}")
    if not 0 <= issued <= MAX_SEQ:
        raise _Reject(RejectReason.MALFORMED, f"issued_ns must be in [0, 2**63), got {issued}")


def _parse(payload: bytes) -> dict[str, Any]:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as e:
        raise _Reject(RejectReason.MALFORMED, f"not UTF-8: {e.reason}") from None
    try:
        obj = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_unique_object)
    except _Reject:
        raise
    except (ValueError, RecursionError) as e:  # JSONDecodeError, int digit limit, deep nesting
        raise _Reject(RejectReason.MALFORMED, f"not JSON: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise _Reject(RejectReason.MALFORMED, f"payload must be a JSON object, got {_jtype(obj)}")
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


def parse_json5(text: str) -> Any:
    """Parse the JSON5 subset zenoh config files use (pure).

    Supported on top of JSON: ``//`` and ``/* */`` comments, unquoted identifier keys, single-quoted
    strings, trailing commas, ``+`` signs, hexadecimal integers. Raises :class:`ConfigError` with
    the line number on anything else.
    """
    from rover_hil.config.yamlio import loads_json_strict  # (a key given twice is an error)

    return loads_json_strict(_json5_to_json(text))


_IDENT = re.compile(r"[A-Za-z_$][A-Za-z0-9_$]*")
_NUMBER = re.compile(r"[+-]?(0[xX][0-9a-fA-F]+|(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|Infinity|NaN)")


def _json5_to_json(text: str) -> str:
    out: list[str] = []
    i, n = 0, len(text)
    line = 1

    def err(msg: str) -> ConfigError:
        return ConfigError(f"JSON5 line {line}: {msg}")

    while i < n:
        c = text[i]
        if c == "\n":
            line += 1
            out.append(c)
            i += 1
        elif c in " \t\r":
            out.append(c)
            i += 1
        elif text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            if j < 0:
                raise err("unterminated /* comment")
            line += text.count("\n", i, j)
            i = j + 2
        elif c in "\"'":
            j = i + 1
            buf: list[str] = []
            while True:
                if j >= n:
                    raise err("unterminated string")
                d = text[j]
                if d == "\\":
                    if j + 1 < n and text[j + 1] == "\n":  # line continuation
                        j += 2
                        line += 1
                        continue
                    if j + 1 < n and text[j + 1] == "'":
                        buf.append("'")
                    else:
                        buf.append(text[j : j + 2])
                    j += 2
                    continue
                if d == c:
                    break
                if d == "\n":
                    raise err("newline in string")
                buf.append('\\"' if d == '"' else d)
                j += 1
            out.append('"' + "".join(buf) + '"')
            i = j + 1
        elif c == ",":
            # drop trailing commas
            j = i + 1
            while j < n:
                if text[j] in " \t\r\n":
                    j += 1
                elif text.startswith("//", j):
                    k = text.find("\n", j)
                    j = n if k < 0 else k
                elif text.startswith("/*", j):
                    k = text.find("*/", j + 2)
                    j = n if k < 0 else k + 2
                else:
                    break
            if j < n and text[j] in "]}":
                i += 1
            else:
                out.append(c)
                i += 1
        elif c in "{}[]:":
            out.append(c)
            i += 1
        else:
            m = _NUMBER.match(text, i) if (c.isdigit() or c in "+-.") else None
            if m:
                tok = m.group(0).lstrip("+")
                if tok.lower().lstrip("-").startswith("0x"):
                    neg = tok.startswith("-")
                    tok = str((-1 if neg else 1) * int(tok.lstrip("-"), 16))
                elif tok.startswith("."):
                    tok = "0" + tok
                elif tok.startswith("-."):
                    tok = "-0" + tok[1:]
                if tok.endswith("."):
                    tok += "0"
                out.append(tok)
                i = m.end()
                continue
            m = _IDENT.match(text, i)
            if not m:
                raise err(f"unexpected character {c!r}")
            word = m.group(0)
            # an identifier followed by ':' is a key; else a literal
            j = m.end()
            while j < n and text[j] in " \t\r\n":
                j += 1
            if j < n and text[j] == ":" and word not in ("true", "false", "null"):
                out.append(json.dumps(word))
            elif word in ("true", "false", "null", "Infinity", "NaN"):
                out.append(word)
            else:
                raise err(f"unquoted value {word!r}")
            i = m.end()
    return "".join(out)


def load_zenoh_config(path: str | Path, *, validate_with_zenoh: bool = True) -> dict[str, Any]:
    """Read a zenoh JSON5 config file into a dict (I/O).

    With ``validate_with_zenoh`` the text is also handed to ``zenoh.Config.from_json5``, so unknown
    keys and wrongly typed values are caught the way zenoh itself would (certificate and
    dictionary files are not opened until a session starts). Raises :class:`ConfigError` naming
    the file on a missing file, a syntax error or a config zenoh refuses.
    """
    from rover_hil.config.yamlio import read_text_file

    p = Path(path)
    text = read_text_file(p, "zenoh config")  # (a regular UTF-8 file of bounded size)
    try:
        data = parse_json5(text)
    except ConfigError as e:
        raise ConfigError(str(e), source=str(p)) from None
    except ValueError as e:
        raise ConfigError(f"invalid JSON5: {e}", source=str(p)) from None
    if not isinstance(data, dict):
        raise ConfigError("a zenoh config must be an object at the top level", source=str(p))
    if validate_with_zenoh:
        import zenoh  # local import: the pure functions above do not need zenoh

        try:
            zenoh.Config.from_json5(json.dumps(data))
        except Exception as e:  # zenoh.ZError; zenoh raises its own type only  # noqa: BLE001
            raise ConfigError(f"zenoh rejects the config: {e}", source=str(p)) from None
    return data
