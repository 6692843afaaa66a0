"""VegaAgent against the NAVSIM devkit STAND-IN in tests/navsim_standin (the devkit is not installable here)."""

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
    import navsim.agents.abstract_agent as aa

    aa.API_VERSION = version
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
    return dc.AgentInput(ego_statuses=statuses, cameras=cams)


def scene(dc, token):
    return dc.Scene(dc.SceneMetadata("log", "scene", "map", token))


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


def test_bad_inputs(devkit):
    with pytest.raises(ValueError, match="pipeline_path"):
        devkit.module.VegaAgent()
    agent = devkit.module.VegaAgent(pipeline=FakePipe())
    with pytest.raises(ValueError, match="agent_input"):
        agent.compute_trajectory(agent_input(devkit.dc, frames=2))


def test_write_submission_v1_structure(devkit, tmp_path):
    poses = np.stack([np.arange(1, 9) * 4.0, np.zeros(8), np.zeros(8)], -1)
    path = devkit.module.write_submission({"aaaa": poses, "bbbb": devkit.dc.Trajectory(poses * 0.5)},
                                          tmp_path / "sub" / "submission.pkl", "team", ["A. Author"],
                                          "a@b.c", "Uni", "DE")
    with open(path, "rb") as f:  # we wrote this file ourselves in this test
        sub = pickle.load(f)
    assert set(sub) == {"team_name", "authors", "email", "institution", "country / region", "predictions"}
    assert isinstance(sub["predictions"], list) and len(sub["predictions"]) == 1
    preds = sub["predictions"][0]
    assert isinstance(preds["aaaa"], devkit.dc.Trajectory)
    np.testing.assert_array_equal(preds["aaaa"].poses, poses)
    np.testing.assert_array_equal(preds["bbbb"].poses, poses * 0.5)
    with pytest.raises(ValueError, match="predictions"):
        devkit.module.write_submission({"x": np.zeros((4, 3))}, tmp_path / "s.pkl", "t", "a", "e", "i", "c")
    assert not list((tmp_path / "sub").glob(".*.tmp"))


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
