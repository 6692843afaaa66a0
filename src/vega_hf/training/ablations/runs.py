"""One run of the ablation study: train (or resume) its model, then plan and score the test examples with it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

from .data import test_examples, training_data
from .plan import ARM_BY_NAME, Run

if TYPE_CHECKING:
    from .study import StudySettings


# -------------------------------------------------------------------------------------------- training
def vega_overrides(run: Run, settings: StudySettings, data: Path, folder: Path) -> list[str]:
    """The recipe overrides of one Vega training."""
    arm, steps = ARM_BY_NAME[run.arm.trains] if run.arm.trains else run.arm, run.steps
    if settings.smoke:
        from ...testing_utils import tiny_overrides

        assets = settings.out / "data" / "smoke_assets"
        base = [o for o in tiny_overrides(str(data), str(folder), arm.model, steps)
                if not o.startswith(("export.", "training.resume", "training.checkpoint_every", "tokenizer.", "vae."))]
        # 1-2 steps: no EMA copy and no latent cache (encoding the 2 rows of a step on the fly is cheaper).
        base += [f"tokenizer.path={assets / 'tokenizer'}", f"vae.path={assets / 'vae'}", "ema.enabled=false",
                 "data.precompute_latents=false"]
    else:
        base = [f"tokenizer.path={settings.assets}/tokenizer", f"vae.path={settings.assets}/vae", "data.source=disk",
                f"data.path={data}", "data.split=train", f"training.max_steps={steps}",
                f"training.output_dir={folder}", f"training.log_every={max(1, steps // 100)}",
                f"schedule.warmup_steps={round(steps * 300 / 3500)}"]
        base += [f"model.config.{k}={json.dumps(v)}" for k, v in arm.model.items()]
    return base + [f"training.seed={run.seed}", "training.resume=auto", "training.keep_checkpoints=1",
                   f"training.checkpoint_every={max(1, steps // 5)}", "export.enabled=true",
                   f"export.dir={folder / 'pipeline'}", "export.sampling={}", "export.model_card=null"]


def train_run(run: Run, settings: StudySettings, root: Path, should_stop=None) -> bool:
    """Train (or resume) the run's model unless it is there; returns False when ``should_stop`` interrupted."""
    folder = settings.out / "train" / run.training
    if _model_dir(run, settings).joinpath("config.json" if run.arm.kind == "vla" else "model_index.json").is_file():
        return True
    data = training_data(root, run.arm.fraction, settings.out)
    start = time.perf_counter()
    if run.arm.kind == "vla":
        done = _train_vla(run, settings, data, folder, should_stop)
    else:
        from ..config import load_train_config
        from ..loop import train

        cfg = load_train_config(settings.recipe, vega_overrides(run, settings, data, folder))
        done = not train(cfg, should_stop=None if should_stop is None else lambda s: should_stop(s.step)).stopped_early
    _add_seconds(folder / "study_seconds.json", time.perf_counter() - start)
    return done


def _train_vla(run: Run, settings: StudySettings, data: Path, folder: Path, should_stop) -> bool:
    import datasets
    import torch
    from transformers import AutoTokenizer

    from ...models.vla_baseline import VlaBaselineModel, VlaTrainSettings, train_vla
    from ...models.vla_baseline.configuration_vla import (
        SIM_ACTION_SPACE,
        VlaBaselineConfig,
        tiny_qwen2_5_vl_config,
    )
    from ...models.vla_baseline.modeling_vla import prepare_tokenizer, token_ids

    assets = settings.out / "data" / "smoke_assets" if settings.smoke else settings.assets
    tok = prepare_tokenizer(AutoTokenizer.from_pretrained(str(assets / "tokenizer")))
    if settings.smoke:
        size, width = {}, (56, 28)
    else:  # the width and depth of the Vega arms' und expert, its ViT's size
        size, width = {"hidden_size": 128, "layers": 4, "heads": 4, "vision_hidden": 64, "vision_depth": 2}, (112, 56)
    torch.manual_seed(run.seed)
    config = VlaBaselineConfig(vlm=tiny_qwen2_5_vl_config(token_ids(tok), **size), image_size=width,
                               head_hidden=256 if not settings.smoke else 32, **SIM_ACTION_SPACE)
    model = VlaBaselineModel(config).attach_tokenizer(tok)
    steps = run.steps
    vla = VlaTrainSettings(steps=steps, batch_size=2 if settings.smoke else 8, lr=1e-3, seed=run.seed,
                           warmup_steps=0 if settings.smoke else round(steps * 300 / 3500),
                           checkpoint_every=max(1, steps // 5), log_every=max(1, steps // 100), output_dir=str(folder))
    rows = datasets.load_from_disk(str(data))["train"]
    return not train_vla(model, rows, vla, should_stop)["stopped_early"]


def _model_dir(run: Run, settings: StudySettings) -> Path:
    return settings.out / "train" / run.training / ("model" if run.arm.kind == "vla" else "pipeline")


def _add_seconds(path: Path, seconds: float) -> None:
    from ...utils.io import atomic_write_text

    total = json.loads(path.read_text())["seconds"] if path.is_file() else 0.0
    atomic_write_text(path, json.dumps({"seconds": round(total + seconds, 2)}))


# ------------------------------------------------------------------------------------------ evaluation
def evaluate_run(run: Run, settings: StudySettings, root: Path) -> None:
    """Plan and score the test examples with the run's model; writes ``<out>/eval/<run>/summary.json`` etc."""
    from ...eval.baselines import PipelinePlanner
    from ...eval.runner import EvalConfig, Method, evaluate_resumable
    from ...eval.tables import write_results

    arm, folder = run.arm, settings.out / "eval" / run.name
    examples = test_examples(root, 1 if settings.smoke else settings.eval_examples)
    if arm.kind == "vla":
        from ...models.vla_baseline import VlaBaselineModel, VlaPlanner

        planner = VlaPlanner(VlaBaselineModel.from_pretrained(str(_model_dir(run, settings))))
    else:
        from ...pipelines.vega.pipeline_vega import VegaPipeline

        pipe = VegaPipeline.from_pretrained(str(_model_dir(run, settings)))
        pipe.set_progress_bar_config(disable=True)
        kwargs = {"select": "medoid"} if arm.select == "medoid" else {}
        planner = PipelinePlanner(pipe, seed=run.seed, **kwargs, **({"num_inference_steps": 2} if settings.smoke else {}))
    methods = [Method("model", planner, "given", arm.num_trajectories, arm.label)]
    config = EvalConfig(select="pdm" if arm.select == "pdm" else "first", batch_size=settings.batch_size, progress=False)
    fingerprint = {"run": run.name, "examples": len(examples), "select": arm.select, "smoke": settings.smoke}
    start = time.perf_counter()
    result = evaluate_resumable(examples, methods, config, folder / "progress.jsonl", fingerprint)
    meta = {"run": run.name, "arm": arm.name, "examples": len(examples), "seconds": round(time.perf_counter() - start, 1)}
    write_results(folder, result.rows, result.summary, meta)  # summary.json: this run is finished
    (folder / "progress.jsonl").unlink(missing_ok=True)
