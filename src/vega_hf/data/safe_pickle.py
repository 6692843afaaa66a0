"""A restricted unpickler for OpenScene / NAVSIM log pickles and the authors' annotation release.

Pickles are programs: ``pickle.load`` on a file you did not make can run any code. OpenScene logs only hold
builtin containers (list, dict, tuple, str, int, float, bool, None, bytes) and numpy arrays / scalars, so
this unpickler resolves exactly the globals needed to rebuild those and refuses every other global *before*
it is called (``find_class`` is the only way a pickle reaches a callable), so nothing else ever runs.

Allowed globals (both the numpy 1.x ``numpy.core`` and numpy 2.x ``numpy._core`` spellings, and the
Python 2 ``__builtin__`` names protocol 0-2 pickles use):

- ``numpy.ndarray``, ``numpy.dtype`` and ``multiarray._reconstruct`` (protocol <= 4 arrays),
  ``numeric._frombuffer`` (protocol 5 arrays), ``multiarray.scalar`` (numpy scalars such as ``np.float64``);
- ``builtins.set``, ``frozenset``, ``bytearray``, ``complex``, ``slice`` and ``collections.OrderedDict``
  (plain data; ``set`` is a global in protocol <= 3);
- ``_codecs.encode`` with the ``latin1`` codec only (protocol 2 stores ``bytes`` through it).

Anything else raises :class:`UnsafePickleError` naming the refused global.
"""

from __future__ import annotations

import collections
import codecs
import io
import os
import pickle

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

__all__ = ["UnsafePickleError", "SafeUnpickler", "safe_load", "safe_loads", "load_pickle_file"]


class UnsafePickleError(ValueError, pickle.UnpicklingError):
    """A pickle asked for a global outside the allow-list (or is not a pickle at all)."""


def _latin1_encode(obj, encoding="utf-8", errors="strict"):
    # Protocol 2 pickles of bytes / numpy buffers call _codecs.encode(str, "latin1"); no other codec is needed,
    # and refusing the rest keeps a crafted pickle from reaching arbitrary codec machinery.
    if str(encoding).lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591"):
        raise UnsafePickleError(f"_codecs.encode is only allowed with the latin1 codec, got {encoding!r}")
    return codecs.encode(obj, "latin1", errors)


_NUMPY = {
    "ndarray": np.ndarray,
    "dtype": np.dtype,
    "_reconstruct": _multiarray._reconstruct,
    "scalar": _multiarray.scalar,
    "_frombuffer": getattr(_numeric, "_frombuffer", None),
}

_ALLOWED: dict[tuple[str, str], object] = {}
for _module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric",
                "numpy._core.numeric"):
    for _name in ("ndarray", "dtype", "_reconstruct", "scalar", "_frombuffer"):
        if _NUMPY[_name] is not None:
            _ALLOWED[(_module, _name)] = _NUMPY[_name]
for _module in ("builtins", "__builtin__"):
    for _name, _obj in (("set", set), ("frozenset", frozenset), ("bytearray", bytearray),
                        ("complex", complex), ("slice", slice)):
        _ALLOWED[(_module, _name)] = _obj
_ALLOWED[("collections", "OrderedDict")] = collections.OrderedDict
_ALLOWED[("_codecs", "encode")] = _latin1_encode
_ALLOWED[("codecs", "encode")] = _latin1_encode


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only the allow-listed globals (see the module docstring)."""

    def __init__(self, file, *, source: str = "<bytes>"):
        super().__init__(file, fix_imports=True, encoding="latin1")  # latin1: numpy 1.x / py2 byte strings
        self._source = source

    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refusing to unpickle {source_hint(self._source)}: it needs the global '{module}.{name}', "
                "but only builtin containers and numpy arrays/scalars are allowed (no code from a pickle is run)"
            ) from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"refusing to unpickle {source_hint(self._source)}: persistent ids are not allowed")


def source_hint(source: str) -> str:
    return source if source.startswith("<") else f"'{source}'"


def safe_load(file, *, source: str = "<stream>"):
    """Unpickle one object from a binary file object with :class:`SafeUnpickler`."""
    try:
        return SafeUnpickler(file, source=source).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError, KeyError) as exc:
        raise UnsafePickleError(f"could not unpickle {source_hint(source)}: {type(exc).__name__}: {exc}") from exc


def safe_loads(data: bytes, *, source: str = "<bytes>"):
    """Unpickle one object from ``data`` (bytes) with :class:`SafeUnpickler`."""
    return safe_load(io.BytesIO(data), source=source)


def load_pickle_file(path: str | os.PathLike):
    """Unpickle the file at ``path`` with :class:`SafeUnpickler`; errors name the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"pickle path {path!r} is not a file")
    with open(path, "rb") as f:
        return safe_load(f, source=path)
