"""Object dictionaries from EDS files, parsed once per file and node id.

An EDS is text that takes ~10 ms to parse; a rover has 14 nodes on two EDS files, and a run
builds them on both sides of the bus (the master's SDO client, a drive model). The parsed
dictionary is a constant description (values live in the drive's own store, the master only
reads it), so one parse per ``(file, node id)`` serves every user in the process. A changed file
(modification time or size) is parsed again.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import canopen


def object_dictionary(eds_path: str | Path, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of ``eds_path`` for ``node_id`` (``$NODEID`` resolved); shared,
    do not modify it. Raises what ``canopen.import_od`` raises for a missing or broken file."""
    p = os.path.realpath(eds_path)
    st = os.stat(p)
    return _parse(p, int(node_id), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=128)
def _parse(path: str, node_id: int, _mtime_ns: int, _size: int) -> canopen.ObjectDictionary:
    return canopen.import_od(path, node_id=node_id)
