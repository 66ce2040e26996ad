"""Writing files atomically: a reader (or a crash) sees the old file or the new one, never half.

The data goes to a temporary file in the destination's folder, is flushed to disk, and replaces
the destination with one ``os.replace`` (atomic on POSIX within a file system).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb", **kwargs: Any) -> Iterator[IO[Any]]:
    """``open(path, mode)`` for writing, atomically: the file object writes a temporary file
    beside ``path``, which replaces ``path`` only when the block ends without an exception (else
    it is removed and ``path`` is untouched). ``mode``: ``"w"`` / ``"wb"``; ``kwargs`` go to
    :func:`open` (``encoding``, ``newline``). Raises ``OSError`` as ``open``."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r} invalid; valid: 'w', 'wb'")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent or ".")
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path. Raises ``OSError`` as ``open``."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """:func:`write_bytes_atomic` of UTF-8 text."""
    return write_bytes_atomic(path, text.encode("utf-8"))
