"""The one validation mechanism of every number in the config and scenario schemas, and the one
formatter of their errors.

Every numeric field carries a :class:`Range` (pydantic metadata): finite, within ``[lo, hi]``
(``lo`` itself excluded with ``lo_open``), in ``unit``::

    rate_hz: Annotated[float, Range(1, 2000, "Hz")] = 250.0

A pair that must be ordered (position limits, time intervals) carries :class:`Ordered` on the
tuple, after the ranges of its two entries. :func:`format_validation` turns a pydantic
``ValidationError`` into one line naming the field (``actuators.3.position_limits_rad``) and what
would be valid; every value shown in a message goes through :func:`short` (bounded size, so a huge
or deeply nested input can never make the message expensive).
"""

from __future__ import annotations

import math
import reprlib
import typing
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, GetCoreSchemaHandler, ValidationError
from pydantic_core import core_schema

__all__ = ["MAX_SHOWN_CHARS", "Ordered", "Range", "format_loc", "format_validation", "short"]

#: the longest text a value is shown with in a message (longer ones are cut with "...")
MAX_SHOWN_CHARS = 60

_repr = reprlib.Repr()
_repr.maxlevel = 2
_repr.maxlist = _repr.maxtuple = _repr.maxset = _repr.maxdict = 4
_repr.maxstring = _repr.maxother = 40
_repr.maxlong = 24


def short(value: Any) -> str:
    """``repr(value)`` of bounded size and cost (at most :data:`MAX_SHOWN_CHARS` characters; only
    the first few entries of the first levels of a container are looked at)."""
    if isinstance(value, float):
        text = repr(value)
    else:
        try:
            text = _repr.repr(value)
        except Exception:  # noqa: BLE001 - a value's own __repr__ failing must not hide the error
            text = f"<{type(value).__name__}>"
    return text if len(text) <= MAX_SHOWN_CHARS else text[:MAX_SHOWN_CHARS - 3] + "..."


def _num(x: float) -> str:
    """A bound as people write it: ``2000``, ``0.001``, ``1e-09``, ``65535``."""
    if float(x).is_integer() and abs(x) < 1e15:
        return str(int(x))
    return f"{x:g}"


@dataclass(frozen=True)
class Range:
    """A number's valid range: finite, ``lo <= v <= hi`` (``lo < v`` with ``lo_open``), in ``unit``.

    Used as pydantic metadata (``Annotated[float, Range(0, 5, "s", lo_open=True)]``); also on int
    fields, so every number of the schema has both bounds stated in one place.
    """

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False

    @property
    def valid(self) -> str:
        """The valid values in words, e.g. ``1 to 2000 Hz`` or ``above 0 up to 5 s``."""
        unit = f" {self.unit}" if self.unit else ""
        if self.lo_open:
            return f"above {_num(self.lo)} up to {_num(self.hi)}{unit}"
        return f"{_num(self.lo)} to {_num(self.hi)}{unit}"

    def check(self, value: Any) -> Any:
        """``value`` if it is in range, else ``ValueError`` naming the valid range."""
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{short(value)} is not a finite number; valid: {self.valid}")
        if value < self.lo or value > self.hi or (self.lo_open and value == self.lo):
            raise ValueError(f"{short(value)} is out of range; valid: {self.valid}")
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> Any:
        return core_schema.no_info_after_validator_function(self.check, handler(source))


@dataclass(frozen=True)
class Ordered:
    """A ``(first, second)`` pair whose first entry must be below its second (``lower``/``upper``
    limits, ``start``/``end`` of an interval). Pydantic metadata on the tuple type."""

    first: str = "lower"
    second: str = "upper"

    def check(self, value: Any) -> Any:
        """``value`` if ``value[0] < value[1]``, else ``ValueError`` saying so."""
        a, b = value
        if not a < b:
            raise ValueError(f"{self.first} {short(a)} must be below {self.second} {short(b)}")
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> Any:
        return core_schema.no_info_after_validator_function(self.check, handler(source))


def format_loc(loc: Sequence[int | str], *, skip: Iterable[str] = ()) -> str:
    """A pydantic error location as a dotted field path, list entries by their index as in the
    dotted keys of ``config_overrides``: ``actuators.3.joint``, ``buses.wheels.channel``; string
    parts in ``skip`` (union tags such as a fault's kind) are left out."""
    skipped = set(skip)
    return ".".join(str(p) for p in loc if isinstance(p, int) or p not in skipped)


def _strip_prefix(msg: str) -> str:
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            return msg[len(prefix):]
    return msg


def _unwrap(tp: Any) -> list[Any]:
    """The candidate types inside ``tp`` (Annotated, Optional and unions unwrapped)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin is typing.Union or type(tp).__name__ == "UnionType":
        return [c for a in typing.get_args(tp) for c in _unwrap(a)]
    return [tp]


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _model_at(model: type[BaseModel], loc: Sequence[int | str]) -> type[BaseModel] | None:
    """The model class at ``loc`` below ``model`` (None when the path leaves the models). A string
    part that is no field but a union member's tag (a fault's ``kind``) selects that member."""
    current: list[Any] = [model]
    for part in loc:
        nxt: list[Any] = []
        for tp in current:
            if _is_model(tp):
                fields = tp.model_fields
                if isinstance(part, str) and part in fields:
                    nxt += _unwrap(fields[part].annotation)
                elif isinstance(part, str) and "kind" in fields and part in typing.get_args(fields["kind"].annotation):
                    nxt.append(tp)
                continue
            origin, args = typing.get_origin(tp), typing.get_args(tp)
            if origin in (tuple, list) and isinstance(part, int) and args:
                homogeneous = origin is list or (len(args) == 2 and args[1] is Ellipsis)
                nxt += _unwrap(args[0] if homogeneous else args[min(part, len(args) - 1)])
            elif origin is dict and len(args) == 2:
                nxt += _unwrap(args[1])
        current = nxt
        if not current:
            return None
    models = [t for t in current if _is_model(t)]
    return models[0] if len(models) == 1 else None


def _one(e: Any, model: type[BaseModel] | None, skip: Iterable[str]) -> str:
    loc = tuple(e["loc"])
    kind = e["type"]
    msg = _strip_prefix(str(e["msg"]))
    ctx = e.get("ctx") or {}
    if kind == "literal_error" and "expected" in ctx:
        msg = f"invalid value {short(e.get('input'))}; allowed: {ctx['expected']}"
    elif kind == "extra_forbidden":
        parent = _model_at(model, loc[:-1]) if model is not None else None
        if parent is not None:
            keys = ", ".join(sorted(k for k, f in parent.model_fields.items() if not f.exclude))
            msg = f"unknown key (check the spelling); valid keys here: {keys}"
        else:
            msg = "unknown key (check the spelling; see configs/lru.yaml for the valid keys)"
    elif kind == "missing":
        msg = "missing: this key is required"
    elif kind.endswith(("_type", "_parsing")) and "input" in e:
        msg = f"{msg}, got {short(e['input'])}"
    where = format_loc(loc, skip=skip)
    return f"{where}: {msg}" if where else msg


def format_validation(err: ValidationError, *, model: type[BaseModel] | None = None,
                      skip: Iterable[str] = ()) -> str:
    """One line for a pydantic ``ValidationError``: the first problem in full (field path, what
    is wrong, what would be valid), then how many more there are and where. ``model``: the
    validated model class (to name the valid keys of an unknown one); ``skip``: location parts
    left out of field paths (union tags)."""
    errors = err.errors(include_url=False)
    if not errors:
        return "invalid"
    skip = tuple(skip)
    first = _one(errors[0], model, skip)
    rest = errors[1:]
    if not rest:
        return first
    names = [format_loc(tuple(e["loc"]), skip=skip) or "(top level)" for e in rest[:3]]
    more = ", ".join(names) + (", ..." if len(rest) > 3 else "")
    return f"{first} (and {len(rest)} more: {more})"
