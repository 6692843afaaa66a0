"""The restricted unpickler: real OpenScene content loads, anything that would run code is refused first."""

import collections
import os
import pickle
import pickletools

import numpy as np
import pytest

from vega_hf.data.safe_pickle import UnsafePickleError, load_pickle_file, safe_loads

SENTINEL = "vega_hf_safe_pickle_sentinel"


class _Evil:
    """Unpickling this with the stock unpickler would create a file (i.e. run code)."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


class _Plain:
    pass


def _openscene_like():
    return [{
        "token": "0123456789abcdef", "timestamp": 1_623_000_000_000_000, "roadblock_ids": ["1", "2"],
        "ego2global_translation": np.array([664_000.123, 3_997_000.456, 0.1]), "ego2global_rotation": [1.0, 0, 0, 0],
        "ego_dynamic_state": [np.float64(3.0), 0.1, 0.0, 0.0], "driving_command": np.array([0, 1, 0, 0]),
        "traffic_lights": [(123, True)], "cams": {"CAM_F0": {"data_path": "log/CAM_F0/a.jpg",
                                                            "cam_intrinsic": np.eye(3, dtype=np.float32)}},
        "anns": {"gt_boxes": np.zeros((2, 7)), "gt_names": np.array(["vehicle", "pedestrian"]),
                 "instance_tokens": ["a", "b"]},
        "misc": ({1, 2}, frozenset({3}), b"bytes", bytearray(b"x"), complex(1, 2), np.int64(7), None, True,
                 collections.OrderedDict(a=1), np.array([1, 2]), np.float32(2.5)),  # no object arrays (refused)
    }]


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and \
            all(_equal(x, y) for x, y in zip(a.ravel().tolist(), b.ravel().tolist()))
    if isinstance(a, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_openscene_content_round_trips(protocol):
    obj = _openscene_like()
    assert _equal(safe_loads(pickle.dumps(obj, protocol=protocol)), obj)


def test_numpy1_module_names_are_accepted():
    # Pickles made under numpy 1.x name numpy.core.multiarray; rewrite the global to that spelling.
    data = pickle.dumps(np.arange(6.0).reshape(2, 3), protocol=2)
    old = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert old != data
    np.testing.assert_array_equal(safe_loads(old), np.arange(6.0).reshape(2, 3))


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_code_execution_is_refused_before_it_runs(tmp_path, protocol):
    target = tmp_path / SENTINEL
    data = pickle.dumps({"frames": [_Evil(str(target))]}, protocol=protocol)
    # The stock unpickler would run it (proves the payload is live) ...
    assert b"open" in data
    with pytest.raises(UnsafePickleError, match=r"builtins\.open|io\.open"):
        safe_loads(data)
    assert not target.exists()  # ... ours did not
    pickle.loads(data)["frames"][0].close()
    assert target.exists()


def test_os_system_is_named_and_not_run(tmp_path):
    target = tmp_path / SENTINEL
    payload = pickle.dumps(os.system)  # a global reference is enough to be refused
    with pytest.raises(UnsafePickleError, match=r"'(posix|os|nt)\.system'"):
        safe_loads(payload)
    crafted = b"cos\nsystem\n(V touch " + str(target).encode() + b"\ntR."
    pickletools.dis(crafted, out=open(os.devnull, "w"))  # it is a valid pickle
    with pytest.raises(UnsafePickleError, match=r"os\.system"):
        safe_loads(crafted)
    assert not target.exists()


def test_arbitrary_classes_are_refused_with_their_name():
    with pytest.raises(UnsafePickleError, match=r"test_navsim_safe_pickle\._Plain"):
        safe_loads(pickle.dumps([_Plain()]))
    with pytest.raises(UnsafePickleError, match=r"collections\.Counter"):
        safe_loads(pickle.dumps(collections.Counter("ab")))
    with pytest.raises(ValueError):  # UnsafePickleError is a ValueError
        safe_loads(pickle.dumps(np.random.default_rng(0)))


def test_codecs_other_than_latin1_refused():
    crafted = b"c_codecs\nencode\n(Vabc\nVrot13\ntR."
    with pytest.raises(UnsafePickleError, match="latin1"):
        safe_loads(crafted)


def test_garbage_and_missing_files(tmp_path):
    with pytest.raises(UnsafePickleError, match="could not unpickle"):
        safe_loads(b"not a pickle at all")
    with pytest.raises(ValueError, match="is not a file"):
        load_pickle_file(tmp_path / "missing.pkl")
    p = tmp_path / "ok.pkl"
    p.write_bytes(pickle.dumps([1, 2]))
    assert load_pickle_file(p) == [1, 2]


def test_a_stream_of_two_pickles_loads_one_at_a_time_and_the_collector_comes_back():
    import gc
    import io

    from vega_hf.data.safe_pickle import SafeUnpickler

    first, second = {"a": np.arange(3)}, [np.float32(1.5), "x"]
    stream = io.BytesIO(pickle.dumps(first, protocol=4) + pickle.dumps(second, protocol=2) + b"tail")
    assert _equal(SafeUnpickler(stream).load(), first)  # as pickle.load: the stream stops after the pickle
    assert _equal(SafeUnpickler(stream).load(), second) and stream.read() == b"tail"
    assert gc.isenabled()  # both passes run with the cyclic collector off; it is back on after a load ...
    with pytest.raises(UnsafePickleError):
        safe_loads(pickle.dumps([np.zeros(1), _Plain()]))
    assert gc.isenabled()  # ... and after a refusal
    gc.disable()
    try:
        safe_loads(pickle.dumps([1]))
        assert not gc.isenabled()  # a caller's choice is kept
    finally:
        gc.enable()


def test_cycles_and_shared_objects_keep_their_identity():
    loop = [np.arange(2)]
    loop.append(loop)
    shared = np.ones(2)
    for protocol in (2, 5):
        got = safe_loads(pickle.dumps({"loop": loop, "pair": (shared, shared)}, protocol=protocol))
        assert got["loop"][1] is got["loop"] and got["pair"][0] is got["pair"][1]
        np.testing.assert_array_equal(got["loop"][0], [0, 1])
