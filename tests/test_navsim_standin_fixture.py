"""tests/navsim_standin against the recorded NAVSIM devkits (tests/fixtures/navsim_devkit/<label>.json).

The fixtures are written by tools/navsim_devkit_check/check_devkit.py inside the real devkits (navsim v1.1 and
navsim main); this test needs neither. It describes the stand-in the way the devkit was described
(vega_hf.eval.navsim.devkit_surface) and compares, so a stand-in that drifts from the devkit fails here and not on
a user's cluster. Re-record the fixtures when the devkit changes (tools/navsim_devkit_check/README.md).
"""

import copy
import importlib
import inspect
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

STANDIN = str(Path(__file__).parent / "navsim_standin")
FIXTURE_DIR = Path(__file__).parent / "fixtures" / "navsim_devkit"
FIXTURES = {p.stem: json.loads(p.read_text(encoding="utf-8")) for p in sorted(FIXTURE_DIR.glob("*.json"))}


def _purge():
    for name in [m for m in sys.modules if m.split(".")[0] in ("navsim", "nuplan")]:
        del sys.modules[name]


@pytest.fixture
def standin():
    """A function that imports the stand-in as devkit API ``version`` and returns the reloaded adapter module."""
    sys.path.insert(0, STANDIN)

    def load(version: int):
        _purge()
        import navsim

        navsim.API_VERSION = version
        import vega_hf.eval.navsim.agent as agent_module

        return importlib.reload(agent_module)

    yield load
    sys.path.remove(STANDIN)
    _purge()
    import vega_hf.eval.navsim.agent as agent_module

    importlib.reload(agent_module)


def submission_problems(fixture: dict, submission: dict) -> list[str]:
    """Where a submission dict departs from what the recorded devkit writes and reads."""
    rec = fixture["submission"]
    out = []
    if sorted(submission) != sorted(rec["writer_keys"]):
        out.append(f"keys {sorted(submission)} != the devkit writer's {sorted(rec['writer_keys'])}")
    for key in rec["reader_keys"]:
        value = submission.get(key)
        if not (isinstance(value, list) and len(value) == 1 and isinstance(value[0], dict)):
            out.append(f"{key}: the devkit reads a list of one dict token -> Trajectory, got {type(value).__name__}")
    return out


def test_fixtures_record_both_devkits():
    assert {label: f["api_version"] for label, f in FIXTURES.items()} == {"v1.1": 1, "main": 2}
    for label, f in FIXTURES.items():
        assert f["devkit"]["label"] == label and f["devkit"]["commit"], "record with --commit (README.md there)"


@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_standin_matches_the_recorded_devkit(standin, label):
    from vega_hf.eval.navsim.devkit_surface import compare_surface, describe_surface

    fixture = FIXTURES[label]
    standin(fixture["api_version"])
    problems = compare_surface(fixture, describe_surface())
    assert not problems, f"tests/navsim_standin drifted from navsim {label}:\n" + "\n".join(problems)


@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_agent_takes_the_calls_the_devkit_makes(standin, label):
    """The devkit calls compute_trajectory(agent_input[, scene]) and name() / get_sensor_config() / initialize()."""
    fixture = FIXTURES[label]
    module = standin(fixture["api_version"])
    recorded = fixture["types"]["AbstractAgent"]["methods"]
    for method, params in recorded.items():
        ours = list(inspect.signature(getattr(module.VegaAgent, method)).parameters.values())[1:]
        assert [p.name for p in ours[:len(params)]] == [p["name"] for p in params], method
        assert all(p.default is not p.empty for p in ours[len(params):]), f"{method}: extra arguments must be optional"
    sensors = module.VegaAgent(pipeline=object()).get_sensor_config()
    assert list(vars(sensors)) == [f["name"] for f in fixture["types"]["SensorConfig"]["fields"]]


@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_write_submission_in_the_recorded_layout(standin, label, tmp_path):
    fixture = FIXTURES[label]
    module = standin(fixture["api_version"])
    path = module.write_submission({"aaaa": np.zeros((8, 3))}, tmp_path / "submission.pkl", "t", "a", "e", "i", "c")
    with open(path, "rb") as f:  # written by this test
        submission = pickle.load(f)
    assert not submission_problems(fixture, submission)
    assert module.SUBMISSION_KEYS[fixture["submission"]["format"]] == tuple(fixture["submission"]["reader_keys"])


def _rename_init_param(f):
    f["types"]["AbstractAgent"]["init"][0]["name"] = "sampling"


def _drop_sensor(f):
    f["types"]["SensorConfig"]["fields"].pop()


def _poses_optional(f):
    f["types"]["Trajectory"]["fields"][0]["required"] = False


def _rename_token(f):
    for field in f["types"]["SceneMetadata"]["fields"]:
        if field["name"] == "initial_token":
            field["name"] = "token"


def _new_agent_attribute(f):
    f["types"]["AbstractAgent"]["instance_attributes"].append("_sensor_config")


def _new_compute_argument(f):
    f["types"]["AbstractAgent"]["methods"]["compute_trajectory"].append(
        {"name": "scene", "kind": "positional_or_keyword", "required": True})


def _sampling_8_to_10(f):
    f["behaviour"]["sampling_4s_0.5s"]["num_poses"] = 10


MUTATIONS = [_rename_init_param, _drop_sensor, _poses_optional, _rename_token, _new_agent_attribute,
             _new_compute_argument, _sampling_8_to_10]


@pytest.mark.parametrize("mutate", MUTATIONS, ids=[m.__name__.strip("_") for m in MUTATIONS])
@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_a_changed_recorded_signature_is_caught(standin, label, mutate):
    """Negative control: the comparison is not vacuous; each edit of a recorded devkit signature is reported."""
    from vega_hf.eval.navsim.devkit_surface import compare_surface, describe_surface

    fixture = copy.deepcopy(FIXTURES[label])
    mutate(fixture)
    standin(fixture["api_version"])
    assert compare_surface(fixture, describe_surface())


@pytest.mark.parametrize("label", sorted(FIXTURES))
def test_a_changed_submission_layout_is_caught(standin, label, tmp_path):
    fixture = copy.deepcopy(FIXTURES[label])
    module = standin(fixture["api_version"])
    path = module.write_submission({"aaaa": np.zeros((8, 3))}, tmp_path / "submission.pkl", "t", "a", "e", "i", "c")
    with open(path, "rb") as f:  # written by this test
        submission = pickle.load(f)
    fixture["submission"]["reader_keys"] = ["trajectories"]
    fixture["submission"]["writer_keys"][-1] = "trajectories"
    assert len(submission_problems(fixture, submission)) == 2
