"""Atomic writes: nothing half-written is ever left at the destination path. The project's one file writer and
one folder swap live here; nothing else calls ``os.replace`` / ``mkstemp`` / ``mkdtemp``.

* Files: :func:`atomic_path` (:func:`atomic_open` for file objects, :func:`atomic_write_file` for libraries that
  write to a path themselves, such as safetensors' ``save_file``) writes to a temporary file in the
  destination's folder (same filesystem, so the final ``os.replace`` is atomic) and removes it on any error, so
  a crash leaves either the old file or the new one.
* Folders: :func:`atomic_dir` builds a folder beside its destination and swaps it in whole.

Permissions are those a plain ``open()`` / ``os.mkdir`` would give (``0o666`` / ``0o777`` less the umask), set
on the finished file and on everything in a finished folder just before it moves into place: ``mkstemp`` /
``mkdtemp`` create private 0600 / 0700 files, and so do writers that use them inside, e.g. safetensors (0.8)
``save_file``, which ``save_pretrained`` calls for the weights.

Temporary names are ``.NAME.write-PID-XXXX.tmp`` for files and ``.NAME.partial-PID-XXXX`` / ``.NAME.old-PID-XXXX``
for folders: hidden, unique, and naming the owning process, so a tool can tell a leftover of a killed run (see
:mod:`vega_hf.conversion.output`).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _sibling_name(path: Path, kind: str, suffix: str = "") -> Path:
    """A fresh hidden name ``.NAME.KIND-PID-XXXX[SUFFIX]`` beside ``path`` (the random tail is hex, no dots)."""
    return path.parent / f".{path.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}{suffix}"


def _umask() -> int:
    """The process umask, read without changing it where the OS tells it (Linux); else set and restored."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # (not thread-safe for that instant; only where /proc is missing)
    os.umask(mask)
    return mask


def _plain_mode(path, mask: int) -> int:
    """What ``open()`` / ``mkdir`` would give ``path``: 0o777 less the umask for folders and files its owner may
    execute, 0o666 less the umask for other files."""
    mode = os.stat(path).st_mode
    return (0o777 if stat.S_ISDIR(mode) or mode & stat.S_IXUSR else 0o666) & ~mask


def set_plain_permissions(path) -> None:
    """Give ``path`` and, for a folder, everything below it (links are left alone) the modes of
    :func:`_plain_mode`."""
    mask, path = _umask(), Path(path)
    os.chmod(path, _plain_mode(path, mask))
    if path.is_dir() and not path.is_symlink():
        for root, dirs, files in os.walk(path):
            for name in dirs + files:
                entry = os.path.join(root, name)
                if not os.path.islink(entry):
                    os.chmod(entry, _plain_mode(entry, mask))


def _new_temp_file(path: Path) -> Path:
    """Create an empty, new, private file beside ``path`` (given its plain mode once the write is done)."""
    while True:
        tmp = _sibling_name(path, "write", ".tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))  # made plain when finished
            return tmp
        except FileExistsError:  # astronomically unlikely; try another name
            continue


def _new_sibling_dir(path, kind: str = "partial") -> Path:
    """Create a new empty folder ``.NAME.KIND-PID-XXXX`` beside ``path`` (mode ``0o777`` less the umask)."""
    path = Path(path)
    while True:
        tmp = _sibling_name(path, kind)
        try:
            os.mkdir(tmp)  # (its final mode is set when the block succeeds)
            return tmp
        except FileExistsError:
            continue


@contextmanager
def atomic_path(path) -> Iterator[str]:
    """Yield a temporary file name beside ``path``; when the block succeeds the file replaces ``path``, on any
    error it is removed and ``path`` is untouched. The file has the mode a plain ``open()`` would give.

    For writers that take a file name (e.g. ``safetensors.torch.save_file``); :func:`atomic_open` for file objects.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_temp_file(path)
    try:
        yield str(tmp)
        set_plain_permissions(tmp)  # the writer may have replaced our file with a private one
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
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


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif os.path.lexists(path):
        os.unlink(path)


def swap_in(tmp, final) -> None:
    """Move the finished folder ``tmp`` onto ``final``. An existing ``final`` is first moved into a fresh
    ``.NAME.old-PID-XXXX`` folder beside it and deleted only once ``tmp`` is in place; if that second rename
    fails, the old ``final`` is moved back. (A kill between the two renames leaves the only copy of the old
    ``final`` in the ``.old-`` folder, under its own name.)"""
    tmp, final = Path(tmp), Path(final)
    if not os.path.lexists(final):
        os.replace(tmp, final)
        return
    aside = _new_sibling_dir(final, "old")
    try:
        os.replace(final, aside / final.name)
        try:
            os.replace(tmp, final)
        except BaseException:
            os.replace(aside / final.name, final)
            raise
    finally:
        _remove(aside)


@contextmanager
def atomic_dir(final_path) -> Iterator[Path]:
    """The project's folder swap: yield a fresh, empty temporary folder beside ``final_path`` (unique name, same
    filesystem); fill it in the block.

    On success the folder replaces ``final_path`` (an existing folder is moved aside and deleted only after the
    new one is in place, see :func:`swap_in`); on any exception the temporary folder is removed and
    ``final_path`` is untouched. The parent folder is created if missing.

    Example::

        with atomic_dir("out/pipeline") as tmp:
            pipe.save_pretrained(tmp)
    """
    final = Path(final_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_sibling_dir(final, "partial")
    try:
        yield tmp
        set_plain_permissions(tmp)  # e.g. save_pretrained's weights arrive 0600 (safetensors' temporary file)
        swap_in(tmp, final)
    except BaseException:
        _remove(tmp)
        raise
