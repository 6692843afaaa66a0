"""The web demo's logic without a browser: input checks, planning, scores, progress, queueing, the command."""

import numpy as np
import pytest
from PIL import Image

from vega_hf.serve.core import (MAX_UPLOAD_SIDE, DemoInputError, check_instruction, load_frame, parse_poses,
                                sim_scene, upload_scene)

SEED = 10000004


@pytest.fixture(scope="module")
def planner():
    from vega_hf.serve.planner import DemoPlanner

    return DemoPlanner()


def _frames(tmp_path, n=4, size=(256, 144)):
    paths = []
    for i in range(n):
        paths.append(tmp_path / f"f{i}.png")
        Image.new("RGB", size, (80 + 30 * i, 90, 100)).save(paths[-1])
    return paths


def test_instruction_and_pose_checks_name_the_problem():
    assert check_instruction("  Turn left.  ") == "Turn left."
    for bad in ("", "   ", None):
        with pytest.raises(DemoInputError, match="Type an instruction"):
            check_instruction(bad)
    with pytest.raises(DemoInputError, match="at most 400"):
        check_instruction("x" * 401)
    assert parse_poses("-15 0 0, -10 0 0, -5 0 0, 0 0 0").shape == (4, 3)
    for bad, match in (("1 2 3", "12 finite numbers"), ("a b c", "12 numbers"), ("0 0 0 " * 3 + "100 0 0", "50 m"),
                       ("nan " * 12, "finite")):
        with pytest.raises(DemoInputError, match=match):
            parse_poses(bad)
    with pytest.raises(DemoInputError, match="whole number"):
        sim_scene("seven")


def test_uploads_are_checked_before_decoding(tmp_path):
    frames = _frames(tmp_path)
    scene = upload_scene([str(p) for p in frames], "-15 0 0 -10 0 0 -5 0 0 0 0 0")
    assert len(scene.frames) == 4 and scene.scene is None and scene.velocity[0] == pytest.approx(10.0)
    with pytest.raises(DemoInputError, match="exactly 4 .* got 3"):
        upload_scene(frames[:3], "")
    (tmp_path / "a.txt").write_text("hello")
    with pytest.raises(DemoInputError, match="'a.txt' is not a PNG, JPEG or WebP"):
        load_frame(tmp_path / "a.txt")
    Image.new("1", (MAX_UPLOAD_SIDE + 1, 20)).save(tmp_path / "wide.png")
    with pytest.raises(DemoInputError, match=f"{MAX_UPLOAD_SIDE + 1} x 20 pixels"):
        load_frame(tmp_path / "wide.png")
    data = (tmp_path / "f0.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoInputError, match="'cut.png'"):
        load_frame(tmp_path / "cut.png")


def test_plan_call_plans_scores_and_reports_progress(planner):
    from vega_hf.serve.app import plan_call

    seen = []
    front, bev, future, table, reading, status = plan_call(
        planner, "sim scene", SEED, None, "", "Go left and keep the same pace.", 4, 3, 3, 0,
        progress=lambda f, text: seen.append(f))
    assert status.startswith(f"Planned InstructScene-Sim seed {SEED}"), status
    assert front.size == (512, 288) and bev.size == (288, 288) and future.size[1] == 192
    assert len(table) == 3 and sum(row[0].startswith("✔") for row in table) == 1
    assert all(0.0 <= v <= 1.0 for row in table for v in row[1:] if v == v)  # EC is NaN without a previous frame
    assert "follows the intent *turn_left*" in reading and "route turn_left" in reading
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen) and len(seen) == 1 + 3 + 2  # per step


def test_bad_input_is_a_status_line_never_an_exception(planner, tmp_path):
    from vega_hf.serve.app import compare_call, plan_call

    out = plan_call(planner, "sim scene", SEED, None, "", "", 4, 3, 2, 0)
    assert out[:4] == (None, None, None, []) and out[5].startswith("**Error:** Type an instruction")
    out = plan_call(planner, "upload frames", SEED, _frames(tmp_path, 3), "", "Stop.", 4, 3, 2, 0)
    assert "exactly 4" in out[5]
    out = plan_call(planner, "sim scene", SEED, None, "", "Stop.", 1, 3, 2, 0)
    assert "action steps must be a whole number in 2 ... 100" in out[5]
    gallery, bev, rows, status = compare_call(planner, SEED, ["Stop."], "", 4, 3, 0)
    assert gallery == [] and "at least 2 instructions" in status


def test_compare_plans_instructions_side_by_side(planner):
    from vega_hf.serve.app import compare_call

    texts = list(sim_scene(SEED).suggestions)
    # The fewest steps the demo takes (2 action, 2 image): nothing below depends on them (~1 s of CPU less).
    gallery, bev, rows, status = compare_call(planner, SEED, texts[:2], "Come to a stop.\n", 2, 2, 0)
    assert status.startswith("Compared 3 instructions"), status
    assert len(gallery) == 3 and all(isinstance(img, Image.Image) for img, _ in gallery)
    assert [r[1] for r in rows] == texts[:2] + ["Come to a stop."]
    assert rows[0][5] in ("yes", "no") and rows[2][5] == "" and all(0 <= r[6] <= 1 for r in rows)
    assert bev.size == (288, 288)


def test_serve_command_help_and_bad_port(capsys):
    from vega_hf.commands.cli import main

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    assert "--pipeline" in capsys.readouterr().out
    assert main(["serve", "--port", "0"]) == 2 and "--port" in capsys.readouterr().err


def test_front_and_bev_mark_the_chosen_plan():
    from vega_hf.serve.core import CHOSEN_COLOR, bev_view, front_view

    scene = sim_scene(SEED)
    plans = np.stack([scene.scene.futures[i][:8] for i in scene.scene.intents])
    for img in (front_view(scene, plans, 0), bev_view(scene, plans, 0)):
        assert (np.asarray(img) == CHOSEN_COLOR).all(-1).sum() > 20
