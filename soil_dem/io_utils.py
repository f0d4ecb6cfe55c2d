"""Small file-writing helpers shared by the commands and campaigns.

Results are written atomically (a temporary file in the destination folder, then
``os.replace``) so that an interrupted run, or a reader polling the output folder of a
long campaign, never sees a half-written CSV or JSON file.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_bytes", "atomic_write_json", "json_default"]


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` so that the file is either the old one or the complete new one.

    The parent folder is created if needed.  The temporary file lives in the same folder
    as the destination because ``os.replace`` is only atomic within one file system.
    Returns the destination path.
    """
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """:func:`atomic_write_text` for bytes (e.g. a PNG rendered into memory)."""
    return atomic_write(path, lambda stream: stream.write(data))


def atomic_write(path: str | os.PathLike[str], write: Callable[[BinaryIO], Any]) -> Path:
    """Call ``write(stream)`` on a temporary file next to ``path``, flush it to disk (fsync),
    then move it onto ``path``: the file is either the old one or the complete new one, also
    after a crash.  The parent folder is created if needed.  Returns the destination path."""
    destination = Path(path)
    destination.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(
        dir=destination.parent, prefix=f".{destination.name}.", suffix=".tmp"
    )
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o644)  # mkstemp makes it owner-only; results are for sharing
        os.replace(temporary, destination)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise
    _fsync_folder(destination.parent)
    return destination


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (best effort: not every system can sync a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def json_default(value: Any) -> Any:
    """``json.dumps`` fallback: numpy scalars and arrays, paths and sets become plain JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serialisable")


def atomic_write_json(path: str | os.PathLike[str], obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as indented JSON (numpy scalars/arrays allowed) atomically to ``path``."""
    text = json.dumps(obj, indent=indent, default=json_default) + "\n"
    return atomic_write_text(path, text)
