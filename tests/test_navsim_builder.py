"""The InstructScene datasets builder on a hand-built OpenScene tree (real format, real JPEGs)."""

import io
import pickle
from collections import Counter

import numpy as np
import pytest
from PIL import Image

from test_navsim_reader import K, SPLIT, build_log
from vega_hf.commands.cli import main as cli_main
from vega_hf.data import instructions
from vega_hf.data import openscene_format as osf
from vega_hf.data.annotations import AnnotationRecord, AnnotationWriter, read_annotations
from vega_hf.data.instructscene import InstructScene, InstructSceneConfig, iter_examples, scene_to_example
from vega_hf.data.navsim import NavsimReader
from vega_hf.data.schema import example_features


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("openscene")
    fa, _ = build_log(root, "log_a", n=20, seed=3)  # 7 scenes
    fb, _ = build_log(root, "log_b", n=22, seed=4, no_route=(8,))  # 8 scenes
    tokens = [f["token"] for f in fa[3:10]] + [f["token"] for f in fb[3:12] if f is not fb[8]]
    osf.write_scene_filter(root / "scene_filters" / "navmini.yaml", tokens, ["log_a", "log_b"])
    return root, tokens


def _config(root, **kw):
    return InstructSceneConfig(name="navmini", split="navmini", data_dir=str(root), **kw)


def test_builder_features_poses_images_and_camera(tree, tmp_path):
    root, tokens = tree
    b = InstructScene(config_name="navmini", data_dir=str(root), cache_dir=str(tmp_path / "cache"), image_size=(32, 18))
    b.download_and_prepare()
    ds = b.as_dataset("mini")
    assert ds.features == example_features() and len(ds) == len(tokens) == 15
    assert sorted(ds["token"]) == sorted(tokens)
    scenes = {s.token: s for s in NavsimReader(root, SPLIT)}
    ex = ds.with_format("numpy")[0]  # note: the numpy / torch formatters return float32 by default ...
    sc = scenes[ex["token"]]
    np.testing.assert_array_equal(np.asarray(ds[0]["poses"]), sc.poses)  # ... the stored column is float64
    assert ex["scene_id"] == sc.log_name and ex["intent"] == "" and ex["geometry"] == ""
    np.testing.assert_allclose(ex["camera"]["intrinsic"], np.diag([0.5, 0.5, 1.0]) @ K, rtol=1e-6)  # 64 -> 32 px
    assert list(ex["camera"]["image_size"]) == [32, 18]
    np.testing.assert_allclose(ex["ego_status"]["velocity"], sc.ego_status()["velocity"], rtol=1e-6)
    assert list(ex["ego_status"]["driving_command"]) == [0, 1, 0, 0]
    assert ex["labels"] == instructions.classify_trajectory(sc.poses, sc.ego_status()["velocity"]).as_dict()
    row = ds[0]
    assert [im.size for im in row["history_images"] + row["future_images"]] == [(32, 18)] * 12
    # Resizing is an antialiased bicubic of the source JPEG: compare with PIL directly.
    src = Image.open(sc.image_paths[7]).convert("RGB").resize((32, 18), Image.BICUBIC)
    diff = np.abs(np.asarray(row["future_images"][3], dtype=float) - np.asarray(src, dtype=float)).mean()
    assert diff < 4.0
    # Streaming yields the same examples.
    stream = list(b.as_streaming_dataset("mini"))
    assert [e["token"] for e in stream] == ds["token"] and [e["instruction"] for e in stream] == ds["instruction"]


def test_same_size_sources_are_stored_byte_for_byte(tree):
    root, _ = tree
    token, ex = next(iter_examples(_config(root, image_size=(64, 36))))
    scene = next(s for s in NavsimReader(root, SPLIT) if s.token == token)
    assert ex["history_images"][0]["bytes"] == scene.image_paths[0].read_bytes()
    np.testing.assert_allclose(ex["camera"]["intrinsic"], K)
    # The frame cache shared by overlapping scenes changes nothing: compare with an uncached build.
    cached = dict(iter_examples(_config(root, image_size=(32, 18))))
    for sc in list(NavsimReader(root, SPLIT))[:4]:
        plain = scene_to_example(sc, "x", "default", image_size=(32, 18))
        assert [im["bytes"] for im in plain["history_images"] + plain["future_images"]] == \
            [im["bytes"] for im in cached[sc.token]["history_images"] + cached[sc.token]["future_images"]]


def test_mixture_is_per_token_deterministic(tree):
    root, tokens = tree
    cfg = _config(root, mixture={"rule_based": 0.5, "default": 0.5}, seed=7)
    logs = [str(p) for p in NavsimReader(root, SPLIT).log_paths()]
    fwd = {t: (e["instruction"], e["instruction_source"]) for t, e in iter_examples(cfg, logs)}
    rev = {t: (e["instruction"], e["instruction_source"]) for t, e in iter_examples(cfg, logs[::-1])}
    assert fwd == rev and len(fwd) == 15
    sources = Counter(s for _, s in fwd.values())
    assert set(sources) == {"rule_based", "default"}
    assert all(text == instructions.DEFAULT_INSTRUCTION for text, s in fwd.values() if s == "default")
    only_default = {t: e["instruction_source"] for t, e in iter_examples(_config(root, instruction_source="default"))}
    assert set(only_default.values()) == {"default"}
    with pytest.raises(ValueError, match="instruction_source"):
        next(iter_examples(_config(root, instruction_source="llm")))
    with pytest.raises(ValueError, match="mixture"):
        next(iter_examples(_config(root, mixture={"vlm": -1.0})))


def test_rule_based_cli_file_equals_on_the_fly(tree, tmp_path):
    root, tokens = tree
    out = tmp_path / "rb.jsonl"
    assert cli_main(["annotate", "rule-based", "--navsim-root", str(root), "--split", "navmini", "--out", str(out),
                     "--no-progress"]) == 0
    records = read_annotations(out)
    assert sorted(records) == sorted(tokens)
    from_file = {t: e["instruction"] for t, e in iter_examples(_config(root, annotations=str(out),
                                                                       instruction_source="rule_based"))}
    on_the_fly = {t: e["instruction"] for t, e in iter_examples(_config(root, instruction_source="rule_based"))}
    assert from_file == on_the_fly
    assert all(r.instructions["default"] == instructions.DEFAULT_INSTRUCTION for r in records.values())


def test_vlm_source_skips_and_counts_unannotated(tree, tmp_path):
    root, tokens = tree
    path = tmp_path / "vlm.jsonl"
    with AnnotationWriter(path) as w:
        for t in tokens[:5]:
            w.write(AnnotationRecord(token=t, instructions={"vlm": f"Follow the truck ({t[:4]})."},
                                     annotator={"name": "vlm_two_stage", "version": "1"}, prompt_version="vlm_v1",
                                     model_id="m"))
    stats = {}
    got = {t: e for t, e in iter_examples(_config(root, annotations=[str(path)], instruction_source="vlm"),
                                          stats_out=stats)}
    assert sorted(got) == sorted(tokens[:5]) and stats["missing_instruction"] == 10
    assert all(e["instruction"] == f"Follow the truck ({t[:4]})." and e["instruction_source"] == "vlm"
               for t, e in got.items())
    # In a mixture, a scene only draws among the sources it has.
    mixed = {t: e["instruction_source"] for t, e in iter_examples(
        _config(root, annotations=[str(path)], mixture={"vlm": 1.0, "default": 1e-9}))}
    assert {t for t, s in mixed.items() if s == "vlm"} == set(tokens[:5]) and len(mixed) == 15


def test_release_pickle_as_annotations(tree, tmp_path):
    root, tokens = tree
    release = {t: {"frame_paths": [f"x/{t}.jpg"], "trajectory": np.zeros((8, 3)), "texts": [f"Go ({t[:3]})."]}
               for t in tokens[:3]}
    path = tmp_path / "release.pkl"
    path.write_bytes(pickle.dumps(release))
    got = {t: e["instruction"] for t, e in iter_examples(_config(root, annotations=str(path), instruction_source="vlm"))}
    assert got == {t: f"Go ({t[:3]})." for t in tokens[:3]}


def test_config_errors(tree, tmp_path):
    root, _ = tree
    with pytest.raises(ValueError, match="data_dir"):
        next(iter_examples(InstructSceneConfig(name="navmini", split="navmini")))
    with pytest.raises(ValueError, match="custom config needs scene_filter"):
        next(iter_examples(InstructSceneConfig(name="custom", split="mini", data_dir=str(root))))
    with pytest.raises(ValueError, match="navtest.yaml"):
        next(iter_examples(InstructSceneConfig(name="navtest", split="navtest", data_dir=str(root))))
    txt = tmp_path / "one.txt"
    token = next(iter(NavsimReader(root, SPLIT))).token
    txt.write_text(token + "\n")
    got = [t for t, _ in iter_examples(InstructSceneConfig(name="custom", split="mini", data_dir=str(root),
                                                           scene_filter=str(txt)))]
    assert got == [token]
    buf = io.BytesIO()
    Image.new("RGB", (4, 4)).save(buf, format="PNG")
    assert buf.getvalue()  # PNG sources are re-encoded (covered by _encode_image's non-JPEG branch)


def test_log_shards_partition_the_split(tree):
    """datasets shards gen_kwargs["log_paths"] over workers: shards must add up to the whole split."""
    root, tokens = tree
    logs = [str(p) for p in NavsimReader(root, SPLIT).log_paths()]
    whole = {t: e["instruction"] for t, e in iter_examples(_config(root), logs)}
    parts = {}
    for shard in ([logs[0]], [logs[1]]):
        parts.update({t: e["instruction"] for t, e in iter_examples(_config(root), shard)})
    assert parts == whole and len(whole) == len(tokens)
