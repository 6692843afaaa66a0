"""Model cards generated from a run: ``run_info.json`` (written at export) plus, when available, the
``summary.json`` of ``vega-hf evaluate`` runs. The card is a ``huggingface_hub.ModelCard``: front matter from
``ModelCardData`` (license, base_model, datasets, tags, pipeline_tag, library_name and the first evaluation's
figures as ``model-index``, see :mod:`vega_hf.utils.hub`) and a body following the usual sections
(LeRobot-style): what it is, how it was trained (data, steps, hardware), how it was evaluated, known limits.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

TEMPLATE = """# {name}

{description}

## Model
- Vega Mixture-of-Transformers, {layers} layers, experts {experts} (widths {widths}); planner expert `{planner}`,
  world model `{world_model}`, history actions `{history_actions}`, action prior {action_prior}.
- Parameters: {params_total:,} ({params_trainable:,} trained).
- Inputs: 4 front-camera frames (VAE {vae_image} px, ViT {vit_image} px long side) and an instruction; output: an
  8-step plan (0.5 s steps, 4 s) and optionally the predicted front image at the end of the plan.
- Tokenizer: byte-level BPE, {vocab_size} tokens. VAE: diffusers `AutoencoderKL` (frozen during training).
- Load: `VegaPipeline.from_pretrained(folder)`. Planning defaults of the folder: {sampling}.

## Training
- Recipe: `{recipe}`; data: {data}.
- {steps:,} optimiser steps, global batch {global_batch}, {samples:,} samples ({epochs:.1f} epochs), {seconds}.
- Optimiser: AdamW lr {lr:g}, betas {betas}, eps {eps:g}, weight decay {wd:g}, clip {clip:g}; schedule
  `{schedule}` with {warmup} warm-up steps; EMA decay {ema} (the exported weights are the EMA).
- Hardware: {device}, {hardware}.
{lora}- Final training losses (mean of the last logged steps): {losses}.
{notes}
## Evaluation
{evaluation}

## Limits
- Trained and evaluated on InstructScene-Sim only when the data above says so: a procedural world, not real
  camera data; NAVSIM numbers need a model trained on NAVSIM.
- Instruction following ("instr. followed") compares the rule-based labels (speed, turn, lane change) of the
  4 s plan with those of the ground-truth future over the same 4 s, on the axes the instruction asks for
  (all three for a rule-based sentence, the intent's axes for a sim phrase); default-instruction examples
  ask for nothing and are not counted. "All axes" also scores what no instruction asked (e.g. how fast
  the default driver goes), over every example.
- Rows with selection `pdm`, where present, pick the best of N with the PDM scorer, which reads the
  ground-truth scene (an oracle). Rows with selection `planner (N=...)` take the pipeline's own choice
  (e.g. the medoid of the N plans), which uses no ground truth.
"""


def _fmt_seconds(s: float) -> str:
    return f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def evaluation_markdown(evaluations: dict | None) -> str:
    """{title: summary.json content} -> Markdown tables (``vega-hf evaluate``'s own format)."""
    if not evaluations:
        return "Not evaluated yet: run `vega-hf evaluate --pipeline <this folder>` and regenerate the card.\n"
    from ..eval.tables import summary_to_markdown

    parts = []
    for title, summary in evaluations.items():
        parts.append(f"### {title}\n\n" + summary_to_markdown(summary["methods"], summary.get("meta")))
    return "\n".join(parts)


def _model_field(info, name: str, default):
    """``name`` of the run's model (run_info files written before the field existed: from the recipe, else
    ``default``)."""
    if name in info["model"]:
        return info["model"][name]
    recipe_model = ((info.get("config") or {}).get("model") or {}).get("config") or {}
    return recipe_model.get(name, default)


def _sampling(info) -> str:
    """The folder's planning settings where they differ from the paper's (run_info files written before they
    were stored: the recipe's)."""
    from ..pipelines.vega.input_checks import PAPER_SAMPLING

    recipe = ((info.get("config") or {}).get("export") or {}).get("sampling") or {}
    stored = info.get("sampling") or {**PAPER_SAMPLING, **recipe}
    own = [f"`{k}` {v}" for k, v in stored.items() if PAPER_SAMPLING.get(k) != v]
    return ", ".join(own) + " (the rest as in the paper)" if own else "the paper's"


def _action_space(info) -> str:
    knee = _model_field(info, "action_dx_knee", None)
    return f"`{_model_field(info, 'action_prior', 'mean')}`" + ("" if knee is None else f", dx companded below {knee} m")


_DISTRIBUTED = {"NO": "no distributed backend", "MULTI_CPU": "DDP on CPU (gloo)", "MULTI_GPU": "DDP",
                "DEEPSPEED": "DeepSpeed", "FSDP": "FSDP"}
_PRECISION = {"no": "full precision (fp32)", "bf16": "bf16 mixed precision", "fp16": "fp16 mixed precision",
              "fp8": "fp8 mixed precision"}


def hardware_text(hardware: dict) -> str:
    """``"1 process, no distributed backend, full precision (fp32)"`` from run_info's ``hardware``."""
    n = int(hardware["num_processes"])
    dist = _DISTRIBUTED.get(hardware["distributed_type"], hardware["distributed_type"])
    mp = _PRECISION.get(str(hardware["mixed_precision"]), f"mixed precision {hardware['mixed_precision']}")
    return f"{n} process{'' if n == 1 else 'es'}, {dist}, {mp}"


def lora_text(config: dict) -> str:
    """The card's LoRA line (empty for a full fine-tune / training from scratch)."""
    lora = config.get("lora") or {}
    if not lora.get("enabled"):
        return ""
    saved = f"; also trained in full: {', '.join(lora['modules_to_save'])}" if lora.get("modules_to_save") else ""
    return (f"- Fine-tuning: LoRA (peft), rank {lora['r']}, alpha {lora['alpha']:g}, dropout {lora['dropout']:g}, "
            f"on {', '.join(lora['modules'])} of the {', '.join(lora['experts'])} expert(s){saved}; every other "
            "weight frozen. The adapter is in `lora_adapter/`; the exported weights have it merged.\n")


def base_model(config: dict) -> str | None:
    """The Hub id the run started from: ``model.pretrained`` when it names a repo (not a local folder)."""
    pretrained = ((config.get("model") or {}).get("pretrained"))
    if not pretrained or os.path.exists(pretrained) or pretrained.startswith((".", "/", "~")):
        return None
    return pretrained if pretrained.count("/") == 1 else None


def render_card_body(info: dict, evaluations: dict | None = None, description: str | None = None) -> str:
    """The card's Markdown body from a ``run_info`` dict (see :func:`vega_hf.training.export.run_info`)."""
    c, m, t, h = info["config"], info["model"], info["training"], info["hardware"]
    data = info["data"]
    src = {"sim": f"InstructScene-Sim `{data['sim_config']}` (built by the sim builder)",
           "disk": f"the saved dataset `{data.get('path')}`"}.get(data["source"], data["source"])
    losses = ", ".join(f"{k} {v:.4f}" for k, v in t.get("mean_last_10", {}).items() if math.isfinite(v)) or "n/a"
    notes = f"- Notes: {info['notes'].strip()}\n" if info.get("notes", "").strip() else ""
    return TEMPLATE.format(
        name=info["name"], description=description or "A Vega planner trained with the vega-hf recipe.",
        layers=m["layers"], experts=", ".join(m["experts"]), widths=m["widths"], planner=m["planner_expert"],
        world_model=m["world_model"], history_actions=m["history_actions"], action_prior=_action_space(info),
        params_total=m["parameters"]["total"], params_trainable=m["parameters"]["trainable"],
        vae_image=m["vae_image"], vit_image=m["vit_image"], vocab_size=m["vocab_size"],
        recipe=info.get("recipe") or "(in code)", data=f"{src}, split `{data['split']}`, {data['examples']:,} examples",
        steps=t["steps"], global_batch=t["global_batch"], samples=t["samples_seen"], epochs=t["epochs"],
        seconds=_fmt_seconds(t["seconds"]), lr=c["optim"]["lr"], betas=tuple(c["optim"]["betas"]),
        eps=c["optim"]["eps"], wd=c["optim"]["weight_decay"], clip=c["optim"]["max_grad_norm"],
        schedule=c["schedule"]["name"], warmup=c["schedule"]["warmup_steps"],
        ema=c["ema"]["decay"] if c["ema"]["enabled"] else "(off)", device=h["device"], hardware=hardware_text(h),
        lora=lora_text(c), losses=losses, notes=notes, evaluation=evaluation_markdown(evaluations),
        sampling=_sampling(info),
    )


def card_data(info: dict, evaluations: dict | None = None):
    """``ModelCardData`` of a run: license, base_model, datasets, tags, pipeline_tag, library_name and, from
    the FIRST evaluation (this model's own; later ones are ablations / other folders), its ``vega`` row as
    ``model-index``."""
    from huggingface_hub import ModelCardData

    from ..utils import hub

    source = "sim" if info["data"]["source"] in ("sim", "disk") else "navsim"
    tags = hub.MODEL_TAGS + (["lora"] if (info["config"].get("lora") or {}).get("enabled") else [])
    results = []
    if evaluations:
        first = next(iter(evaluations.values()))
        if "vega" in (first.get("methods") or {}):
            results = hub.eval_results(first, "vega", source)
    return ModelCardData(license=hub.LICENSE, library_name=hub.LIBRARY_NAME, pipeline_tag=hub.PIPELINE_TAG,
                         tags=tags, datasets=[hub.DATASET_IDS[source]], base_model=base_model(info["config"]),
                         model_name=info["name"], eval_results=results or None)


def build_model_card(info: dict, evaluations: dict | None = None, description: str | None = None):
    """The ``huggingface_hub.ModelCard`` of a run (metadata + body)."""
    from ..utils.hub import model_card

    return model_card(card_data(info, evaluations), render_card_body(info, evaluations, description))


def render_model_card(info: dict, evaluations: dict | None = None, description: str | None = None) -> str:
    """The card text (YAML front matter + Markdown) of a run; see :func:`build_model_card`."""
    return build_model_card(info, evaluations, description).content


def load_evaluations(evaluations: dict | None = None, evaluations_file=None) -> dict:
    """{title: summary} from {title: path to summary.json} and / or a file ``{"evaluations": {title: summary},
    "description": optional opening paragraph}`` (e.g. model_cards/vega-sim.evaluations.json)."""
    loaded = {}
    if evaluations_file is not None:
        doc = json.loads(Path(evaluations_file).read_text(encoding="utf-8"))
        if not isinstance(doc.get("evaluations"), dict):
            raise ValueError(f"evaluations_file: {evaluations_file} has no 'evaluations' mapping")
        loaded.update(doc["evaluations"])
    loaded.update({k: json.loads(Path(p).read_text(encoding="utf-8")) for k, p in (evaluations or {}).items()})
    return loaded


def write_model_card(run_info_path, out_path, evaluations: dict | None = None, description: str | None = None,
                     evaluations_file=None):
    """Read ``run_info.json`` and the evaluation summaries ({title: path to summary.json}, and / or an
    ``evaluations_file``, whose ``description`` is used when none is given), write the card atomically;
    returns its path."""
    info = json.loads(Path(run_info_path).read_text(encoding="utf-8"))
    from ..utils.io import atomic_write_text

    if description is None and evaluations_file is not None:  # the file may carry the card's opening paragraph
        description = json.loads(Path(evaluations_file).read_text(encoding="utf-8")).get("description")

    text = render_model_card(info, load_evaluations(evaluations, evaluations_file), description)
    return atomic_write_text(out_path, text)
