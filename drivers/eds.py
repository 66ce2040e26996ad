"""Object dictionaries from EDS files, parsed once per file.

An EDS is text that takes ~4 ms to parse here; a rover has 14 nodes on two EDS files, and a run
builds their dictionaries on both sides of the bus (the master's SDO client, a drive model). The
parsed dictionary is a constant description (values live in the drive's own store, the master only
reads it), so one parse per file serves every node in the process: the dictionary of node ``n``
is a copy of the file's with the entries written relative to the node id (``$NODEID+0x180``:
COB-IDs) evaluated for ``n``, exactly as :func:`canopen.import_od` evaluates them (a test
compares every entry of every node with a fresh parse). A changed file (modification time or
size) is parsed again.
"""

from __future__ import annotations

import copy
import functools
import os
import re
from collections.abc import Iterator
from pathlib import Path

import canopen
from canopen.objectdictionary import ODVariable

__all__ = ["object_dictionary"]

_NODEID_TERM = re.compile(r"\+?\$NODEID\+?")
#: the node id the file is parsed with (any valid one: the relative entries are evaluated again)
_TEMPLATE_NODE_ID = 1


def object_dictionary(eds_path: str | Path, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of ``eds_path`` for ``node_id`` (``$NODEID`` resolved); shared,
    do not modify it. Raises what ``canopen.import_od`` raises for a missing or broken file."""
    p = os.path.realpath(eds_path)
    st = os.stat(p)
    return _for_node(p, int(node_id), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=128)
def _for_node(path: str, node_id: int, mtime_ns: int, size: int) -> canopen.ObjectDictionary:
    template = _parse(path, mtime_ns, size)
    if node_id == _TEMPLATE_NODE_ID:
        return template
    od = copy.deepcopy(template)
    for var in _variables(od):
        for raw_name, name in (("default_raw", "default"), ("value_raw", "value")):
            raw = getattr(var, raw_name, None)  # (canopen sets them where the EDS has the entry)
            # relative and read as an integer in the template (canopen leaves an entry it
            # could not read as it was, and so does this)
            if isinstance(raw, str) and "$NODEID" in raw and isinstance(getattr(var, name, None), int):
                try:
                    setattr(var, name, _relative_value(raw, node_id))
                except ValueError:
                    pass
    return od


@functools.lru_cache(maxsize=16)
def _parse(path: str, _mtime_ns: int, _size: int) -> canopen.ObjectDictionary:
    return canopen.import_od(path, node_id=_TEMPLATE_NODE_ID)


def _variables(od: canopen.ObjectDictionary) -> Iterator[ODVariable]:
    for obj in od.values():
        if isinstance(obj, ODVariable):
            yield obj
        else:  # a record or an array: its sub-entries
            yield from (v for v in obj.values() if isinstance(v, ODVariable))


def _relative_value(raw: str, node_id: int) -> int:
    """An integer entry written relative to the node id (``$NODEID+0x180``) for ``node_id``:
    canopen's own rule (spaces dropped, the ``$NODEID`` term removed, the rest read with its
    base, plus the node id)."""
    return int(_NODEID_TERM.sub("", raw.replace(" ", "").upper()), 0) + node_id
