"""The in-memory recorder: the :class:`rover_hil.recorder.writer.Recorder` interface, kept in a list.

Used by replay (the replayed run is compared, not written) and by tests; ``forward`` also hands
every call to a real recorder (``rover-hil replay --out``).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # (the MCAP writer's module: imported only when the counters are asked for)
    from rover_hil.recorder.writer import RecorderStats


class MemoryRecorder:
    """Duck type of :class:`rover_hil.recorder.writer.Recorder` that keeps every message in memory.

    ``messages``: ``(topic, log_time_ns, message)`` in record order (the sequence); ``message`` is
    the dict or the JSON bytes the daemon passed. ``forward``: optional real recorder that gets
    every call too (``--out``).
    """

    def __init__(self, forward: Any | None = None) -> None:
        self.messages: list[tuple[str, int, dict[str, Any] | bytes]] = []
        self.schemas: dict[str, str] = {}
        self.forward = forward
        self.metadata: dict[str, dict[str, str]] = {}
        self._closed = False
        self._lock = threading.Lock()

    def register(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> None:
        """Note ``topic``'s schema name (see ``Recorder.register``); forwarded if ``forward``."""
        self.schemas[topic] = schema_name
        if self.forward is not None:
            self.forward.register(topic, schema_name, schema)

    def record(self, topic: str, log_time_ns: int, message: Any) -> bool:
        """Keep one message as given (a record, a dict or JSON bytes; see ``Recorder.record``)."""
        return self.record_many(((topic, log_time_ns, message),))

    def record_many(self, items: Any) -> bool:
        """Keep several ``(topic, log_time_ns, message)`` (see ``Recorder.record_many``)."""
        if self._closed:
            return False
        batch = [(t, int(lt), m) for t, lt, m in items]
        with self._lock:
            self.messages.extend(batch)
        if self.forward is not None:
            self.forward.record_many(batch)
        return True

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Keep a metadata record (see ``Recorder.add_metadata``); forwarded if ``forward``."""
        self.metadata[str(name)] = {str(k): str(v) for k, v in data.items()}
        if self.forward is not None:
            self.forward.add_metadata(name, data)

    def close(self) -> None:
        """Stop keeping messages (later ones return False) and close the ``forward`` recorder."""
        self._closed = True
        if self.forward is not None:
            self.forward.close()

    @property
    def stats(self) -> RecorderStats:
        """The counters of a recorder that drops nothing: every kept message is recorded and
        written."""
        from rover_hil.recorder.writer import RecorderStats

        n = len(self.messages)
        return RecorderStats(recorded=n, written=n)

    def of(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """``(log_time_ns, message as dict)`` of one topic, in record order."""
        return [(lt, as_dict(m)) for t, lt, m in self.messages if t == topic]



def as_dict(message: Any) -> dict[str, Any]:
    """A recorded message as a dict: JSON bytes decoded, records by ``to_dict``, dicts as they are."""
    if isinstance(message, (bytes, bytearray)):
        return json.loads(message)
    to_dict = getattr(message, "to_dict", None)
    return to_dict() if to_dict is not None else message
