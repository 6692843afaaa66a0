"""The JSONL annotation format, crash-safe appends, merging, and the authors' release pickle format."""

import json
import pickle

import numpy as np
import pytest

from vega_hf.data.annotations import (
    AnnotationRecord, AnnotationWriter, annotated_tokens, iter_annotation_file, merge_records, read_annotations,
    read_release_annotations, token_seed,
)
from vega_hf.data.safe_pickle import UnsafePickleError

LABELS = {"speed": "accelerate", "turn": "left", "lane_change": "none"}


def _rec(token, **kw):
    return AnnotationRecord(token=token, **kw)


def test_record_round_trip_and_documented_keys(tmp_path):
    r = _rec("9c1b39dcbbf954cc", instructions={"rule_based": "Turn left and speed up.", "default": "Drive."},
             labels=LABELS, log_name="log", annotator={"name": "rule_based", "version": "1"},
             extra={"m": np.float64(1.5), "a": np.arange(2)})
    line = r.to_json()
    d = json.loads(line)
    assert list(d) == ["v", "token", "log_name", "instructions", "labels", "annotator", "prompt_version", "model_id",
                       "extra"]
    assert d["v"] == 1 and d["extra"] == {"m": 1.5, "a": [0, 1]} and "\n" not in line
    back = AnnotationRecord.from_dict(d)
    assert back.instructions == r.instructions and back.labels == LABELS and back.log_name == "log"


def test_validation_errors_name_the_field():
    with pytest.raises(ValueError, match="token"):
        _rec("")
    with pytest.raises(ValueError, match="instruction source must be one of"):
        _rec("t", instructions={"llm": "x"})
    with pytest.raises(ValueError, match=r"labels\['turn'\]"):
        _rec("t", labels={**LABELS, "turn": "around"})
    with pytest.raises(ValueError, match="format version"):
        AnnotationRecord.from_dict({"v": 2, "token": "t"})


def test_writer_appends_whole_lines_and_repairs_a_torn_tail(tmp_path, caplog):
    path = tmp_path / "sub" / "a.jsonl"
    with AnnotationWriter(path) as w:
        w.write_many([_rec("a", instructions={"vlm": "x"}), _rec("b", instructions={"vlm": "ü ✓"})])
    assert annotated_tokens(path) == ["a", "b"]
    with open(path, "ab") as f:  # a crash in the middle of writing "c"
        f.write(b'{"v":1,"token":"c","instructions":{"vl')
    with caplog.at_level("WARNING"):
        assert annotated_tokens(path) == ["a", "b"]  # the torn line is not a committed record
    assert "unterminated" in caplog.text
    with AnnotationWriter(path) as w:
        w.write(_rec("c", instructions={"vlm": "y"}))
    assert annotated_tokens(path) == ["a", "b", "c"]
    assert path.read_bytes().count(b"\n") == 3 and b'"vl{' not in path.read_bytes()
    # A complete but malformed line is an error naming file:line.
    with open(path, "ab") as f:
        f.write(b"{not json}\n")
    with pytest.raises(ValueError, match=r"a\.jsonl:4"):
        list(iter_annotation_file(path))
    assert annotated_tokens(tmp_path / "missing.jsonl") == []


def test_files_merge_per_token_and_source(tmp_path):
    a, b = tmp_path / "rb.jsonl", tmp_path / "vlm.jsonl"
    with AnnotationWriter(a) as w:
        w.write_many([_rec("t1", instructions={"rule_based": "Go.", "default": "D."}, labels=LABELS),
                      _rec("t2", instructions={"rule_based": "Stop."})])
    with AnnotationWriter(b) as w:
        w.write_many([_rec("t1", instructions={"vlm": "Follow the bus."}, model_id="qwen", prompt_version="vlm_v1")])
    merged = read_annotations([a, b])
    assert merged["t1"].instructions == {"rule_based": "Go.", "default": "D.", "vlm": "Follow the bus."}
    assert merged["t1"].labels == LABELS and merged["t1"].model_id == "qwen"
    assert merged["t2"].instructions == {"rule_based": "Stop."}
    with pytest.raises(ValueError, match="different tokens"):
        merge_records(merged["t1"], merged["t2"])


def test_release_format_through_the_safe_unpickler(tmp_path):
    release = {"tok1": {"frame_paths": ["a.jpg", "b.jpg"], "trajectory": np.ones((8, 3)),
                        "texts": ["Turn right at the light.", "Go right."]},
               "tok2": {"frame_paths": [], "trajectory": [[0.0, 0.0, 0.0]], "texts": "Slow down."}}
    path = tmp_path / "release.pkl"
    path.write_bytes(pickle.dumps(release, protocol=4))
    recs = read_release_annotations(path)
    assert recs["tok1"].instructions == {"vlm": "Turn right at the light."}
    assert recs["tok1"].extra["texts"] == ["Turn right at the light.", "Go right."]
    assert recs["tok1"].extra["trajectory"] == np.ones((8, 3)).tolist()
    assert recs["tok2"].instructions == {"vlm": "Slow down."}
    assert read_annotations(path)["tok1"].annotator["name"] == "vega_release"

    class Payload:
        def __reduce__(self):
            return (print, ("pwned",))

    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps({"tok": {"texts": [Payload()]}}))
    with pytest.raises(UnsafePickleError, match=r"builtins\.print"):
        read_release_annotations(bad)
    worse = tmp_path / "list.pkl"
    worse.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match="must be a dict"):
        read_release_annotations(worse)


def test_token_seed_is_stable():
    assert token_seed("abc", 0) == token_seed("abc", 0) != token_seed("abc", 1)
    assert 0 <= token_seed("abc") < 2 ** 63
    # Pinned: changing the seed derivation silently changes every released instruction.
    assert token_seed("9c1b39dcbbf954cc", 0) == 4560721218866353355
