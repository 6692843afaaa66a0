"""The ablation study on InstructScene-Sim (issue 20): the arms, the run plan, and running / resuming / gathering it.

An *arm* is one row of a paper table: VegaConfig switches over the base recipe (``recipes/configs/ablation_sim.yaml``),
a training-data fraction, how its plans are chosen (N and the selection), or the VLA baseline. A *run* is
(arm, seed, fraction, budget) with a stable name; its training lives in ``<out>/train/<training name>`` (the
best-of-N arms evaluate the trained models of ``wm_plan_end`` instead of training their own) and its evaluation
in ``<out>/eval/<run name>``. A run whose ``summary.json`` exists is skipped; a training with a checkpoint is
resumed (the Vega loop's ``resume=auto``, the VLA loop's ``checkpoint/``), an evaluation from its
``progress.jsonl``. :func:`gather` writes ``results.csv`` (one row per run: arm, seed, fraction, steps, every
metric), ``comparisons.csv`` (per comparison the paper makes, the paired bootstrap of the difference on the
same test examples, :mod:`vega_hf.eval.bootstrap`), ``ablations.md`` (mean +- std over seeds beside the paper's
numbers), ``loss_curves.csv`` and, with matplotlib, the loss-curve PNGs.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..eval.bootstrap import mean_std, paired_bootstrap

GROUPS = ("world_model", "planner", "history", "best_of_n", "vla", "data")
MEAN_PRIOR = {"action_prior": "mean"}  # the only prior without interleaved past actions: every history arm's


@dataclass(frozen=True)
class Arm:
    name: str
    group: str
    label: str  # the paper's row name
    model: dict = field(default_factory=dict)  # VegaConfig switches over the base recipe
    fraction: float = 1.0  # of the training scenes
    num_trajectories: int = 1
    select: str = "first"  # first, pdm (the PDM oracle: reads the ground truth) or medoid (the consensus plan)
    trains: str | None = None  # evaluate this arm's trained models instead of training
    kind: str = "vega"  # vega or vla
    seeds: int = 2
    paper: dict = field(default_factory=dict)  # the paper's numbers (PDMS / EPDMS, x 100)


def _wm(name, label, world_model, paper=None):
    return Arm(name, "world_model", label, {"world_model": world_model}, seeds=3, paper=paper or {})


def _hist(length):
    model = {**MEAN_PRIOR, "history_actions": "interleave", "interleave_length": length}
    return Arm(f"hist_{length}", "history", f"interleaved, {length} frames", model)


ARMS = (
    # Table 1 (paper Table "Ablation of future image prediction"; its ablation base is the next-frame model).
    _wm("wm_none", "action only", "none", {"pdms": 51.8, "epdms": 48.9}),
    _wm("wm_next_frame", "next frame", "next_frame", {"pdms": 77.9, "epdms": 76.0}),
    _wm("wm_random_frame", "random frame", "random_frame", {"pdms": 77.3, "epdms": 75.2}),
    _wm("wm_plan_end", "plan end (this repo's default)", "plan_end"),
    # Planner ("Ablation of action expert"); the act expert is wm_plan_end.
    Arm("planner_und", "planner", "use VLM (und)", {"planner_expert": "und"}, paper={"pdms": 77.6, "epdms": 75.7}),
    Arm("planner_gen", "planner", "use diffusion (gen)", {"planner_expert": "gen"}, paper={"pdms": 19.7, "epdms": 19.6}),
    # History (paper Fig. 5: training losses): all four with the mean action prior.
    Arm("hist_none", "history", "not interleaved", {**MEAN_PRIOR, "history_actions": "none"}),
    _hist(2), _hist(4), _hist(6),
    # Best-of-N on wm_plan_end's models (N = 1 is wm_plan_end itself).
    Arm("bon6_oracle", "best_of_n", "N = 6, PDM oracle", num_trajectories=6, select="pdm", trains="wm_plan_end",
        seeds=3, paper={"pdms": 89.8, "epdms": 89.4}),
    Arm("bon6_medoid", "best_of_n", "N = 6, medoid", num_trajectories=6, select="medoid", trains="wm_plan_end",
        seeds=3),
    Arm("vla", "vla", "VLA baseline (Qwen2.5-VL + head)", kind="vla", paper={"pdms": 60.0}),
    Arm("data25_none", "data", "action only, 25 % scenes", {"world_model": "none"}, fraction=0.25),
    Arm("data25_plan_end", "data", "plan end, 25 % scenes", {"world_model": "plan_end"}, fraction=0.25),
)
ARM_BY_NAME = {a.name: a for a in ARMS}
PAPER_FULL = {"pdms": 87.9, "epdms": 86.9}  # the full model (Tables 1-2), trained 200k steps: not an ablation row
# wm_plan_end stands in the planner and best-of-N tables as their base row: (label there, the paper's numbers).
BASE_ROWS = {"planner": ("action expert (= plan end)", {"pdms": 77.9, "epdms": 76.0}),
             "best_of_n": ("N = 1 (= plan end)", PAPER_FULL)}
# (arm a, arm b, what the paper says): the difference is b - a.
COMPARISONS = (
    ("wm_none", "wm_next_frame", "future frame prediction helps (+26.1 PDMS)"),
    ("wm_none", "wm_random_frame", "future frame prediction helps (+25.5 PDMS)"),
    ("wm_none", "wm_plan_end", "future frame prediction helps"),
    ("wm_next_frame", "wm_random_frame", "the choice of frame matters little (-0.6 PDMS)"),
    ("wm_plan_end", "planner_und", "act expert slightly better than the VLM (-0.3 PDMS)"),
    ("wm_plan_end", "planner_gen", "act expert far better than diffusion (-58.2 PDMS)"),
    ("hist_none", "hist_2", "interleaving converges faster, lower loss (Fig. 5)"),
    ("hist_none", "hist_4", "interleaving converges faster, lower loss (Fig. 5)"),
    ("hist_none", "hist_6", "interleaving converges faster, lower loss (Fig. 5)"),
    ("wm_plan_end", "bon6_oracle", "best-of-6 oracle: +1.9 PDMS, +2.5 EPDMS (Tables 1-2)"),
    ("wm_plan_end", "bon6_medoid", "(not in the paper)"),
    ("wm_plan_end", "vla", "the VLA baseline is far worse (~60 PDMS)"),
    ("data25_none", "wm_none", "(not in the paper: 25 -> 100 % scenes)"),
    ("data25_plan_end", "wm_plan_end", "(not in the paper: 25 -> 100 % scenes)"),
)
COMPARED_METRICS = ("pdms", "epdms", "match_instructed", "ade")


@dataclass(frozen=True)
class Run:
    arm: Arm
    seed: int
    steps: int

    @property
    def name(self) -> str:
        return f"{self.arm.name}-f{round(100 * self.arm.fraction)}-s{self.seed}-n{self.steps}"

    @property
    def training(self) -> str:
        """The training folder's name (shared by the arms that evaluate another arm's models)."""
        arm = ARM_BY_NAME[self.arm.trains] if self.arm.trains else self.arm
        return f"{arm.name}-f{round(100 * arm.fraction)}-s{self.seed}-n{self.steps}"


@dataclass
class StudySettings:
    out: Path
    recipe: Path  # the base recipe YAML
    steps: int
    seeds: int | None = None  # None: each arm's own count
    only: tuple = ()  # arm or group names (empty: every arm)
    smoke: bool = False  # tiny model, synthetic data, 1-2 eval examples with 2 sampling steps
    assets: Path = Path("outputs/vega-sim")  # InstructScene-Sim snapshot, tokenizer, VAE (recipes/train_sim.sh's)
    recipes_dir: Path = Path("recipes")
    eval_examples: int | None = 400  # evenly spaced test examples (None: the whole split)
    batch_size: int = 8
    shard: tuple = (0, 1)  # (index, count): this process runs the trained arms with index % count == its index


def select_arms(only=()) -> list[Arm]:
    """The arms named in ``only`` (arm or group names; empty: all); unknown names are refused."""
    if not only:
        return list(ARMS)
    unknown = [n for n in only if n not in ARM_BY_NAME and n not in GROUPS]
    if unknown:
        raise ValueError(f"--only: unknown arm(s) {unknown}; arms {sorted(ARM_BY_NAME)}, groups {list(GROUPS)}")
    return [a for a in ARMS if a.name in only or a.group in only]


def plan_runs(steps: int, seeds: int | None = None, only=()) -> list[Run]:
    """Every run of the study (or of the arms in ``only``), in order; ``seeds`` overrides each arm's count."""
    return [Run(arm, seed, steps) for arm in select_arms(only) for seed in range(seeds or arm.seeds)]


def describe(runs: list[Run]) -> str:
    """The dry-run listing: one line per run, then the comparisons."""
    lines = [f"{len(runs)} runs ({len({r.training for r in runs})} trainings):"]
    for r in runs:
        a = r.arm
        shared = f"  [evaluates {r.training}]" if a.trains else ""
        lines.append(f"  {r.name:34s} {a.group:12s} {a.label:34s} seed {r.seed}  fraction {a.fraction:.2f}  "
                     f"steps {r.steps}  N={a.num_trajectories} {a.select}{shared}")
    lines.append(f"{len(COMPARISONS)} comparisons (paired bootstrap of b - a on the same test examples, "
                 f"metrics {', '.join(COMPARED_METRICS)}):")
    lines += [f"  {a} vs {b}: {note}" for a, b, note in COMPARISONS]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ data
def prepare_assets(settings: StudySettings) -> Path:
    """The dataset, tokenizer and VAE of recipes/train_sim.sh (same commands, same folder; each reused when
    present), or the synthetic smoke data; returns the dataset folder (splits train, test)."""
    if settings.smoke:
        return _smoke_data(settings.out / "data" / "smoke")
    a, r = Path(settings.assets), Path(settings.recipes_dir)
    steps = [(a / "sim" / "dataset_dict.json", ["vega-hf", "sim", "build", "--config", "default", "--out",
                                                   str(a / "sim"), "--num-proc", "2"]),
             (a / "tokenizer" / "tokenizer.json", [sys.executable, str(r / "train_tokenizer.py"), "--data",
                                                   str(a / "sim"), "--vocab-size", "1024", "--out", str(a / "tokenizer")]),
             (a / "vae" / "config.json", [sys.executable, str(r / "train_vae.py"), "--data", str(a / "sim"),
                                          "--image-size", "128", "--steps", "800", "--batch-size", "16", "--lr",
                                          "2e-3", "--out", str(a / "vae")])]
    for done, command in steps:
        if not done.is_file():
            subprocess.run(command, check=True)
    return a / "sim"


def _smoke_data(path: Path) -> Path:
    """Synthetic rows (8 train, 2 test) and, beside them, the tiny VAE and the offline tokenizer, saved once so
    that every smoke run loads them instead of building its own."""
    from ..utils.io import atomic_dir

    if not (path / "dataset_dict.json").is_file():
        import datasets

        from ..testing_utils import synthetic_rows

        with atomic_dir(path) as tmp:
            datasets.DatasetDict({"train": synthetic_rows(8), "test": synthetic_rows(2, seed=1)}).save_to_disk(str(tmp))
    assets = path.parent / "smoke_assets"
    if not (assets / "vae" / "config.json").is_file():
        from ..models.vega.tokenization import offline_tokenizer
        from ..testing_utils import tiny_flux_vae

        with atomic_dir(assets) as tmp:
            tiny_flux_vae(0).save_pretrained(str(tmp / "vae"))
            offline_tokenizer(320).save_pretrained(str(tmp / "tokenizer"))
    return path


def training_data(root: Path, fraction: float, out: Path) -> Path:
    """``root`` itself, or a saved copy of the first ``fraction`` of its training scenes (by scene_id, in order)."""
    if fraction >= 1:
        return root
    dest = out / "data" / f"train_f{round(100 * fraction)}"
    if not (dest / "dataset_dict.json").is_file():
        import datasets

        from ..utils.io import atomic_dir

        train = datasets.load_from_disk(str(root))["train"]
        scenes = list(dict.fromkeys(train["scene_id"]))
        keep = set(scenes[:max(1, math.ceil(fraction * len(scenes)))])
        with atomic_dir(dest) as tmp:
            datasets.DatasetDict({"train": train.filter(lambda s: s in keep, input_columns="scene_id")}).save_to_disk(str(tmp))
    return dest


def test_examples(root: Path, count: int | None):
    """The test split, or ``count`` evenly spaced examples of it (the same for every run: paired comparisons)."""
    import datasets

    test = datasets.load_from_disk(str(root))["test"]
    if count is None or count >= len(test):
        return test
    return test.select(np.linspace(0, len(test) - 1, count).round().astype(int).tolist())


# -------------------------------------------------------------------------------------------- training
def vega_overrides(run: Run, settings: StudySettings, data: Path, folder: Path) -> list[str]:
    """The recipe overrides of one Vega training."""
    arm, steps = ARM_BY_NAME[run.arm.trains] if run.arm.trains else run.arm, run.steps
    if settings.smoke:
        from ..testing_utils import tiny_overrides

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
        from .config import load_train_config
        from .loop import train

        cfg = load_train_config(settings.recipe, vega_overrides(run, settings, data, folder))
        done = not train(cfg, should_stop=None if should_stop is None else lambda s: should_stop(s.step)).stopped_early
    _add_seconds(folder / "study_seconds.json", time.perf_counter() - start)
    return done


def _train_vla(run: Run, settings: StudySettings, data: Path, folder: Path, should_stop) -> bool:
    import datasets
    import torch
    from transformers import AutoTokenizer

    from ..models.vla_baseline import VlaBaselineModel, VlaTrainSettings, train_vla
    from ..models.vla_baseline.configuration_vla import (
        SIM_ACTION_SPACE,
        VlaBaselineConfig,
        tiny_qwen2_5_vl_config,
    )
    from ..models.vla_baseline.modeling_vla import prepare_tokenizer, token_ids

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
    from ..utils.io import atomic_write_text

    total = json.loads(path.read_text())["seconds"] if path.is_file() else 0.0
    atomic_write_text(path, json.dumps({"seconds": round(total + seconds, 2)}))


# ------------------------------------------------------------------------------------------ evaluation
def evaluate_run(run: Run, settings: StudySettings, root: Path) -> None:
    """Plan and score the test examples with the run's model; writes ``<out>/eval/<run>/summary.json`` etc."""
    from ..eval.baselines import PipelinePlanner
    from ..eval.runner import EvalConfig, Method, evaluate_resumable
    from ..eval.tables import write_results

    arm, folder = run.arm, settings.out / "eval" / run.name
    examples = test_examples(root, 1 if settings.smoke else settings.eval_examples)
    if arm.kind == "vla":
        from ..models.vla_baseline import VlaBaselineModel, VlaPlanner

        planner = VlaPlanner(VlaBaselineModel.from_pretrained(str(_model_dir(run, settings))))
    else:
        from ..pipelines.vega.pipeline_vega import VegaPipeline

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


def shard_runs(runs: list[Run], index: int, count: int) -> list[Run]:
    """The runs of shard ``index`` of ``count``: every seed of a trained arm on one shard (they share the VAE
    latent cache of their frame window; the best-of-N arms go with the arm whose models they evaluate)."""
    trained = list(dict.fromkeys(r.arm.trains or r.arm.name for r in runs))
    return [r for r in runs if trained.index(r.arm.trains or r.arm.name) % count == index]


def run_study(settings: StudySettings, should_stop=None, log=print) -> dict[str, str]:
    """Run every planned run of this shard (skip finished, resume interrupted), then :func:`gather`.
    Returns run name -> "skipped" / "done" / "interrupted" (the study stops at the first interruption)."""
    runs = plan_runs(settings.steps, settings.seeds, settings.only)
    mine = shard_runs(runs, *settings.shard)
    root, status = prepare_assets(settings), {}
    for run in mine:
        if (settings.out / "eval" / run.name / "summary.json").is_file():
            status[run.name] = "skipped"
            continue
        log(f"[{time.strftime('%H:%M:%S')}] {run.name}: train {run.training}")
        if not train_run(run, settings, root, should_stop):
            status[run.name] = "interrupted"
            break
        log(f"[{time.strftime('%H:%M:%S')}] {run.name}: evaluate")
        evaluate_run(run, settings, root)
        status[run.name] = "done"
    gather(settings, runs)
    return status


# -------------------------------------------------------------------------------------------- results
def _flatten(prefix: str, value, out: dict) -> None:
    """Numbers of a nested summary as ``section.key`` columns (per-intent breakdowns left out)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "per_intent":
                _flatten(f"{prefix}{k}.", v, out)
    elif value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        out[prefix.rstrip(".")] = math.nan if value is None else value


def run_row(run: Run, settings: StudySettings) -> dict | None:
    """The results.csv row of a finished run (None when it is not finished)."""
    path = settings.out / "eval" / run.name / "summary.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    train = settings.out / "train" / run.training
    log = _read_log(train / "train_log.jsonl")
    last = log[-1] if log else {}
    seconds = train / "study_seconds.json"
    row = {"run": run.name, "arm": run.arm.name, "group": run.arm.group, "label": run.arm.label, "seed": run.seed,
           "fraction": run.arm.fraction, "steps": run.steps, "kind": run.arm.kind,
           "num_trajectories": run.arm.num_trajectories, "select": run.arm.select,
           "train_seconds": json.loads(seconds.read_text())["seconds"] if seconds.is_file() else math.nan,
           "eval_seconds": data["meta"].get("seconds", math.nan),
           **{f"final_{k}": last.get(k, math.nan) for k in ("loss", "action_loss", "image_loss")}}
    _flatten("", data["methods"]["model"], row)
    return row


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _value(text: str) -> float:
    """A per_example.csv cell as a number (True / False -> 1 / 0, empty -> NaN)."""
    if text in ("True", "False"):
        return float(text == "True")
    try:
        return float(text)
    except ValueError:
        return math.nan


def per_example(run: Run, settings: StudySettings, metric: str) -> dict[str, float]:
    """token -> the metric of the run's chosen plan on that test example."""
    path = settings.out / "eval" / run.name / "per_example.csv"
    with open(path, encoding="utf-8") as f:
        return {r["token"]: _value(r.get(metric, "")) for r in csv.DictReader(f)}


def compare(settings: StudySettings, runs: list[Run], num_resamples: int = 10_000) -> list[dict]:
    """The paired bootstrap of every comparison whose two arms have finished runs, per compared metric."""
    done = {r.name for r in runs if (settings.out / "eval" / r.name / "summary.json").is_file()}
    by_arm: dict[str, list[Run]] = {}
    for r in runs:
        if r.name in done:
            by_arm.setdefault(r.arm.name, []).append(r)
    rows = []
    for a, b, note in COMPARISONS:
        if a not in by_arm or b not in by_arm:
            continue
        for metric in COMPARED_METRICS:
            va = [per_example(r, settings, metric) for r in by_arm[a]]
            vb = [per_example(r, settings, metric) for r in by_arm[b]]
            tokens = sorted(set.intersection(*(set(v) for v in va + vb)))
            res = paired_bootstrap([[v[t] for t in tokens] for v in va], [[v[t] for t in tokens] for v in vb],
                                   num_resamples=num_resamples)
            rows.append({"a": a, "b": b, "metric": metric, "difference": res.difference, "low": res.low,
                         "high": res.high, "n": res.n, "seeds_a": len(va), "seeds_b": len(vb),
                         "significant": res.significant, "paper": note})
    return rows


def gather(settings: StudySettings, runs: list[Run]) -> dict[str, Path]:
    """Write results.csv, comparisons.csv, loss_curves.csv, ablations.md and (with matplotlib) the plots."""
    from ..eval.tables import rows_to_csv
    from ..utils.io import atomic_write_text

    out = settings.out
    rows = [row for r in runs if (row := run_row(r, settings)) is not None]
    comparisons = compare(settings, runs, num_resamples=200 if settings.smoke else 10_000)
    curves = [{"training": r.training, "arm": r.arm.name, "seed": r.seed, **{k: e.get(k, math.nan) for k in
               ("step", "loss", "action_loss", "image_loss")}}
              for r in {r.training: r for r in runs if not r.arm.trains}.values()
              for e in _read_log(out / "train" / r.training / "train_log.jsonl")]
    paths = {"results": out / "results.csv", "comparisons": out / "comparisons.csv",
             "curves": out / "loss_curves.csv", "markdown": out / "ablations.md"}
    for key, data in (("results", rows), ("comparisons", comparisons), ("curves", curves)):
        atomic_write_text(paths[key], rows_to_csv(data) if data else "")
    atomic_write_text(paths["markdown"], report_markdown(rows, comparisons))
    paths.update(plot_loss_curves(curves, out / "plots"))
    return paths


ARM_COLUMNS = (("pdm.pdms", "PDMS"), ("pdm.epdms", "EPDMS"), ("instruction.followed", "followed"),
               ("open_loop.ade", "ADE (m)"))


def report_markdown(rows: list[dict], comparisons: list[dict]) -> str:
    """Per group: each arm's mean +- std over seeds beside the paper's numbers; then the comparisons."""
    lines = ["# Ablations on InstructScene-Sim", ""]
    for group in GROUPS:
        arms = [a for a in ARMS if a.group == group and any(r["arm"] == a.name for r in rows)]
        if group in BASE_ROWS and any(r["arm"] == "wm_plan_end" for r in rows):
            label, paper = BASE_ROWS[group]
            arms = [Arm("wm_plan_end", group, label, paper=paper), *arms]
        if not arms:
            continue
        lines += [f"## {group}", "", "| arm | seeds | " + " | ".join(c for _, c in ARM_COLUMNS) +
                  " | paper PDMS | paper EPDMS |", "|---|---|" + "---|" * (len(ARM_COLUMNS) + 2)]
        for arm in arms:
            mine = [r for r in rows if r["arm"] == arm.name]
            cells = []
            for key, _ in ARM_COLUMNS:
                scale = 1.0 if key.startswith("open_loop") else 100.0
                m, s = mean_std(r.get(key, math.nan) for r in mine)
                cells.append("–" if math.isnan(m) else f"{scale * m:.1f} ± {scale * s:.1f}" if not math.isnan(s)
                             else f"{scale * m:.1f}")
            paper = [str(arm.paper.get(k, "–")) for k in ("pdms", "epdms")]
            lines.append(f"| {arm.label} | {len(mine)} | " + " | ".join(cells + paper) + " |")
        lines.append("")
    lines += ["## Comparisons (b - a, paired bootstrap 95 % interval over the same test examples)", "",
              "| a | b | metric | b - a | 95 % interval | n | paper |", "|---|---|---|---|---|---|---|"]
    for c in comparisons:
        scale = 1.0 if c["metric"] == "ade" else 100.0  # ADE in metres; the scores and rates x 100
        d, lo, hi = (f"{scale * v:+.1f}" if math.isfinite(v) else "–" for v in (c["difference"], c["low"], c["high"]))
        lines.append(f"| {c['a']} | {c['b']} | {c['metric']} | {d} | [{lo}, {hi}] | {c['n']} | {c['paper']} |")
    return "\n".join(lines) + "\n"


def plot_loss_curves(curves: list[dict], folder: Path) -> dict[str, Path]:
    """PNGs of the loss curves: the history arms (paper Fig. 5) and every trained arm's action loss (how far
    the budget is from convergence). Needs matplotlib; without it nothing is drawn (loss_curves.csv has the data)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no loss-curve PNGs (the data is in loss_curves.csv)")
        return {}
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, arms, keys in (("ablation_history_loss", [a.name for a in ARMS if a.group == "history"],
                              ("loss", "action_loss")),
                             ("ablation_loss_curves", [a.name for a in ARMS if not a.trains], ("action_loss",))):
        fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.5), squeeze=False)
        for ax, key in zip(axes[0], keys):
            for arm in arms:
                steps, mean = _mean_curve([c for c in curves if c["arm"] == arm], key)
                if steps:
                    ax.plot(steps, mean, label=ARM_BY_NAME[arm].label)
            ax.set_xlabel("optimiser step")
            ax.set_ylabel(f"{key} (seed mean, running mean of 5 logs)")
            if ax.get_lines():  # no finished training yet: an empty panel, not a legend warning
                ax.legend(fontsize=7)
        fig.tight_layout()
        paths[name] = folder / f"{name}.png"
        fig.savefig(paths[name], dpi=120)
        plt.close(fig)
    return paths


def _mean_curve(rows: list[dict], key: str, window: int = 5):
    """Steps and the mean over seeds of ``key``, smoothed by a centred running mean over ``window`` logged rows
    (each logged loss is one step's batch of 8: noisy)."""
    by_step: dict[int, list[float]] = {}
    for r in rows:
        if isinstance(r.get(key), (int, float)) and math.isfinite(r[key]):
            by_step.setdefault(int(r["step"]), []).append(float(r[key]))
    steps = sorted(by_step)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    half = window // 2
    return steps, [float(mean[max(0, i - half):i + half + 1].mean()) for i in range(len(mean))]
