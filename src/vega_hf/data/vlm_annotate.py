"""The paper's two-stage VLM instruction annotator, with any transformers image-text-to-text model.

Stage 1 (scene understanding), one conversation of two turns per scene:
  1. the 4 history frames -> "describe the scene: participants, static objects";
  2. the next 10 frames -> "describe how the car drives and interacts with them" (with the rule-based
     motion measurements as hints, since VLMs misjudge ego motion).
Stage 2 (instruction formulation), a fresh conversation: the 4 history frames + both stage-1 answers + the
rule-based hints -> "one concise instruction that would make a driver do this".

Prompts live in a versioned YAML (``prompts/vlm_v1.yaml``); each output line records the prompt version and
the model id. Runs are batched (left padding, greedy decoding) and resumable: tokens already in the output
file are skipped and each finished scene is one atomic line append (:class:`AnnotationWriter`).

Default model: ``Qwen/Qwen2.5-VL-72B-Instruct`` (needs a multi-GPU ``device_map="auto"``); any model id or
local folder loadable with ``AutoModelForImageTextToText`` + ``AutoProcessor`` works.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from vega_hf.data.annotations import AnnotationRecord, AnnotationWriter, annotated_tokens
from vega_hf.data.instructions import PLAN_POSES, InstructionLabels, classify_trajectory

logger = logging.getLogger(__name__)

DEFAULT_MODEL = "Qwen/Qwen2.5-VL-72B-Instruct"
PROMPTS_DIR = Path(__file__).parent / "prompts"
ANNOTATOR = {"name": "vlm_two_stage", "version": "1"}
# Frames shown to the VLM: 448 x 252 is 32 x 18 Qwen2.5-VL patches -> 144 visual tokens per frame after the
# 2 x 2 merge, so the 14 frames of a scene cost ~2k tokens instead of ~37k at the native 1920 x 1080.
DEFAULT_IMAGE_SIZE = (448, 252)
NUM_HISTORY, NUM_FUTURE = 4, 10
VLM_CAMERA_FRAMES = tuple(range(NUM_HISTORY + NUM_FUTURE))


# -- prompts -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PromptSet:
    """One versioned prompt file (see ``prompts/vlm_v1.yaml``)."""

    version: str
    system: str
    stage1_scene: str
    stage1_behaviour: str
    stage2_instruction: str
    generation: dict = field(default_factory=dict)


def load_prompts(name_or_path: str = "vlm_v1") -> PromptSet:
    """A bundled prompt version (``"vlm_v1"``) or a path to a YAML with the same keys."""
    path = Path(name_or_path)
    if not path.is_file():
        path = PROMPTS_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        bundled = sorted(p.stem for p in PROMPTS_DIR.glob("*.yaml"))
        raise ValueError(f"prompts must be a bundled version {bundled} or a YAML file, got {name_or_path!r}")
    data = yaml.safe_load(path.read_text())
    keys = ("version", "system", "stage1_scene", "stage1_behaviour", "stage2_instruction")
    missing = [k for k in keys if not isinstance(data.get(k), str)]
    if missing:
        raise ValueError(f"prompt file {str(path)!r} lacks the string fields {missing}")
    return PromptSet(**{k: data[k].strip() for k in keys}, generation=dict(data.get("generation") or {}))


def motion_hints(labels: InstructionLabels) -> str:
    """Rule-based measurements as a sentence for the prompts, e.g. 'speeds up from 4.1 to 7.9 m/s, ...'."""
    speed = {"accelerate": "speeds up", "decelerate": "slows down", "stop": "comes to a stop",
             "keep_speed": "keeps its speed", "stay_stopped": "stays stopped"}[labels.speed]
    parts = [f"the car {speed} (from {labels.v0:.1f} to {labels.v_end:.1f} m/s)"]
    turn = {"left": "turns left", "right": "turns right", "straight": "goes straight"}[labels.turn]
    parts.append(f"{turn} (heading change {np.degrees(labels.heading_change):.0f} degrees)")
    parts.append({"left": "changes to the left lane", "right": "changes to the right lane",
                  "none": "does not change lanes"}[labels.lane_change])
    return ", ".join(parts)


def clean_instruction(text: str) -> str:
    """First non-empty line of a model answer, without quotes or an 'Instruction:' prefix."""
    for line in text.strip().splitlines():
        line = re.sub(r"^\s*(instruction\s*:)\s*", "", line.strip(), flags=re.I).strip().strip("\"'`*").strip()
        if line:
            return line
    return ""


# -- model loading -----------------------------------------------------------------------------------------------


def _image_only_processor_class():
    # Qwen2.5-VL's processor also wants a video processor, which needs torchvision; this subclass drops it
    # (its attributes come from the __init__ signature), so the annotator runs on a torch-only install.
    from transformers import Qwen2_5_VLProcessor
    from transformers.processing_utils import ProcessorMixin

    class ImageOnlyQwen2_5_VLProcessor(Qwen2_5_VLProcessor):
        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            self.image_token = getattr(tokenizer, "image_token", None) or "<|image_pad|>"
            self.video_token = getattr(tokenizer, "video_token", None) or "<|video_pad|>"
            self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)
            self.video_token_id = tokenizer.convert_tokens_to_ids(self.video_token)
            ProcessorMixin.__init__(self, image_processor, tokenizer, chat_template=chat_template)

    return ImageOnlyQwen2_5_VLProcessor


def load_processor(model_id: str):
    """``AutoProcessor``, or for Qwen2-VL / Qwen2.5-VL without torchvision an image-only processor.

    AutoProcessor silently returns just the tokenizer when a sub-processor cannot be built, so the result is
    checked for an image processor.
    """
    from transformers import AutoConfig, AutoImageProcessor, AutoProcessor, AutoTokenizer

    try:
        processor = AutoProcessor.from_pretrained(model_id)
        if getattr(processor, "image_processor", None) is not None:
            return processor
        reason = f"AutoProcessor returned a {type(processor).__name__} without an image processor"
    except (ImportError, ValueError, OSError, TypeError) as exc:
        reason = f"AutoProcessor failed: {exc}"
    model_type = getattr(AutoConfig.from_pretrained(model_id), "model_type", "")
    if model_type not in ("qwen2_5_vl", "qwen2_vl"):
        raise ValueError(f"model {model_id!r}: {reason}; install the model's processor dependencies "
                         "(torchvision) or use a Qwen2-VL / Qwen2.5-VL model")
    tokenizer = AutoTokenizer.from_pretrained(model_id)
    logger.info("model %s: %s; using an image-only Qwen2.5-VL processor", model_id, reason)
    return _image_only_processor_class()(image_processor=AutoImageProcessor.from_pretrained(model_id),
                                         tokenizer=tokenizer, chat_template=tokenizer.chat_template)


def load_vlm(model_id: str = DEFAULT_MODEL, *, dtype="auto", device_map=None):
    """(model, processor) for ``model_id`` (hub id or local folder), model in eval mode."""
    from transformers import AutoModelForImageTextToText

    model = AutoModelForImageTextToText.from_pretrained(model_id, dtype=dtype, device_map=device_map)
    return model.eval(), load_processor(model_id)


# -- the annotator -----------------------------------------------------------------------------------------------


@dataclass
class VLMScene:
    """What the annotator needs of one scene: 14 frames (4 history + 10 future) and the ego-frame poses."""

    token: str
    frames: list  # 14 PIL images or paths, oldest first
    poses: np.ndarray  # (14, 3) ego frame
    velocity: np.ndarray | None = None  # (2,) m/s at t0
    log_name: str | None = None

    @classmethod
    def from_navsim(cls, scene) -> "VLMScene":
        """From a :class:`vega_hf.data.navsim.NavsimScene` read with ``camera_frames=range(14)``."""
        if any(p is None for p in scene.image_paths):
            raise ValueError(f"scene {scene.token} lacks CAM_F0 frames; read it with camera_frames=range(14)")
        return cls(scene.token, list(scene.image_paths), scene.poses, scene.ego_status()["velocity"], scene.log_name)


class VLMAnnotator:
    """Two-stage annotation of batches of :class:`VLMScene` with a loaded model and processor."""

    def __init__(self, model, processor, *, model_id: str, prompts: PromptSet | str = "vlm_v1",
                 image_size=DEFAULT_IMAGE_SIZE):
        self.model, self.processor, self.model_id = model, processor, str(model_id)
        self.prompts = load_prompts(prompts) if isinstance(prompts, str) else prompts
        w, h = (int(v) for v in image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be a positive (width, height), got {image_size}")
        self.image_size = (w, h)
        gen = self.prompts.generation
        self.stage1_tokens = int(gen.get("stage1_max_new_tokens", 256))
        self.stage2_tokens = int(gen.get("stage2_max_new_tokens", 48))
        self.do_sample = bool(gen.get("do_sample", False))

    def _image(self, frame) -> Image.Image:
        img = frame if isinstance(frame, Image.Image) else Image.open(frame)
        if img.format == "JPEG":
            img.draft("RGB", (2 * self.image_size[0], 2 * self.image_size[1]))  # fast reduced-size decode
        return img.convert("RGB").resize(self.image_size, Image.BICUBIC)

    def _user(self, n_images: int, text: str) -> dict:
        return {"role": "user", "content": [{"type": "image"}] * n_images + [{"type": "text", "text": text}]}

    def generate(self, conversations: list[list[dict]], images: list[list[Image.Image]], max_new_tokens: int):
        """Greedy-decode one answer per conversation; returns the decoded strings (prompt removed)."""
        import torch

        proc = self.processor
        tok = getattr(proc, "tokenizer", proc)
        tok.padding_side = "left"  # decoder-only batching: the answer must start at the same column
        texts = [proc.apply_chat_template(c, add_generation_prompt=True, tokenize=False) for c in conversations]
        inputs = proc(text=texts, images=images, return_tensors="pt", padding=True)
        inputs = {k: (v.to(self.model.device) if hasattr(v, "to") else v) for k, v in inputs.items()}
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(self.model.dtype)
        with torch.no_grad():
            out = self.model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=self.do_sample,
                                      pad_token_id=tok.pad_token_id)
        return [s.strip() for s in proc.batch_decode(out[:, inputs["input_ids"].shape[1]:], skip_special_tokens=True)]

    def annotate_batch(self, scenes: list[VLMScene]) -> list[AnnotationRecord]:
        """Both stages for a batch of scenes; one :class:`AnnotationRecord` (source ``vlm``) per scene."""
        p = self.prompts
        fmt = {"num_history": NUM_HISTORY, "num_future": NUM_FUTURE, "frame_rate": 2,
               "future_seconds": NUM_FUTURE * 0.5}
        # Labels and hints off the 4 s a plan covers (history + PLAN_POSES), as the rule-based path and the sim
        # label them; the VLM still sees all 10 future frames.
        labels = [classify_trajectory(np.asarray(s.poses)[: NUM_HISTORY + PLAN_POSES], s.velocity) for s in scenes]
        hints = [motion_hints(lb) for lb in labels]
        frames = [[self._image(f) for f in s.frames] for s in scenes]
        if any(len(f) != NUM_HISTORY + NUM_FUTURE for f in frames):
            raise ValueError(f"each scene needs {NUM_HISTORY + NUM_FUTURE} frames")
        system = {"role": "system", "content": p.system}
        turn1 = [[system, self._user(NUM_HISTORY, p.stage1_scene.format(**fmt))] for _ in scenes]
        scene_txt = self.generate(turn1, [f[:NUM_HISTORY] for f in frames], self.stage1_tokens)
        turn2 = [c + [{"role": "assistant", "content": [{"type": "text", "text": a}]},
                      self._user(NUM_FUTURE, p.stage1_behaviour.format(**fmt, hints=h))]
                 for c, a, h in zip(turn1, scene_txt, hints)]
        behaviour_txt = self.generate(turn2, frames, self.stage1_tokens)
        stage2 = [[system, self._user(NUM_HISTORY, p.stage2_instruction.format(**fmt, scene=a, behaviour=b, hints=h))]
                  for a, b, h in zip(scene_txt, behaviour_txt, hints)]
        raw = self.generate(stage2, [f[:NUM_HISTORY] for f in frames], self.stage2_tokens)
        records = []
        for s, lb, h, a, b, r in zip(scenes, labels, hints, scene_txt, behaviour_txt, raw):
            text = clean_instruction(r)
            records.append(AnnotationRecord(
                token=s.token, log_name=s.log_name, instructions={"vlm": text} if text else {},
                labels=lb.as_dict(), annotator=dict(ANNOTATOR), prompt_version=p.version, model_id=self.model_id,
                extra={"scene": a, "behaviour": b, "hints": h, "raw_instruction": r, "empty": not text}))
        return records


class VLMWorker:
    """One loaded VLM and its annotator, built once per process (a Ray actor: one model per GPU or GPU group).

    ``run(batch)`` annotates one batch of :class:`VLMScene` (:meth:`VLMAnnotator.annotate_batch`).
    """

    def __init__(self, model_id: str, dtype="auto", device_map=None, prompts: str = "vlm_v1",
                 image_size=DEFAULT_IMAGE_SIZE):
        model, processor = load_vlm(model_id, dtype=dtype, device_map=device_map)
        self.annotator = VLMAnnotator(model, processor, model_id=model_id, prompts=prompts, image_size=image_size)

    def run(self, batch: list[VLMScene]) -> list[AnnotationRecord]:
        return self.annotator.annotate_batch(batch)


def pending_batches(scenes: Iterable[VLMScene], done: set, batch_size: int, counts: dict):
    """Batches of the scenes whose token is neither in ``done`` nor already batched, in input order.

    Repeats are counted in ``counts["skipped_existing"]``. The batches depend only on the input order and on
    ``done``, never on how they are run, so a sharded run annotates exactly the batches a single process would.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    seen = set(done)
    batch: list[VLMScene] = []
    for scene in scenes:
        if scene.token in seen:
            counts["skipped_existing"] += 1
            continue
        seen.add(scene.token)
        batch.append(scene)
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def annotate_scenes(scenes: Iterable[VLMScene], out_path, annotator: VLMAnnotator | None, *, batch_size: int = 4,
                    on_batch_end: Callable[[int, list[AnnotationRecord]], None] | None = None,
                    progress: bool = True, total: int | None = None,
                    run_batches: Callable[[Iterable[list[VLMScene]]], Iterable[list[AnnotationRecord]]] | None = None,
                    ) -> dict:
    """Annotate ``scenes`` into the JSONL ``out_path``, skipping tokens it already holds.

    Each finished batch is appended line by line (atomic appends) and fsynced before ``on_batch_end(i,
    records)`` runs, so an interruption at any point loses at most the batches in flight. ``run_batches``
    maps the batches to their records in the same order (default: ``annotator.annotate_batch`` here; the Ray
    path passes :func:`vega_hf.distributed.ray_pool.ordered_map` over :class:`VLMWorker` actors), so the file
    is the same either way. Returns counts {"skipped_existing", "annotated", "empty"}.
    """
    from tqdm.auto import tqdm

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if run_batches is None:
        if annotator is None:
            raise ValueError("annotate_scenes: give an annotator or run_batches")
        run_batches = lambda batches: (annotator.annotate_batch(b) for b in batches)  # noqa: E731
    done = set(annotated_tokens(out_path))
    counts = {"skipped_existing": 0, "annotated": 0, "empty": 0}
    bar = tqdm(total=total, desc="VLM annotation", unit="scene", disable=not progress)
    with AnnotationWriter(out_path) as writer:
        for n_batch, records in enumerate(run_batches(pending_batches(scenes, done, batch_size, counts))):
            writer.write_many(records)
            counts["annotated"] += len(records)
            counts["empty"] += sum(1 for r in records if "vlm" not in r.instructions)
            bar.update(len(records))
            if on_batch_end is not None:
                on_batch_end(n_batch, records)
    bar.close()
    return counts
