"""The NAVSIM log reader on hand-built OpenScene-format trees (real key set, real JPEG files)."""

import math
import os

import numpy as np
import pytest

from vega_hf.data import openscene_format as osf
from vega_hf.data.navsim import (
    NavsimReader, camera_calibration, quaternion_matrix, quaternion_yaw, resolve_sensor_path, split_paths,
)
from vega_hf.data.navsim_filters import SceneFilter, load_scene_filter
from vega_hf.utils.poses import local_to_global

SPLIT = "mini"
K = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])
S2L_R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera (z forward) -> x forward
S2L_T = np.array([0.1, 0.0, 0.2])
L2E_T = (1.5, 0.0, 1.8)


def smooth_global_poses(n, seed=0, origin=(664_123.456, 3_997_789.012, 2.3)):
    """(n, 3) global poses of a car driving a gentle curve at ~8 m/s, far from the map origin."""
    rng = np.random.default_rng(seed)
    yaw_rate = rng.uniform(-0.1, 0.1)
    t = np.arange(n) * 0.5
    heading = yaw_rate * t
    speed = 8.0 + 0.5 * np.sin(t)
    x = np.cumsum(np.r_[0.0, speed[1:] * 0.5 * np.cos(heading[:-1])])
    y = np.cumsum(np.r_[0.0, speed[1:] * 0.5 * np.sin(heading[:-1])])
    return local_to_global(np.stack([x, y, heading], -1), np.asarray(origin, dtype=np.float64))


def smooth_image(rng, size):
    """A random but smooth RGB image (JPEG keeps it to a few grey levels), PIL, ``size`` = (width, height)."""
    from PIL import Image

    coarse = rng.integers(0, 255, size=(3, 4, 3), dtype=np.uint8)
    return Image.fromarray(coarse).resize(size, Image.BILINEAR)


def build_log(root, log_name, n=20, *, seed=0, split=SPLIT, poses=None, timestamps=None, no_route=(),
              image_size=(64, 36), data_paths=None, write_images=True):
    """Write one log of ``n`` frames (+ CAM_F0 JPEGs); returns (frames, global poses)."""
    poses = smooth_global_poses(n, seed) if poses is None else poses
    stamps = (1_620_000_000_000_000 + np.arange(n) * 500_000) if timestamps is None else timestamps
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        token = osf.hex_token(log_name, i)
        rel = data_paths[i] if data_paths is not None else f"{log_name}/CAM_F0/{token}.jpg"
        cams = {c: osf.make_camera(rel if c == "CAM_F0" else f"{log_name}/{c}/{token}.jpg", K, S2L_R, S2L_T)
                for c in osf.CAMERAS}
        frames.append(osf.make_frame(
            token=token, timestamp_us=int(stamps[i]), log_name=log_name, pose=poses[i], cams=cams, frame_idx=i,
            velocity=(8.0, 0.1 * i), acceleration=(0.5, -0.1), driving_command=(0, 1, 0, 0),
            roadblock_ids=() if i in no_route else ("r1", "r2"), lidar2ego_translation=L2E_T))
        if write_images and data_paths is None:
            osf.write_jpeg(root, split, rel, smooth_image(rng, image_size))
    osf.write_log(root, split, log_name, osf.link_frames(frames))
    return frames, poses


def navsim_reference_tokens(frames, num_history=4, num_future=10, stride=1, has_route=True, tokens=None):
    """NAVSIM's filter_scenes semantics, restated: windows at range(0, len, stride), drop short / no-route."""
    out, n = [], num_history + num_future
    for i in range(0, len(frames), stride):
        window = frames[i:i + n]
        if len(window) < n or (has_route and not window[num_history - 1]["roadblock_ids"]):
            continue
        tok = window[num_history - 1]["token"]
        if tokens is None or tok in tokens:
            out.append(tok)
    return out


def test_slicing_matches_navsim(tmp_path):
    frames, _ = build_log(tmp_path, "log_a", n=23, no_route=(5, 9))
    reader = NavsimReader(tmp_path, SPLIT)
    scenes = list(reader)
    assert [s.token for s in scenes] == navsim_reference_tokens(frames)
    assert [s.token for s in scenes] == [frames[i]["token"] for i in range(3, 13) if i not in (5, 9)]
    st = reader.stats
    assert (st.logs, st.frames, st.windows, st.too_short, st.no_route, st.kept) == (1, 23, 23, 13, 2, 8)
    # Each scene's 14 frames are the log's frames start..start+13, and its paths are those frames' CAM_F0 files.
    for s in scenes:
        i = next(k for k, f in enumerate(frames) if f["token"] == s.token) - 3
        assert [f["token"] for f in s.frames] == [f["token"] for f in frames[i:i + 14]]
        for j in range(12):
            rel = frames[i + j]["cams"]["CAM_F0"]["data_path"]
            assert s.image_paths[j] == (tmp_path / "sensor_blobs" / SPLIT / rel).resolve()


def test_poses_in_current_ego_frame_float64(tmp_path):
    local = np.zeros((14, 3))
    local[:, 0] = np.arange(-3, 11) * 4.0
    local[:, 1] = 0.02 * np.arange(-3, 11) ** 2
    local[:, 2] = np.arctan2(0.04 * np.arange(-3, 11), 4.0)
    local[3] = 0.0
    origin = np.array([664_123.456789, 3_997_789.012345, -3.0])
    poses = local_to_global(local, origin)
    build_log(tmp_path, "log_p", n=14, poses=poses)
    (scene,) = list(NavsimReader(tmp_path, SPLIT))
    assert scene.poses.dtype == np.float64 and scene.poses.shape == (14, 3)
    np.testing.assert_allclose(scene.poses[:, :2], local[:, :2], atol=1e-6)
    np.testing.assert_allclose(scene.poses[:, 2], local[:, 2], atol=1e-9)
    assert np.all(scene.poses[3] == 0.0)
    # A hand-computed case: heading pi/2 at (100, 200); 10 m further along +y is 10 m ahead.
    hand = np.array([[100.0, 200.0, math.pi / 2]] * 14)
    hand[4] = (100.0, 210.0, math.pi / 2)
    build_log(tmp_path, "log_q", n=14, poses=hand)
    sc = next(s for s in NavsimReader(tmp_path, SPLIT) if s.log_name == "log_q")
    np.testing.assert_allclose(sc.poses[4], [10.0, 0.0, 0.0], atol=1e-12)


def test_quaternion_yaw_is_pyquaternion_convention():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        r = quaternion_matrix(q)
        # pyquaternion: R = Rx(roll) Ry(pitch) Rz(yaw) -> first row = [cp cy, -cp sy, sp] -> yaw = atan2(-R01, R00)
        assert quaternion_yaw(q) == pytest.approx(math.atan2(-r[0, 1], r[0, 0]), abs=1e-12)
    assert quaternion_yaw(osf.yaw_quaternion(2.0)) == pytest.approx(2.0, abs=1e-15)
    with pytest.raises(ValueError, match="non-zero quaternion"):
        quaternion_yaw([0, 0, 0, 0])


def test_timestamp_gaps_are_skipped_and_counted(tmp_path, caplog):
    stamps = 1_620_000_000_000_000 + np.arange(24) * 500_000
    stamps[12:] += 600_000  # a 1.1 s hole between frames 11 and 12
    frames, _ = build_log(tmp_path, "log_g", n=24, timestamps=stamps)
    reader = NavsimReader(tmp_path, SPLIT)
    with caplog.at_level("WARNING"):
        kept = [s.token for s in reader]
    # The complete windows start at s = 0..10 and each holds frames 11 and 12 (s <= 11 and s + 13 >= 12).
    assert kept == [] and reader.stats.timestamp_gap == 11 and reader.stats.kept == 0
    assert "timestamp_gap=11" in caplog.text
    stamps2 = 1_620_000_000_000_000 + np.arange(20) * 500_000
    stamps2[16:] += 60_000  # 0.56 s between frames 15 and 16: just over the 0.55 s limit
    frames, _ = build_log(tmp_path, "log_h", n=20, timestamps=stamps2)
    reader = NavsimReader(tmp_path, SPLIT, scene_filter=SceneFilter(log_names=["log_h"]))
    kept = [s.token for s in reader]
    # Windows s = 0..6; those with s + 13 >= 16 (s = 3..6) hold the gap.
    assert kept == [frames[i]["token"] for i in (3, 4, 5)] and reader.stats.timestamp_gap == 4


def test_missing_cam_files_are_skipped_and_counted(tmp_path):
    frames, _ = build_log(tmp_path, "log_m", n=20)
    os.remove(tmp_path / "sensor_blobs" / SPLIT / frames[5]["cams"]["CAM_F0"]["data_path"])
    reader = NavsimReader(tmp_path, SPLIT)
    kept = [s.token for s in reader]
    # Windows s = 0..6 exist; frame 5 is one of the needed frames 0..11 of windows s = 0..5.
    assert kept == [frames[9]["token"]] and reader.stats.missing_camera == 6
    # A reader that needs only the 4 history frames loses only windows s = 2..5.
    reader = NavsimReader(tmp_path, SPLIT, camera_frames=range(4))
    assert [s.token for s in reader] == [frames[i]["token"] for i in (3, 4, 9)]
    assert reader.stats.missing_camera == 4
    # An entry without a data_path counts the same way.
    del frames[15]["cams"]["CAM_F0"]["data_path"]
    osf.write_log(tmp_path, SPLIT, "log_m", frames)
    reader = NavsimReader(tmp_path, SPLIT)
    assert [s.token for s in reader] == [] and reader.stats.missing_camera == 7


def test_paths_outside_sensor_blobs_are_refused(tmp_path):
    build_log(tmp_path, "log_ok", n=14)
    blobs = tmp_path / "sensor_blobs" / SPLIT
    for bad in ("../../etc/passwd", "/etc/passwd", "log_ok/../../../x.jpg", "", None):
        with pytest.raises(ValueError, match="data_path"):
            resolve_sensor_path(blobs, bad)
    # In a log: the scan stops with a clear error instead of reading the file.
    paths = ["../../etc/passwd"] + [f"log_bad/CAM_F0/{i}.jpg" for i in range(1, 14)]
    build_log(tmp_path, "log_bad", n=14, data_paths=paths, write_images=False)
    with pytest.raises(ValueError, match=r"'\.\./\.\./etc/passwd' resolves to .* outside the sensor folder"):
        list(NavsimReader(tmp_path, SPLIT, scene_filter=SceneFilter(log_names=["log_bad"])))
    # A symlink inside the blobs folder that points outside it is refused too.
    outside = tmp_path / "outside.jpg"
    outside.write_bytes(b"x")
    (blobs / "log_ok" / "link.jpg").symlink_to(outside)
    with pytest.raises(ValueError, match="outside the sensor folder"):
        resolve_sensor_path(blobs, "log_ok/link.jpg")
    assert resolve_sensor_path(blobs, "log_ok/CAM_F0/a.jpg") == (blobs / "log_ok/CAM_F0/a.jpg").resolve()


def test_scene_filter_yaml_and_token_files(tmp_path):
    fa, _ = build_log(tmp_path, "log_a", n=20, seed=1)
    fb, _ = build_log(tmp_path, "log_b", n=30, seed=2)
    wanted = [fa[4]["token"], fb[3]["token"], fb[10]["token"], "1234567890123456"]  # last: not in any log
    yaml_path = osf.write_scene_filter(tmp_path / "scene_filters" / "navmini.yaml", wanted, ["log_a", "log_b"])
    sf = load_scene_filter(yaml_path)
    assert sf.tokens == wanted and sf.frame_interval == 1 and sf.log_names == ["log_a", "log_b"]
    assert isinstance(sf.tokens[3], str)  # an all-digit token stays a string
    reader = NavsimReader(tmp_path, SPLIT, scene_filter=yaml_path)
    assert [s.token for s in reader] == wanted[:3]
    assert reader.stats.tokens_not_found == 1 and reader.stats.not_in_filter == 7 + 17 - 3
    # Plain token file, comments and YAML-style dashes tolerated.
    txt = tmp_path / "tokens.txt"
    txt.write_text(f"# navtest subset\n{wanted[1]}\n- {wanted[2]}  # inline\n\n")
    assert load_scene_filter(txt).tokens == wanted[1:3]
    assert [s.token for s in NavsimReader(tmp_path, SPLIT, scene_filter=txt)] == wanted[1:3]
    # frame_interval: null means non-overlapping windows (NAVSIM's default, used by navmini).
    osf.write_scene_filter(tmp_path / "f14.yaml", [], None, frame_interval=None)
    sf14 = load_scene_filter(tmp_path / "f14.yaml")
    assert sf14.stride == 14
    sf14.tokens = None
    r14 = NavsimReader(tmp_path, SPLIT, scene_filter=sf14)
    assert [s.token for s in r14] == navsim_reference_tokens(fa, stride=14) + navsim_reference_tokens(fb, stride=14)
    # Split names resolve to data splits and default filter locations.
    assert split_paths(tmp_path, "navmini")[0] == "mini"
    with pytest.raises(ValueError, match="navtrain.yaml"):
        split_paths(tmp_path, "navtrain")
    with pytest.raises(ValueError, match="split must be one of"):
        split_paths(tmp_path, "nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_history_frames: four\ntokens: []\n")
    with pytest.raises(ValueError, match="num_history_frames"):
        load_scene_filter(bad)


def test_camera_calibration_maps_lidar_to_ego(tmp_path):
    frames, _ = build_log(tmp_path, "log_c", n=14)
    cal = camera_calibration(frames[3])
    np.testing.assert_allclose(cal["sensor2ego_rotation"], S2L_R)  # lidar2ego rotation is identity here
    np.testing.assert_allclose(cal["sensor2ego_translation"], S2L_T + np.array(L2E_T))
    np.testing.assert_allclose(cal["intrinsic"], K)
    assert not cal["lidar_frame_assumed"]
    # A yawed lidar: R_se = R_le R_sl, t_se = R_le t_sl + t_le.
    f = dict(frames[3])
    c, s = math.cos(0.3), math.sin(0.3)
    r_le = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    f["lidar2ego"] = np.block([[r_le, np.array([[1.0], [2.0], [3.0]])], [np.zeros((1, 3)), np.ones((1, 1))]])
    cal = camera_calibration(f)
    np.testing.assert_allclose(cal["sensor2ego_rotation"], r_le @ S2L_R)
    np.testing.assert_allclose(cal["sensor2ego_translation"], r_le @ S2L_T + [1.0, 2.0, 3.0])
    for key in ("lidar2ego", "lidar2ego_rotation", "lidar2ego_translation"):
        f.pop(key)
    assert camera_calibration(f)["lidar_frame_assumed"]


def test_ego_status_and_bad_logs(tmp_path):
    frames, _ = build_log(tmp_path, "log_e", n=14)
    (scene,) = list(NavsimReader(tmp_path, SPLIT))
    st = scene.ego_status()
    np.testing.assert_allclose(st["velocity"], [8.0, 0.3])
    np.testing.assert_allclose(st["acceleration"], [0.5, -0.1])
    assert st["driving_command"].tolist() == [0, 1, 0, 0]
    osf.write_log(tmp_path, SPLIT, "log_e", [{"token": "x"}])
    with pytest.raises(ValueError, match=r"frame 0 lacks the keys"):
        list(NavsimReader(tmp_path, SPLIT))
    osf.atomic_write_bytes(tmp_path / "navsim_logs" / SPLIT / "log_e.pkl", b"\x80\x04K\x01.")
    with pytest.raises(ValueError, match="list of frame dicts"):
        list(NavsimReader(tmp_path, SPLIT))
    with pytest.raises(ValueError, match="no log folder"):
        NavsimReader(tmp_path, "trainval")
