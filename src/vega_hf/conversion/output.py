"""The ``--out`` folder of a conversion: built beside its destination, moved into place whole.

What a conversion may delete, and nothing else:

  * its own partial folder ``.NAME.partial-PID-XXXX`` beside ``--out``, when the conversion fails;
  * with ``--overwrite`` only, an existing ``--out`` that is an earlier conversion output: it holds
    ``model_index.json`` and the record ``conversion.json`` whose file list covers every file in the folder
    (an empty folder also qualifies: it holds nothing to lose). Anything else is refused, and so is a
    ``--out`` that is, contains or lies inside ``--src`` (checked by the caller, :mod:`.convert`);
  * leftovers of earlier runs of the same ``--out`` that were killed (SIGKILL, power loss):
    ``.NAME.partial-PID-XXXX`` and ``.NAME.old-PID-XXXX`` folders whose process ``PID`` is gone. The PID in
    the name is the owner; a folder whose owner still runs, or whose name does not parse, is left alone. A
    stale ``.old-`` folder while ``--out`` is missing holds the only copy of the earlier output (the run died
    between its two renames), so it is moved back to ``--out`` instead of deleted.

Folders and files get ordinary permissions (``0o777`` / ``0o666`` less the umask, i.e. 0755 / 0644 under the
usual umask 022), as ``save_pretrained`` writes them: the folder swap is :func:`vega_hf.utils.io.atomic_dir`,
which gives everything in the finished folder those modes.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..utils.io import atomic_dir, swap_in

logger = logging.getLogger(__name__)
RECORD = "conversion.json"  # written last by every conversion; lists the files it wrote (key "files")
INDEX = "model_index.json"
_KINDS = ("partial", "old")


def list_files(folder) -> list[str]:
    """Every file under ``folder`` as a sorted relative POSIX path (what :data:`RECORD` lists)."""
    folder = Path(folder)
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir())


def _recorded_files(folder: Path) -> set[str] | None:
    try:
        files = json.loads((folder / RECORD).read_text()).get("files")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return set(files)


def _foreign(folder: Path, known: set[str], limit: int = 3) -> list[str]:
    """Up to ``limit`` entries under ``folder`` that no conversion wrote (links count as foreign: a
    conversion never writes one). Folders are not listed: an extra empty folder loses nothing."""
    found = []
    for root, dirs, files in os.walk(folder):
        base = Path(root)
        for name in dirs + files:
            path = base / name
            rel = path.relative_to(folder).as_posix()
            if path.is_symlink() or (name in files and rel != RECORD and rel not in known):
                found.append(rel)
                if len(found) == limit:
                    return found
        dirs[:] = [d for d in dirs if not (base / d).is_symlink()]
    return found


def replace_refusal(out) -> str | None:
    """Why the existing folder ``out`` must not be replaced; None when it is an earlier conversion output
    (or empty). Cheap on a foreign folder: the record is looked at before anything is walked."""
    out = Path(out)
    if not any(out.iterdir()):
        return None
    known = _recorded_files(out)
    if known is None:
        return f"it has no readable {RECORD} listing the files a conversion wrote"
    if not (out / INDEX).is_file():
        return f"it has no {INDEX}"
    foreign = _foreign(out, known)
    if foreign:
        return f"it holds files that no conversion wrote, e.g. {foreign}"
    return None


def _check_replaceable(out: Path) -> None:
    why = replace_refusal(out)
    if why:
        raise ValueError(f"--out {out} is not an earlier conversion output ({why}); --overwrite only replaces a "
                         "folder that `vega-hf convert` wrote: choose a new --out or remove it yourself")


# ------------------------------------------------------------------------------------------ leftovers
def _leftover_name(out: Path) -> re.Pattern:
    # The random tail is hex (no dots), so the leftovers of an output named "NAME.partial-1-x" never match.
    return re.compile(rf"\.{re.escape(out.name)}\.({'|'.join(_KINDS)})-(\d+)-[0-9a-f]+")


def _process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (unknown counts as alive: the folder is then kept)."""
    if pid == os.getpid() or os.name == "nt":  # Windows: os.kill(pid, 0) would send CTRL_C_EVENT, not probe
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists, as another user's process
        return True
    return True


def remove_stale_leftovers(out) -> list[Path]:
    """Remove the ``.NAME.partial-PID-*`` / ``.NAME.old-PID-*`` folders beside ``out`` whose process is gone
    (see the module docstring); log each one. Returns the folders removed or restored."""
    out = Path(out)
    pattern, done = _leftover_name(out), []
    if not out.parent.is_dir():
        return done
    # Earlier outputs first: one may be moved back to `out`, which must not exist for that.
    found = sorted((m for p in out.parent.iterdir() if (m := pattern.fullmatch(p.name)) and p.is_dir()),
                   key=lambda m: m.group(1) != "old")
    for m in found:
        kind, pid, path = m.group(1), int(m.group(2)), out.parent / m.group(0)
        if _process_alive(pid):
            continue
        previous = path / out.name
        if kind == "old" and previous.is_dir() and not out.exists():
            swap_in(previous, out)  # `out` is missing: a plain rename
            logger.warning("restored %s from %s: a conversion (process %d, gone) was killed while replacing it",
                           out, path, pid)
        else:
            logger.warning("removed %s: left by a conversion of %s that was killed (process %d is gone)",
                           path, out, pid)
        shutil.rmtree(path, ignore_errors=True)
        done.append(path)
    return done


# ------------------------------------------------------------------------------------------- the folder
def _check_existing(out: Path, overwrite: bool) -> None:
    """Refuse an existing ``out`` unless ``overwrite`` and it is an earlier conversion output."""
    if not out.exists():
        return
    if not overwrite:
        raise ValueError(f"--out {out} already exists; choose a new folder or pass --overwrite")
    if not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    _check_replaceable(out)


@contextmanager
def atomic_directory(out, overwrite: bool = False) -> Iterator[Path]:
    """Yield a new partial folder beside ``out`` that becomes ``out`` only if the block succeeds.

    On any error the partial folder is removed and ``out`` is untouched. An existing ``out`` is an error
    unless ``overwrite`` and it is an earlier conversion output (checked before the block and again just
    before it is replaced, after the new folder is complete). Stale leftovers of killed runs of the same
    ``out`` are removed first.
    """
    out = Path(out).resolve()
    remove_stale_leftovers(out)  # first: it may move an earlier output back to `out`
    _check_existing(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out) as tmp:  # the project's folder swap: same .NAME.partial- / .NAME.old- names as above
        yield tmp
        _check_existing(out, overwrite)  # again: `out` may have appeared or changed while the conversion ran
