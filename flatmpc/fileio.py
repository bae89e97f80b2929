"""Atomic file writes: a file is either its previous version or the complete new one.

Every file flatmpc writes (designs, generated C, sidecars, figures, traces, configs) goes through
:func:`atomic_open` or :func:`write_atomic`: the bytes go to a temporary file in the target's own
folder (same file system), are flushed and fsynced, and only then renamed over the target with
:func:`os.replace` (atomic on POSIX). A full disk, a crash or Ctrl-C before the rename leaves the
previous file untouched and removes the temporary one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once: the new file gets the mode open() would give it, not mkstemp's 0600


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing (``mode`` "w" or "wb", ``kwargs`` as
    :func:`open`, text defaults to UTF-8); on a clean exit it replaces ``path``, else it is removed.

    Raises:
        OSError: the folder is missing or unwritable, or the disk is full (``path`` unchanged).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode 'w' or 'wb', not {mode!r}")
    target = Path(path)
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with open(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns ``path``."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
    return Path(path)
