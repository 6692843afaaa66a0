"""`vega-hf convert bagel|vega`: tiny releases in both layouts convert, load with zero missing / unexpected keys,
keep every tensor, create only the documented fresh ones, stream with bounded memory, and fail cleanly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from test_conversion_fixtures import ACT, LLM, SMALL_IMAGES, QWEN25_SPECIALS, model_tensors, raw, write_release

from vega_hf import VegaConfig, VegaModel
from vega_hf.conversion.bagel import convert_bagel
from vega_hf.conversion.checkpoint import LiveBytes, SafetensorsReader, ShardedWriter, parse_size
from vega_hf.conversion.keys import PATCH_EMBED_SOURCE, is_fresh, map_key
from vega_hf.conversion.vega import convert_vega
from vega_hf.models.vega.embeddings import sincos_1d_table


def _convert(layout: str, src, out, **kw):
    if layout == "bagel":
        return convert_bagel(src, out, act_sizes=ACT, overrides=SMALL_IMAGES, **kw)
    return convert_vega(src, out, overrides=SMALL_IMAGES, **kw)


@pytest.fixture(scope="module", params=["bagel", "vega"])
def converted(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    src = write_release(root / "release", layout=request.param)
    result = _convert(request.param, src, root / "out", max_shard_size="150KB")
    return request.param, src, root / "out", result


def _written(model_dir: Path) -> dict[str, torch.Tensor]:
    out = {}
    for f in sorted(model_dir.glob("*.safetensors")):
        out.update(load_file(str(f)))
    return out


def test_converted_folder_loads_with_zero_missing_or_unexpected_keys(converted):
    from diffusers import AutoencoderKL
    from transformers import AutoTokenizer

    layout, src, out, result = converted
    model, info = VegaModel.from_pretrained(out / "model", output_loading_info=True)
    assert not any(info.values()), info
    vae, info = AutoencoderKL.from_pretrained(out / "vae", output_loading_info=True)
    assert not any(info.values()), info
    index = json.loads((out / "model" / "model.safetensors.index.json").read_text())
    assert len(result.shard_files) > 3 and set(index["weight_map"]) == set(model.state_dict())
    cfg = model.config
    assert (cfg.act_config.hidden_size, cfg.act_config.intermediate_size) == ACT
    assert cfg.max_latent_size == 64 and cfg.vit_max_patches_per_side == 70 and cfg.vision_config.num_hidden_layers == 2
    assert cfg.latent_patch_size == 2 and cfg.vae_downsample == 8 and cfg.und_config.hidden_size == LLM["hidden_size"]
    tok = AutoTokenizer.from_pretrained(out / "tokenizer")
    first = tok.convert_tokens_to_ids(QWEN25_SPECIALS[0])
    assert cfg.pad_token_id == first and cfg.im_start_token_id == first + 1 and cfg.vision_start_token_id == first + 9
    # The markers follow Qwen2.5's 22 specials, inside the padded embedding (151665 / 151666 in the 7B).
    assert (cfg.action_start_token_id, cfg.action_end_token_id) == (first + 22, first + 23)
    assert first + 23 < cfg.vocab_size
    assert tok.convert_tokens_to_ids("<|action_start|>") == cfg.action_start_token_id
    index = json.loads((out / "model_index.json").read_text())
    assert index["model"] == ["vega_hf", "VegaModel"] and index["vae"] == ["diffusers", "AutoencoderKL"]
    record = json.loads((out / "conversion.json").read_text())
    assert record["layout"] == layout and record["mapped"] == len(result.plan.renames)
    assert max(result.table_deviation.values()) < 1e-6  # the release's sin-cos tables = VegaModel's own


def test_every_tensor_is_the_release_tensor_or_documented_fresh(converted):
    layout, src, out, result = converted
    got, ref = _written(out / "model"), raw(src)
    fresh = [k for k in got if is_fresh(k)]
    assert sorted(result.plan.fresh) == (sorted(fresh) if layout == "bagel" else [])
    for source, tensor in ref.items():
        rename = map_key(source, layout, vit_layers=2)
        value = got[rename.target]
        if source == PATCH_EMBED_SOURCE:  # Linear (row, col, channel) -> Conv2d (channel, row, col)
            p = value.shape[-1]
            assert torch.equal(value[:, 1, 2, 5], tensor[:, (2 * p + 5) * 3 + 1])
            assert torch.equal(value.permute(0, 2, 3, 1).reshape(tensor.shape), tensor)
        else:
            assert torch.equal(value, tensor), source
    if layout == "bagel":
        assert len(fresh) == 14 * LLM["num_hidden_layers"] + 1 + 2 + 2 + 4 + 1  # layers, norm, in, out, time, pos
        reference = VegaModel(VegaConfig.from_pretrained(out / "model")).state_dict()  # core _init_weights
        for k in fresh:
            if k.endswith("bias") or "norm" in k or k.endswith("pos_embed"):
                assert torch.equal(got[k], reference[k]), k  # zeros / ones / sin-cos table
            else:
                assert abs(got[k].std().item() - 0.02) < 0.006 and abs(got[k].mean().item()) < 0.006, k
        assert torch.allclose(got["action_pos_embed.pos_embed"], sincos_1d_table(32, ACT[0]))


def test_fresh_init_is_reproducible_from_the_seed(tmp_path):
    src = write_release(tmp_path / "rel")
    a = _written(_convert("bagel", src, tmp_path / "a").out / "model")
    b = _written(_convert("bagel", src, tmp_path / "b").out / "model")
    c = _written(_convert("bagel", src, tmp_path / "c", seed=1).out / "model")
    key = "layers.0.experts.act.q_proj.weight"
    assert torch.equal(a[key], b[key]) and not torch.equal(a[key], c[key])
    assert torch.equal(a["layers.0.experts.und.q_proj.weight"], c["layers.0.experts.und.q_proj.weight"])


# ----------------------------------------------------------------------------------------------- memory
def test_live_bytes_meter_sees_a_materialised_checkpoint(tmp_path):
    """The meter can fail: reading everything into a list peaks at the checkpoint size."""
    tensors = {f"t{i}": torch.randn(1000) for i in range(10)}
    save_file(tensors, str(tmp_path / "w.safetensors"))
    meter = LiveBytes()
    with SafetensorsReader.from_path(tmp_path / "w.safetensors", meter) as r:
        held = [r.get(k) for k in r.keys()]
        assert meter.peak == 10 * 4000
        del held
        for k in r.keys():
            r.get(k)
    assert meter.current == 0 and meter.peak == 10 * 4000
    meter = LiveBytes()
    with SafetensorsReader.from_path(tmp_path / "w.safetensors", meter) as r:
        for k in r.keys():
            x = r.get(k)
            del x
    assert meter.peak == 4000


def test_conversion_streams_one_tensor_at_a_time(tmp_path):
    src = write_release(tmp_path / "rel")
    sizes = [t.numel() * t.element_size() for t in raw(src).values()]
    peaks = []
    for i, shard in enumerate((parse_size("64KB"), parse_size("1GB"))):
        meter = LiveBytes()
        result = _convert("bagel", src, tmp_path / f"out{i}", max_shard_size=shard, meter=meter)
        assert result.total_bytes > sum(sizes) * 0.9  # (+ fresh act expert)
        # Held at once: the tensor in flight and its converted copy - not a shard, far below the whole model.
        assert meter.peak <= 2 * max(sizes) and meter.peak < result.total_bytes / 2, (meter.peak, result.total_bytes)
        assert meter.current == 0 and result.peak_live_bytes == meter.peak
        peaks.append(meter.peak)
        files = [f for f in (tmp_path / f"out{i}" / "model").iterdir() if f.suffix == ".safetensors"]
        assert len(files) == (1 if shard > result.total_bytes else len(result.shard_files) - 1) and len(files) >= 1
        assert all(f.stat().st_size <= max(shard, max(sizes)) + 65536 for f in files)
    assert peaks[0] == peaks[1]  # the writer buffers nothing, whatever the shard size


def test_sharded_writer_checks_its_plan(tmp_path):
    w = ShardedWriter(tmp_path, [("a", (2,), torch.float32), ("b", (3,), torch.bfloat16), ("c", (1,), torch.float32)],
                      max_shard_size=8)
    assert w.shards == [["a"], ["b"], ["c"]]
    with pytest.raises(ValueError, match="planned"):
        w.add("a", torch.zeros(3))
    with pytest.raises(ValueError, match="out of order"):
        w.add("b", torch.zeros(3, dtype=torch.bfloat16))
    w.add("a", torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="written twice"):
        w.add("a", torch.zeros(2))
    w.add("b", torch.tensor([1.0, 2.0, 3.0], dtype=torch.bfloat16))
    with pytest.raises(ValueError, match="never written"):
        w.close()
    with pytest.raises(ValueError, match="not in the writer's plan"):
        w.add("d", torch.zeros(1))
    w.add("c", torch.ones(1))
    w.close()
    with SafetensorsReader.from_path(tmp_path / "model.safetensors.index.json") as r:
        assert torch.equal(r.get("b"), torch.tensor([1.0, 2.0, 3.0], dtype=torch.bfloat16))
        assert r.dtype("b") == torch.bfloat16 and torch.equal(r.get("a"), torch.tensor([1.0, 2.0]))
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="max_shard_size"):
        parse_size("lots")


# ------------------------------------------------------------------------------------- bad input / errors
def _no_leftovers(parent: Path, name: str = "out") -> None:
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")]


@pytest.mark.parametrize("case, match", [
    ("unexpected", "(?s)unexpected release keys.*language_model.model.extra_proj.weight"),
    ("misshaped", r"(?s)mis-shaped keys.*connector.fc1.weight \[32, 17\]"),
    ("act_in_bagel", "act-expert weight: use `vega-hf convert vega`"),
    ("missing_act", "(?s)model keys missing from the release.*layers.0.experts.act.q_proj.weight"),
    ("bagel_as_vega", "looks like a BAGEL checkpoint; convert it with `vega-hf convert bagel`"),
    ("bad_vae", "ae.safetensors does not match"),
])
def test_mismatches_are_errors_listing_the_keys_and_leave_nothing(tmp_path, case, match):
    layout = "vega" if case in ("act_in_bagel", "missing_act") else "bagel"
    extra = {"unexpected": {"language_model.model.extra_proj.weight": torch.zeros(2, 2)},
             "misshaped": {"connector.fc1.weight": torch.zeros(32, 17)}}.get(case)
    drop = ("language_model.model.layers.0.self_attn.q_proj_moe_act.weight",) if case == "missing_act" else ()
    src = write_release(tmp_path / "rel", layout=layout, extra=extra, drop=drop)
    if case == "bad_vae":  # fails after the model shards were written: the temp folder must go too
        vae = raw(src, "ae.safetensors")
        vae["encoder.quant_conv.weight"] = torch.zeros(1)
        save_file(vae, str(src / "ae.safetensors"))
    with pytest.raises(ValueError, match=match) as err:
        if case in ("missing_act", "bagel_as_vega"):
            convert_vega(src, tmp_path / "out", overrides=SMALL_IMAGES)
        else:
            convert_bagel(src, tmp_path / "out", act_sizes=ACT, overrides=SMALL_IMAGES)
    assert err.value.args
    _no_leftovers(tmp_path)


def test_output_folder_rules(tmp_path):
    src = write_release(tmp_path / "rel")
    with pytest.raises(ValueError, match="must not be --src or inside it"):
        _convert("bagel", src, src / "out")
    _convert("bagel", src, tmp_path / "out")
    with pytest.raises(ValueError, match="already exists"):
        _convert("bagel", src, tmp_path / "out")
    (tmp_path / "out" / "vae" / "config.json").write_text("old")  # an earlier output, edited: replaced whole
    _convert("bagel", src, tmp_path / "out", overwrite=True)  # (a foreign file is refused: test_hostile_conversion)
    assert (tmp_path / "out" / "vae" / "config.json").read_text() != "old"
    assert (tmp_path / "out" / "model_index.json").exists()
    with pytest.raises(ValueError, match="not a folder"):
        _convert("bagel", tmp_path / "nope", tmp_path / "out2")
    with pytest.raises(ValueError, match="dtype must be"):
        _convert("bagel", src, tmp_path / "out3", dtype="int4")
    with pytest.raises(ValueError, match="not a VegaConfig field"):
        convert_bagel(src, tmp_path / "out4", act_sizes=ACT, overrides={"no_such_field": 1})
    _no_leftovers(tmp_path, "out2"), _no_leftovers(tmp_path, "out3"), _no_leftovers(tmp_path, "out4")


def test_unused_vit_layer_is_dropped_and_recorded(tmp_path):
    src = write_release(tmp_path / "rel", vit_layers_in_file=3)  # vit_config says 3; BAGEL runs 2
    result = _convert("bagel", src, tmp_path / "out")
    dropped = json.loads((tmp_path / "out" / "conversion.json").read_text())["dropped"]
    assert dropped and all(k.startswith("vit_model.vision_model.encoder.layers.2.") for k in dropped)
    assert len(result.plan.dropped) == 16 and "is not run" in next(iter(dropped.values()))


def test_bf16_release_keeps_its_dtype_unless_told(tmp_path):
    src = write_release(tmp_path / "rel", dtype=torch.bfloat16)
    _convert("bagel", src, tmp_path / "a")
    model = VegaModel.from_pretrained(tmp_path / "a" / "model")
    assert model.dtype == torch.bfloat16 and model.config.dtype == torch.bfloat16
    _convert("bagel", src, tmp_path / "b", dtype="fp32")
    got = _written(tmp_path / "b" / "model")
    assert got["lm_head.weight"].dtype == torch.float32
    assert torch.equal(got["lm_head.weight"], raw(src)["language_model.lm_head.weight"].float())


def test_index_sharded_release_and_cli(tmp_path, capsys):
    from vega_hf.commands.cli import main

    src = write_release(tmp_path / "rel", layout="vega", weights_name="full.safetensors")
    sd = load_file(str(src / "full.safetensors"))
    keys = sorted(sd)
    halves = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
    for name, part in halves.items():
        save_file({k: sd[k] for k in part}, str(src / name))
    (src / "model.safetensors.index.json").write_text(json.dumps(
        {"metadata": {}, "weight_map": {k: n for n, part in halves.items() for k in part}}))
    (src / "full.safetensors").unlink()
    rc = main(["convert", "vega", "--src", str(src), "--out", str(tmp_path / "out"), "--max-shard-size", "1MB",
               "--set", "vae_image_max_size=64", "--set", "vit_image_max_size=56"])
    assert rc == 0 and "0 created fresh" in capsys.readouterr().out
    assert torch.equal(_written(tmp_path / "out" / "model")["embed2act.weight"], sd["embed2act.weight"])
    rc = main(["convert", "bagel", "--src", str(write_release(tmp_path / "b")), "--out", str(tmp_path / "out_b"),
               "--act-hidden-size", "16", "--act-intermediate-size", "32", "--dtype", "bf16"])
    assert rc == 0 and VegaModel.from_pretrained(tmp_path / "out_b" / "model").dtype == torch.bfloat16
    for folder in ("out", "out_b"):  # both commands write the release's conventions (issue 16)
        written = json.loads((tmp_path / folder / "model" / "config.json").read_text())
        assert (written["action_marker_expert"], written["image_resample"], written["vit_input"],
                written["prompt_trailing_space"]) == ("und", "pil_bicubic", "vae_image", True), folder


def test_model_tensors_are_not_all_equal_sizes():
    """Guard for the memory test: the fixture has a few large tables and many small tensors."""
    sizes = sorted(t.numel() for t in model_tensors("bagel").values())
    assert sizes[-1] > 100 * sizes[len(sizes) // 2]


@pytest.mark.parametrize("converted", ["bagel"], indirect=True)  # the folder layout does not depend on it
def test_converted_folder_is_a_vega_pipeline(converted, tmp_path):
    import numpy as np

    from vega_hf.pipelines.vega.pipeline_vega import VegaPipeline

    layout, src, out, result = converted
    pipe = VegaPipeline.from_pretrained(out)
    frames = list(np.random.default_rng(0).integers(0, 256, (4, 72, 128, 3), dtype=np.uint8))
    res = pipe(frames, "Turn left at the next intersection.", num_inference_steps=3, num_trajectories=2,
               generate_future_image=True, future_num_inference_steps=2, output_type="np",
               generator=torch.Generator().manual_seed(0))
    assert res.trajectories.shape == (1, 2, 8, 3) and np.isfinite(res.trajectories).all()
    assert res.future_images.shape == (1, 32, 64, 3)
    pipe.save_pretrained(tmp_path / "resaved")  # the converted folder is what save_pretrained writes
    for name in ("model_index.json", "scheduler/scheduler_config.json"):
        mine, theirs = (json.loads((d / name).read_text()) for d in (out, tmp_path / "resaved"))
        theirs.pop("_name_or_path", None)  # added by from_pretrained
        assert mine == theirs, name
    assert (out / "vega_pipeline.py").read_text() == (tmp_path / "resaved" / "vega_pipeline.py").read_text()


def test_a_table_with_other_conventions_is_kept_but_warned_about(tmp_path, caplog):
    import numpy as np
    from test_conversion_fixtures import np_sincos_1d

    half = LLM["hidden_size"] // 2
    rows, cols = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    swapped = np.concatenate([np_sincos_1d(rows, half), np_sincos_1d(cols, half)], axis=1)  # row first: wrong
    table = torch.from_numpy(swapped).float()
    src = write_release(tmp_path / "rel", extra={"latent_pos_embed.pos_embed": table})
    with caplog.at_level("WARNING", logger="vega_hf.conversion.convert"):
        result = _convert("bagel", src, tmp_path / "out")
    assert result.table_deviation["latent_pos_embed.pos_embed"] > 0.5
    assert "latent_pos_embed.pos_embed differs from VegaModel's sin-cos table" in caplog.text
    assert torch.equal(_written(tmp_path / "out" / "model")["latent_pos_embed.pos_embed"], table)


def test_converted_config_states_the_release_conventions(converted):
    """Issue 16: both converters write the authors' inference conventions into config.json explicitly (not by
    relying on VegaConfig's defaults), and a loaded folder keeps them."""
    layout, src, out, result = converted
    written = json.loads((out / "model" / "config.json").read_text())
    want = {"action_marker_expert": "und", "image_resample": "pil_bicubic", "vit_input": "vae_image",
            "prompt_trailing_space": True, "vega_hf_convention_version": 2}
    assert {k: written.get(k) for k in want} == want, layout
    cfg = VegaModel.from_pretrained(out / "model").config
    assert {k: getattr(cfg, k) for k in want} == want
    assert written["default_instruction"] == "Drive smoothly and safely according to the observations. "


def test_convention_fields_can_be_overridden_and_are_checked(tmp_path):
    src = write_release(tmp_path / "rel", layout="vega")
    convert_vega(src, tmp_path / "out", overrides={**SMALL_IMAGES, "prompt_trailing_space": False})
    assert json.loads((tmp_path / "out" / "model" / "config.json").read_text())["prompt_trailing_space"] is False
    with pytest.raises(ValueError, match="image_resample"):
        convert_vega(src, tmp_path / "out2", overrides={**SMALL_IMAGES, "image_resample": "lanczos"})
    assert not (tmp_path / "out2").exists()
