"""``vega-hf demo``: the embedded model plans held-out InstructScene-Sim scenes for several instructions.

    vega-hf demo [--scenes 2] [--instructions 4] [--out vega_demo.png] [--pipeline FOLDER]

For each scene (test seeds, never seen in training) it asks for the plan under each of a few instructions (the
dataset's phrasing of the scene's feasible intents, plus the default instruction), prints a table
(instruction, what the plan did per the rule-based classifier over its 4 s, whether that is what the
instruction asks for, PDM score against the intent's route) and writes a PNG: the t0 front view with every
plan projected, the BEV with every plan, and per instruction the generated future image next to the true one
(the sim rendered from the pose the plan reaches at +4 s).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

# Intents shown first: the ones whose plans differ most from plain lane keeping.
PRIORITY = ("turn_left", "turn_right", "change_lane_left", "change_lane_right", "stop", "accelerate", "overtake",
            "decelerate", "go_straight", "follow_lead", "keep_lane")


def embedded_pipeline_path() -> Path:
    """The embedded vega-sim pipeline folder shipped inside the package."""
    return Path(__file__).resolve().parents[1] / "assets" / "vega-sim"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pipeline", default=None, help="VegaPipeline folder (default: the embedded vega-sim)")
    parser.add_argument("--scenes", type=int, default=2, help="held-out scenes to plan (default 2)")
    parser.add_argument("--first-seed", type=int, default=None, help="first test seed to look at (default: the "
                        "sim's test split start)")
    parser.add_argument("--instructions", type=int, default=4, help="instructions per scene (default 4)")
    parser.add_argument("--steps", type=int, default=None,
                        help="action denoising grid points (default: the pipeline's setting, else 20)")
    parser.add_argument("--image-steps", type=int, default=25, help="future-image grid points (default 25)")
    parser.add_argument("--no-future-image", action="store_true", help="skip the generated future images")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("--out", default="vega_demo.png", help="PNG to write (default vega_demo.png)")


def pick_scenes(num: int, first_seed: int, min_intents: int = 3, max_tries: int = 200) -> list:
    """The first ``num`` test scenes from ``first_seed`` on with at least ``min_intents`` feasible intents."""
    from ..sim.scene import generate_scene

    scenes = []
    for seed in range(first_seed, first_seed + max_tries):
        scene = generate_scene(seed)
        if len(scene.intents) >= min_intents:
            scenes.append(scene)
        if len(scenes) == num:
            return scenes
    raise ValueError(f"no {num} scenes with >= {min_intents} intents among seeds {first_seed}..+{max_tries}")


def scene_requests(scene, max_instructions: int) -> list[dict]:
    """Rows to plan: the dataset rows of the scene's most distinctive intents, then the default instruction."""
    from ..data.instructions import DEFAULT_INSTRUCTION

    rows = scene.to_examples(include_default=False)
    by_intent = {r["intent"]: r for r in rows}
    chosen = [by_intent[i] for i in PRIORITY if i in by_intent][: max(1, max_instructions - 1)]
    default = dict(by_intent.get(scene.default_intent, rows[0]))
    default.update(instruction=DEFAULT_INSTRUCTION, intent=scene.default_intent, instruction_source="default")
    return chosen + [default]


def plan_scene(pipe, scene, requests, args, past_actions: bool = True):
    """One batched pipeline call for every instruction of a scene -> (plans (R, 8, 3), future images or None).

    Sampling settings are the pipeline's own (``sampling_defaults``); with N plans per instruction the plan
    shown is the one the pipeline chose (``selected_index``), the one its future image follows. A model that
    reads past motion gets the scene's past ego deltas unless ``past_actions=False`` (frames and instruction
    only: models trained with ``past_actions_droppable``)."""
    import torch

    from ..eval.baselines import pipeline_past_actions

    history = list(requests[0]["history_images"])
    past = pipeline_past_actions(pipe, requests) if past_actions else None
    out = pipe(images=[history] * len(requests), instruction=[r["instruction"] for r in requests],
               num_inference_steps=args.steps, generate_future_image=not args.no_future_image,
               future_num_inference_steps=args.image_steps, past_actions=past,
               generator=torch.Generator().manual_seed(args.seed),
               output_type="pil")
    traj = np.asarray(out.trajectories)
    return traj[np.arange(len(traj)), np.asarray(out.selected_index)], out.future_images


ASKED_HEADER = "does what was asked (plan's labels vs the instruction's)"


def describe(labels: dict) -> str:
    return f"{labels['speed']}, {labels['turn']}, lane {labels['lane_change']}"


def does_what_was_asked(request: dict, labels: dict) -> bool | None:
    """Whether a plan's labels are what the request's instruction asks for; None when it asks for nothing.

    A rule-based instruction was rendered from the row's labels (speed, turn, lane change of the expert's 4 s
    future), so the plan must match all three; a sim phrase states its intent ("Take the next left."), so the
    plan must satisfy the intent's labels (:func:`vega_hf.sim.config.labels_agree`); the default instruction
    asks for nothing. This is not agreement with the ground truth on axes nobody asked about."""
    from ..sim.config import labels_agree

    source = request["instruction_source"]
    if source == "default":
        return None
    if source == "rule_based":
        return all(labels[a] == request["labels"][a] for a in ("speed", "turn", "lane_change"))
    return labels_agree(request["intent"], labels)


def score_requests(scene, requests, plans) -> list[dict]:
    """Per instruction: the plan's labels, whether they are what the instruction asks for
    (:func:`does_what_was_asked`, key ``follows``: True / False / None), its PDM score on the intent's route.

    A request whose ``instruction`` was swapped (e.g. for the default instruction, as a control) is still
    judged on what its ``instruction_source``, ``labels`` and ``intent`` asked for."""
    from ..eval.instruction import plan_labels
    from ..eval.pdm import score_plans
    from ..eval.scene import prepare_scene

    rows = []
    for req, plan in zip(requests, plans):
        labels = plan_labels(plan, scene.history_poses, scene.ego_velocity)
        route = req["intent"] if req["instruction_source"] != "default" else "default"
        pdms = float(score_plans(plan[None], prepare_scene(scene.geometry, route)).pdms[0])
        rows.append({"seed": scene.seed, "instruction": req["instruction"], "intent": req["intent"],
                     "did": describe(labels), "follows": does_what_was_asked(req, labels), "pdms": pdms})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"| scene | instruction | intent | the plan did (speed, turn, lane change; 4 s) | {ASKED_HEADER} | PDMS |",
             "|---|---|---|---|---|---|"]
    shown = {True: "yes", False: "no", None: "– (asks nothing)"}
    for r in rows:
        lines.append(f"| {r['seed']} | {r['instruction']} | {r['intent']} | {r['did']} | "
                     f"{shown[r['follows']]} | {100 * r['pdms']:.1f} |")
    return "\n".join(lines)


def summary_line(rows: list[dict], num_scenes: int) -> str:
    """The printed summary: how many plans do what their instruction asks, and the mean PDMS."""
    judged = [r["follows"] for r in rows if r["follows"] is not None]
    asked = f"{sum(judged)} of {len(judged)}" if judged else "none"
    return (f"{len(rows)} plans on {num_scenes} held-out scenes: {asked} instructed plans do what was asked (the "
            "plan's speed / turn / lane-change labels vs those the instruction states: all three for a rule-based "
            "sentence, the intent's for a sim phrase; the default instruction asks nothing), mean PDMS "
            f"{100 * np.mean([r['pdms'] for r in rows]):.1f}")


def figure(scene, requests, plans, futures, rows):
    from ..utils.visualisation import draw_bev, draw_front, scene_panel

    front = draw_front(requests[0]["history_images"][3], scene.camera, plans)
    resolution = 0.4
    bev = draw_bev(scene.bev(intents=[], size=front.size[1] * 2, resolution=resolution / 2), plans, resolution / 2)
    captions = [[r["instruction"], f"-> {r['did']}, PDMS {100 * r['pdms']:.0f}"] for r in rows]
    pairs = [(futures[i] if futures is not None else None, scene.render_front(11, ego_pose=plans[i][-1]))
             for i in range(len(plans))]
    title = f"seed {scene.seed} ({scene.kind}); left: generated +4 s frame, right: sim rendered at the plan's +4 s pose"
    return scene_panel(title, front, bev, captions, pairs)


def main(args) -> int:
    logging.basicConfig(level=logging.WARNING)
    from ..pipelines.vega.pipeline_vega import VegaPipeline
    from ..sim.dataset import TEST_SEED_START
    from ..utils.visualisation import save_png, stack_panels

    if args.scenes < 1 or args.instructions < 1:
        raise ValueError("--scenes and --instructions must be >= 1")
    start = time.perf_counter()
    path = Path(args.pipeline) if args.pipeline else embedded_pipeline_path()
    if not (path / "model_index.json").is_file():
        raise ValueError(f"--pipeline: {str(path)!r} is not a VegaPipeline folder (no model_index.json); the "
                         "embedded model is built by recipes/train_sim.sh")
    pipe = VegaPipeline.from_pretrained(str(path))
    # A few seconds of planning: no bar of its own; the per-step denoising bars only with --verbose.
    pipe.set_progress_bar_config(disable=not getattr(args, "verbose", False))
    if pipe.model.config.world_model == "none":
        args.no_future_image = True
    scenes = pick_scenes(args.scenes, TEST_SEED_START if args.first_seed is None else args.first_seed)
    panels, table = [], []
    for scene in scenes:
        requests = scene_requests(scene, args.instructions)
        plans, futures = plan_scene(pipe, scene, requests, args)
        rows = score_requests(scene, requests, plans)
        table += rows
        panels.append(figure(scene, requests, plans, futures, rows))
    print(format_table(table))
    print("\n" + summary_line(table, len(scenes)))
    save_png(stack_panels(panels, header=f"vega-hf demo: {path.name}"), args.out)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0
