"""`vega-hf plan` with the embedded vega-sim pipeline (a model with interleaved past actions): the past motion
as --past-poses or --past-actions, a one-line error when a model that needs it goes without, and destination
checks."""

import json

import numpy as np
import pytest
from PIL import Image

from vega_hf.commands import cli
from vega_hf.commands.demo import embedded_pipeline_path

PAST_POSES = ["-15", "0", "0", "-10", "0", "0", "-5", "0", "0", "0", "0", "0"]  # straight at 10 m/s
PAST_ACTIONS = ["5", "0", "0"] * 3  # the same motion as raw deltas
FAST = ["--steps", "3", "--num-trajectories", "1", "--seed", "7"]


def write_frames(folder, colours) -> list[str]:
    """One flat 256x144 PNG per colour, oldest first; their paths."""
    paths = []
    for k, colour in enumerate(colours):
        paths.append(str(folder / f"t{k}.png"))
        Image.new("RGB", (256, 144), colour).save(paths[-1])
    return paths


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    return write_frames(tmp_path_factory.mktemp("frames"), [(90 + 20 * k, 110, 100) for k in range(4)])


def plan_args(images, *extra, pipeline=None):
    return ["plan", "--pipeline", str(pipeline or embedded_pipeline_path()), "--images", *images, *extra]


@pytest.fixture(scope="module")
def needs_past(tmp_path_factory):
    """A folder whose model reads past actions and was not trained to go without them (no
    past_actions_droppable, as every model before the flag)."""
    from helpers import tiny_pipeline, tiny_tokenizer

    folder = tmp_path_factory.mktemp("needs_past")
    tiny_pipeline(tiny_tokenizer(), history_actions="interleave").save_pretrained(str(folder))
    return folder


def test_missing_past_motion_is_one_line_naming_both_options(images, needs_past, capsys):
    assert cli.main(plan_args(images, pipeline=needs_past)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vega-hf plan: error: ") and "Traceback" not in err
    assert "--past-poses" in err and "--past-actions" in err and " ".join(PAST_POSES) in err


def test_past_poses_plan_equals_past_actions_plan(images, tmp_path, capsys):
    assert cli.main(plan_args(images, "--past-poses", *PAST_POSES, *FAST, "--output", str(tmp_path / "out.json"))) == 0
    assert cli.main(plan_args(images, "--past-actions", *PAST_ACTIONS, *FAST, "--output",
                              str(tmp_path / "actions.json"))) == 0
    assert "trajectory 0" in capsys.readouterr().out
    from_poses = np.asarray(json.loads((tmp_path / "out.json").read_text())["trajectories"])
    from_actions = np.asarray(json.loads((tmp_path / "actions.json").read_text())["trajectories"])
    assert from_poses.shape == (1, 8, 3) and np.isfinite(from_poses).all()
    np.testing.assert_array_equal(from_poses, from_actions)


def test_past_poses_and_past_actions_together_are_refused(images, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(plan_args(images, "--past-poses", *PAST_POSES, "--past-actions", *PAST_ACTIONS))
    assert exc.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


@pytest.mark.parametrize("option, name, expected", [
    ("--output", "a_file.png/out.json", "is a file"),  # a folder that cannot be made
    ("--output", ".", "is a folder"),
    ("--future-image", "future.pgn", "extension '.pgn'"),
])
def test_bad_destinations_fail_before_planning(images, tmp_path, capsys, option, name, expected):
    (tmp_path / "a_file.png").write_bytes(b"")
    argv = plan_args(images, "--past-poses", *PAST_POSES, option, str(tmp_path / name))
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"vega-hf plan: error: {option}: ") and expected in captured.err
    assert "Loading" not in captured.err and not captured.out  # nothing was loaded or planned


def test_the_embedded_model_plans_from_frames_and_instruction_alone(images, tmp_path):
    """The embedded vega-sim was trained with the past actions droppable: no --past-poses is needed, and
    giving them changes the plan."""
    assert cli.main(plan_args(images, *FAST, "--output", str(tmp_path / "alone.json"))) == 0
    assert cli.main(plan_args(images, "--past-poses", *PAST_POSES, *FAST, "--output", str(tmp_path / "past.json"))) == 0
    alone, past = (np.asarray(json.loads((tmp_path / f"{n}.json").read_text())["trajectories"]) for n in ("alone", "past"))
    assert alone.shape == past.shape == (1, 8, 3) and np.isfinite(alone).all()
    assert not np.array_equal(alone, past)


# 6 frames of a log, speeding up from 8 to 16 m/s on a gentle curve: each window has other past actions.
LOG_POSES = [str(v) for x, y, h in zip((-30, -26, -21, -15, -8, 0), (0.6, 0.4, 0.25, 0.1, 0.02, 0),
                                       (-0.1, -0.08, -0.06, -0.04, -0.02, 0)) for v in (x, y, h)]


@pytest.fixture(scope="module")
def log_images(tmp_path_factory):
    return write_frames(tmp_path_factory.mktemp("log"), [(60 + 25 * k, 120 - 10 * k, 100) for k in range(6)])


def test_a_log_plans_each_window_encoding_each_frame_once(log_images, tmp_path, monkeypatch, capsys):
    from vega_hf.pipelines.vega import frame_cache

    encoded, encode = [], frame_cache.encode_missing
    monkeypatch.setattr(frame_cache, "encode_missing",
                        lambda vae, config, frames, *a: encoded.append(len(frames)) or encode(vae, config, frames, *a))
    out = tmp_path / "log.json"
    assert cli.main(plan_args(log_images, "--past-poses", *LOG_POSES, *FAST, "--output", str(out))) == 0
    assert sum(encoded) == 6 and encoded[0] == 4  # the first window encodes 4 frames, each later one its new frame
    assert "frame cache: 6 of 12 frames encoded (6 images, 3 windows)" in capsys.readouterr().out
    windows = json.loads(out.read_text())["windows"]
    assert [w["images"] for w in windows] == [[1, 4], [2, 5], [3, 6]]
    for w in windows:  # each window's plan is `vega-hf plan` on its 4 frames alone, bit for bit
        i = w["images"][0] - 1
        alone = tmp_path / f"alone{i}.json"
        assert cli.main(plan_args(log_images[i:i + 4], "--past-poses", *LOG_POSES[3 * i:3 * i + 12], *FAST,
                                  "--output", str(alone))) == 0
        assert json.loads(alone.read_text())["trajectories"] == w["trajectories"]


@pytest.mark.parametrize("extra, expected", [
    (["--past-poses", *PAST_POSES], "--past-poses: expected 3 numbers ('x y heading' per image) for 6 images, 18"),
    (["--past-actions", *PAST_ACTIONS], "--past-actions: expected 3 numbers ('dx dy dtheta' per pair of images) "
                                         "for 6 images, 15"),
    (["--future-image", "f.png"], "--future-image: plans the future image of one scene; give 4 --images, not 6"),
])
def test_a_log_with_mismatched_options_fails_before_loading(log_images, tmp_path, capsys, extra, expected):
    extra = [str(tmp_path / v) if v.endswith(".png") else v for v in extra]
    assert cli.main(plan_args(log_images, *extra)) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("vega-hf plan: error: ") and expected in captured.err, captured.err
    assert "Loading" not in captured.err and not captured.out


def test_fewer_than_four_images_are_refused(images, capsys):
    assert cli.main(plan_args(images[:3], "--past-poses", *PAST_POSES[:9])) == 2
    assert "--images: expected 4 history frames" in capsys.readouterr().err
