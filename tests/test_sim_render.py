"""Camera model, near-plane clipping, front-camera and BEV rendering, and the preview command."""

import numpy as np
import pytest
from PIL import Image

from vega_hf.sim import Camera, SimConfig, generate_scene
from vega_hf.sim.render import clip_near

TINY = SimConfig(image_width=64, image_height=36)


@pytest.fixture(scope="module")
def scene():
    # seed 2 has moving traffic and several intents with different futures
    return generate_scene(2, TINY)


def test_camera_intrinsics_and_projection_hand_computed():
    cfg = SimConfig(image_width=256, image_height=144, fov_deg=64.0, camera_pitch_deg=0.0,
                    camera_position=(1.7, 0.0, 1.55))
    cam = Camera.from_config(cfg)
    f = 128 / np.tan(np.radians(32))
    assert np.allclose(cam.intrinsic, [[f, 0, 128], [0, f, 72], [0, 0, 1]])
    r = cam.sensor2ego_rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    # a point 10 m straight ahead at camera height is the principal point; 1 m to the left is f/10 px left
    uv = cam.project(cam.ego_to_camera(np.array([[11.7, 0.0, 1.55], [11.7, 1.0, 1.55], [11.7, 0.0, 0.55]])))
    assert np.allclose(uv[0], [128, 72]) and np.allclose(uv[1], [128 - f / 10, 72])
    assert np.allclose(uv[2], [128, 72 + f / 10])  # 1 m below: f / 10 px down
    assert cam.horizon_row() == pytest.approx(72)
    pitched = Camera.from_config(SimConfig(camera_pitch_deg=3.0))
    assert pitched.horizon_row() == pytest.approx(72 - f * np.tan(np.radians(3.0)), abs=1e-6)
    d = cam.as_dict()
    assert d["image_size"] == [256, 144] and np.array(d["intrinsic"]).shape == (3, 3)


def test_near_plane_clipping():
    square = np.array([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 3.0], [-1.0, 0.0, 3.0]])
    clipped = clip_near(square, 0.5)
    assert (clipped[:, 2] >= 0.5 - 1e-9).all() and len(clipped) == 4
    assert np.allclose(sorted(clipped[:, 2]), [0.5, 0.5, 3.0, 3.0])
    front = square + np.array([0, 0, 5.0])
    assert np.allclose(clip_near(front, 0.5), front)
    assert len(clip_near(square - np.array([0, 0, 10.0]), 0.5)) == 0


def test_render_size_determinism_and_content(scene):
    img = scene.render_front(3)
    assert isinstance(img, Image.Image) and img.size == (64, 36) and img.mode == "RGB"
    assert img.tobytes() == generate_scene(scene.seed, TINY).render_front(3).tobytes()
    assert img.tobytes() != generate_scene(scene.seed + 1, TINY).render_front(3).tobytes()
    big = generate_scene(0).render_front(3)
    a = np.asarray(big, dtype=int)
    assert big.size == (256, 144)
    top, bottom = a[2, 128], a[-2, 128]
    assert top[2] > top[0] + 40  # sky is blue
    assert abs(bottom[0] - bottom[2]) < 15 and bottom.mean() < 120  # asphalt right in front of the ego
    # the default camera pose of frame 3 is the ego origin
    assert scene.render_front(3, ego_pose=np.zeros(3)).tobytes() == img.tobytes()


def test_future_frames_follow_each_intent_and_traffic_moves(scene):
    assert len(scene.render_history()) == 4
    ends = {i: scene.futures[i][7, :2] for i in scene.intents}
    a_i, b_i = max(((a, b) for a in ends for b in ends), key=lambda p: np.linalg.norm(ends[p[0]] - ends[p[1]]))
    assert np.linalg.norm(ends[a_i] - ends[b_i]) > 2.0
    fa, fb = scene.render_future(a_i), scene.render_future(b_i)
    assert len(fa) == len(fb) == 8
    assert fa[-1].tobytes() != fb[-1].tobytes()  # the +4 s views follow the intents' futures
    # same camera pose, different times: only the other traffic (and lights) change the picture
    a = scene.render_front(0, ego_pose=np.zeros(3))
    b = scene.render_front(3, ego_pose=np.zeros(3))
    assert a.tobytes() != b.tobytes()
    with pytest.raises(ValueError, match="t_index"):
        scene.render_front(14)
    with pytest.raises(ValueError, match="ego_pose"):
        scene.render_front(3, ego_pose=[0.0, 1.0])


def test_bev(scene):
    img = scene.bev(size=128, resolution=0.2)
    assert img.size == (128, 128)
    px = np.asarray(img)[int(0.7 * 128) - 5, 64 + 4]  # 1 m ahead of the rear axle, 0.8 m right: the ego box
    assert (px > 200).all()
    with pytest.raises(ValueError, match="size"):
        scene.bev(size=4)


def test_preview_cli(tmp_path):
    from vega_hf.commands.cli import main

    out = tmp_path / "p.png"
    assert main(["sim", "preview", "--seed", "2", "--out", str(out), "--width", "64", "--height", "36"]) == 0
    img = Image.open(out)
    assert img.size[0] > 64 * 4 and img.size[1] > 36 * 2


def test_export_navsim_guard_when_module_missing(monkeypatch, capsys):
    import sys

    from vega_hf.commands.cli import main

    monkeypatch.setitem(sys.modules, "vega_hf.data.navsim_export", None)  # makes the import fail
    assert main(["sim", "export-navsim"]) == 2
    assert "vega_hf.data.navsim_export" in capsys.readouterr().err
