"""Strict reading of the text files a configuration is made of: YAML (rover configs, scenarios)
and JSON (operator command payloads).

Every problem is a :class:`rover_hil.errors.ConfigError` whose one-line message names the file
and the line; nothing here can take long or much memory on a hostile file:

* :func:`read_text_file`: regular files only (a FIFO or a device would block or never end), at
  most :data:`MAX_FILE_BYTES`, UTF-8.
* :func:`load_yaml`: PyYAML's safe loader plus three rules. A key given twice in one mapping is
  an error (PyYAML lets the last one win silently). At most :data:`MAX_ALIASES` aliases (``*name``;
  the shipped configs use none) and at most :data:`MAX_NODES` values once aliases are expanded,
  so an alias bomb (nested ``&a [*b, *b, ...]``) is refused while it is composed, before anything
  walks or prints the expanded document.
* :func:`loads_json_strict`: ``json.loads`` with a key given twice in one object an error.
"""

from __future__ import annotations

import json
import json.decoder
import json.scanner
from pathlib import Path
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from rover_hil.config.fields import short
from rover_hil.errors import ConfigError

__all__ = ["MAX_ALIASES", "MAX_FILE_BYTES", "MAX_NODES", "load_yaml", "loads_json_strict",
           "read_text_file"]

#: the largest config / scenario file read [bytes] (the shipped ones are a few kB)
MAX_FILE_BYTES = 1 << 20
#: aliases (``*name``) a YAML document may use (the shipped configs use none)
MAX_ALIASES = 20
#: values (scalars, sequences, mappings) a YAML document may hold with its aliases expanded
MAX_NODES = 100_000

_MERGE_TAG = "tag:yaml.org,2002:merge"


class _Refused(Exception):
    """A YAML document the strict loader refuses (the message says why and where)."""


def read_text_file(path: str | Path, what: str = "config") -> str:
    """The text of ``path``: a regular UTF-8 file of at most :data:`MAX_FILE_BYTES`; anything else
    is a :class:`ConfigError` naming the file (``what``: the kind of file, for the message)."""
    p = Path(path)
    try:
        if p.exists() and not p.is_file():
            raise ConfigError(f"cannot read {what}: not a regular file (a folder, device or pipe); "
                              f"give a regular file", source=str(p))
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"cannot read {what}: {err.strerror or err}", source=str(p)) from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"cannot read {what}: larger than {MAX_FILE_BYTES // 1024} KiB; a {what} "
                          f"file is a few kB of YAML", source=str(p))
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"cannot read {what}: not UTF-8 text (byte 0x{data[err.start]:02x} at "
                          f"offset {err.start}); save it as UTF-8", source=str(p)) from None


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader with an alias budget, an expanded-size budget and unique keys."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise _Refused(f"line {mark.line + 1}: more than {MAX_ALIASES} YAML aliases "
                               f"(*name); a config needs none: write the values out")
        return super().compose_node(parent, index)

    def compose_document(self) -> Node | None:
        node = super().compose_document()
        _check_expanded_size(node)
        return node

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # an unhashable key: the base class reports it
                    continue
                line = key_node.start_mark.line + 1
                if first is not None:
                    raise _Refused(f"line {line}: duplicate key {short(key)} (first at line "
                                   f"{first}); each key may appear once in a mapping")
                seen[key] = line
        return super().construct_mapping(node, deep=deep)


def _check_expanded_size(root: Node | None) -> None:
    """Refuse a document with more than :data:`MAX_NODES` values once its aliases are expanded
    (and one whose aliases refer to themselves). Iterative, linear in the distinct nodes."""
    if root is None:
        return
    weight: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        nid = id(node)
        children: list[Node] = []
        if isinstance(node, SequenceNode):
            children = list(node.value)
        elif isinstance(node, MappingNode):
            children = [n for pair in node.value for n in pair]
        if done:
            on_path.discard(nid)
            total = 1 + sum(weight[id(c)] for c in children)
            if total > MAX_NODES:
                raise _Refused(f"line {node.start_mark.line + 1}: more than {MAX_NODES} values "
                               "once its aliases are expanded; a config holds a few hundred")
            weight[nid] = total
            continue
        if nid in weight:
            continue
        if nid in on_path:
            raise _Refused(f"line {node.start_mark.line + 1}: an alias refers to the value it is in "
                           "(a recursive structure); write the values out")
        if isinstance(node, ScalarNode):
            weight[nid] = 1
            continue
        on_path.add(nid)
        stack.append((node, True))
        stack.extend((c, False) for c in children if id(c) not in weight)


def _yaml_error(err: yaml.YAMLError) -> str:
    """A PyYAML error as one line: where, what, and in which construct."""
    if isinstance(err, yaml.MarkedYAMLError) and err.problem_mark is not None:
        m = err.problem_mark
        text = f"line {m.line + 1}, column {m.column + 1}: {err.problem}"
        if err.context:
            text += f" ({err.context}"
            if err.context_mark is not None:
                text += f" at line {err.context_mark.line + 1}"
            text += ")"
        return text
    return " ".join(str(err).split())


def load_yaml(text: str, *, source: str) -> Any:
    """The YAML document in ``text`` (the rules of the module docstring), or a
    :class:`ConfigError` naming ``source`` and the line."""
    loader = _StrictLoader(text)
    try:
        return loader.get_single_data()
    except _Refused as err:
        raise ConfigError(str(err), source=source) from None
    except yaml.YAMLError as err:
        raise ConfigError(f"not valid YAML: {_yaml_error(err)}", source=source) from None
    except RecursionError:
        raise ConfigError("not valid YAML: nested too deeply", source=source) from None
    finally:
        loader.dispose()


class _DuplicateKey(Exception):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _key_positions(s: str, start: int) -> list[tuple[str, int]]:
    """The keys of the JSON object whose text starts after index ``start`` (just past its ``{``),
    with their positions, nested objects and arrays skipped."""
    out: list[tuple[str, int]] = []
    depth, i, n = 0, start, len(s)
    expect_key = True
    while i < n:
        c = s[i]
        if c == '"':
            try:
                text, end = json.decoder.scanstring(s, i + 1)  # type: ignore[attr-defined]
            except ValueError:
                return out
            if depth == 0 and expect_key:
                out.append((text, i))
                expect_key = False
            i = end
            continue
        if c in "{[":
            depth += 1
        elif c in "}]":
            if depth == 0:
                return out
            depth -= 1
        elif c == "," and depth == 0:
            expect_key = True
        i += 1
    return out


def loads_json_strict(text: str, *, parse_constant: Any = None) -> Any:
    """``json.loads(text)``, but a key given twice in one object is a :class:`ConfigError`
    naming the key and its line (``json.loads`` keeps the last one silently). Other syntax
    errors raise ``ValueError`` as ``json.loads`` does (nesting deeper than the recursion limit
    too). ``parse_constant`` (a callable of one str, or None) is ``json.loads``'s hook for
    ``NaN``/``Infinity``/``-Infinity``; whatever it raises propagates. The C parser does the
    work; only a text with a duplicate key is parsed again, by the pure-Python scanner, to find
    the line."""
    try:
        return json.loads(text, object_pairs_hook=_unique_pairs, parse_constant=parse_constant)
    except _DuplicateKey:
        pass  # find its line below
    except RecursionError:
        raise ValueError("nested too deeply") from None
    decoder = json.JSONDecoder(object_pairs_hook=_unique_pairs, parse_constant=parse_constant)

    def parse_object(s_and_end: tuple[str, int], *args: Any, **kwargs: Any) -> Any:
        s, end = s_and_end
        try:
            return json.decoder.JSONObject(s_and_end, *args, **kwargs)  # type: ignore[attr-defined]
        except _DuplicateKey as dup:
            positions = [pos for key, pos in _key_positions(s, end) if key == dup.key]
            pos = positions[1] if len(positions) > 1 else end
            line = s.count("\n", 0, pos) + 1
            raise ConfigError(f"line {line}: duplicate key {short(dup.key)}; each key may appear "
                              "once in an object") from None

    decoder.parse_object = parse_object  # type: ignore[attr-defined]
    # the pure-Python scanner: the C one parses objects itself, without the hook
    decoder.scan_once = json.scanner.py_make_scanner(decoder)  # type: ignore[attr-defined]
    try:
        return decoder.decode(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None
