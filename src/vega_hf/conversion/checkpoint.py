"""Streaming safetensors I/O for conversion: lazy reading, shard-by-shard writing, input checks.

Memory model: :class:`SafetensorsReader` hands out one tensor at a time (``safe_open``; headers give names,
shapes and dtypes without reading data); :class:`ShardedWriter` knows every shard's header from the plan and
appends each tensor's bytes to its shard file as soon as it arrives, holding nothing. Peak tensor memory is
therefore about the largest tensor (twice for one that is reshaped or cast), independent of the shard size
and never the whole checkpoint; ``max_shard_size`` only bounds file sizes. :class:`LiveBytes` counts the
bytes of tracked tensors that are still alive (weak references), which is how the tests show that bound.
(The source files are memory-mapped: pages already read stay resident as reclaimable page cache.)

Inputs are checked, naming the file or tensor: a file that is not complete safetensors (truncated download,
another format), an index whose ``weight_map`` points outside its folder, and float tensors holding NaN or
infinite values (:func:`check_finite`; refused unless the caller allows them).
"""

from __future__ import annotations

import json
import logging
import re
import struct
import weakref
from contextlib import ExitStack
from pathlib import Path, PurePosixPath, PureWindowsPath

import torch
from safetensors import SafetensorError, safe_open

from ..utils.io import atomic_open, write_json_atomic

logger = logging.getLogger(__name__)

_DTYPES = {"BF16": torch.bfloat16, "F16": torch.float16, "F32": torch.float32, "F64": torch.float64,
           "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
           "BOOL": torch.bool}
_CODES = {v: k for k, v in _DTYPES.items()}
_UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30}


def parse_size(size: int | str) -> int:
    """``"2GB"``, ``"500MiB"``, ``"1000"`` or an int -> bytes (decimal units as in transformers)."""
    if isinstance(size, int) and size > 0:
        return size
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMG]I?B|B)?\s*", str(size), flags=re.IGNORECASE)
    if not m or float(m.group(1)) <= 0:
        raise ValueError(f"max_shard_size must be a positive size such as '2GB' or '500MiB', got {size!r}")
    return int(float(m.group(1)) * _UNITS[(m.group(2) or "").upper()])


def nbytes(shape, dtype: torch.dtype) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n * torch.empty((), dtype=dtype).element_size()


class LiveBytes:
    """Bytes of tracked tensors that are still referenced somewhere, and the peak of that count."""

    def __init__(self):
        self.current = 0
        self.peak = 0
        self._alive: set[int] = set()

    def track(self, tensor: torch.Tensor) -> torch.Tensor:
        key = id(tensor)
        if key not in self._alive:
            n = tensor.numel() * tensor.element_size()
            self._alive.add(key)
            self.current += n
            self.peak = max(self.peak, self.current)
            weakref.finalize(tensor, self._release, key, n)
        return tensor

    def _release(self, key: int, n: int) -> None:
        self._alive.discard(key)
        self.current -= n


class SafetensorsReader:
    """Lazy read access to one or several ``.safetensors`` files (e.g. the shards of an index).

    Use as a context manager. ``shapes()`` / ``dtype(key)`` read headers only; ``get(key)`` loads one tensor.
    """

    def __init__(self, files, meter: LiveBytes | None = None):
        self.files = [Path(f) for f in files]
        if not self.files:
            raise ValueError("SafetensorsReader needs at least one .safetensors file")
        for f in self.files:
            if not f.is_file():
                raise ValueError(f"weights file {f} does not exist")
        self.meter = meter
        self._stack = ExitStack()
        self._where: dict[str, object] = {}
        self._file: dict[str, Path] = {}

    @classmethod
    def from_path(cls, path, meter: LiveBytes | None = None) -> "SafetensorsReader":
        """A ``.safetensors`` file, or a ``*.safetensors.index.json`` (its shards are read)."""
        return cls(weight_files(path), meter)

    def __enter__(self) -> "SafetensorsReader":
        try:
            for f in self.files:
                try:
                    handle = self._stack.enter_context(safe_open(str(f), framework="pt"))
                except SafetensorError as err:  # its message names no file
                    raise ValueError(f"{f} is not a complete safetensors file ({err}): a truncated download or "
                                     "another format; download it again") from None
                for key in handle.keys():
                    if key in self._where:
                        raise ValueError(f"tensor {key!r} appears in more than one weights file "
                                         f"({self._file[key]} and {f})")
                    self._where[key], self._file[key] = handle, f
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()
        self._where.clear()
        self._file.clear()

    def keys(self) -> list[str]:
        return list(self._where)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(h.get_slice(k).get_shape()) for k, h in self._where.items()}

    def dtype(self, key: str) -> torch.dtype:
        code = self._where[key].get_slice(key).get_dtype()
        if code not in _DTYPES:
            raise ValueError(f"tensor {key!r} has unsupported dtype {code}")
        return _DTYPES[code]

    def file_of(self, key: str) -> Path:
        """The file that holds tensor ``key``."""
        return self._file[key]

    def get(self, key: str) -> torch.Tensor:
        if key not in self._where:
            raise KeyError(key)
        t = self._where[key].get_tensor(key)
        return self.meter.track(t) if self.meter is not None else t


def _stays_inside(name) -> bool:
    """Whether ``name`` is a relative path that stays in its folder (no root, drive, backslash or ``..``)."""
    if not isinstance(name, str) or "\\" in name or PureWindowsPath(name).drive:
        return False
    path = PurePosixPath(name)
    return bool(path.parts) and not path.is_absolute() and ".." not in path.parts


def weight_files(path) -> list[Path]:
    """The safetensors files behind ``path``: itself, or the shards a ``*.safetensors.index.json`` names.

    Every ``weight_map`` entry must be a relative path inside the index's folder (no absolute path, no
    ``..``): an index is data from a download and must not make the converter read files elsewhere. The
    check is on the names, not on resolved links, so a Hugging Face cache snapshot (links into ``blobs/``)
    still converts.
    """
    path = Path(path)
    if not path.name.endswith(".index.json"):
        return [path]
    try:
        with open(path) as fh:
            weight_map = json.load(fh).get("weight_map")
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(f"{path} is not a safetensors index (a JSON object with a 'weight_map'): {err}") from None
    if not isinstance(weight_map, dict) or not weight_map:
        raise ValueError(f"{path} has no 'weight_map'")
    for key, name in weight_map.items():
        if not _stays_inside(name):
            raise ValueError(f"{path}: weight_map entry {key!r} -> {name!r} is not a file inside {path.parent} "
                             "(expected a relative file name such as 'model-00001-of-00004.safetensors')")
    return [path.parent / f for f in sorted(set(weight_map.values()))]


def count_non_finite(tensor: torch.Tensor, chunk: int = 1 << 24) -> int:
    """NaN and infinite values in a float tensor (0 for other dtypes), counted in chunks so the check needs
    a small buffer, not one of the tensor's size."""
    if not tensor.is_floating_point():
        return 0
    flat = tensor.reshape(-1)
    return sum(int((~torch.isfinite(flat[i:i + chunk])).sum()) for i in range(0, flat.numel(), chunk))


def check_finite(tensor: torch.Tensor, name: str, file, allow: bool = False, when: str = "") -> int:
    """Refuse a tensor with NaN / infinite values, naming it and its file; with ``allow`` only warn.

    A NaN weight makes every output NaN, and it would otherwise surface only when the converted model is
    first run. ``when`` says at which step they appeared (e.g. after a cast). Returns the count found.
    """
    bad = count_non_finite(tensor)
    if bad:
        what = f"tensor {name!r} of {file} has {bad} NaN / infinite values (of {tensor.numel()}){when}"
        if not allow:
            raise ValueError(f"{what}: the checkpoint is damaged (download it again), or pass "
                             "--allow-non-finite to convert it as it is")
        logger.warning("%s; converted anyway (--allow-non-finite)", what)
    return bad


def plan_shards(entries: list[tuple[str, int]], max_shard_bytes: int) -> list[list[str]]:
    """Greedy split of (name, bytes) in order into shards of at most ``max_shard_bytes`` (a larger tensor
    gets a shard of its own)."""
    shards, current, size = [], [], 0
    for name, n in entries:
        if current and size + n > max_shard_bytes:
            shards.append(current)
            current, size = [], 0
        current.append(name)
        size += n
    if current:
        shards.append(current)
    return shards


class ShardedWriter:
    """Write tensors, in the planned order, straight into safetensors shards plus an index json.

    ``entries`` (name, shape, dtype) fix the shards and every shard's safetensors header up front, so each
    tensor's bytes go to disk the moment it arrives and nothing is buffered: the writer holds no tensor. File
    names are final from the start: one shard -> ``{prefix}.safetensors``; several ->
    ``{prefix}-0000i-of-0000n.safetensors`` + ``{prefix}.safetensors.index.json`` (what transformers / diffusers
    ``from_pretrained`` read). A shard is written as ``<name>.tmp`` and renamed when its last tensor is in.
    """

    def __init__(self, out_dir, entries, max_shard_size: int | str = "2GB", prefix: str = "model",
                 metadata: dict | None = None):
        self.out_dir = Path(out_dir)
        self.expected = {name: (tuple(shape), dtype) for name, shape, dtype in entries}
        if len(self.expected) != len(entries):
            raise ValueError("ShardedWriter: duplicate tensor names in the plan")
        sizes = [(name, nbytes(shape, dtype)) for name, shape, dtype in entries]
        self.total_size = sum(n for _, n in sizes)
        self.shards = plan_shards(sizes, parse_size(max_shard_size))
        n = len(self.shards)
        self.file_names = ([f"{prefix}.safetensors"] if n == 1 else
                           [f"{prefix}-{i + 1:05d}-of-{n:05d}.safetensors" for i in range(n)])
        self.shard_of = {name: i for i, names in enumerate(self.shards) for name in names}
        self.index_name = f"{prefix}.safetensors.index.json"
        self.metadata = {"format": "pt", **(metadata or {})}
        self._order = [name for names in self.shards for name in names]
        self._next = 0
        self._file = None

    def _header(self, shard: int) -> bytes:
        header, offset = {"__metadata__": self.metadata}, 0
        for name in self.shards[shard]:
            shape, dtype = self.expected[name]
            size = nbytes(shape, dtype)
            header[name] = {"dtype": _CODES[dtype], "shape": list(shape), "data_offsets": [offset, offset + size]}
            offset += size
        raw = json.dumps(header, separators=(",", ":")).encode()
        return raw + b" " * (-len(raw) % 8)  # the format pads the header to 8 bytes

    def add(self, name: str, tensor: torch.Tensor) -> None:
        """Write one tensor (the next in plan order; shape / dtype checked against the plan)."""
        if name not in self.expected:
            raise ValueError(f"tensor {name!r} is not in the writer's plan")
        if self._next >= len(self._order) or name != self._order[self._next]:
            done = self._next > self._order.index(name)
            raise ValueError(f"tensor {name!r} " + ("was written twice" if done else
                             f"arrived out of order; next planned is {self._order[self._next]!r}"))
        shape, dtype = self.expected[name]
        if tuple(tensor.shape) != shape or tensor.dtype != dtype:
            raise ValueError(f"tensor {name!r}: got {tuple(tensor.shape)} {tensor.dtype}, planned {shape} {dtype}")
        shard = self.shard_of[name]
        if self._file is None:
            header = self._header(shard)
            self._shard_stack = ExitStack()  # the shard's atomic_open, closed when its last tensor is written
            self._file = self._shard_stack.enter_context(atomic_open(self.out_dir / self.file_names[shard], "wb"))
            self._file.write(struct.pack("<Q", len(header)) + header)
        self._file.write(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
        self._next += 1
        if self._next == len(self._order) or self.shard_of[self._order[self._next]] != shard:
            self._file = None
            self._shard_stack.close()  # success: the shard replaces its final name

    def abort(self) -> None:
        """Close and delete a partly written shard (the caller's folder is removed anyway on failure)."""
        if self._file is not None:
            self._file = None
            aborted = RuntimeError("shard aborted")
            self._shard_stack.__exit__(type(aborted), aborted, None)  # atomic_open removes its temporary

    def close(self) -> list[Path]:
        """Check every planned tensor was written; write the index (several shards). Returns the files."""
        if self._next != len(self._order):
            left = self._order[self._next:]
            self.abort()
            raise ValueError(f"{len(left)} planned tensors were never written, e.g. {left[:5]}")
        files = [self.out_dir / f for f in self.file_names]
        if len(self.shards) > 1:
            index = {"metadata": {"total_size": self.total_size},
                     "weight_map": {n: self.file_names[self.shard_of[n]] for n in sorted(self.shard_of)}}
            write_json_atomic(self.out_dir / self.index_name, index)
            files.append(self.out_dir / self.index_name)
        return files
