"""The checking pass of :mod:`vega_hf.data.safe_pickle`: C-unpickler globals that check, and stand-ins.

Every allowed global (:data:`GLOBALS`) resolves to a checking function; what numpy would build comes back as a
stand-in, so no numpy object exists until the whole pickle has passed. The checks and their
reasons are listed in :mod:`vega_hf.data.safe_pickle`'s docstring.
"""

from __future__ import annotations

import codecs
import collections
import pickle
import re

import numpy as np

__all__ = ["GLOBALS", "Checker", "Refused", "short"]

MAX_DTYPE_DEPTH = 8  # structured / subarray dtypes nested deeper than this are refused
_ITEM_BYTES = 64  # what one set / dict entry is counted as against the limit
_ALIGNED_STRUCT = 0x80  # numpy's NPY_ALIGNED_STRUCT dtype flag
# The first argument numpy writes for dtype(...): a kind and a size, never an object ('O') or a field list.
_TYPE_CODE = re.compile(r"[biufcSUVMm][0-9]{1,12}")
_LATIN1 = ("latin1", "iso88591", "l1")


class Refused(Exception):
    """Raised inside the unpickler; :meth:`SafeUnpickler.load` turns it into an UnsafePickleError naming the file."""


class _Stand:
    """Pass 1's stand-in for an object pass 2 builds: a BUILD on it is refused unless a subclass checks it.

    ``__slots__`` leaves it no ``__dict__``, so pickle's default BUILD cannot reach it either.
    """

    __slots__ = ("what",)

    def __init__(self, what: str):
        self.what = what

    def __setstate__(self, state):
        raise Refused(f"BUILD (setting the state of) {self.what} is refused: pickle and numpy only write it for "
                      "fresh numpy arrays and dtypes")

    def __repr__(self):
        return self.what


class _Call(_Stand):
    """A checked global: calling it runs the check; it is not a type, so NEWOBJ / NEWOBJ_EX refuse it."""

    __slots__ = ("fn",)

    def __init__(self, what: str, fn):
        super().__init__(what)
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)


def _ndarray_call(*args):
    raise Refused("it calls numpy.ndarray(...) directly; numpy's own pickles only pass numpy.ndarray to "
                  "_reconstruct, and ndarray(shape, dtype, buffer) can turn raw bytes into object pointers")


_NDARRAY = _Call("numpy.ndarray", _ndarray_call)  # accepted only as _reconstruct's first argument


class _FreshArray(_Stand):
    """What ``_reconstruct`` returns in pass 1: awaiting its one checked BUILD."""

    __slots__ = ("checker",)
    what = "a numpy array that is not fresh from _reconstruct (or a second BUILD)"  # shadows the slot: one per class

    def __init__(self, checker):
        self.checker = checker

    def __setstate__(self, state):
        checker, self.checker = self.checker, None
        if checker is None:
            super().__setstate__(state)
        checker._build_array(state)


class _FreshDtype(_Stand):
    """What ``dtype(code, align, True)`` returns in pass 1: the real dtype, usable once its BUILD was checked."""

    __slots__ = ("args", "checker", "depth", "dtype")

    def __init__(self, checker, dtype, args):
        super().__init__("a numpy dtype that is not fresh from dtype(...) (or a second BUILD)")
        self.dtype, self.args, self.depth, self.checker = dtype, args, 0, checker

    def __setstate__(self, state):
        checker, self.checker = self.checker, None
        if checker is None:
            super().__setstate__(state)
        checker._build_dtype(self, state)


def short(obj, n: int = 80) -> str:
    text = repr(obj)
    return text if len(text) <= n else text[:n] + "..."


def _is_latin1(encoding) -> bool:
    return isinstance(encoding, str) and encoding.lower().replace("-", "").replace("_", "") in _LATIN1


def _count(shape, what: str) -> int:
    """Number of elements of a pickled ``shape``, which must be a tuple of non-negative ints."""
    if type(shape) is tuple:  # a plain loop: this runs once per array, and a log holds thousands
        n = 1
        for size in shape:
            if type(size) is not int or size < 0:
                break
            n *= size
        else:
            return n
    raise Refused(f"{what} shape must be a tuple of non-negative ints, got {short(shape)}")


def _requested_bytes(args, what: str) -> int:
    """Bytes ``bytes(*args)`` / ``bytearray(*args)`` would allocate, refusing arguments pickle never writes."""
    if not args:
        return 0
    if len(args) > 2 or (len(args) == 2 and not _is_latin1(args[1])):
        raise Refused(f"{what} takes (data) or (str, 'latin-1') in a pickle, got {short(args)}")
    source = args[0]
    if isinstance(source, (str, bytes, bytearray, list, tuple)):
        return len(source)
    if isinstance(source, (int, np.integer)) and not isinstance(source, bool):
        return int(source)  # bytearray(n): n zero bytes
    raise Refused(f"{what} of a {type(source).__name__} is not plain data")


class _OrderedDictStand(collections.OrderedDict):
    """Pass 1's OrderedDict: a real one (SETITEMS fill it), whose BUILD is refused."""

    def __setstate__(self, state):
        raise Refused("BUILD (setting the state of) an OrderedDict is refused: pickle and numpy only write it for "
                      "fresh numpy arrays and dtypes")


class Checker(pickle.Unpickler):
    """Pass 1: the C unpickler with checking globals that return stand-ins for numpy's objects (module docstring)."""

    def __init__(self, file, max_bytes: int):
        super().__init__(file, fix_imports=True, encoding="latin1")  # latin1: numpy 1.x / py2 byte strings
        self._max_bytes = self._budget = max_bytes
        fns = {"ndarray": _ndarray_call, "dtype": self._dtype, "_reconstruct": self._reconstruct,
               "scalar": self._scalar, "_frombuffer": self._frombuffer, "set": self._set,
               "frozenset": self._frozenset, "bytearray": self._bytearray, "bytes": self._bytes,
               "complex": complex, "slice": slice, "OrderedDict": self._ordered_dict, "encode": self._latin1_encode}
        self._calls = {k: _NDARRAY if k == "ndarray" else _Call(f"the global {k}", fn) for k, fn in fns.items()}

    def find_class(self, module: str, name: str):
        key = GLOBALS.get((module, name))
        if key is None:
            raise Refused(f"it needs the global '{module}.{name}', but only builtin containers and numpy "
                          "arrays/scalars are allowed (no code from a pickle is run)")
        return self._calls[key]

    def persistent_load(self, pid):
        raise Refused("persistent ids are not allowed")

    # -- the allocation bound ----------------------------------------------------------------------------------

    def _charge(self, nbytes: int, what: str) -> None:
        if nbytes > self._budget:
            used = self._max_bytes - self._budget
            raise Refused(f"{what} asks for {nbytes} bytes, over the limit of {self._max_bytes} bytes one pickle "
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
            raise Refused(f"{what} of a {type(items).__name__} is not plain data")
        self._charge(_ITEM_BYTES * len(items), what)
        return items

    def _set(self, items=()):
        return set(self._sized(items, "set(...)"))

    def _frozenset(self, items=()):
        return frozenset(self._sized(items, "frozenset(...)"))

    def _ordered_dict(self, items=()):
        return _OrderedDictStand(self._sized(items, "OrderedDict(...)"))

    def _latin1_encode(self, obj, encoding="utf-8", errors="strict"):
        # Protocol 2 pickles of bytes / numpy buffers call _codecs.encode(str, "latin1"); no other codec is needed,
        # and refusing the rest keeps a crafted pickle from reaching arbitrary codec machinery.
        if not _is_latin1(encoding) or not isinstance(obj, str):
            raise Refused(f"_codecs.encode is only allowed on a str with the latin1 codec, got {short(encoding)}")
        self._charge(len(obj), "_codecs.encode(...)")
        return codecs.encode(obj, "latin1", errors)

    # -- numpy -------------------------------------------------------------------------------------------------

    def _reconstruct(self, subtype, shape, typecode):
        if subtype is not _NDARRAY or type(shape) is not tuple or shape != (0,) or type(shape[0]) is not int \
                or type(typecode) not in (bytes, str) or typecode not in (b"b", "b"):
            raise Refused(f"_reconstruct{short((subtype, shape, typecode))} is not numpy's own array header "
                          "(numpy.ndarray, (0,), b'b')")
        return _FreshArray(self)

    def _dtype(self, code, align=False, copy=True):
        if type(code) is not str or not _TYPE_CODE.fullmatch(code):
            if isinstance(code, str) and code.lstrip("<>|=").startswith("O"):
                raise Refused(f"numpy dtype {code!r} holds Python objects: its memory is raw object pointers "
                              "(object arrays are refused)")
            raise Refused(f"numpy dtype {short(code)} is not a plain type code such as 'f8' or 'U5' (numpy writes "
                          "every dtype, structured ones included, that way)")
        if type(align) is not bool or copy is not True:
            raise Refused(f"numpy dtype({code!r}, align={short(align)}, copy={short(copy)}): numpy's pickles pass "
                          "copy=True (copy=False is numpy's shared dtype, which BUILD would change process-wide)")
        return _FreshDtype(self, np.dtype(code, align, True), (code, align, True))

    def _usable_dtype(self, dt) -> tuple[np.dtype, int]:
        """(dtype, nesting depth) of a dtype this pickle made and BUILT; anything else is refused."""
        if type(dt) is not _FreshDtype or dt.depth == 0:
            raise Refused(f"{short(dt)} is used as a numpy dtype before dtype(...) + BUILD made it")
        return dt.dtype, dt.depth

    def _scalar(self, dt, data):
        dt, _ = self._usable_dtype(dt)
        if type(data) is str:  # Python 2 pickles: a latin1-decoded byte string
            data = data.encode("latin1")
        if type(data) is not bytes or len(data) != dt.itemsize:
            raise Refused(f"numpy scalar of {dt} needs {dt.itemsize} bytes, got {short(data)}")
        self._charge(dt.itemsize, "a numpy scalar")
        return _Stand("a numpy scalar")

    def _frombuffer(self, data, dt, shape, order):
        dt, _ = self._usable_dtype(dt)
        n = _count(shape, "numpy array")
        if type(data) not in (bytes, bytearray) or type(order) is not str or order not in ("C", "F"):
            raise Refused(f"_frombuffer takes (bytes, dtype, shape, 'C' or 'F'), got data {short(data, 40)}, "
                          f"order {short(order)}")
        if len(data) != n * dt.itemsize:
            raise Refused(f"numpy array data is {len(data)} bytes, but shape {shape} of {dt} needs {n * dt.itemsize}")
        self._charge(max(len(data), n), "a numpy array")
        return _Stand("a numpy array that is not fresh from _reconstruct")

    # -- BUILD -------------------------------------------------------------------------------------------------

    # -- BUILD (the stand-ins' __setstate__ calls these once; any other BUILD is refused) -------------------------

    def _build_array(self, state):
        if type(state) is tuple and len(state) == 5 and state[0] == 1 and type(state[0]) is int:
            state = state[1:]
        if type(state) is not tuple or len(state) != 4:
            raise Refused(f"numpy array state {short(state)} is not (1, shape, dtype, is_fortran, data)")
        shape, dt, fortran, data = state
        n = _count(shape, "numpy array")
        if type(dt) is not _FreshDtype or dt.depth == 0:
            self._usable_dtype(dt)  # raises
        if type(fortran) not in (bool, int) or fortran not in (0, 1) or type(data) not in (bytes, str):
            raise Refused(f"numpy array state needs is_fortran 0/1 and data bytes, got {short(fortran)}, "
                          f"{type(data).__name__}")
        if len(data) != n * dt.dtype.itemsize:  # a str here is a Python 2 byte string: one char per byte
            raise Refused(f"numpy array data is {len(data)} bytes, but shape {shape} of {dt.dtype} needs "
                          f"{n * dt.dtype.itemsize}")
        self._charge(max(len(data), n), "a numpy array")

    def _build_dtype(self, fresh: _FreshDtype, state):
        dt = fresh.dtype
        want, depth = self._dtype_from_state(dt, state)
        # The pickle must be exactly numpy's own for the dtype it describes: its state, with this pickle's dtypes
        # in it, the state numpy's constructors give that dtype, leaf by leaf. Pass 2's BUILD applies the pickle's
        # state, so (by induction over the nested dtypes) exactly numpy's; here numpy's is applied to pass 1's real
        # dtype, so that later checks (itemsize, fields) read the dtype pass 2 will have.
        reduced = want.__reduce__()
        if reduced[1] != fresh.args or not _same_state(reduced[2], state):
            raise Refused(f"numpy dtype({fresh.args[0]!r}) with state {short(state, 160)} is not what numpy "
                          f"writes for {want} (state {short(reduced[2], 160)})")
        if depth > MAX_DTYPE_DEPTH:
            raise Refused(f"numpy dtype nested {depth} deep (the limit is {MAX_DTYPE_DEPTH})")
        np.dtype.__setstate__(dt, reduced[2])
        if dt != want or dt.itemsize != want.itemsize or dt.hasobject:  # pragma: no cover - numpy invariant
            raise Refused(f"numpy dtype state did not rebuild {want}")
        fresh.depth = depth

    def _dtype_from_state(self, base: np.dtype, state) -> tuple[np.dtype, int]:
        """The dtype (and its nesting depth) a dtype state describes, built with numpy's public constructors."""
        if type(state) is not tuple or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise Refused(f"numpy dtype state {short(state)} is not numpy's (version 3 or 4, 8 or 9 fields)")
        _, order, sub, names, fields, elsize, _, flags = state[:8]
        if order not in ("<", ">", "|", "=") or type(flags) is not int:
            raise Refused(f"numpy dtype state {short(state)} has a bad byte order or flags")
        if sub is not None:
            if type(sub) is not tuple or len(sub) != 2:
                raise Refused(f"numpy subarray dtype state {short(sub)} is not (dtype, shape)")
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
            raise Refused(f"numpy structured dtype state needs a tuple of names and a dict of fields, got "
                          f"{short(names)}, {short(fields)}")
        formats, offsets, titles, depth = [], [], [], 1
        for name in names:
            entry = fields.get(name)
            if type(entry) is not tuple or len(entry) not in (2, 3) or type(entry[1]) is not int \
                    or (len(entry) == 3 and type(entry[2]) is not str):
                raise Refused(f"numpy field {name!r} state {short(entry)} is not (dtype, offset[, title])")
            sub, sub_depth = self._usable_dtype(entry[0])
            formats.append(sub)
            offsets.append(entry[1])
            titles.append(entry[2] if len(entry) == 3 else None)
            depth = max(depth, sub_depth + 1)
        spec = {"names": list(names), "formats": formats, "offsets": offsets, "itemsize": elsize}
        if any(t is not None for t in titles):
            spec["titles"] = titles
        return np.dtype(spec, align=bool(flags & _ALIGNED_STRUCT)), depth


def _same_state(want, got) -> bool:
    """Whether dtype state ``got`` (the pickle's, pass 1's dtype stand-ins in it) is numpy's ``want`` exactly: the
    same types and values at every leaf (``True`` is not ``1``), each stand-in's dtype equal to numpy's. The
    recursion follows ``want``, numpy's own state (3 levels deep at most)."""
    if type(got) is _FreshDtype:
        return type(want) is type(got.dtype) and got.dtype == want
    if type(want) is not type(got):
        return False
    if type(got) is tuple:
        return len(want) == len(got) and all(_same_state(w, g) for w, g in zip(want, got))
    if type(got) is dict:
        return want.keys() == got.keys() and all(_same_state(want[k], got[k]) for k in want)
    return want == got


def _with_datetime_unit(dt: np.dtype, meta) -> np.dtype:
    """``M8`` / ``m8`` with the unit of a dtype state's datetime metadata ``(None, (unit, num, 1, 1))``."""
    if dt.kind not in "Mm" or type(meta) is not tuple or len(meta) != 2 or meta[0] is not None \
            or type(meta[1]) is not tuple or len(meta[1]) != 4 or type(meta[1][0]) is not bytes \
            or type(meta[1][1]) is not int or not re.fullmatch(rb"[a-zA-Z]{1,7}", meta[1][0]):
        raise Refused(f"numpy dtype metadata {short(meta)} is not a datetime unit (other metadata is refused)")
    unit, num = meta[1][0].decode("ascii"), meta[1][1]
    code = dt.str if unit == "generic" else f"{dt.str}[{num}{unit}]"
    return np.dtype(code)


GLOBALS: dict[tuple[str, str], str] = {}
for _module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric",
                "numpy._core.numeric"):
    for _name in ("ndarray", "dtype", "_reconstruct", "scalar", "_frombuffer"):
        GLOBALS[(_module, _name)] = _name
for _module in ("builtins", "__builtin__"):
    for _name in ("set", "frozenset", "bytearray", "bytes", "complex", "slice"):
        GLOBALS[(_module, _name)] = _name
GLOBALS[("collections", "OrderedDict")] = "OrderedDict"
GLOBALS[("_codecs", "encode")] = "encode"
GLOBALS[("codecs", "encode")] = "encode"
