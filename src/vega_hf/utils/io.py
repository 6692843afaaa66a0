"""Atomic file writing: nothing half-written is ever left at the destination path.

The writers here share :func:`atomic_path` (:func:`atomic_open` for file objects, :func:`atomic_write_file` for
libraries that write to a path themselves, such as safetensors' ``save_file``): each writes to a temporary file
in the destination's folder (same filesystem, so the final ``os.replace`` is atomic) and removes it on any
error, so a crash leaves either the old file or the new one.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path):
    """Yield a temporary file name beside ``path`` (same folder, so the final ``os.replace`` is atomic); when the
    block succeeds the file replaces ``path`` with ordinary 0644 permissions, on any error it is removed.

    For writers that take a file name (e.g. ``safetensors.torch.save_file``); :func:`atomic_open` for file objects.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_open(path, mode: str = "wb", encoding: str | None = None, newline: str | None = None):
    """Open a temporary sibling of ``path`` for writing; on success it replaces ``path``.

    Args:
        path: destination file; its folder is created if missing.
        mode: "wb" or "w" (text; pass ``encoding``).
    Yields:
        the open file object.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, encoding=encoding, newline=newline) as f:
        yield f


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns the path."""
    with atomic_open(path, "w", encoding=encoding, newline="") as f:
        f.write(text)
    return Path(path)


def atomic_write_file(path, write) -> Path:
    """Run ``write(tmp_path)`` for a writer that takes a file name, then move the result onto ``path``."""
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def write_json_atomic(path, data) -> Path:
    """``data`` as indented, key-sorted JSON with a final newline, written atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
