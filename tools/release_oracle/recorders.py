"""Instance-level wrappers that record what the authors' inferencer computes (their classes untouched).

Each wrapper replaces one attribute of one object (a transform, the VAE's ``encode``, a Bagel method) and
appends to a :class:`Log`. Branch velocities are read with forward hooks on the heads (``embed2act`` for
actions, ``llm2vae`` for images), which their ``_forward_flow*`` call once per CFG branch in a fixed order:
cond, no-text, no-image (actions); cond, no-text, no-image, no-action (images).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch


class Log(defaultdict):
    def __init__(self):
        super().__init__(list)


class RecordingTransform:
    """Wraps their ``ImageTransform``: logs the uint8 resized image and the normalised tensor of every call."""

    def __init__(self, inner, log: Log, name: str):
        self.inner, self.log, self.name = inner, log, name
        self.resize_transform = inner.resize_transform  # their inferencer calls it directly

    def __call__(self, img, img_num=1):
        out = self.inner(img, img_num=img_num)
        self.log[f"{self.name}_uint8"].append(torch.from_numpy(np.asarray(self.inner.resize_transform(img)).copy()))
        self.log[f"{self.name}_pixels"].append(out.clone())
        return out


def record_vae(vae, log: Log) -> None:
    orig = vae.encode

    def encode(x):
        z = orig(x)
        log["vae_latent"].append(z.detach().clone())
        return z

    vae.encode = encode


def record_vit(model, log: Log):
    return model.vit_model.register_forward_hook(lambda m, a, out: log["vit_output"].append(out.detach().clone()))


def inject_noise(model, noises: dict) -> None:
    """Replace the initial noise their ``prepare_act_latent`` / ``prepare_vae_latent`` draw with ``torch.randn``
    by ``noises["action"]`` (T, A) / ``noises["image"]`` (tokens, p p C), set before each call."""
    act, img = model.prepare_act_latent, model.prepare_vae_latent

    def prepare_act_latent(*a, **k):
        out = act(*a, **k)
        assert out["packed_act_init_noises"].shape == noises["action"].shape
        out["packed_act_init_noises"] = noises["action"].clone()
        return out

    def prepare_vae_latent(*a, **k):
        out = img(*a, **k)
        assert out["packed_init_noises"].shape == noises["image"].shape
        out["packed_init_noises"] = noises["image"].clone()
        return out

    model.prepare_act_latent, model.prepare_vae_latent = prepare_act_latent, prepare_vae_latent


def record_flow(model, log: Log) -> None:
    """Per denoising step: x_t, t, every branch's raw velocity and the guided velocity (actions and images)."""
    heads = []
    model.embed2act.register_forward_hook(lambda m, a, out: heads.append(out.detach().clone()))
    model.llm2vae.register_forward_hook(lambda m, a, out: heads.append(out.detach().clone()))
    flow_act, flow_img = model._forward_flow_action, model._forward_flow

    def forward_flow_action(**kw):
        heads.clear()
        v = flow_act(**kw)
        log["act_xt"].append(kw["x_t"].clone())
        log["act_t"].append(kw["action_timestep"][:1].clone())
        log["act_branches"].append(torch.stack(heads))
        log["act_guided"].append(v.detach().clone())
        return v

    def forward_flow(**kw):
        heads.clear()
        v = flow_img(**kw)
        idx = kw["packed_vae_token_indexes"]
        log["img_xt"].append(kw["x_t"].clone())
        log["img_t"].append(kw["timestep"][:1].clone())
        log["img_branches"].append(torch.stack([h[idx] for h in heads]))
        log["img_guided"].append(v.detach().clone())
        return v

    model._forward_flow_action, model._forward_flow = forward_flow_action, forward_flow


def cache_tensors(ctx: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """A context's NaiveCache as (layers, seq, kv_heads, head_dim) keys and values (RoPE applied to keys)."""
    cache = ctx["past_key_values"]
    n = cache.num_layers
    return (torch.stack([cache.key_cache[i] for i in range(n)]), torch.stack([cache.value_cache[i] for i in range(n)]))


def record_contexts(inferencer, log: Log) -> None:
    """Log the contexts handed to ``gen_action`` / ``gen_image`` (cond and each CFG pre-context)."""
    gen_action, gen_image = inferencer.gen_action, inferencer.gen_image

    def grab(prefix, kw, ctx):
        entry = {"cond": ctx}
        for name, key in (("no_text", "cfg_text_precontext"), ("no_image", "cfg_img_precontext"),
                          ("no_action", "cfg_act_precontext")):
            if kw.get(key) is not None:
                entry[name] = kw[key]
        log[prefix].append({k: {"kv_lens": list(v["kv_lens"]), "ropes": list(v["ropes"]), "kv": cache_tensors(v)}
                            for k, v in entry.items()})

    def action(num_action_tokens, gen_context, **kw):
        grab("action_contexts", kw, gen_context)
        return gen_action(num_action_tokens, gen_context, **kw)

    def image(image_shape, gen_context, **kw):
        grab("image_contexts", kw, gen_context)
        return gen_image(image_shape, gen_context, **kw)

    inferencer.gen_action, inferencer.gen_image = action, image
