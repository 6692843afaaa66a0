"""Golden test against the authors' own code: a converted release checkpoint plans and imagines what the
release's inferencer does (issue 16).

The fixtures in ``tests/fixtures/release_oracle/`` were recorded by ``tools/release_oracle/run_oracle.py``: the
authors' public code (github zuosc19/Vega) run on a CPU in float32 with run-time patches only, on a tiny
checkpoint built with their classes and saved in the release layout (``release/``), with synthetic frames
(``frames/``), one instruction and injected noise. Here that checkpoint goes through ``vega-hf convert vega``
and the converted pipeline runs on the same frames, prompt and noise; every stage is compared:

    preprocessed images (VAE-size and ViT input, uint8 PIL bicubic)      exact (1e-6)
    VAE latents (posterior mean), ViT outputs, KV cache of each context  1e-4
    per-step velocities of every CFG branch, guided velocities           1e-4
    final normalised actions and poses                                   1e-4
    future image: branch velocities, latents per step, decoded pixels    1e-3

The release puts the no-image context's text at RoPE id 0 (vega-hf keeps the dropped frames' ids, 8 here);
attention only sees relative positions, so the keys are compared after rotating vega-hf's back by the offset.
The same checkpoint without its act expert goes through ``vega-hf convert bagel``: its prefix (everything before
the first action token) must match too. Negative controls: each of the five differences of issue 16,
reintroduced alone, must break the comparison at the stage it touches.
The training loss of one sample packed by their data code is in test_release_parity_training.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

import vega_hf.pipelines.vega.pipeline_vega as pv
from vega_hf import VegaPipeline
from vega_hf.commands.cli import main as cli_main
from vega_hf.models.vega import modeling_vega
from vega_hf.models.vega.image_processing import patchify, preprocess_frames
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import clean_action_block, noisy_image_block
from vega_hf.models.vega.tokenization import tokenize_prompt

FIX = Path(__file__).parent / "fixtures" / "release_oracle"
META = json.loads((FIX / "oracle.json").read_text())
TOL = {"pixels": 1e-6, "encoders": 1e-4, "kv": 1e-4, "action": 1e-4, "image": 1e-3}
SETTINGS = dict(num_inference_steps=20, timestep_shift=3.0, text_guidance_scale=4.0, image_guidance_scale=2.0,
                num_trajectories=1)  # their inference_action.py; the future image: scales 4 / 2 / 2, shift 3


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The committed release checkpoint through the CLI (``vega-hf convert vega``), float32 kept."""
    out = tmp_path_factory.mktemp("release_parity") / "pipe"
    assert cli_main(["convert", "vega", "--src", str(FIX / "release"), "--out", str(out), "--dtype", "fp32"]) == 0
    return out


ACT_KEYS = ("_moe_act", "act2embed", "embed2act", "action_time_embedder", "action_pos_embed")


@pytest.fixture(scope="module")
def converted_bagel(tmp_path_factory):
    """The same checkpoint without its act expert (a BAGEL-7B-MoT folder) through ``vega-hf convert bagel``."""
    from safetensors.torch import save_file

    root = tmp_path_factory.mktemp("release_parity_bagel")
    src = root / "bagel"
    shutil.copytree(FIX / "release", src)
    sd = load_file(str(src / "ema.safetensors"))
    save_file({k: v for k, v in sd.items() if not any(a in k for a in ACT_KEYS)}, str(src / "ema.safetensors"))
    assert cli_main(["convert", "bagel", "--src", str(src), "--out", str(root / "pipe"), "--dtype", "fp32",
                     "--act-hidden-size", "16", "--act-intermediate-size", "32"]) == 0  # tiny widths
    return root / "pipe"


def frames(scene: str) -> list:
    return [Image.open(FIX / "frames" / f"{scene}_{k}.png").convert("RGB") for k in range(4)]


class Recorder:
    """Captures the package's intermediate tensors of one pipeline call (wrapping names in pipeline_vega)."""

    def __init__(self, monkeypatch):
        self.log = {"act": [], "img": [], "vit": [], "cb": []}
        guide_a, guide_i, build, vit = pv.guide_actions, pv.guide_image, pv.build_prefix, modeling_vega.encode_vit_patches

        def guide_actions(cond, no_text=None, no_image=None, *a, **k):
            v = guide_a(cond, no_text, no_image, *a, **k)
            self.log["act"].append((torch.stack([cond, no_text, no_image], 1), v))
            return v

        def guide_image(cond, no_text=None, no_image=None, no_action=None, *a, **k):
            v = guide_i(cond, no_text, no_image, no_action, *a, **k)
            self.log["img"].append((torch.stack([cond, no_text, no_image, no_action], 1), v))
            return v

        def build_prefix(*a, **k):
            self.evaluator, self.table = build(*a, **k)
            return self.evaluator, self.table

        def encode_vit_patches(*a, **k):
            out = vit(*a, **k)
            self.log["vit"].append(out)
            return out

        monkeypatch.setattr(pv, "guide_actions", guide_actions)
        monkeypatch.setattr(pv, "guide_image", guide_image)
        monkeypatch.setattr(pv, "build_prefix", build_prefix)
        monkeypatch.setattr(modeling_vega, "encode_vit_patches", encode_vit_patches)

    def callback(self, pipe, step, timestep, tensors):
        self.log["cb"].append({k: v.clone() for k, v in tensors.items()})
        return tensors


def unpatchify_release(tokens: torch.Tensor, grid) -> torch.Tensor:
    """The release's token layout (h w, p p C) ("hwpqc", patch 2) -> (C, 2h, 2w) latents."""
    h, w = grid
    return torch.einsum("hwpqc->chpwq", tokens.reshape(h, w, 2, 2, -1)).reshape(-1, 2 * h, 2 * w)


def rotate_keys(keys: torch.Tensor, offset: int, theta: float) -> torch.Tensor:
    """Apply RoPE (Qwen2's rotate-half convention) for a position ``offset`` to keys (..., d)."""
    d = keys.shape[-1]
    inv = 1.0 / theta ** (torch.arange(0, d, 2, dtype=torch.float64) / d)
    ang = torch.cat([inv, inv]) * offset
    half = torch.cat([-keys[..., d // 2:], keys[..., : d // 2]], dim=-1)
    return (keys.double() * ang.cos() + half.double() * ang.sin()).to(keys.dtype)


def run_package(pipe, scene: str, monkeypatch, image: bool):
    """One converted-pipeline call on the oracle's frames / instruction / noise; returns (fixture, output,
    recorder)."""
    fx = load_file(str(FIX / f"{scene}.safetensors"))
    rec = Recorder(monkeypatch)  # wraps what pipeline_vega holds now (a negative control patches it before)
    kw = dict(SETTINGS, latents=fx["action_noise"][None, None], output_type="pt", callback_on_step_end=rec.callback,
              callback_on_step_end_tensor_inputs=["latents", "future_image_latents"])
    if image:
        grid = META["scenes"][scene]["latent_grid"]
        kw.update(generate_future_image=True, future_num_inference_steps=META["scenes"][scene]["image_steps"],
                  future_timestep_shift=3.0, future_text_guidance_scale=4.0, future_image_guidance_scale=2.0,
                  future_action_guidance_scale=2.0, future_image_latents=unpatchify_release(fx["image_noise"], grid)[None])
    out = pipe(frames(scene), META["instruction"], **kw)
    return fx, out, rec


def _diff(a, b) -> float:
    a, b = torch.as_tensor(a).detach().double(), torch.as_tensor(b).detach().double()
    if a.shape != b.shape:
        return float("inf")
    return float((a - b).abs().max()) if a.numel() else 0.0


def compare(pipe, scene: str, monkeypatch, image: bool) -> list[tuple[str, float, float]]:
    """Every stage as (name, max |difference|, tolerance)."""
    fx, out, rec = run_package(pipe, scene, monkeypatch, image)
    cfg, meta = pipe.model.config, META["scenes"][scene]
    rows = []
    ids, _ = tokenize_prompt(cfg, pipe.tokenizer, META["instruction"])
    rel_ids = [META["new_token_ids"]["bos_token_id"], *meta["prompt_ids"], META["new_token_ids"]["eos_token_id"]]
    rows.append(("prompt token ids", 0.0 if ids == rel_ids else float("inf"), 0.0))
    vae_px, vit_px = preprocess_frames(frames(scene), cfg)
    for name, px in (("vae", vae_px), ("vit", vit_px)):
        ref = (fx[f"{name}_uint8"].permute(0, 3, 1, 2).double() / 255 - 0.5) / 0.5
        rows.append((f"{name} input pixels", _diff(px[meta["uint8_frames"]], ref), TOL["pixels"]))
    with torch.no_grad():
        lat, _ = pipe.encode_history([frames(scene)])
    rows.append(("VAE latents", _diff(lat[0], fx["vae_latent"]), TOL["encoders"]))
    vit = rec.log["vit"][0] if rec.log["vit"] else torch.empty(0)
    rows.append(("ViT outputs", _diff(vit.reshape(fx["vit_output"].shape) if vit.numel() == fx["vit_output"].numel()
                                      else vit, fx["vit_output"]), TOL["encoders"]))
    rows += kv_rows(pipe, rec, fx, meta)
    steps = min(len(rec.log["act"]), fx["act_guided"].shape[0])
    for i in range(steps):
        branches, v = rec.log["act"][i]
        rows.append((f"action step {i} branches (cond, no-text, no-image)", _diff(branches[0, :, 0], fx["act_branches"][i]),
                     TOL["action"]))
        rows.append((f"action step {i} guided velocity", _diff(v[0, 0], fx["act_guided"][i]), TOL["action"]))
    rows.append(("final actions", _diff(torch.as_tensor(out.actions)[0, 0], fx["actions"]), TOL["action"]))
    rows.append(("poses", _diff(torch.as_tensor(out.trajectories)[0, 0], fx["poses"]), TOL["action"]))
    if image:
        rows += image_rows(pipe, rec, out, fx, meta)
    return rows


def kv_rows(pipe, rec, fx, meta) -> list:
    """Keys / values of each CFG context at the recorded rows (context columns in sequence order)."""
    rows, cache = [], rec.evaluator.cache
    state, theta = cache.state, pipe.model.config.rope_parameters["rope_theta"]
    for name in ("cond", "no_text", "no_image"):
        ctx = rec.table.index[0][name]
        cols = state.visible[ctx].nonzero()[:, 0]
        ref = meta["action_contexts"][name]
        if len(cols) != ref["length"]:
            rows.append((f"KV {name} length {len(cols)} vs {ref['length']}", float("inf"), 0.0))
            continue
        sel = cols[fx[f"kv_{name}_rows"]]
        keys = torch.stack([k[0][:, sel].permute(1, 0, 2) for k, _ in cache.key_values])  # (layers, rows, G, d)
        values = torch.stack([v[0][:, sel].permute(1, 0, 2) for _, v in cache.key_values])
        # cond / no-text must sit at the release's RoPE ids; the no-image context may be shifted as a whole (the
        # release starts its text at 0, vega-hf after the dropped frames' ids): attention sees only differences.
        offset = int(state.next_position[ctx]) - ref["ropes"][0]
        rows.append((f"KV {name} next RoPE id (offset {offset})", 0.0 if name == "no_image" or offset == 0
                     else float(offset), 0.0))
        rows.append((f"KV {name} keys", _diff(rotate_keys(keys, -offset, theta), fx[f"kv_{name}_keys"]), TOL["kv"]))
        rows.append((f"KV {name} values", _diff(values, fx[f"kv_{name}_values"]), TOL["kv"]))
    return rows


def image_rows(pipe, rec, out, fx, meta) -> list:
    rows, steps = [], fx["img_guided"].shape[0]
    img_cb = [c["future_image_latents"] for c in rec.log["cb"] if "future_image_latents" in c]
    for i in range(min(steps, len(rec.log["img"]))):
        branches, v = rec.log["img"][i]
        if i == 0:
            rows.append(("image step 0 branches (cond, no-text, no-image, no-action)", _diff(branches[0],
                                                                                             fx["image_branches_step0"]),
                         TOL["image"]))
        rows.append((f"image step {i} guided velocity", _diff(v[0], fx["img_guided"][i]), TOL["image"]))
        if i + 1 < steps and i < len(img_cb):
            x = patchify(img_cb[i][0], 2)[0]
            rows.append((f"image latents after step {i}", _diff(x, fx["img_xt"][i + 1]), TOL["image"]))
    final = img_cb[-1][0] if img_cb else torch.empty(0)
    rows.append(("image final latents", _diff(final, fx["image_latent"]), TOL["image"]))
    ref = (fx["image_decoded"] * 0.5 + 0.5).clamp(0, 1)
    rows.append(("image decoded pixels", _diff(torch.as_tensor(out.future_images)[0], ref), TOL["image"]))
    return rows


def failures(rows) -> list:
    return [r for r in rows if not r[1] <= r[2]]


def report(rows) -> str:
    return "\n".join(f"{'FAIL' if not d <= t else 'ok  '} {name}: {d:.3g} (tol {t:g})" for name, d, t in rows)


def _release_grid(n: int, shift: float = 3.0) -> torch.Tensor:
    """The release's grid: linspace(1, 0, n) then t' = s t / (1 + (s - 1) t) (float32, as their sampler)."""
    t = torch.linspace(1, 0, n)
    return shift * t / (1 + (shift - 1) * t)


def _nested(branches: torch.Tensor, scales: tuple) -> torch.Tensor:
    """The release's ``text_channel`` CFG written out: text (renormed per token against cond), [action], image."""
    cond, no_text, no_image = branches[0], branches[1], branches[2]
    v = no_text + scales[0] * (cond - no_text)
    v = v * (cond.norm(dim=-1, keepdim=True) / (v.norm(dim=-1, keepdim=True) + 1e-8)).clamp(0, 1)
    if len(branches) == 4:
        v = branches[3] + scales[2] * (v - branches[3])
    return no_image + scales[1] * (v - no_image)


def test_fixture_follows_the_documented_release_sampler():
    """The recorded tensors obey architecture.md §8 (guards the oracle's recording, no vega-hf involved)."""
    for scene in ("wide", "odd"):
        fx = load_file(str(FIX / f"{scene}.safetensors"))
        grid = _release_grid(20)
        assert torch.allclose(fx["act_t"][:, 0], grid[:-1])
        for i in range(19):
            assert torch.allclose(_nested(fx["act_branches"][i], (4.0, 2.0)), fx["act_guided"][i], atol=1e-6)
            if i < 18:
                step = fx["act_xt"][i] - fx["act_guided"][i] * (grid[i] - grid[i + 1])
                assert torch.allclose(step, fx["act_xt"][i + 1], atol=1e-6)
        assert torch.allclose(fx["act_xt"][-1] - fx["act_guided"][-1] * grid[-2], fx["actions"], atol=1e-6)
    fx, grid = load_file(str(FIX / "wide.safetensors")), _release_grid(META["scenes"]["wide"]["image_steps"])
    assert torch.allclose(_nested(fx["image_branches_step0"], (4.0, 2.0, 2.0)), fx["img_guided"][0], atol=1e-5)
    final = fx["img_xt"][-1] - fx["img_guided"][-1] * grid[-2]
    assert torch.allclose(unpatchify_release(final, META["scenes"]["wide"]["latent_grid"]), fx["image_latent"],
                          atol=1e-6)


def test_prompt_without_instruction_matches_the_release(converted):
    """No instruction: the release formats its DEFAULT_INSTRUCTION (with its own trailing space) into the
    template and keeps the template's trailing space; the converted config does the same."""
    pipe = VegaPipeline.from_pretrained(converted)
    ids, _ = tokenize_prompt(pipe.model.config, pipe.tokenizer, None)
    special = META["new_token_ids"]
    assert ids == [special["bos_token_id"], *META["default_prompt_ids"], special["eos_token_id"]]


@pytest.mark.parametrize("scene,image", [("wide", True), ("odd", False)])
def test_converted_release_matches_the_authors_code(converted, monkeypatch, scene, image):
    pipe = VegaPipeline.from_pretrained(converted)
    rows = compare(pipe, scene, monkeypatch, image)
    print(report(rows))
    assert not failures(rows), f"{scene}: stages that differ from the release:\n{report(rows)}"


def test_converted_bagel_prefix_matches_the_authors_code(converted_bagel, monkeypatch):
    """``convert bagel`` writes the same conventions: without the act expert (created fresh) the plans differ,
    but everything before the first action token (prompt, preprocessing, encoders, the KV cache of every CFG
    context) is the release's."""
    rows = compare(VegaPipeline.from_pretrained(converted_bagel), "odd", monkeypatch, image=False)
    prefix = [r for r in rows if not r[0].startswith(("action", "final", "poses", "image"))]
    assert len(prefix) == 14 and not failures(prefix), report(prefix)


# ------------------------------------------------------------------------------------------ negative controls
def guide_image_v01(v_cond, v_notext=None, v_noimg=None, v_noact=None, text_scale=4.0, image_scale=2.0,
                    action_scale=2.0, renorm_min=0.0):
    """vega-hf 0.1's image CFG: text, then image, then action, one renorm over all tokens and channels."""
    v = v_cond
    if v_notext is not None:
        v = v_notext + text_scale * (v_cond - v_notext)
    if v_noimg is not None:
        v = v_noimg + image_scale * (v - v_noimg)
    if v_noact is not None:
        v = v_noact + action_scale * (v - v_noact)
    ratio = torch.linalg.vector_norm(v_cond, dim=(-2, -1), keepdim=True) / torch.linalg.vector_norm(
        v, dim=(-2, -1), keepdim=True)
    return v * ratio.clamp(renorm_min, 1.0)


def future_chunk_v01(self, evaluator, table, plans, noise, names, with_plan, t0):
    """vega-hf 0.1's image contexts: the no-action image after a dropped action block (RoPE id r + 1)."""
    config, b = self.model.config, noise.shape[0]
    clean = pack([[clean_action_block(config, plans[i])] for i in range(b) for _ in with_plan], config,
                 prefix=evaluator.state, contexts=table.ids(with_plan))
    base = evaluator.state.num_contexts
    ext = evaluator.extend(self._place(evaluator, clean))
    seqs, ids = [], []
    for i in range(b):
        for j, name in enumerate(names):
            block = noisy_image_block(config, noise[i].cpu(), t0)
            if name == "no_action":
                seqs.append([clean_action_block(config, plans[i], dropped=True), block])
                ids.append(table.index[i]["cond"])
            else:
                seqs.append([block])
                ids.append(base + i * len(with_plan) + j)
    return ext, self._place(ext, pack(seqs, config, prefix=ext.state, contexts=ids))


# difference -> (how to reintroduce it, scene, with image, first stage expected to break)
CONTROLS = {
    "markers through the act expert": (("config", "action_marker_expert", "act"), "odd", False,
                                       "action step 0 branches"),
    "torch antialiased float resampling": (("config", "image_resample", "torch_bicubic_antialias"), "odd", False,
                                           "vae input pixels"),
    "ViT input from the full frame": (("config", "vit_input", "frame"), "odd", False, "vit input pixels"),
    "prompt rstripped at inference": (("config", "prompt_trailing_space", False), "odd", False, "prompt token ids"),
    "image CFG nesting text-image-action, global renorm": (("attr", pv, "guide_image", guide_image_v01), "wide",
                                                           True, "image step 0 guided velocity"),
    "no-action image after a dropped action (r + 1)": (("attr", VegaPipeline, "_future_chunk", future_chunk_v01),
                                                       "wide", True, "image step 0 branches"),
}


@pytest.mark.parametrize("difference", list(CONTROLS))
def test_each_release_difference_breaks_the_golden_comparison(converted, monkeypatch, difference):
    """Reintroduce one difference of issue 16 alone: the comparison must fail, first at the stage it touches."""
    how, scene, image, stage = CONTROLS[difference]
    pipe = VegaPipeline.from_pretrained(converted)
    if how[0] == "config":
        setattr(pipe.model.config, how[1], how[2])
    else:
        monkeypatch.setattr(*how[1:])
    rows = compare(pipe, scene, monkeypatch, image)
    print(report(rows))
    failed = failures(rows)
    assert failed, f"{difference}: the golden comparison still passes"
    assert failed[0][0].startswith(stage), f"{difference}: first failing stage {failed[0][0]!r}, expected {stage!r}"
