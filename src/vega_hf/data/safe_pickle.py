"""A restricted unpickler for OpenScene / NAVSIM log pickles and the authors' annotation release.

Pickles are programs: ``pickle.load`` on a file you did not make can run any code, and numpy alone can be made
to read raw bytes as object pointers (a segfault on first use: the first step to code execution). OpenScene logs
only hold builtin containers (list, dict, tuple, str, int, float, bool, None, bytes) and numpy arrays / scalars,
so this unpickler accepts exactly what pickle and numpy write for those, in the shapes they write it (protocols
0-5), and refuses everything else *before* it runs. It is built on the pure-Python unpickler, whose BUILD step
(``__setstate__``) can be checked; the C one hands BUILD straight to numpy. That costs speed: about 10x the C
unpickler's time (about 1 s instead of 0.1 s for a 5 MB, 400-frame log).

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
field), so object arrays are refused. BUILD on anything but a fresh array or dtype, the NEWOBJ / NEWOBJ_EX / OBJ /
INST opcodes (never written for these types), persistent ids and out-of-band buffers are refused too.

Memory: the objects one pickle's constructors build (arrays, scalars, bytes, bytearrays, sets...) may hold at
most ``max_bytes`` (default 1 GiB) in total; a 30-byte pickle asking for ``bytearray(10**12)`` is refused before
anything is allocated. :func:`load_pickle_file` reads the file whole first, so a length field claiming more data
than the file holds is a truncated pickle, not a huge read.

Every refusal raises :class:`UnsafePickleError` (a ``ValueError``) naming the file and what was refused.
"""

from __future__ import annotations

import codecs
import collections
import io
import math
import os
import pickle
import re
from typing import ClassVar

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

__all__ = ["MAX_PICKLE_BYTES", "SafeUnpickler", "UnsafePickleError", "load_pickle_file", "safe_load", "safe_loads"]

MAX_PICKLE_BYTES = 1 << 30  # what one pickle's constructors may allocate in total (an OpenScene log: ~5 MB)
MAX_DTYPE_DEPTH = 8  # structured / subarray dtypes nested deeper than this are refused
_ITEM_BYTES = 64  # what one set / dict entry is counted as against the limit
_ALIGNED_STRUCT = 0x80  # numpy's NPY_ALIGNED_STRUCT dtype flag
# The first argument numpy writes for dtype(...): a kind and a size, never an object ('O') or a field list.
_TYPE_CODE = re.compile(r"[biufcSUVMm][0-9]{1,12}")
_LATIN1 = ("latin1", "iso88591", "l1")


class UnsafePickleError(ValueError, pickle.UnpicklingError):
    """A pickle asked for something outside what this unpickler accepts (or is not a pickle at all)."""


class _Refused(Exception):
    """Raised inside the unpickler; :meth:`SafeUnpickler.load` turns it into an UnsafePickleError naming the file."""


class _NdarrayMarker:
    """What the global ``numpy.ndarray`` resolves to: accepted only as the first argument of ``_reconstruct``."""

    def __call__(self, *args, **kwargs):
        raise _Refused("it calls numpy.ndarray(...) directly; numpy's own pickles only pass numpy.ndarray to "
                       "_reconstruct, and ndarray(shape, dtype, buffer) can turn raw bytes into object pointers")

    def __repr__(self):
        return "numpy.ndarray"


_NDARRAY = _NdarrayMarker()

_DATA_ERRORS = (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError, KeyError, ValueError,
                OverflowError, MemoryError, RecursionError, RuntimeError)


def _short(obj, n: int = 80) -> str:
    text = repr(obj)
    return text if len(text) <= n else text[:n] + "..."


def _is_latin1(encoding) -> bool:
    return isinstance(encoding, str) and encoding.lower().replace("-", "").replace("_", "") in _LATIN1


def _count(shape, what: str) -> int:
    """Number of elements of a pickled ``shape``, which must be a tuple of non-negative ints."""
    if type(shape) is not tuple or not all(type(n) is int and n >= 0 for n in shape):
        raise _Refused(f"{what} shape must be a tuple of non-negative ints, got {_short(shape)}")
    return math.prod(shape)


def _requested_bytes(args, what: str) -> int:
    """Bytes ``bytes(*args)`` / ``bytearray(*args)`` would allocate, refusing arguments pickle never writes."""
    if not args:
        return 0
    if len(args) > 2 or (len(args) == 2 and not _is_latin1(args[1])):
        raise _Refused(f"{what} takes (data) or (str, 'latin-1') in a pickle, got {_short(args)}")
    source = args[0]
    if isinstance(source, (str, bytes, bytearray, list, tuple)):
        return len(source)
    if isinstance(source, (int, np.integer)) and not isinstance(source, bool):
        return int(source)  # bytearray(n): n zero bytes
    raise _Refused(f"{what} of a {type(source).__name__} is not plain data")


class SafeUnpickler(pickle._Unpickler):
    """An unpickler that accepts only builtin containers and numpy arrays / scalars / dtypes (module docstring).

    Args:
        file: a binary file object.
        source: the name errors give for the data (a path, or ``<bytes>``).
        max_bytes: what the pickle's constructors may allocate in total (default :data:`MAX_PICKLE_BYTES`).
    """

    dispatch: ClassVar[dict] = dict(pickle._Unpickler.dispatch)  # opcode -> loader; BUILD and 4 more replaced

    def __init__(self, file, *, source: str = "<bytes>", max_bytes: int = MAX_PICKLE_BYTES):
        super().__init__(file, fix_imports=True, encoding="latin1")  # latin1: numpy 1.x / py2 byte strings
        self._source = source
        self._max_bytes = self._budget = int(max_bytes)
        self._fresh_arrays: dict[int, np.ndarray] = {}  # from _reconstruct, awaiting their one BUILD
        self._fresh_dtypes: dict[int, tuple] = {}  # id -> (dtype, dtype() arguments), awaiting their one BUILD
        self._dtypes: dict[int, tuple] = {}  # id -> (dtype, depth): built by this pickle, usable from now on
        self._callables = {
            "ndarray": _NDARRAY, "dtype": self._dtype, "_reconstruct": self._reconstruct, "scalar": self._scalar,
            "_frombuffer": self._frombuffer, "set": self._set, "frozenset": self._frozenset,
            "bytearray": self._bytearray, "bytes": self._bytes, "complex": complex, "slice": slice,
            "OrderedDict": self._ordered_dict, "encode": self._latin1_encode,
        }

    def load(self):
        try:
            return super().load()
        except _Refused as exc:
            raise UnsafePickleError(f"refusing to unpickle {source_hint(self._source)}: {exc}") from None
        except UnsafePickleError:
            raise
        except _DATA_ERRORS as exc:
            raise UnsafePickleError(f"could not unpickle {source_hint(self._source)}: {type(exc).__name__}: "
                                    f"{_short(str(exc), 200)}") from exc

    def find_class(self, module: str, name: str):
        key = _GLOBALS.get((module, name))
        if key is None:
            raise _Refused(f"it needs the global '{module}.{name}', but only builtin containers and numpy "
                           "arrays/scalars are allowed (no code from a pickle is run)")
        return self._callables[key]

    def persistent_load(self, pid):
        raise _Refused("persistent ids are not allowed")

    # -- the allocation bound ----------------------------------------------------------------------------------

    def _charge(self, nbytes: int, what: str) -> None:
        if nbytes > self._budget:
            used = self._max_bytes - self._budget
            raise _Refused(f"{what} asks for {nbytes} bytes, over the limit of {self._max_bytes} bytes one pickle "
                           f"may allocate ({used} already used; see max_bytes)")
        self._budget -= nbytes

    # -- builtins ----------------------------------------------------------------------------------------------

    def _bytes(self, *args):
        self._charge(_requested_bytes(args, "bytes(...)"), "bytes(...)")
        return bytes(*args)

    def _bytearray(self, *args):
        self._charge(_requested_bytes(args, "bytearray(...)"), "bytearray(...)")
        return bytearray(*args)

    def _sized(self, items, what: str):
        # set / frozenset / OrderedDict copy their argument: a memo reference to one big list, passed again and
        # again, would allocate without bound.
        if not isinstance(items, (list, tuple, set, frozenset, dict)):
            raise _Refused(f"{what} of a {type(items).__name__} is not plain data")
        self._charge(_ITEM_BYTES * len(items), what)
        return items

    def _set(self, items=()):
        return set(self._sized(items, "set(...)"))

    def _frozenset(self, items=()):
        return frozenset(self._sized(items, "frozenset(...)"))

    def _ordered_dict(self, items=()):
        return collections.OrderedDict(self._sized(items, "OrderedDict(...)"))

    def _latin1_encode(self, obj, encoding="utf-8", errors="strict"):
        # Protocol 2 pickles of bytes / numpy buffers call _codecs.encode(str, "latin1"); no other codec is needed,
        # and refusing the rest keeps a crafted pickle from reaching arbitrary codec machinery.
        if not _is_latin1(encoding) or not isinstance(obj, str):
            raise _Refused(f"_codecs.encode is only allowed on a str with the latin1 codec, got {_short(encoding)}")
        self._charge(len(obj), "_codecs.encode(...)")
        return codecs.encode(obj, "latin1", errors)

    # -- numpy -------------------------------------------------------------------------------------------------

    def _reconstruct(self, subtype, shape, typecode):
        if subtype is not _NDARRAY or type(shape) is not tuple or shape != (0,) or type(shape[0]) is not int \
                or type(typecode) not in (bytes, str) or typecode not in (b"b", "b"):
            raise _Refused(f"_reconstruct{_short((subtype, shape, typecode))} is not numpy's own array header "
                           "(numpy.ndarray, (0,), b'b')")
        arr = _multiarray._reconstruct(np.ndarray, (0,), b"b")
        self._fresh_arrays[id(arr)] = arr
        return arr

    def _dtype(self, code, align=False, copy=True):
        if type(code) is not str or not _TYPE_CODE.fullmatch(code):
            if isinstance(code, str) and code.lstrip("<>|=").startswith("O"):
                raise _Refused(f"numpy dtype {code!r} holds Python objects: its memory is raw object pointers "
                               "(object arrays are refused)")
            raise _Refused(f"numpy dtype {_short(code)} is not a plain type code such as 'f8' or 'U5' (numpy writes "
                           "every dtype, structured ones included, that way)")
        if type(align) is not bool or copy is not True:
            raise _Refused(f"numpy dtype({code!r}, align={_short(align)}, copy={_short(copy)}): numpy's pickles pass "
                           "copy=True (copy=False is numpy's shared dtype, which BUILD would change process-wide)")
        dt = np.dtype(code, align, True)
        self._fresh_dtypes[id(dt)] = (dt, (code, align, True))
        return dt

    def _usable_dtype(self, dt) -> tuple[np.dtype, int]:
        """(dtype, nesting depth) of a dtype this pickle made and BUILT; anything else is refused."""
        entry = self._dtypes.get(id(dt))
        if entry is None or entry[0] is not dt:
            raise _Refused(f"{_short(dt)} is used as a numpy dtype before dtype(...) + BUILD made it")
        return entry

    def _scalar(self, dt, data):
        dt, _ = self._usable_dtype(dt)
        if type(data) is str:  # Python 2 pickles: a latin1-decoded byte string
            data = data.encode("latin1")
        if type(data) is not bytes or len(data) != dt.itemsize:
            raise _Refused(f"numpy scalar of {dt} needs {dt.itemsize} bytes, got {_short(data)}")
        self._charge(dt.itemsize, "a numpy scalar")
        return _multiarray.scalar(dt, data)

    def _frombuffer(self, data, dt, shape, order):
        dt, _ = self._usable_dtype(dt)
        n = _count(shape, "numpy array")
        if type(data) not in (bytes, bytearray) or type(order) is not str or order not in ("C", "F"):
            raise _Refused(f"_frombuffer takes (bytes, dtype, shape, 'C' or 'F'), got data {_short(data, 40)}, "
                           f"order {_short(order)}")
        if len(data) != n * dt.itemsize:
            raise _Refused(f"numpy array data is {len(data)} bytes, but shape {shape} of {dt} needs {n * dt.itemsize}")
        self._charge(max(len(data), n), "a numpy array")
        return _numeric._frombuffer(data, dt, shape, order)

    # -- BUILD -------------------------------------------------------------------------------------------------

    def _load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if type(inst) is np.ndarray:
            self._build_array(inst, state)
        elif isinstance(inst, np.dtype):
            self._build_dtype(inst, state)
        else:
            raise _Refused(f"BUILD (setting the state of) a {type(inst).__name__} is refused: pickle and numpy only "
                           "write it for fresh numpy arrays and dtypes")

    dispatch[pickle.BUILD[0]] = _load_build

    def _build_array(self, arr, state):
        if self._fresh_arrays.pop(id(arr), None) is not arr:
            raise _Refused("BUILD on a numpy array that is not fresh from _reconstruct (or a second BUILD)")
        if type(state) is tuple and len(state) == 5 and type(state[0]) is int and state[0] == 1:
            state = state[1:]
        if type(state) is not tuple or len(state) != 4:
            raise _Refused(f"numpy array state {_short(state)} is not (1, shape, dtype, is_fortran, data)")
        shape, dt, fortran, data = state
        n = _count(shape, "numpy array")
        dt, _ = self._usable_dtype(dt)
        if type(fortran) not in (bool, int) or fortran not in (0, 1) or type(data) not in (bytes, str):
            raise _Refused(f"numpy array state needs is_fortran 0/1 and data bytes, got {_short(fortran)}, "
                           f"{type(data).__name__}")
        if len(data) != n * dt.itemsize:  # a str here is a Python 2 byte string: one char per byte
            raise _Refused(f"numpy array data is {len(data)} bytes, but shape {shape} of {dt} needs {n * dt.itemsize}")
        self._charge(max(len(data), n), "a numpy array")
        np.ndarray.__setstate__(arr, (1, shape, dt, bool(fortran), data))

    def _build_dtype(self, dt, state):
        fresh = self._fresh_dtypes.pop(id(dt), None)
        if fresh is None or fresh[0] is not dt:
            raise _Refused("BUILD on a numpy dtype that is not fresh from dtype(...) (or a second BUILD)")
        want, depth = self._dtype_from_state(dt, state)
        # The pickle must be exactly numpy's own for the dtype it describes; then applying numpy's state of that
        # dtype (made by numpy's constructors, so consistent) is what numpy's own unpickling would do.
        reduced = want.__reduce__()
        if reduced[1] != fresh[1] or reduced[2] != state:
            raise _Refused(f"numpy dtype({fresh[1][0]!r}) with state {_short(state, 160)} is not what numpy writes "
                           f"for {want} (state {_short(reduced[2], 160)})")
        if depth > MAX_DTYPE_DEPTH:
            raise _Refused(f"numpy dtype nested {depth} deep (the limit is {MAX_DTYPE_DEPTH})")
        np.dtype.__setstate__(dt, reduced[2])
        if dt != want or dt.itemsize != want.itemsize or dt.hasobject:  # pragma: no cover - numpy invariant
            raise _Refused(f"numpy dtype state did not rebuild {want}")
        self._dtypes[id(dt)] = (dt, depth)

    def _dtype_from_state(self, base: np.dtype, state) -> tuple[np.dtype, int]:
        """The dtype (and its nesting depth) a dtype state describes, built with numpy's public constructors."""
        if type(state) is not tuple or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise _Refused(f"numpy dtype state {_short(state)} is not numpy's (version 3 or 4, 8 or 9 fields)")
        _, order, sub, names, fields, elsize, _, flags = state[:8]
        if order not in ("<", ">", "|", "=") or type(flags) is not int:
            raise _Refused(f"numpy dtype state {_short(state)} has a bad byte order or flags")
        if sub is not None:
            if type(sub) is not tuple or len(sub) != 2:
                raise _Refused(f"numpy subarray dtype state {_short(sub)} is not (dtype, shape)")
            inner, depth = self._usable_dtype(sub[0])
            _count(sub[1], "numpy subarray")
            return np.dtype((inner, sub[1])), depth + 1
        if names is not None or fields is not None:
            return self._structured(names, fields, elsize, flags)
        want = base.newbyteorder(order)
        if len(state) == 9 and state[8] is not None:
            want = _with_datetime_unit(want, state[8])
        return want, 1

    def _structured(self, names, fields, elsize, flags) -> tuple[np.dtype, int]:
        if type(names) is not tuple or type(fields) is not dict or not all(type(n) is str for n in names):
            raise _Refused(f"numpy structured dtype state needs a tuple of names and a dict of fields, got "
                           f"{_short(names)}, {_short(fields)}")
        formats, offsets, titles, depth = [], [], [], 1
        for name in names:
            entry = fields.get(name)
            if type(entry) is not tuple or len(entry) not in (2, 3) or type(entry[1]) is not int \
                    or (len(entry) == 3 and type(entry[2]) is not str):
                raise _Refused(f"numpy field {name!r} state {_short(entry)} is not (dtype, offset[, title])")
            sub, sub_depth = self._usable_dtype(entry[0])
            formats.append(sub)
            offsets.append(entry[1])
            titles.append(entry[2] if len(entry) == 3 else None)
            depth = max(depth, sub_depth + 1)
        spec = {"names": list(names), "formats": formats, "offsets": offsets, "itemsize": elsize}
        if any(t is not None for t in titles):
            spec["titles"] = titles
        return np.dtype(spec, align=bool(flags & _ALIGNED_STRUCT)), depth

    # -- opcodes pickle and numpy never write for these types ---------------------------------------------------

    def _refuse_opcode(name):  # a factory, used in the class body only
        def load(self):
            raise _Refused(f"the {name} opcode is refused: pickle and numpy never write it for builtin containers "
                           "or numpy objects, and it would call a class without the checks above")
        return load

    for _op in ("NEWOBJ", "NEWOBJ_EX", "OBJ", "INST"):
        dispatch[getattr(pickle, _op)[0]] = _refuse_opcode(_op)
    del _op, _refuse_opcode


def _with_datetime_unit(dt: np.dtype, meta) -> np.dtype:
    """``M8`` / ``m8`` with the unit of a dtype state's datetime metadata ``(None, (unit, num, 1, 1))``."""
    if dt.kind not in "Mm" or type(meta) is not tuple or len(meta) != 2 or meta[0] is not None \
            or type(meta[1]) is not tuple or len(meta[1]) != 4 or type(meta[1][0]) is not bytes \
            or type(meta[1][1]) is not int or not re.fullmatch(rb"[a-zA-Z]{1,7}", meta[1][0]):
        raise _Refused(f"numpy dtype metadata {_short(meta)} is not a datetime unit (other metadata is refused)")
    unit, num = meta[1][0].decode("ascii"), meta[1][1]
    code = dt.str if unit == "generic" else f"{dt.str}[{num}{unit}]"
    return np.dtype(code)


_GLOBALS: dict[tuple[str, str], str] = {}
for _module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric",
                "numpy._core.numeric"):
    for _name in ("ndarray", "dtype", "_reconstruct", "scalar", "_frombuffer"):
        _GLOBALS[(_module, _name)] = _name
for _module in ("builtins", "__builtin__"):
    for _name in ("set", "frozenset", "bytearray", "bytes", "complex", "slice"):
        _GLOBALS[(_module, _name)] = _name
_GLOBALS[("collections", "OrderedDict")] = "OrderedDict"
_GLOBALS[("_codecs", "encode")] = "encode"
_GLOBALS[("codecs", "encode")] = "encode"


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
