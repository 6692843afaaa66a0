"""The public API at the top of the package and the folder format that does not depend on module paths:
lazy names, folders written before the package layout, and the hint for a pipeline folder given to VegaModel.
(That ``import vega_hf`` loads neither torch nor transformers, and the Auto classes register when the model is
imported, needs a fresh interpreter: tests/test_cli_startup.py checks both in the one it starts.)"""

import json
import shutil
from pathlib import Path

import pytest
import torch
from diffusers import DiffusionPipeline, FlowMatchEulerDiscreteScheduler
from helpers import tiny_model, tiny_tokenizer, tiny_vae

import vega_hf
from vega_hf import VegaModel, VegaPipeline
from vega_hf.models.vega.configuration_vega import LEGACY_CONVENTIONS

LEGACY = Path(__file__).parent / "fixtures" / "legacy_folder"


def test_every_public_name_resolves_to_the_class_of_its_module():
    for name, module in vega_hf._EXPORTS.items():
        value = getattr(vega_hf, name)
        assert value.__module__ == f"vega_hf.{module}" and value.__name__ == name
    assert set(vega_hf.__all__) == {"__version__", *vega_hf._EXPORTS} and "VegaPipeline" in dir(vega_hf)
    with pytest.raises(AttributeError, match="no attribute 'Trainer'"):
        vega_hf.Trainer  # noqa: B018


def _plan(pipe, record):
    g = torch.Generator().manual_seed(record["frames_seed"])
    frames = [torch.rand(3, 72, 128, generator=g) for _ in range(4)]
    pipe.set_progress_bar_config(disable=True)
    return pipe(frames, record["instruction"], num_inference_steps=record["num_inference_steps"],
                num_trajectories=record["num_trajectories"], output_type="pt",
                generator=torch.Generator().manual_seed(record["noise_seed"]))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """(new-format folder, the same weights in the 0.1 format).

    plan.json was recorded by vega-hf 0.1, before the convention fields of issue 16: the new-format folder
    states the 0.1 conventions explicitly; the 0.1 folder's config.json has none of those keys (as 0.1 wrote
    it), so it must load with the legacy values (VegaConfig.from_dict) and plan the same numbers."""
    root = tmp_path_factory.mktemp("folders")
    model = tiny_model(seed=0, **LEGACY_CONVENTIONS)
    pipe = VegaPipeline(model, tiny_vae(), FlowMatchEulerDiscreteScheduler(shift=3.0), tiny_tokenizer())
    pipe.save_pretrained(root / "new")
    shutil.copytree(root / "new", root / "old")
    for name in ("model_index.json", "vega_pipeline.py"):
        shutil.copy(LEGACY / name, root / "old" / name)
    config = json.loads((root / "old" / "model" / "config.json").read_text())
    for key in (*LEGACY_CONVENTIONS, "vega_hf_convention_version"):
        del config[key]
    (root / "old" / "model" / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return root / "new", root / "old"


def test_components_are_saved_by_public_name(folders):
    index = json.loads((folders[0] / "model_index.json").read_text())
    assert index["model"] == ["vega_hf", "VegaModel"] and index["_class_name"] == ["vega_pipeline", "VegaPipeline"]
    assert "from vega_hf import VegaPipeline" in (folders[0] / "vega_pipeline.py").read_text()
    assert json.loads((folders[1] / "model_index.json").read_text())["model"] == ["vega_hf.modeling_vega", "VegaModel"]


def test_folder_in_the_old_format_loads_both_ways_and_plans_as_the_old_code_did(folders):
    record = json.loads((LEGACY / "plan.json").read_text())
    want = torch.tensor(record["actions"])
    new = _plan(VegaPipeline.from_pretrained(folders[0]), record)
    torch.testing.assert_close(new.actions, want, atol=0, rtol=0)  # the layout move changed no number
    for folder in folders:
        for loaded in (VegaPipeline.from_pretrained(folder),
                       DiffusionPipeline.from_pretrained(folder, trust_remote_code=True)):
            assert type(loaded) is VegaPipeline
            assert loaded.model.config.action_marker_expert == "act" and not loaded.model.config.prompt_trailing_space
            out = _plan(loaded, record)
            torch.testing.assert_close(out.actions, want, atol=0, rtol=0)
            torch.testing.assert_close(out.trajectories, torch.tensor(record["trajectories"]), atol=0, rtol=0)


def test_vega_model_on_a_pipeline_folder_says_to_pass_the_subfolder(folders):
    with pytest.raises(ValueError, match="subfolder='model'"):
        VegaModel.from_pretrained(folders[0])
    assert type(VegaModel.from_pretrained(folders[0], subfolder="model")) is VegaModel
