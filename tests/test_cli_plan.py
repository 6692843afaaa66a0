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


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("frames")
    paths = []
    for k in range(4):
        paths.append(str(folder / f"t{k}.png"))
        Image.new("RGB", (256, 144), (90 + 20 * k, 110, 100)).save(paths[-1])
    return paths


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
