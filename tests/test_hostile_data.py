"""Hostile inputs, one section per entry point, so the list of bad inputs each one survives reads at a glance.

- the unpickler (:mod:`vega_hf.data.safe_pickle`): hand-made pickles that build raw object pointers, call numpy
  constructors in shapes numpy never writes, or ask for huge allocations; real numpy pickles at every protocol;
- the NAVSIM reader (:class:`vega_hf.data.navsim.NavsimReader`): logs with one bad field in one frame;
- the scene filter (:func:`vega_hf.data.navsim_filters.load_scene_filter`): malformed YAML;
- the InstructScene builder (:mod:`vega_hf.data.instructscene`): corrupt, truncated and decompression-bomb JPEGs.

Every refusal must be a ``ValueError`` that names the file (and the frame / field / scene where there is one).
Hostile pickles are loaded in a child process: a segfault there is a failing return code, not a dead pytest.
"""

import collections
import io
import json
import pickle
import re
import struct
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from test_navsim_reader import SPLIT, build_log
from vega_hf.commands.cli import main as cli_main
from vega_hf.data import openscene_format as osf
from vega_hf.data.instructscene import InstructScene, InstructSceneConfig, iter_examples
from vega_hf.data.navsim import NavsimReader
from vega_hf.data.navsim_filters import load_scene_filter
from vega_hf.data.safe_pickle import UnsafePickleError, safe_loads

try:  # numpy >= 2
    from numpy._core.multiarray import _reconstruct, scalar
    from numpy._core.numeric import _frombuffer
except ImportError:  # numpy 1.x
    from numpy.core.multiarray import _reconstruct, scalar
    from numpy.core.numeric import _frombuffer


# == the unpickler =============================================================================================


class _Reduce:
    """Pickles as ``func(*args)``, then BUILD with ``state`` when given: payloads made of real numpy globals."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def _dumps(obj) -> bytes:
    return pickle.dumps(obj, protocol=2)


def _array_of(dtype, raw, shape=(1,)):
    """numpy's own protocol <= 4 array shape (``_reconstruct`` + BUILD) around any dtype and raw data."""
    return _Reduce(_reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dtype, False, raw))


# A V8 dtype whose state claims an object field at offset 0 but no "holds objects" flag: its 8 raw bytes
# would be read as a PyObject pointer.
_LYING_DTYPE = _Reduce(np.dtype, ("V8", False, True), (3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0))


def _deep_dtype(depth):
    dt = np.dtype("f8")
    for _ in range(depth):
        dt = np.dtype([("a", dt)])
    return dt


# One array state pickled alone (its own PROTO and STOP cut off), to follow an array's own BUILD with a second.
_STATE_O = pickle.dumps((1, (1,), np.dtype("O"), False, b"A" * 8), protocol=2)[2:-1]
_STATE_F8 = pickle.dumps((1, (1,), np.dtype("f8"), False, b"A" * 8), protocol=2)[2:-1]


def _newobj_ndarray(dtype) -> bytes:
    # NEWOBJ on numpy.ndarray: ndarray.__new__(ndarray, (3,), dtype, b'A' * 24), written by hand.
    args = pickle.dumps(((3,), np.dtype(dtype), b"A" * 24), protocol=2)[2:-1]
    return b"\x80\x02cnumpy\nndarray\n" + args + b"\x81."


HOSTILE_PICKLES = {
    # name: (pickle bytes, what the refusal must say)
    # The payload: refused at its dtype('O') argument, before the call.
    "ndarray() over raw bytes, object dtype": (_dumps(_Reduce(np.ndarray, ((3,), np.dtype("O"), b"A" * 24))),
                                               r"object"),
    "ndarray() over raw bytes, float dtype": (_dumps(_Reduce(np.ndarray, ((3,), np.dtype("f8"), b"A" * 24))),
                                              r"numpy\.ndarray"),
    "NEWOBJ on ndarray, object dtype": (_newobj_ndarray("O"), r"object"),
    "NEWOBJ on ndarray, float dtype": (_newobj_ndarray("f8"), r"NEWOBJ"),
    "object array, list shorter than its shape": (_dumps(_array_of(np.dtype("O"), [], shape=(1000,))), r"object"),
    "benign object array": (_dumps(np.array([1.0, "x"], dtype=object)), r"object"),
    "dtype state with a hidden object field (array)": (_dumps(_array_of(_LYING_DTYPE, b"A" * 8)), r"dtype"),
    "dtype state with a hidden object field (void scalar)": (_dumps(_Reduce(scalar, (_LYING_DTYPE, b"A" * 8))),
                                                             r"dtype"),
    "dtype state with a hidden object field (_frombuffer)": (
        _dumps(_Reduce(_frombuffer, (b"A" * 8, _LYING_DTYPE, (1,), "C"))), r"dtype"),
    "structured dtype with an object field": (_dumps(np.dtype([("a", "i4"), ("b", "O")])), r"object"),
    "object dtype from a comma string": (_dumps(_Reduce(np.dtype, ("i4,O", False, True))), r"dtype"),
    "dtype state with the object flags": (_dumps(_array_of(
        _Reduce(np.dtype, ("V8", False, True), (3, "|", None, None, None, 8, 1, 63)), [b"A" * 8])), r"dtype"),
    "dtype(copy=False) then BUILD (the shared float64)": (_dumps(_Reduce(
        np.dtype, ("f8", False, False), (3, ">", None, None, None, -1, -1, 0))), r"copy"),
    "dtype state with True for an int": (_dumps(_Reduce(np.dtype, ("V1", False, True), (
        3, "|", None, ("a",), {"a": (np.dtype("u1"), 0)}, 1, True, 16))), r"not what numpy writes"),
    "dtype nested 40 deep": (_dumps(np.zeros(1, dtype=_deep_dtype(40))), r"nested"),
    "BUILD on an OrderedDict": (_dumps(_Reduce(collections.OrderedDict, (), {"x": 1})), r"BUILD"),
    "bytearray(10**12)": (_dumps(_Reduce(bytearray, (10**12,))), r"1000000000000"),
    "bytes(10**12)": (_dumps(_Reduce(bytes, (10**12,))), r"1000000000000"),
    "five bytearray(250 MB) calls": (_dumps([_Reduce(bytearray, (250_000_000,)) for _ in range(5)]), r"limit"),
    "BINBYTES8 claiming 10**12 bytes": (b"\x80\x04\x8e" + (10**12).to_bytes(8, "little") + b".", r"could not"),
    # The checking pass stands in for numpy's objects; a BUILD on any but a fresh array / dtype is refused.
    "second BUILD on an array, object dtype": (_dumps(np.zeros(1))[:-1] + _STATE_O + b"b.", r"object"),
    "second BUILD on an array, float dtype": (_dumps(np.zeros(1))[:-1] + _STATE_F8 + b"b.", r"BUILD"),
    "BUILD on a numpy scalar": (_dumps(_Reduce(scalar, (np.dtype("f8"), bytes(8)), {"x": 1})), r"BUILD"),
    "BUILD on a _frombuffer array": (_dumps(_Reduce(_frombuffer, (bytes(8), np.dtype("f8"), (1,), "C"),
                                                    (1, (1,), np.dtype("f8"), False, b"A" * 8))), r"BUILD"),
    "BUILD on the dtype global itself": (b"\x80\x02cnumpy\ndtype\n}b.", r"BUILD"),
    # INST / OBJ call their global like REDUCE does: the same checks apply.
    "INST numpy.dtype('O8')": (b"(S'O8'\nI00\nI01\ninumpy\ndtype\n.", r"object"),
    "OBJ numpy.ndarray(3)": (b"(cnumpy\nndarray\nI3\no.", r"numpy\.ndarray"),
    "NEWOBJ on complex": (b"\x80\x02c__builtin__\ncomplex\n)\x81.", r"NEWOBJ"),
}

# The child loads each file in turn, then reads every element (repr), as `vega-hf annotate` and the builder would;
# one JSON line per file. One child for all of them pays the interpreter's start once; each file's line is
# printed before the next is opened, so a crash (segfault, out of memory) on one shows as its missing line and
# the child's return code, and pytest lives on.
_CHILD = """
import json, sys
from vega_hf.data.safe_pickle import UnsafePickleError, load_pickle_file
for path in sys.argv[1:]:
    try:
        obj = load_pickle_file(path)
        line = "LOADED " + repr(obj)[:200]
    except UnsafePickleError as exc:
        line = "REFUSED " + str(exc)
    print(json.dumps([path, line]), flush=True)
"""


def _load_in_child(*paths):
    return subprocess.run([sys.executable, "-c", _CHILD, *map(str, paths)], capture_output=True, text=True,
                          timeout=300, check=False)


@pytest.fixture(scope="module")
def hostile_loads(tmp_path_factory):
    """name -> (path, the child's line for it or None, the child's return code and stderr)."""
    folder = tmp_path_factory.mktemp("hostile")
    paths = {}
    for i, (name, (data, _)) in enumerate(HOSTILE_PICKLES.items()):
        paths[name] = folder / f"hostile{i}.pkl"
        paths[name].write_bytes(data)
    proc = _load_in_child(*paths.values())
    lines = dict(json.loads(line) for line in proc.stdout.splitlines())
    return {name: (path, lines.get(str(path)), proc.returncode, proc.stderr) for name, path in paths.items()}


@pytest.mark.parametrize("name", list(HOSTILE_PICKLES))
def test_unpickler_refuses_hostile_pickle(hostile_loads, name):
    reason = HOSTILE_PICKLES[name][1]
    path, line, returncode, stderr = hostile_loads[name]
    assert returncode == 0 and line is not None and line.startswith("REFUSED"), \
        f"{name}: rc={returncode} line={line!r} stderr={stderr[-500:]!r}"
    assert str(path) in line and re.search(reason, line), line


def test_unpickler_size_limit_names_source_and_size():
    with pytest.raises(UnsafePickleError, match=r"'log_x\.pkl'.*1000000000000 bytes.*limit"):
        safe_loads(_dumps(_Reduce(bytearray, (10**12,))), source="log_x.pkl")
    # The limit is for the whole pickle (two 800-byte arrays: 1600), and a caller may lower it.
    from vega_hf.data.safe_pickle import SafeUnpickler

    two = pickle.dumps([np.zeros(100), np.zeros(100)], protocol=5)
    assert len(SafeUnpickler(io.BytesIO(two), max_bytes=1600).load()) == 2
    with pytest.raises(UnsafePickleError, match=r"'two\.pkl'.*limit of 1599 bytes"):
        SafeUnpickler(io.BytesIO(two), source="two.pkl", max_bytes=1599).load()


_BIG_F4 = np.dtype(">f4")


def _numpy_objects():
    """Real numpy objects of every kind an OpenScene log or release pickle could hold (no Python objects)."""
    return {
        "float64 2-d": np.arange(6.0).reshape(2, 3),
        "float32 fortran": np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3)),
        "non-contiguous": np.arange(10)[::3],
        "big-endian": np.arange(3, dtype=">f8"),
        "empty int64": np.array([], dtype=np.int64),
        "empty (0, 3)": np.zeros((0, 3)),
        "0-d": np.array(5.0),
        "bool": np.array([True, False]),
        "complex": np.array([1 + 2j]),
        "unicode": np.array(["vehicle", "pedestrian"]),
        "bytes": np.array([b"ab", b"c"]),
        "structured": np.zeros(2, dtype=[("a", "<f4"), ("b", "i2")]),
        "aligned structured": np.zeros(2, dtype=np.dtype([("a", "u1"), ("b", "f8")], align=True)),
        "subarray field": np.arange(12, dtype="f4").view([("a", "f4", (2, 3))]),
        "titled field": np.zeros(1, dtype={"names": ["a"], "formats": ["i4"], "titles": ["T"]}),
        "datetime": np.array(["2021-06-01T12:00"], dtype="M8[ms]"),
        "timedelta": np.array([5], dtype="m8[s]"),
        "shared dtype (memo)": [np.zeros(2, _BIG_F4), np.ones(3, _BIG_F4)],
        "float64 scalar": np.float64(2.5),
        "int64 scalar": np.int64(-7),
        "float32 scalar": np.float32(1.5),
        "bool scalar": np.bool_(True),
        "str scalar": np.str_("x"),
        "bytes scalar": np.bytes_(b"y"),
        "void scalar": np.zeros(1, dtype=[("a", "i4")])[0],
        "datetime scalar": np.datetime64("2021-06-01"),
        "dtype": np.dtype(">i4"),
        "structured dtype": np.dtype([("a", "f8"), ("b", "S3")]),
        "empty bytes": b"",
        "empty bytearray": bytearray(),
        "bytes with every byte": bytes(range(256)),
        "containers": [{1, 2}, frozenset({3}), bytearray(b"x"), complex(1, 2), slice(1, 2, 3),
                       collections.OrderedDict(a=1), (None, True, 1.5, "s")],
    }


def _order(a) -> str:
    return "F" if a.flags.f_contiguous and not a.flags.c_contiguous else "C"


def _same(a, b) -> bool:
    """Equal, with the same types, dtypes (byte order, fields, alignment), shapes, memory order and bytes."""
    if isinstance(a, np.ndarray):
        return type(b) is np.ndarray and _same(a.dtype, b.dtype) and a.shape == b.shape and \
            _order(a) == _order(b) and a.tobytes(order="A") == b.tobytes(order="A")
    if isinstance(a, np.dtype):
        return isinstance(b, np.dtype) and a == b and a.str == b.str and a.descr == b.descr and \
            a.isalignedstruct == b.isalignedstruct and a.fields == b.fields
    if isinstance(a, np.generic):
        return type(a) is type(b) and _same(a.dtype, b.dtype) and a.tobytes() == b.tobytes()
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", range(6))
def test_unpickler_loads_real_numpy_pickles_identically(protocol):
    # "Identically": what the stock unpickler returns (which at protocol <= 4 is in native byte order).
    for name, obj in _numpy_objects().items():
        data = pickle.dumps(obj, protocol=protocol)
        try:
            got = safe_loads(data)
        except UnsafePickleError as exc:
            raise AssertionError(f"{name} at protocol {protocol}: {exc}") from None
        assert _same(pickle.loads(data), got), f"{name} at protocol {protocol}: {got!r}"


def test_unpickler_protocol2_empty_array_and_bytes():
    # Protocol <= 2 writes b'' (and so an empty array's data) as __builtin__.bytes().
    data = pickle.dumps([np.zeros((0, 3)), b""], protocol=2)
    assert b"__builtin__\nbytes" in data
    arr, empty = safe_loads(data)
    assert arr.shape == (0, 3) and arr.dtype == np.float64 and empty == b""


# == the NAVSIM reader =========================================================================================


def _log_with(tmp_path, field, value, frame=3, n=14):
    """A 14-frame log (one scene, current frame 3) whose ``frame`` has ``field`` set to ``value``."""
    frames, _ = build_log(tmp_path, "log_bad", n=n)
    frames[frame][field] = value
    return osf.write_log(tmp_path, SPLIT, "log_bad", frames)


NAVSIM_BAD_FIELDS = {
    "timestamp 'abc'": ("timestamp", "abc"),
    "timestamp None": ("timestamp", None),
    "timestamp NaN": ("timestamp", float("nan")),
    "NaN translation": ("ego2global_translation", np.array([np.nan, 0.0, 0.0])),
    "scalar translation": ("ego2global_translation", 3.0),
    "string-array translation": ("ego2global_translation", np.array(["a", "b", "c"])),
    "2-vector translation": ("ego2global_translation", [1.0, 2.0]),
    "zero quaternion": ("ego2global_rotation", [0.0, 0.0, 0.0, 0.0]),
    "string quaternion": ("ego2global_rotation", "wxyz"),
    "infinite quaternion": ("ego2global_rotation", [1.0, np.inf, 0.0, 0.0]),
    "int roadblock_ids": ("roadblock_ids", 7),
    "string roadblock_ids": ("roadblock_ids", "r1"),
    "velocity as a string": ("ego_dynamic_state", "fast"),
    "velocity with a word in it": ("ego_dynamic_state", [8.0, "east", 0.0, 0.0]),
    "NaN velocity": ("ego_dynamic_state", [np.nan, 0.0, 0.0, 0.0]),
    "short driving_command": ("driving_command", [0, 1]),
    "string driving_command": ("driving_command", "left"),
}


@pytest.mark.parametrize("name", list(NAVSIM_BAD_FIELDS))
def test_reader_bad_field_names_log_frame_and_field(tmp_path, name):
    field, value = NAVSIM_BAD_FIELDS[name]
    path = _log_with(tmp_path, field, value)
    with pytest.raises(ValueError) as err:
        list(NavsimReader(tmp_path, SPLIT))
    msg = str(err.value)
    assert str(path) in msg and "frame 3" in msg and repr(field) in msg, msg


def test_reader_object_array_refused_with_log_name(tmp_path):
    # A benign object array (floats held as Python objects) is refused by the unpickler, which runs before
    # there are frames: the error names the log and the dtype, not a frame.
    path = _log_with(tmp_path, "ego2global_translation", np.array([1.0, 2.0, 3.0], dtype=object))
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*object"):
        list(NavsimReader(tmp_path, SPLIT))


def test_cli_annotate_reports_bad_field(tmp_path, capsys):
    path = _log_with(tmp_path, "roadblock_ids", 7)
    code = cli_main(["annotate", "rule-based", "--navsim-root", str(tmp_path), "--split", SPLIT,
                     "--out", str(tmp_path / "out.jsonl"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and "frame 3" in err and "'roadblock_ids'" in err, err


# == the scene filter ==========================================================================================


BAD_SCENE_FILTERS = {
    "unclosed flow list": "tokens: [abc, def\n",
    "mapping value in a scalar": "tokens: a: b: c\n",
    "tab indentation": "tokens:\n\t- a\n",
    "control character": "tokens:\n  - a\x00b\n",
    "a list as a token": "tokens:\n  - [a, b]\n",
    "aliases expanding to lists": "x: &x [t1, t2]\ntokens: [*x, *x]\n",
    "word for a number": "num_history_frames: four\ntokens: []\n",
    "mapping for log_names": "log_names: {a: b}\ntokens: []\n",
}


@pytest.mark.parametrize("name", list(BAD_SCENE_FILTERS))
def test_scene_filter_malformed_yaml_names_file(tmp_path, name):
    path = tmp_path / "filter.yaml"
    path.write_text(BAD_SCENE_FILTERS[name])
    with pytest.raises(ValueError, match=re.escape(str(path))):
        load_scene_filter(path)


def test_scene_filter_not_utf8_names_file(tmp_path):
    path = tmp_path / "filter.yaml"
    path.write_bytes(b"tokens:\n  - \xff\xfe\n")
    with pytest.raises(ValueError, match=re.escape(str(path))):
        load_scene_filter(path)


# == the InstructScene builder =================================================================================


def _one_scene_tree(root):
    """A 14-frame log (one scene) of 64 x 36 JPEGs + its token file; returns (token, CAM_F0 path of frame 5)."""
    frames, _ = build_log(root, "log_i", n=14)
    (root / "tokens.txt").write_text(frames[3]["token"] + "\n")
    return frames[3]["token"], root / "sensor_blobs" / SPLIT / frames[5]["cams"]["CAM_F0"]["data_path"]


def _config(root, size):
    return InstructSceneConfig(name="custom", split=SPLIT, data_dir=str(root), image_size=size,
                               scene_filter=str(root / "tokens.txt"))


def _with_size(jpeg: bytes, width: int, height: int) -> bytes:
    """The same JPEG with its frame header (SOF0) claiming ``width`` x ``height`` (PIL reads the size there)."""
    i = jpeg.index(b"\xff\xc0")  # SOF0: marker, length (2), precision (1), height (2), width (2)
    return jpeg[:i + 5] + struct.pack(">HH", height, width) + jpeg[i + 9:]


BAD_IMAGES = {
    "not an image": lambda jpeg: b"this is not a JPEG at all",
    "JPEG header only": lambda jpeg: jpeg[:200],
    "truncated JPEG": lambda jpeg: jpeg[:len(jpeg) // 2],
    "decompression bomb (PIL's limit)": lambda jpeg: _with_size(jpeg, 65000, 65000),
    "decompression bomb (8200 x 8200)": lambda jpeg: _with_size(jpeg, 8200, 8200),
    "EPS disguised as a JPEG": lambda jpeg: b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 64 36\n",
}


@pytest.mark.parametrize("size", [(64, 36), (32, 18)], ids=["stored as is", "resized"])
@pytest.mark.parametrize("name", list(BAD_IMAGES))
def test_builder_bad_image_names_file_and_scene(tmp_path, name, size):
    token, image = _one_scene_tree(tmp_path)
    image.write_bytes(BAD_IMAGES[name](image.read_bytes()))
    with pytest.raises(ValueError) as err:
        next(iter_examples(_config(tmp_path, size)))
    msg = str(err.value)
    assert str(image) in msg and token in msg, msg


def test_builder_does_not_store_a_truncated_jpeg(tmp_path):
    # Through datasets: the build fails (before any row is written) with our error as the cause.
    _, image = _one_scene_tree(tmp_path)
    image.write_bytes(image.read_bytes()[:-400])
    builder = InstructScene(config_name="custom", data_dir=str(tmp_path), cache_dir=str(tmp_path / "cache"),
                            split=SPLIT, scene_filter=str(tmp_path / "tokens.txt"), image_size=(64, 36))
    with pytest.raises(Exception) as err:
        builder.download_and_prepare()
    chain, exc = [], err.value
    while exc is not None:
        chain.append(exc)
        exc = exc.__cause__ or exc.__context__
    assert any(isinstance(e, ValueError) and str(image) in str(e) for e in chain), chain


def test_builder_good_images_still_pass_through(tmp_path):
    _, image = _one_scene_tree(tmp_path)
    _, ex = next(iter_examples(_config(tmp_path, (64, 36))))
    assert ex["future_images"][1]["bytes"] == image.read_bytes()  # frame 5 = future index 1, byte for byte
    assert Image.open(io.BytesIO(ex["future_images"][1]["bytes"])).size == (64, 36)

