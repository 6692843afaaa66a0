"""VegaAgent against the NAVSIM devkit STAND-IN in tests/navsim_standin (the devkit is not installable here).

tests/test_navsim_standin_fixture.py keeps the stand-in equal to the recorded devkits (v1.1 and main);
tools/navsim_devkit_check runs the agent inside the real ones.
"""

import importlib
import inspect
import json
import pickle
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

STANDIN = str(Path(__file__).parent / "navsim_standin")
YAML = Path(__file__).parents[1] / "src" / "vega_hf" / "navsim_configs" / "agent" / "vega_agent.yaml"


@pytest.fixture
def devkit(request):
    """Import the stand-in under the devkit's module names with API version v1 or v2; reload the adapter."""
    version = getattr(request, "param", 2)
    sys.path.insert(0, STANDIN)
    for name in [m for m in sys.modules if m.split(".")[0] in ("navsim", "nuplan")]:
        del sys.modules[name]
    import navsim

    navsim.API_VERSION = version
    import vega_hf.eval.navsim.agent as agent_module

    agent_module = importlib.reload(agent_module)
    from navsim.common import dataclasses as dc

    yield SimpleNamespace(module=agent_module, dc=dc, version=version)
    sys.path.remove(STANDIN)
    for name in [m for m in sys.modules if m.split(".")[0] in ("navsim", "nuplan")]:
        del sys.modules[name]
    importlib.reload(agent_module)


class FakePipe:
    """Records the call a VegaPipeline would get; plans depend on the instruction so lookups are visible."""

    def __init__(self, history_actions=None):
        self.calls = []
        self.model = SimpleNamespace(config=SimpleNamespace(history_actions=history_actions))

    def __call__(self, images, instruction, num_trajectories, generator, **kwargs):
        self.calls.append({"images": images, "instruction": instruction, "n": num_trajectories, **kwargs})
        num_trajectories = 1 if num_trajectories is None else num_trajectories  # None: the folder's default
        speed = 2.0 if "stop" in instruction[0].lower() else 8.0
        t = np.arange(1, 9) * 0.5
        plan = np.stack([speed * t, np.zeros(8), np.zeros(8)], -1)
        traj = np.stack([plan + k for k in range(num_trajectories)])[None]
        return SimpleNamespace(trajectories=traj, selected_index=np.array([num_trajectories - 1]))


def agent_input(dc, frames=4):
    statuses = [dc.EgoStatus(np.array([-5.0 * (3 - i), 0.0, 0.0]), np.array([10.0, 0.0]), np.zeros(2),
                             np.array([0, 1, 0, 0])) for i in range(4)]
    cams = [dc.Cameras(cam_f0=dc.Camera(image=np.full((36, 64, 3), 40 * i, np.uint8))) for i in range(frames)]
    return dc.AgentInput(ego_statuses=statuses, cameras=cams, lidars=[None] * 4)


def scene(dc, token, **links):
    return dc.Scene(dc.SceneMetadata("log", "scene", "map", token, 4, 10, **links))


@pytest.mark.parametrize("devkit", [1, 2], indirect=True)
def test_constructor_and_trajectory_for_both_devkit_versions(devkit):
    agent_cls = devkit.module.VegaAgent
    pipe = FakePipe()
    if devkit.version == 2:
        sampling = devkit.module.TrajectorySampling(time_horizon=4, interval_length=0.5)
        agent = agent_cls(trajectory_sampling=sampling, pipeline=pipe, num_trajectories=3)
        assert agent._trajectory_sampling is sampling
    else:
        assert "trajectory_sampling" not in inspect.signature(devkit.module.AbstractAgent.__init__).parameters
        agent = agent_cls(pipeline=pipe, num_trajectories=3)
    assert agent.name() == "vega_agent" and agent.requires_scene is False
    assert agent.get_sensor_config().cam_f0 == [0, 1, 2, 3] and agent.get_sensor_config().lidar_pc is False
    agent.initialize()
    traj = agent.compute_trajectory(agent_input(devkit.dc))
    assert isinstance(traj, devkit.dc.Trajectory) and traj.poses.shape == (8, 3)
    np.testing.assert_allclose(traj.poses[:, 0], 8.0 * np.arange(1, 9) * 0.5 + 2)  # selected index 2 of 3
    call = pipe.calls[0]
    assert call["n"] == 3 and len(call["images"]) == 1 and len(call["images"][0]) == 4
    assert call["images"][0][3].size == (64, 36) and np.asarray(call["images"][0][3])[0, 0, 0] == 120
    assert call["instruction"] == [devkit.module.DEFAULT_INSTRUCTION]


def test_instructions_by_token_from_annotation_files(devkit, tmp_path):
    from vega_hf.data.annotations import AnnotationRecord, AnnotationWriter

    jsonl = tmp_path / "ann.jsonl"
    with AnnotationWriter(jsonl) as w:
        w.write(AnnotationRecord("aaaa", instructions={"vlm": "Stop at the light.", "rule_based": "Come to a stop."}))
        w.write(AnnotationRecord("bbbb", instructions={"rule_based": "Keep a steady speed."}))
    pipe = FakePipe()
    agent = devkit.module.VegaAgent(pipeline=pipe, annotations=str(jsonl), requires_scene=True)
    agent.initialize()
    slow = agent.compute_trajectory(agent_input(devkit.dc), scene(devkit.dc, "aaaa"))
    fast = agent.compute_trajectory(agent_input(devkit.dc), scene(devkit.dc, "bbbb"))
    agent.compute_trajectory(agent_input(devkit.dc), scene(devkit.dc, "zzzz"))
    assert [c["instruction"][0] for c in pipe.calls] == [
        "Stop at the light.", "Keep a steady speed.", devkit.module.DEFAULT_INSTRUCTION]
    assert slow.poses[-1, 0] == pytest.approx(8.0) and fast.poses[-1, 0] == pytest.approx(32.0)
    # A plain {token: text} JSON mapping works too.
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"cccc": "Turn left."}))
    assert devkit.module.load_instructions(mapping) == {"cccc": "Turn left."}
    with pytest.raises(ValueError, match="annotations"):
        devkit.module.load_instructions(tmp_path / "none.jsonl")


def test_past_actions_passed_when_the_model_interleaves_them(devkit):
    pipe = FakePipe(history_actions="interleave")
    agent = devkit.module.VegaAgent(pipeline=pipe)
    agent.compute_trajectory(agent_input(devkit.dc))
    np.testing.assert_allclose(pipe.calls[0]["past_actions"], [[[5.0, 0, 0]] * 3])
    assert pipe.calls[0]["n"] is None  # no num_trajectories given: the pipeline folder's own setting applies


def test_initialize_turns_the_pipelines_frame_cache_on(devkit):
    class CachingPipe(FakePipe):
        frame_cache = None

        def enable_frame_cache(self, max_frames):
            self.frame_cache = max_frames

    pipe = CachingPipe()
    devkit.module.VegaAgent(pipeline=pipe).initialize()
    assert pipe.frame_cache == 8
    off = CachingPipe()
    devkit.module.VegaAgent(pipeline=off, frame_cache=0).initialize()
    assert off.frame_cache is None
    devkit.module.VegaAgent(pipeline=FakePipe()).initialize()  # a pipeline without a cache is left alone


def test_bad_inputs(devkit):
    with pytest.raises(ValueError, match="pipeline_path"):
        devkit.module.VegaAgent()
    agent = devkit.module.VegaAgent(pipeline=FakePipe())
    with pytest.raises(ValueError, match="agent_input"):
        agent.compute_trajectory(agent_input(devkit.dc, frames=2))


@pytest.mark.parametrize("devkit", [1, 2], indirect=True)
def test_write_submission_in_the_installed_devkits_layout(devkit, tmp_path):
    poses = np.stack([np.arange(1, 9) * 4.0, np.zeros(8), np.zeros(8)], -1)
    path = devkit.module.write_submission({"aaaa": poses, "bbbb": devkit.dc.Trajectory(poses * 0.5)},
                                          tmp_path / "sub" / "submission.pkl", "team", ["A. Author"],
                                          "a@b.c", "Uni", "DE")
    with open(path, "rb") as f:  # we wrote this file ourselves in this test
        sub = pickle.load(f)
    keys = ["predictions"] if devkit.version == 1 else ["first_stage_predictions", "second_stage_predictions"]
    assert set(sub) == {"team_name", "authors", "email", "institution", "country / region", *keys}
    assert all(isinstance(sub[k], list) and len(sub[k]) == 1 for k in keys)  # one seed per stage
    preds = sub[keys[0]][0]
    assert isinstance(preds["aaaa"], devkit.dc.Trajectory)
    np.testing.assert_array_equal(preds["aaaa"].poses, poses)
    np.testing.assert_array_equal(preds["bbbb"].poses, poses * 0.5)
    if devkit.version == 2:
        assert sub["second_stage_predictions"] == [{}]
    with pytest.raises(ValueError, match="predictions"):
        devkit.module.write_submission({"x": np.zeros((4, 3))}, tmp_path / "s.pkl", "t", "a", "e", "i", "c")
    assert not list((tmp_path / "sub").glob(".*.tmp"))


def test_write_submission_both_layouts_explicitly(devkit, tmp_path):
    poses = np.zeros((8, 3))
    second = {"cccc": poses + 1.0}
    path = devkit.module.write_submission({"aaaa": poses}, tmp_path / "v2.pkl", "t", "a", "e", "i", "c",
                                          second_stage=second, submission_format="v2")
    with open(path, "rb") as f:  # written by this test
        sub = pickle.load(f)
    assert list(sub["first_stage_predictions"][0]) == ["aaaa"]
    np.testing.assert_array_equal(sub["second_stage_predictions"][0]["cccc"].poses, poses + 1.0)
    path = devkit.module.write_submission({"aaaa": poses}, tmp_path / "v1.pkl", "t", "a", "e", "i", "c",
                                          submission_format="v1")
    with open(path, "rb") as f:  # written by this test
        assert "predictions" in pickle.load(f)
    with pytest.raises(ValueError, match="second_stage"):
        devkit.module.write_submission({"aaaa": poses}, tmp_path / "x.pkl", "t", "a", "e", "i", "c",
                                       second_stage=second, submission_format="v1")
    with pytest.raises(ValueError, match="second_stage"):
        devkit.module.write_submission({"aaaa": poses}, tmp_path / "x.pkl", "t", "a", "e", "i", "c",
                                       second_stage={"d": np.zeros((3, 3))}, submission_format="v2")
    with pytest.raises(ValueError, match="submission_format"):
        devkit.module.write_submission({"aaaa": poses}, tmp_path / "x.pkl", "t", "a", "e", "i", "c",
                                       submission_format="v3")


def test_synthetic_scenes_fall_back_to_their_original_scenes_annotation(devkit, tmp_path):
    """navsim main: a second-stage scene has a token of its own; its annotation is that of the original scene."""
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"orig": "Stop at the light.", "syn2": "Turn left."}))
    pipe = FakePipe()
    agent = devkit.module.VegaAgent(pipeline=pipe, annotations=str(mapping), requires_scene=True)
    dc = devkit.dc
    agent.compute_trajectory(agent_input(dc), scene(dc, "syn1", corresponding_original_initial_token="orig"))
    agent.compute_trajectory(agent_input(dc), scene(dc, "syn2", corresponding_original_initial_token="orig"))
    agent.compute_trajectory(agent_input(dc), scene(dc, "syn3", corresponding_original_initial_token="none"))
    assert [c["instruction"][0] for c in pipe.calls] == [
        "Stop at the light.", "Turn left.", devkit.module.DEFAULT_INSTRUCTION]  # own token first


@pytest.mark.parametrize("devkit", [1, 2], indirect=True)
def test_plan_scenes_looks_instructions_up_by_token(devkit, tmp_path):
    """The offline loop: tokens from a scene loader, no Scene (building one needs the nuPlan maps)."""
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"aaaa": "Stop at the light."}))
    loader = SimpleNamespace(tokens=["aaaa", "bbbb"], get_agent_input_from_token=lambda t: agent_input(devkit.dc))
    pipe = FakePipe()
    agent = devkit.module.VegaAgent(pipeline=pipe, annotations=str(mapping))  # requires_scene not needed
    plans = devkit.module.plan_scenes(agent, loader)
    assert list(plans) == ["aaaa", "bbbb"] and isinstance(plans["aaaa"], devkit.dc.Trajectory)
    assert [c["instruction"][0] for c in pipe.calls] == ["Stop at the light.", devkit.module.DEFAULT_INSTRUCTION]
    assert list(devkit.module.plan_scenes(agent, loader, ["bbbb"])) == ["bbbb"]


def test_a_sampling_other_than_the_plan_grid_is_refused_up_front(devkit):
    """The devkit's Trajectory asserts len(poses) == num_poses: refuse at construction, not per scene in scoring."""
    ts = devkit.module.TrajectorySampling
    for bad in (ts(num_poses=10, interval_length=0.5), ts(time_horizon=4, interval_length=0.1)):
        with pytest.raises(ValueError, match="trajectory_sampling"):
            devkit.module.VegaAgent(pipeline=FakePipe(), trajectory_sampling=bad)
    devkit.module.VegaAgent(pipeline=FakePipe(), trajectory_sampling=ts(num_poses=8, time_horizon=4.0))


def test_module_imports_without_the_devkit():
    import vega_hf.eval.navsim.agent as m

    if m.HAVE_NAVSIM:  # pragma: no cover - only where the real devkit is installed
        pytest.skip("the NAVSIM devkit is installed")
    with pytest.raises(ImportError, match="NAVSIM devkit"):
        m.VegaAgent(pipeline_path="x")
    with pytest.raises(ImportError, match="NAVSIM devkit"):
        m.write_submission({"a": np.zeros((8, 3))}, "x.pkl", "t", "a", "e", "i", "c")


def test_hydra_yaml_targets_the_agent():
    cfg = yaml.safe_load(YAML.read_text())
    assert cfg["_target_"] == "vega_hf.VegaAgent"  # the public name, not a module path
    import importlib

    import vega_hf.eval.navsim.agent as m

    module, name = cfg["_target_"].rsplit(".", 1)  # as hydra's _locate resolves it: import, then getattr
    assert getattr(importlib.import_module(module), name) is m.VegaAgent

    params = inspect.signature(m.VegaAgent.__init__).parameters
    assert {k for k in cfg if not k.startswith("_")} <= set(params)
    assert cfg["trajectory_sampling"]["time_horizon"] == 4 and cfg["trajectory_sampling"]["interval_length"] == 0.5
