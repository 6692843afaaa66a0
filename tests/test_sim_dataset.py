"""The InstructSceneSim builder: schema, splits, num_proc, streaming, determinism; Scene.to_examples."""

import json

import numpy as np
import pytest

from vega_hf.data.instructions import DEFAULT_INSTRUCTION, classify_trajectory
from vega_hf.data.schema import INSTRUCTION_SOURCES, example_features
from vega_hf.sim import SceneGeometry, SimConfig, generate_scene
from vega_hf.sim.dataset import InstructSceneSim, InstructSceneSimConfig

# two train scenes still give num_proc=2 two shards (one scene each) to compare with num_proc=1
SIZES = {"num_train_scenes": 2, "num_test_scenes": 1}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    b1 = InstructSceneSim(config_name="tiny", cache_dir=str(tmp_path_factory.mktemp("c1")), **SIZES)
    b1.download_and_prepare(num_proc=2)
    # b2 is only compared on its train split: no test scene to build (a scene's train rows do not depend on
    # how many test scenes a build has; test_num_proc_and_streaming_give_the_same_rows checks them all)
    b2 = InstructSceneSim(config_name="tiny", cache_dir=str(tmp_path_factory.mktemp("c2")),
                          **dict(SIZES, num_test_scenes=0))
    b2.download_and_prepare(num_proc=1)
    return b1, b2


def _row_key(r):
    return (r["token"], r["instruction"], np.asarray(r["poses"]).tobytes(), r["history_images"][0].tobytes(),
            r["future_images"][7].tobytes())


def test_features_splits_and_rows(built):
    ds = built[0].as_dataset()
    assert ds["train"].features == example_features() and ds["test"].features == example_features()
    train, test = ds["train"], ds["test"]
    assert {r for r in train["scene_id"]} == {f"sim-{s}" for s in range(2)}
    assert {r for r in test["scene_id"]} == {f"sim-{10_000_000 + s}" for s in range(1)}
    assert not set(train["token"]) & set(test["token"])
    row = train[0]
    assert len(row["history_images"]) == 4 and len(row["future_images"]) == 8
    assert row["history_images"][0].size == (64, 36)
    poses = np.asarray(row["poses"])
    assert poses.shape == (14, 3) and np.allclose(poses[3], 0.0)
    assert row["instruction_source"] in INSTRUCTION_SOURCES and row["instruction"]
    assert row["camera"]["image_size"] == [64, 36]
    geometry = SceneGeometry.from_json(row["geometry"])
    assert geometry.token == row["token"]
    assert np.allclose(geometry.routes[row["intent"]].reference_plan, poses[4:12], atol=2e-3)
    # labels are the annotator's, recomputed from the stored poses and ego velocity
    for r in train:
        labels = classify_trajectory(np.asarray(r["poses"]), velocity=r["ego_status"]["velocity"])
        assert labels.as_dict() == r["labels"]


def test_num_proc_and_streaming_give_the_same_rows(built):
    a = built[0].as_dataset("train")
    b = built[1].as_dataset("train")
    assert [_row_key(r) for r in a] == [_row_key(r) for r in b]
    streamed = list(built[0].as_streaming_dataset("train"))
    assert [r["token"] for r in streamed] == a["token"]
    assert [r["instruction"] for r in streamed] == a["instruction"]


def test_scene_examples_mixture_and_default_row():
    cfg = SimConfig(image_width=32, image_height=18, instruction_mix={"sim": 1.0})
    scene = generate_scene(4, cfg)
    rows = scene.to_examples(include_default=True)
    assert len(rows) == len(scene.intents) + 1
    assert [r["intent"] for r in rows[:-1]] == scene.intents
    assert all(r["instruction_source"] == "sim" for r in rows[:-1])
    last = rows[-1]
    assert last["instruction_source"] == "default" and last["instruction"] == DEFAULT_INSTRUCTION
    assert last["intent"] == scene.default_intent
    assert np.allclose(last["poses"][4:], scene.default_future)
    assert len({r["token"] for r in rows}) == len(rows)
    again = generate_scene(4, cfg).to_examples(include_default=True)
    assert [r["instruction"] for r in again] == [r["instruction"] for r in rows]
    json.loads(rows[0]["geometry"])
    rb = generate_scene(4, SimConfig(instruction_mix={"rule_based": 1.0})).to_examples(render=False)
    assert all(r["instruction_source"] == "rule_based" for r in rb) and rb[0]["history_images"] == []


def test_config_validation():
    with pytest.raises(ValueError, match="overlap"):
        InstructSceneSimConfig(name="x", num_train_scenes=10, test_seed_start=5)
    with pytest.raises(ValueError, match="image_width"):
        InstructSceneSimConfig(name="x", sim={"image_width": 2})


def test_build_writes_the_folder_with_a_dataset_card(tmp_path):
    import datasets

    from vega_hf.sim.dataset import build
    from vega_hf.utils.hub import check_card

    out = tmp_path / "sim"
    ds = build("tiny", str(out), cache_dir=str(tmp_path / "cache"), num_train_scenes=1, num_test_scenes=1)
    meta = check_card(out / "README.md", kind="dataset")
    assert meta["license"] == "apache-2.0" and meta["size_categories"] == ["n<1K"]
    assert meta["configs"] == [{"config_name": "tiny", "data_files": [{"split": "train", "path": "train/*.arrow"},
                                                                      {"split": "test", "path": "test/*.arrow"}]}]
    for split in ("train", "test"):  # the card's patterns name the files save_to_disk wrote
        assert list(out.glob(f"{split}/*.arrow"))
    assert f"train {len(ds['train']):,} rows" in (out / "README.md").read_text()
    assert datasets.load_from_disk(str(out))["test"]["token"] == ds["test"]["token"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left
    with pytest.raises(ValueError, match="output_dir must not exist or be empty"):
        build("tiny", str(out), cache_dir=str(tmp_path / "cache"), num_train_scenes=1, num_test_scenes=1)
