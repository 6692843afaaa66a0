"""Exported OpenScene trees: the reader and builder recover the examples they were written from."""

import io

import numpy as np
import pytest
from PIL import Image

from vega_hf.data import instructions
from vega_hf.data.instructscene import InstructScene, InstructSceneConfig, iter_examples
from vega_hf.data.navsim import NavsimReader
from vega_hf.data.navsim_export import export_examples
from vega_hf.data.navsim_filters import load_scene_filter
from vega_hf.data.safe_pickle import load_pickle_file
from vega_hf.utils.poses import deltas_to_poses

EXACT_FIELDS = ("token", "instruction", "instruction_source", "labels")
OPENSCENE_KEYS = {"token", "frame_idx", "timestamp", "log_name", "log_token", "scene_name", "scene_token",
                  "map_location", "roadblock_ids", "vehicle_name", "can_bus", "lidar_path", "lidar2ego_translation",
                  "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation", "ego_dynamic_state",
                  "traffic_lights", "driving_command", "cams", "sample_prev", "sample_next", "ego2global",
                  "lidar2ego", "lidar2global", "anns"}


def _image(rng, size):
    coarse = rng.integers(0, 255, size=(3, 5, 3), dtype=np.uint8)
    return Image.fromarray(coarse).resize(size, Image.BILINEAR)


def hand_example(i, size=(64, 36)):
    """A schema example as a sim would produce it (images as PIL), with a curved, speeding-up future."""
    rng = np.random.default_rng(i)
    deltas = np.zeros((13, 3))
    deltas[:, 0] = 3.0 + 0.25 * np.arange(13) + rng.uniform(0, 1)
    deltas[3:, 2] = rng.uniform(-0.08, 0.08)
    fwd = deltas_to_poses(deltas[3:])  # 10 future poses from t0
    back = -deltas_to_poses(deltas[:3])[::-1]  # 3 history poses behind t0 on a straight line
    poses = np.concatenate([back, np.zeros((1, 3)), fwd])
    vel = np.array([deltas[2, 0] / 0.5, 0.0])
    labels = instructions.classify_trajectory(poses[: 4 + instructions.PLAN_POSES], vel).as_dict()
    k = np.array([[size[0] * 0.8, 0, size[0] / 2], [0, size[0] * 0.8, size[1] / 2], [0, 0, 1.0]], np.float32)
    r = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)
    return {
        "token": f"{i:016x}", "scene_id": f"sim-{i}", "history_images": [_image(rng, size) for _ in range(4)],
        "future_images": [_image(rng, size) for _ in range(8)], "poses": poses,
        "instruction": instructions.render_instruction(labels, i), "instruction_source": "rule_based",
        "labels": labels, "intent": "accelerate",
        "ego_status": {"velocity": vel.astype(np.float32).tolist(), "acceleration": [0.5, 0.0],
                       "driving_command": [0, 1, 0, 0]},
        "camera": {"intrinsic": k, "sensor2ego_rotation": r, "sensor2ego_translation": [1.7, 0.0, 1.55],
                   "image_size": list(size)},
        "geometry": "",
    }


def _pixels(img):
    if isinstance(img, dict):
        img = Image.open(io.BytesIO(img["bytes"]))
    return np.asarray(img.convert("RGB"), dtype=np.float64)


def compare_examples(navsim_ex: dict, sim_ex: dict, image_tol: float = 3.0) -> list[str]:
    """Fields where an example built from an exported tree differs from the sim's (empty = all match).

    Exact: token, instruction and its source, labels. Poses to 1e-6 m / rad. Ego status, camera to float32
    round-off. Images: mean absolute difference per pixel below ``image_tol`` grey levels (JPEG storage).
    ``scene_id`` maps to the log name ``<scene_id>_<index>``; ``intent`` / ``geometry`` are "" for NAVSIM.
    """
    bad = [f for f in EXACT_FIELDS if navsim_ex[f] != sim_ex[f]]
    if not np.allclose(np.asarray(navsim_ex["poses"]), np.asarray(sim_ex["poses"]), atol=1e-6, rtol=0):
        bad.append("poses")
    if not navsim_ex["scene_id"].startswith(sim_ex["scene_id"] + "_"):
        bad.append("scene_id")
    for key in ("velocity", "acceleration", "driving_command"):
        if not np.allclose(navsim_ex["ego_status"][key], sim_ex["ego_status"][key], atol=1e-5):
            bad.append(f"ego_status.{key}")
    for key in ("intrinsic", "sensor2ego_rotation", "sensor2ego_translation", "image_size"):
        if not np.allclose(np.asarray(navsim_ex["camera"][key], float), np.asarray(sim_ex["camera"][key], float),
                           atol=1e-5):
            bad.append(f"camera.{key}")
    for key in ("history_images", "future_images"):
        a, b = navsim_ex[key], sim_ex[key]
        if len(a) != len(b) or any(np.abs(_pixels(x) - _pixels(y)).mean() > image_tol for x, y in zip(a, b)):
            bad.append(key)
    if navsim_ex["intent"] != "" or navsim_ex["geometry"] != "":
        bad.append("intent/geometry")
    return bad


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    examples = [hand_example(i) for i in range(5)]
    info = export_examples(out, examples, split="navmini")
    return out, examples, info


def test_tree_has_the_openscene_layout_and_keys(exported):
    out, examples, info = exported
    logs = sorted((out / "navsim_logs" / "mini").glob("*.pkl"))
    assert [p.stem for p in logs] == sorted(info["log_names"])
    frames = load_pickle_file(logs[0])  # the safe unpickler reads what we write
    assert len(frames) == 14 and set(frames[3]) == OPENSCENE_KEYS
    assert frames[3]["token"] in info["tokens"] and len(frames[3]["token"]) == 16
    assert set(frames[3]["cams"]) == {"CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0"}
    rel = frames[3]["cams"]["CAM_F0"]["data_path"]
    assert rel == f"{logs[0].stem}/CAM_F0/{frames[3]['token']}.jpg"
    assert Image.open(out / "sensor_blobs" / "mini" / rel).format == "JPEG"
    assert frames[4]["sample_prev"] == frames[3]["token"] and frames[0]["sample_prev"] is None
    sf = load_scene_filter(info["scene_filter"])
    assert sf.tokens == info["tokens"] and sf.log_names == info["log_names"]


def test_reader_recovers_poses_tokens_and_frame_paths(exported):
    out, examples, info = exported
    scenes = {s.token: s for s in NavsimReader(out, "mini", info["scene_filter"])}
    assert sorted(scenes) == sorted(info["tokens"])
    for ex, log in zip(examples, info["log_names"]):
        sc = scenes[ex["token"]]
        assert sc.log_name == log
        np.testing.assert_allclose(sc.poses, ex["poses"], atol=1e-6, rtol=0)  # through a ~4e6 m global offset
        blobs = out / "sensor_blobs" / "mini"
        expected = [(blobs / log / "CAM_F0" / f"{f['token']}.jpg").resolve() for f in sc.frames[:12]]
        assert sc.image_paths[:12] == expected and sc.image_paths[12:] == [None, None]


def test_builder_matches_the_source_examples_field_by_field(exported, tmp_path):
    out, examples, info = exported
    cfg = InstructSceneConfig(name="navmini", split="navmini", data_dir=str(out), image_size=(64, 36),
                              annotations=str(info["annotations"]), instruction_source="annotation")
    built = dict(iter_examples(cfg))
    assert sorted(built) == sorted(info["tokens"])
    for ex in examples:
        assert compare_examples(built[ex["token"]], ex) == []
    # The check can fail: a perturbed example is caught field by field.
    wrong = dict(examples[0], poses=np.asarray(examples[0]["poses"]) + 1e-4, instruction="Stop.")
    assert compare_examples(built[wrong["token"]], wrong) == ["instruction", "poses"]
    # Through datasets (Arrow round trip) the examples still match.
    b = InstructScene(config_name="navmini", data_dir=str(out), cache_dir=str(tmp_path / "c"), image_size=(64, 36),
                      annotations=str(info["annotations"]), instruction_source="annotation")
    b.download_and_prepare()
    ds = b.as_dataset("mini")
    by_token = {row["token"]: row for row in ds}
    for ex in examples:
        assert compare_examples(by_token[ex["token"]], ex) == []


def test_sim_export_matches_the_sim_builder(tmp_path):
    """Acceptance 1: export the sim builder's scenes; reader and builder give its examples back."""
    from vega_hf.commands.cli import main
    from vega_hf.sim.dataset import InstructSceneSim

    # one scene: its rows (one per feasible intent, each its own log) are what is compared field by field
    sim = InstructSceneSim(config_name="tiny", cache_dir=str(tmp_path / "sim"), num_train_scenes=0, num_test_scenes=1)
    sim.download_and_prepare()
    sim_rows = {row["token"]: row for row in sim.as_dataset("test")}
    assert len(sim_rows) >= 2  # several logs in the tree
    out = tmp_path / "tree"
    assert main(["sim", "export-navsim", "--out", str(out), "--sim-config", "tiny", "--num-scenes", "1"]) == 0
    # The reader: the sim's own poses, tokens and frame paths (all 14 frames rendered).
    scenes = {s.token: s for s in NavsimReader(out, "test", out / "scene_filters" / "navtest.yaml",
                                               camera_frames=range(14))}
    assert sorted(scenes) == sorted(sim_rows)
    for token, sc in scenes.items():
        np.testing.assert_allclose(sc.poses, np.asarray(sim_rows[token]["poses"]), atol=1e-6, rtol=0)
        assert all(p.parent.name == "CAM_F0" and p.parent.parent.name == sc.log_name for p in sc.image_paths)
    # The builder, through datasets, field by field.
    b = InstructScene(config_name="navtest", data_dir=str(out), cache_dir=str(tmp_path / "c"), image_size=(64, 36),
                      annotations=str(out / "annotations" / "navtest.jsonl"), instruction_source="annotation")
    b.download_and_prepare()
    built = {row["token"]: row for row in b.as_dataset("test")}
    assert sorted(built) == sorted(sim_rows)
    for token, row in built.items():
        assert compare_examples(row, sim_rows[token]) == [], token


def test_export_command_errors(tmp_path):
    from vega_hf.commands.cli import main

    assert main(["sim", "export-navsim", "--out", str(tmp_path), "--num-scenes", "0"]) == 2
    assert main(["sim", "export-navsim", "--out", str(tmp_path), "--sim-config", "huge"]) == 2
    with pytest.raises(ValueError, match="NAVSIM split with a scene filter"):
        export_examples(tmp_path, [], split="test")
