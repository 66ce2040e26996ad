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


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: the mode a plain ``open`` would give a new file: 0o666 less the process umask (read once, at
#: import, while nothing else runs: reading the umask means setting it)
NEW_FILE_MODE = 0o666 & ~_read_umask()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb", **kwargs: Any) -> Iterator[IO[Any]]:
    """``open(path, mode)`` for writing, atomically: the file object writes a temporary file
    beside ``path``, which replaces ``path`` only when the block ends without an exception (else
    it is removed and ``path`` is untouched). The new file gets the permissions ``open`` would
    give it (those of the file it replaces, if any). ``mode``: ``"w"`` / ``"wb"``; ``kwargs`` go to
    :func:`open` (``encoding``, ``newline``). Raises ``OSError`` as ``open``."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r} invalid; valid: 'w', 'wb'")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent or ".")
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            # mkstemp makes the file 0600; the result gets what ``open`` would give it (or keeps
            # the mode of the file it replaces), where the file system keeps modes at all
            with contextlib.suppress(OSError):
                os.fchmod(f.fileno(), path.stat().st_mode & 0o7777 if path.is_file() else NEW_FILE_MODE)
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
