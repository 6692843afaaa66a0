"""The demo's planner: one loaded pipeline, calls for one or several instructions on a scene, scores and readings.

A call plans every instruction of a scene in one batched pipeline call (they share the history frames), then
per instruction: the N plans and the pipeline's choice, the future image, what the rule-based classifier reads
off the chosen plan (:func:`vega_hf.eval.instruction.plan_labels`), and, where the geometry is known (sim
scenes), the PDM sub-scores of every plan (:func:`vega_hf.eval.score_plans`) on the route of the instruction's
intent (a suggested instruction) or the scene's default route (typed text).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core import DEMO_IMAGE_STEPS, DEMO_STEPS, DemoInputError, SceneInput

PDM_SHOWN = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "lk", "hc", "ec", "pdms", "epdms")


@dataclass
class PlanResult:
    """One instruction's outcome on a scene."""

    instruction: str
    intent: str | None  # the sim intent of a suggested instruction ("" for the default), None for typed text
    plans: np.ndarray  # (N, 8, 3)
    chosen: int
    future_image: object | None  # PIL image or None (a model without a world model, or turned off)
    labels: dict  # the classifier's reading of the chosen plan: {speed, turn, lane_change}
    pdm: list[dict] | None  # per plan: PDM_SHOWN -> fraction in [0, 1]; None without geometry
    route: str | None  # the route the plans were scored on

    @property
    def follows(self) -> bool | None:
        """Whether the chosen plan does what a suggested instruction's intent asks (None for typed text)."""
        if not self.intent:
            return None
        from ..sim.config import labels_agree

        return bool(labels_agree(self.intent, self.labels))

    def reading(self) -> str:
        lab = self.labels
        lane = {"none": "no lane change", "left": "changes lane to the left", "right": "changes lane to the right"}
        text = f"speed: **{lab['speed']}**, turn: **{lab['turn']}**, {lane[lab['lane_change']]}"
        if self.follows is not None:
            text += f" — {'follows' if self.follows else 'does not follow'} the intent *{self.intent}*"
        return text


def typed_route(scene, labels: dict) -> str:
    """The route a plan for typed text is scored on: among the feasible intents whose labels the plan's reading
    satisfies, one that fixes the turn (routes differ most there), then a lane change, then the most axes;
    the scene's default route when none agrees."""
    from ..sim.config import INTENT_LABELS, labels_agree

    def rank(intent):
        fixed = INTENT_LABELS[intent]
        return "turn" in fixed, fixed.get("lane_change", ("none",)) != ("none",), len(fixed)

    agree = [i for i in scene.intents if i in scene.geometry.routes and labels_agree(i, labels)]
    return max(agree, key=rank) if agree else "default"


def embedded_pipeline_path() -> Path:
    """The vega-sim pipeline folder shipped inside the package."""
    return Path(__file__).resolve().parents[1] / "assets" / "vega-sim"


class DemoPlanner:
    """A loaded :class:`~vega_hf.pipelines.vega.VegaPipeline` behind a lock (one call at a time).

    Args:
        pipeline: a pipeline folder (default: the embedded vega-sim model).
        device: torch device (default: cuda when available).
    """

    def __init__(self, pipeline: str | None = None, device: str | None = None):
        import torch

        from ..pipelines.vega.pipeline_vega import VegaPipeline

        path = Path(pipeline) if pipeline else embedded_pipeline_path()
        if not (path / "model_index.json").is_file():
            raise ValueError(f"--pipeline: {str(path)!r} is not a VegaPipeline folder (no model_index.json)")
        self.path = path
        self.pipe = VegaPipeline.from_pretrained(str(path))
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.pipe.to(self.device)
        self.pipe.set_progress_bar_config(disable=True)
        self.pipe.enable_frame_cache(max_frames=16)  # exact; repeated calls on one scene encode nothing again
        self.config = self.pipe.model.config
        self._lock = threading.Lock()

    @property
    def has_world_model(self) -> bool:
        return self.config.world_model != "none"

    @property
    def reads_past(self) -> bool:
        """The model takes the ego's past motion (interleaved past actions)."""
        return self.config.history_actions != "none"

    @property
    def needs_past(self) -> bool:
        """It cannot plan without it (not trained with the past actions as a droppable condition)."""
        return self.reads_past and not getattr(self.config, "past_actions_droppable", False)

    @property
    def default_trajectories(self) -> int:
        return int(self.pipe.sampling_defaults["num_trajectories"])

    def plan(self, scene_input: SceneInput, instructions: list[str], *, steps: int = DEMO_STEPS,
             image_steps: int = DEMO_IMAGE_STEPS, num_trajectories: int | None = None, seed: int = 0,
             future_image: bool = True, progress=None) -> list[PlanResult]:
        """Plan ``instructions`` on one scene (one batched call); ``progress(fraction, text)`` after each step."""
        import torch

        from ..utils.poses import past_actions_from_poses

        if not instructions:
            raise DemoInputError("Give at least one instruction.")
        for name, value, low, high in (("action steps", steps, 2, 100), ("image steps", image_steps, 2, 100),
                                       ("plans per instruction", num_trajectories or 1, 1, 32)):
            if not isinstance(value, (int, np.integer)) or not low <= value <= high:
                raise DemoInputError(f"The number of {name} must be a whole number in {low} ... {high}, got {value!r}.")
        past = None
        if self.needs_past and scene_input.history_poses is None:
            raise DemoInputError("This model reads the ego's past motion: give the past poses of the 4 frames.")
        if self.reads_past and scene_input.history_poses is not None:
            past = np.stack([past_actions_from_poses(scene_input.history_poses)] * len(instructions))
        make_image = future_image and self.has_world_model
        total = steps - 1 + (image_steps - 1 if make_image else 0)
        done = [0]

        def on_step(pipe, step, timestep, tensors):
            done[0] += 1
            if progress is not None:
                progress(min(done[0] / max(total, 1), 1.0), f"denoising step {done[0]} of {total}")
            return {}

        with self._lock:
            out = self.pipe(images=[list(scene_input.frames)] * len(instructions), instruction=list(instructions),
                            num_inference_steps=int(steps), num_trajectories=num_trajectories, past_actions=past,
                            generate_future_image=make_image, future_num_inference_steps=int(image_steps),
                            generator=torch.Generator().manual_seed(int(seed)), output_type="pil",
                            callback_on_step_end=on_step)
        trajectories = np.asarray(out.trajectories, dtype=np.float64)
        chosen = np.asarray(out.selected_index).reshape(-1)
        return [self._result(scene_input, text, trajectories[i], int(chosen[i]),
                             out.future_images[i] if make_image and out.future_images is not None else None)
                for i, text in enumerate(instructions)]

    def _result(self, scene_input: SceneInput, text: str, plans: np.ndarray, chosen: int, image) -> PlanResult:
        from ..eval.instruction import plan_labels

        intent = scene_input.suggestions.get(text)
        labels = plan_labels(plans[chosen], scene_input.history_poses, scene_input.velocity)
        if scene_input.history_poses is None and scene_input.velocity is None:
            labels["speed"] = "unknown (no past poses)"  # speed labels are relative to the current speed
        pdm, route = None, None
        if scene_input.scene is not None:
            from ..eval.pdm import score_plans

            geometry = scene_input.scene.geometry
            route = intent if intent and intent in geometry.routes else typed_route(scene_input.scene, labels)
            res = score_plans(plans, geometry, intent=route)
            pdm = [{k: float(getattr(res, k)[i]) for k in PDM_SHOWN} for i in range(len(plans))]
        return PlanResult(text, intent, plans, chosen, image, labels, pdm, route)
