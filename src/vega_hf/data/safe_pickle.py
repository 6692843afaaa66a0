"""A restricted unpickler for OpenScene / NAVSIM log pickles and the authors' annotation release.

Pickles are programs: ``pickle.load`` on a file you did not make can run any code, and numpy alone can be made
to read raw bytes as object pointers (a segfault on first use: the first step to code execution). OpenScene logs
only hold builtin containers (list, dict, tuple, str, int, float, bool, None, bytes) and numpy arrays / scalars,
so this unpickler accepts exactly what pickle and numpy write for those, in the shapes they write it (protocols
0-5), and refuses everything else *before* it runs.

It reads a pickle twice, both times with the C unpickler (one pass of the pure-Python unpickler, which this module
used before, took 3x as long: ``benchmarks/bench_navsim_read.py``), the checking pass in
:mod:`vega_hf.data.pickle_check`:

1. the checking pass: every global is a checking function (below) that returns, for anything numpy would build,
   a stand-in: a fresh array or dtype stand-in accepts one BUILD (``__setstate__``), checked; every other object
   refuses BUILD, and none is a type, so the NEWOBJ opcodes refuse them; INST / OBJ call them as REDUCE does.
   No numpy array or scalar is made, so nothing numpy does with unchecked state can happen here;
2. the building pass, only for a pickle the first accepted: the same program with numpy's own functions. The
   pickle machine has no branches, so it makes the same calls with the same arguments (stand-ins now the real
   objects, built from checked arguments); only dict / set insertion hashes them differently, which can make
   this pass fail (an array is unhashable), never call anything new.

Globals (``find_class``; the numpy 1.x ``numpy.core`` and 2.x ``numpy._core`` spellings, and the Python 2
``__builtin__`` names protocols 0-2 use), each a checking wrapper:

- ``multiarray._reconstruct(numpy.ndarray, (0,), b'b')`` exactly (protocol 0-4 arrays), then one BUILD with
  numpy's array state ``(1, shape, dtype, is_fortran, data)`` whose ``data`` is bytes of shape x itemsize.
  ``numpy.ndarray`` is only a marker for that call: it cannot be called (nor NEWOBJ'd);
- ``numpy.dtype(code, align, True)`` with ``code`` a plain type code (``'f8'``, ``'U5'``, ``'V16'``, ``'M8'``),
  then one BUILD whose state must be exactly the state numpy writes for the dtype it describes (rebuilt here
  with numpy's public constructors); a dtype is usable only after that BUILD, and nests at most 8 deep;
- ``multiarray.scalar(dtype, data)`` (numpy scalars) with ``len(data) == dtype.itemsize``;
- ``numeric._frombuffer(data, dtype, shape, order)`` (protocol 5 arrays) with ``len(data)`` = shape x itemsize;
- ``set``, ``frozenset``, ``bytearray``, ``bytes``, ``complex``, ``slice``, ``collections.OrderedDict`` (plain
  data) and ``_codecs.encode(str, 'latin1')`` (protocols 0-2 store bytes through it).

No dtype holding Python objects is ever built (no ``'O'``, no structured / void / subarray dtype with an object
field), so object arrays are refused. BUILD on anything but a fresh array or dtype, NEWOBJ / NEWOBJ_EX (never
written for these types), persistent ids and out-of-band buffers are refused too.

Memory: the objects one pickle's constructors build (arrays, scalars, bytes, bytearrays, sets...) may hold at
most ``max_bytes`` (default 1 GiB) in total; a 30-byte pickle asking for ``bytearray(10**12)`` is refused before
anything is allocated. :func:`load_pickle_file` reads the file whole first, so a length field claiming more data
than the file holds is a truncated pickle, not a huge read.

Every refusal raises :class:`UnsafePickleError` (a ``ValueError``) naming the file and what was refused.
"""

from __future__ import annotations

import codecs
import collections
import contextlib
import gc
import io
import os
import pickle

import numpy as np

from vega_hf.data.pickle_check import GLOBALS, Checker, Refused, short

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

__all__ = ["MAX_PICKLE_BYTES", "SafeUnpickler", "UnsafePickleError", "load_pickle_file", "safe_load", "safe_loads"]

MAX_PICKLE_BYTES = 1 << 30  # what one pickle's constructors may allocate in total (an OpenScene log: ~5 MB)


class UnsafePickleError(ValueError, pickle.UnpicklingError):
    """A pickle asked for something outside what this unpickler accepts (or is not a pickle at all)."""


_DATA_ERRORS = (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError, KeyError, ValueError,
                OverflowError, MemoryError, RecursionError, RuntimeError)


class SafeUnpickler:
    """An unpickler that accepts only builtin containers and numpy arrays / scalars / dtypes (module docstring).

    Args:
        file: a binary file object; :meth:`load` reads it to its end (and, if it can seek, steps back to just
            after the pickle, as ``pickle.load`` leaves it).
        source: the name errors give for the data (a path, or ``<bytes>``).
        max_bytes: what the pickle's constructors may allocate in total (default :data:`MAX_PICKLE_BYTES`).
    """

    def __init__(self, file, *, source: str = "<bytes>", max_bytes: int = MAX_PICKLE_BYTES):
        self._file, self._source, self._max_bytes = file, source, int(max_bytes)

    def load(self):
        seekable = getattr(self._file, "seekable", None)
        start = self._file.tell() if seekable is not None and seekable() else None
        data = self._file.read()
        if not isinstance(data, (bytes, bytearray)):
            raise TypeError(f"file: expected a binary file object, got one that reads {type(data).__name__}")
        try:
            with _no_cyclic_gc():
                stream = io.BytesIO(data)
                Checker(stream, self._max_bytes).load()  # pass 1: every check, no numpy object built
                used = stream.tell()
                obj = _Builder(io.BytesIO(data)).load()  # pass 2: the checked program, numpy's own calls
        except Refused as exc:
            raise UnsafePickleError(f"refusing to unpickle {source_hint(self._source)}: {exc}") from None
        except UnsafePickleError:
            raise
        except _DATA_ERRORS as exc:
            raise UnsafePickleError(f"could not unpickle {source_hint(self._source)}: {type(exc).__name__}: "
                                    f"{short(str(exc), 200)}") from exc
        if start is not None:
            self._file.seek(start + used)
        return obj


@contextlib.contextmanager
def _no_cyclic_gc():
    """The cyclic collector off for the two passes (and back on after, if it was on).

    Both passes make many objects that all live until the end, so the collector would walk them again and again:
    in a process with a large heap (a dataset builder) it made the load 3x slower (``bench_navsim_read.py``).
    Reference counting still frees everything; a cycle a pickle builds waits for the next collection.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class _Builder(pickle.Unpickler):
    """Pass 2: the C unpickler with numpy's and Python's own globals, run only on a pickle pass 1 accepted."""

    def __init__(self, file):
        super().__init__(file, fix_imports=True, encoding="latin1")  # as pass 1, so the same program runs

    def find_class(self, module: str, name: str):
        key = GLOBALS.get((module, name))
        if key is None:  # pragma: no cover - pass 1 refused it already
            raise Refused(f"the global '{module}.{name}' is not allowed")
        return _REAL[key]

    def persistent_load(self, pid):  # pragma: no cover - pass 1 refused it already
        raise Refused("persistent ids are not allowed")


_REAL = {"ndarray": np.ndarray, "dtype": np.dtype, "_reconstruct": _multiarray._reconstruct,
         "scalar": _multiarray.scalar, "_frombuffer": _numeric._frombuffer, "set": set, "frozenset": frozenset,
         "bytearray": bytearray, "bytes": bytes, "complex": complex, "slice": slice,
         "OrderedDict": collections.OrderedDict, "encode": codecs.encode}  # what pass 2 calls


def source_hint(source: str) -> str:
    return source if source.startswith("<") else f"'{source}'"


def safe_load(file, *, source: str = "<stream>", max_bytes: int = MAX_PICKLE_BYTES):
    """Unpickle one object from a binary file object with :class:`SafeUnpickler`."""
    return SafeUnpickler(file, source=source, max_bytes=max_bytes).load()


def safe_loads(data: bytes, *, source: str = "<bytes>", max_bytes: int = MAX_PICKLE_BYTES):
    """Unpickle one object from ``data`` (bytes) with :class:`SafeUnpickler`."""
    return safe_load(io.BytesIO(data), source=source, max_bytes=max_bytes)


def load_pickle_file(path: str | os.PathLike, *, max_bytes: int = MAX_PICKLE_BYTES):
    """Unpickle the file at ``path`` with :class:`SafeUnpickler`; errors name the file.

    The file is read whole first, so a length field claiming more data than the file holds is a truncated pickle
    instead of a huge read buffer.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"pickle path {path!r} is not a file")
    with open(path, "rb") as f:
        data = f.read()
    return safe_loads(data, source=path, max_bytes=max_bytes)
