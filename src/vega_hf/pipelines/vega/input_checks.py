"""Input checking for :class:`~vega_hf.VegaPipeline`: every bad argument raises a ``ValueError``
that names the argument and says what was expected, before any model work starts.

Legend: B scenes, K history frames (``config.num_history_frames``, oldest first), N trajectories per scene,
T = ``action_horizon`` steps, A = ``action_dim``.

Bounds (what a call refuses besides wrong types and shapes): grid points in [2, :data:`MAX_INFERENCE_STEPS`],
shifts in [:data:`MIN_SHIFT`, :data:`MAX_SHIFT`], guidance scales in [1, :data:`MAX_GUIDANCE_SCALE`], past
actions within :data:`PAST_ACTION_LIMITS` per 0.5 s step, instructions that are not valid UTF-8, tensors on the
meta device. Numpy integer / float scalars count as Python ints / floats. What the loops produce is checked in
:mod:`.output_checks` (a non-finite velocity, callback tensor or plan raises instead of being returned).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import torch

from ...models.vega.configuration_vega import VegaConfig
from ...models.vega.action_space import normalise
from ...models.vega.image_processing import vae_input_size
from ...models.vega.tokenization import check_text

# "Wildly wrong" frame sizes: the model sees 16:9 CAM_F0 frames resized to a few hundred pixels.
MIN_SIDE, MAX_SIDE = 16, 8192
MIN_ASPECT, MAX_ASPECT = 0.5, 4.0  # width / height
OUTPUT_TYPES = ("np", "pt", "pil", "latent")
# Denoising settings (paper: 20 points, shift 3, scales 4 / 2; future image: 50 points, shift 3, scales 4 / 2 / 2).
# 1000 points is 50x the paper's (10**7 ran for hours); within these bounds the shifted float32 grid keeps its
# points distinct, outside the shift range it collapses onto t = 0 or t = 1 (shift 1e-9 gave NaN plans, 1e9 an
# IndexError in the scheduler); larger scales only extrapolate past the model (1e300 overflowed to inf).
MAX_INFERENCE_STEPS = 1000
MIN_SHIFT, MAX_SHIFT = 0.01, 100.0
MAX_GUIDANCE_SCALE = 20.0
# Per 0.5 s step, what a car can drive: |dx|, |dy| <= 50 m (360 km/h), |dtheta| <= pi rad (dx, dy, dtheta).
PAST_ACTION_LIMITS = (50.0, 50.0, math.pi)
_PAST_ACTION_UNITS = (("dx", "m"), ("dy", "m"), ("dtheta", "rad"))


@dataclass
class VegaRequest:
    """A checked call: ``frames[b]`` the K frames of scene b; ``instructions[b]`` its text (None = the
    config's default instruction); ``past_deltas`` (B, K-1, A) raw float64 past deltas or None."""

    frames: list
    instructions: list
    past_deltas: torch.Tensor | None
    scenes: list
    config: VegaConfig

    @property
    def past_actions(self) -> torch.Tensor | None:
        """(B, K-1, A) float32 normalised past deltas (what the model reads), or None."""
        return None if self.past_deltas is None else normalise(self.past_deltas, self.config).float()

    @property
    def batch_size(self) -> int:
        return len(self.frames)

    def latent_shape(self, config: VegaConfig) -> tuple[int, int, int]:
        """(C, h, w) of one frame's VAE latent (all frames of a request share one size)."""
        w, h = frame_size(self.frames[0][0], "images[0][0]")
        vw, vh = vae_input_size(config, w, h)
        return config.latent_channels, vh // config.vae_downsample, vw // config.vae_downsample


def check_not_meta(name: str, tensor: torch.Tensor) -> None:
    """A tensor on the meta device has a shape but no values: refused before anything reads them."""
    if tensor.device.type == "meta":
        raise ValueError(f"{name}: a tensor on the meta device holds no values; pass a tensor with data (on the CPU "
                         "or the model's device)")


def _is_frame(x) -> bool:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        Image = None
    if Image is not None and isinstance(x, Image.Image):
        return True
    return isinstance(x, (np.ndarray, torch.Tensor)) and x.ndim == 3


def split_scenes(images) -> list:
    """``images`` -> B lists of frames: one scene (a list of frames, a (K, H, W, 3) array or a (K, 3, H, W)
    tensor) or a batch (a list of such, a (B, K, ...) array / tensor)."""
    if isinstance(images, (np.ndarray, torch.Tensor)):
        check_not_meta("images", images)
        if images.ndim == 4:
            return [list(images)]
        if images.ndim == 5:
            return [list(scene) for scene in images]
        raise ValueError(f"images: an array / tensor must be (K, ...) for one scene or (B, K, ...) for a batch, "
                         f"got {images.ndim} dimensions")
    if not isinstance(images, (list, tuple)) or not images:
        raise ValueError(f"images: expected a list of frames or a list of such lists, got {type(images).__name__}")
    if all(_is_frame(x) for x in images):
        return [list(images)]
    scenes = []
    for b, scene in enumerate(images):
        if isinstance(scene, (np.ndarray, torch.Tensor)) and scene.ndim == 4:
            scene = list(scene)
        if not isinstance(scene, (list, tuple)):
            raise ValueError(f"images[{b}]: expected the list of frames of one scene, got {type(scene).__name__}")
        scenes.append(list(scene))
    return scenes


def frame_size(frame, where: str) -> tuple[int, int]:
    """(width, height) of one frame after checking its type, mode and value range."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        Image = None
    if Image is not None and isinstance(frame, Image.Image):
        if frame.mode != "RGB":
            raise ValueError(f"{where}: expected an RGB image, got PIL mode {frame.mode!r} (use .convert('RGB'))")
        return frame.size
    if isinstance(frame, np.ndarray):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"{where}: expected a (H, W, 3) uint8 RGB array, got {frame.shape} {frame.dtype}")
        return frame.shape[1], frame.shape[0]
    if isinstance(frame, torch.Tensor):
        check_not_meta(where, frame)
        if frame.ndim != 3 or frame.shape[0] != 3:
            raise ValueError(f"{where}: expected a (3, H, W) RGB tensor, got shape {tuple(frame.shape)}")
        if frame.dtype != torch.uint8:
            if not frame.is_floating_point() or not torch.isfinite(frame).all() or frame.min() < 0 or frame.max() > 1:
                raise ValueError(f"{where}: a float tensor frame must hold finite values in [0, 1]")
        return frame.shape[2], frame.shape[1]
    raise ValueError(f"{where}: expected a PIL image, numpy array or torch tensor, got {type(frame).__name__}")


def check_frames(scenes: list, config: VegaConfig) -> None:
    """K frames per scene, all of one size that is neither tiny nor absurdly shaped."""
    k = config.num_history_frames
    sizes = set()
    for b, frames in enumerate(scenes):
        if len(frames) != k:
            raise ValueError(f"images[{b}]: expected {k} history frames (oldest first, 2 Hz), got {len(frames)}")
        for i, frame in enumerate(frames):
            w, h = frame_size(frame, f"images[{b}][{i}]")
            if min(w, h) < MIN_SIDE or max(w, h) > MAX_SIDE or not MIN_ASPECT <= w / h <= MAX_ASPECT:
                raise ValueError(f"images[{b}][{i}]: size {w}x{h} is not a camera frame (expected sides in "
                                 f"[{MIN_SIDE}, {MAX_SIDE}] px and width / height in [{MIN_ASPECT}, {MAX_ASPECT}]; "
                                 "CAM_F0 is 1920x1080)")
            sizes.add((w, h))
    if len(sizes) > 1:
        raise ValueError(f"images: all frames of a call must have one size, got {sorted(sizes)}")


def check_instructions(instruction, batch_size: int) -> list:
    """A string (every scene), a list of B strings, or None (the default instruction)."""
    if instruction is None:
        return [None] * batch_size
    if isinstance(instruction, str):
        instruction = [instruction] * batch_size
    if not isinstance(instruction, (list, tuple)):
        raise ValueError(f"instruction: expected a string or a list of strings, got {type(instruction).__name__}")
    if len(instruction) != batch_size:
        raise ValueError(f"instruction: got {len(instruction)} instructions for {batch_size} scenes")
    for b, text in enumerate(instruction):
        check_text(f"instruction[{b}]", text)
        if not text.strip():
            raise ValueError(f"instruction[{b}]: expected a non-empty instruction (pass None for the default)")
    return list(instruction)


def check_past_actions(past_actions, config: VegaConfig, batch_size: int) -> torch.Tensor | None:
    """Raw past deltas (m, m, rad per 0.5 s step, each in the frame of the previous pose; oldest first):
    (B, K-1, A), or (K-1, A) for one scene -> float64 (B, K-1, A), still raw."""
    shape = (config.num_history_frames - 1, config.action_dim)
    if config.history_actions == "none":
        if past_actions is not None:
            raise ValueError("past_actions: this model was trained without past actions "
                             "(config.history_actions='none'); pass None")
        return None
    if past_actions is None:
        if config.past_actions_droppable:  # planned from the context with the past actions dropped
            return None
        raise ValueError(f"past_actions: required with config.history_actions='interleave': {shape} raw deltas "
                         "per scene (this model was not trained with droppable past actions: "
                         "config.past_actions_droppable is False)")
    if isinstance(past_actions, torch.Tensor):
        check_not_meta("past_actions", past_actions)
    try:
        raw = past_actions.detach().cpu().double().numpy() if isinstance(past_actions, torch.Tensor) else past_actions
        x = torch.as_tensor(np.asarray(raw, dtype=np.float64))
    except (TypeError, ValueError) as err:
        raise ValueError(f"past_actions: expected an array of numbers of shape {shape} per scene ({err})") from None
    if x.shape == shape:
        x = x[None]
    if tuple(x.shape) != (batch_size, *shape):
        raise ValueError(f"past_actions: expected shape {(batch_size, *shape)}, got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError("past_actions: expected finite values")
    check_past_bounds(x)
    return x


def check_past_bounds(x: torch.Tensor) -> None:
    """(B, K-1, A) raw past deltas within :data:`PAST_ACTION_LIMITS` (what a car drives in 0.5 s)."""
    limits = torch.tensor(PAST_ACTION_LIMITS[: x.shape[-1]], dtype=x.dtype)
    over = (x[..., : len(limits)].abs() > limits).nonzero()
    if len(over):
        b, k, a = over[0].tolist()
        name, unit = _PAST_ACTION_UNITS[a]
        raise ValueError(f"past_actions: scene {b}, step {k}: {name} = {x[b, k, a].item():.6g} {unit} is more than a "
                         "car moves in one 0.5 s step (expected |dx| <= 50 m, |dy| <= 50 m, |dtheta| <= pi rad, "
                         "each in the frame of the previous pose)")


def _real(value) -> float | None:
    """``value`` as a float when it is a real number (Python or numpy scalar, not a bool), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    return float(value)


def _integer(value) -> int | None:
    """``value`` as an int when it is an integer (Python or numpy scalar, not a bool), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        return None
    return int(value)


def check_scale(name: str, value) -> float:
    """A guidance scale in [1, :data:`MAX_GUIDANCE_SCALE`] (1 = the stage is off)."""
    x = _real(value)
    if x is None or not 1 <= x <= MAX_GUIDANCE_SCALE:  # NaN fails both comparisons
        raise ValueError(f"{name}: expected a finite guidance scale >= 1 and <= {MAX_GUIDANCE_SCALE:g} (1 switches "
                         f"the stage off), got {value!r}")
    return x


def check_steps(name: str, value) -> int:
    """A number of grid points in [2, :data:`MAX_INFERENCE_STEPS`] (N - 1 model evaluations)."""
    n = _integer(value)
    if n is None or not 2 <= n <= MAX_INFERENCE_STEPS:
        raise ValueError(f"{name}: expected an integer >= 2 and <= {MAX_INFERENCE_STEPS} (grid points, t = 1 ... 0), "
                         f"got {value!r}")
    return n


def check_shift(name: str, value) -> float:
    """A timestep shift in [:data:`MIN_SHIFT`, :data:`MAX_SHIFT`] (s > 1 spends more steps near the noise)."""
    x = _real(value)
    if x is None or not MIN_SHIFT <= x <= MAX_SHIFT:
        raise ValueError(f"{name}: expected a timestep shift >= {MIN_SHIFT:g} and <= {MAX_SHIFT:g} (3 in the paper), "
                         f"got {value!r}")
    return x


# The release's action-CFG scale on the past actions (inference_action.py: cfg_act_scale=2.0, beside
# cfg_text_scale=4.0 / cfg_img_scale=2.0, the paper defaults above).
ACTION_GUIDANCE_SCALE = 2.0


def check_action_guidance(value, config: VegaConfig, has_past: bool) -> float:
    """The effective past-action guidance scale of a call (1 = the stage is off, no extra context).

    None: :data:`ACTION_GUIDANCE_SCALE` for a ``config.past_actions_droppable`` model given past actions, else 1.
    A scale > 1 is refused for a model without the dropped-past-action context; without past actions (nothing
    to guide on) the stage is off, as in the release (its ``use_cfg_act`` needs past actions).
    """
    if value is None:
        value = ACTION_GUIDANCE_SCALE if config.past_actions_droppable else 1.0
    scale = check_scale("action_guidance_scale", value)
    if scale > 1 and not config.past_actions_droppable:
        raise ValueError(f"action_guidance_scale: this model was not trained with droppable past actions "
                         f"(config.past_actions_droppable is False), so it has no context without them; got "
                         f"{value!r}, pass 1 or None")
    return scale if has_past else 1.0


def check_generator(generator, batch_size: int) -> None:
    if isinstance(generator, (list, tuple)):
        if len(generator) != batch_size or not all(isinstance(g, torch.Generator) for g in generator):
            raise ValueError(f"generator: a list must hold one torch.Generator per scene ({batch_size}), "
                             f"got {len(generator)} items")
    elif generator is not None and not isinstance(generator, torch.Generator):
        raise ValueError(f"generator: expected a torch.Generator, a list of them or None, got "
                         f"{type(generator).__name__}")


def check_noise(name: str, value, shape: tuple) -> torch.Tensor | None:
    """Optional initial noise of exactly ``shape`` (a leading B * N is accepted for (B, N, ...))."""
    if value is None:
        return None
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {shape}, got {type(value).__name__}")
    check_not_meta(name, value)
    if tuple(value.shape) != shape:
        flat = (shape[0] * shape[1], *shape[2:]) if len(shape) == 4 and name == "latents" else None
        if tuple(value.shape) != flat:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")
        value = value.reshape(shape)
    if not torch.isfinite(value).all():
        raise ValueError(f"{name}: expected finite values")
    return value.float()


def check_request(config: VegaConfig, images, instruction, past_actions, scenes) -> VegaRequest:
    """Check the per-scene inputs and bring them to per-scene lists (see :class:`VegaRequest`)."""
    frames = split_scenes(images)
    check_frames(frames, config)
    b = len(frames)
    texts = check_instructions(instruction, b)
    past = check_past_actions(past_actions, config, b)
    if scenes is None:
        scenes = [None] * b
    elif not isinstance(scenes, (list, tuple)) or len(scenes) != b:
        raise ValueError(f"scenes: expected a list with one entry per scene ({b})")
    return VegaRequest(frames=frames, instructions=texts, past_deltas=past, scenes=list(scenes), config=config)


# The planning settings of a call when neither the call nor the pipeline folder names them: the paper's
# (architecture.md §8) and one plan per scene. A folder may override any of them (``sampling`` in its
# model_index.json, e.g. settings tuned for a small model on a validation split); a call overrides both.
PAPER_SAMPLING = {"num_inference_steps": 20, "timestep_shift": 3.0, "text_guidance_scale": 4.0,
                  "image_guidance_scale": 2.0, "num_trajectories": 1, "select": None}
SELECT_NAMES = ("medoid",)  # built-in choices of ``select`` that can be stored in a folder (JSON)


def check_num_trajectories(name: str, value) -> int:
    n = _integer(value)
    if n is None or n < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    return n


_CHECKS = {"num_inference_steps": check_steps, "timestep_shift": check_shift,
           "text_guidance_scale": check_scale, "image_guidance_scale": check_scale,
           "num_trajectories": check_num_trajectories}


def check_select(value):
    if value is not None and not callable(value) and value not in SELECT_NAMES:
        raise ValueError(f"select: expected a callable select(scene, plans) -> index, one of {list(SELECT_NAMES)} "
                         f"or None, got {value!r}")
    return value


def check_sampling(sampling) -> dict:
    """Validate a pipeline's stored planning defaults: a dict over keys of :data:`PAPER_SAMPLING` (None = {})."""
    if sampling is None:
        return {}
    if not isinstance(sampling, dict):
        raise ValueError(f"sampling: expected a dict of planning defaults, got {type(sampling).__name__}")
    unknown = sorted(set(sampling) - set(PAPER_SAMPLING))
    if unknown:
        raise ValueError(f"sampling: unknown keys {unknown}; expected a subset of {sorted(PAPER_SAMPLING)}")
    if sampling.get("select") not in (None, *SELECT_NAMES):  # a folder (JSON) can only name a built-in
        raise ValueError(f"sampling['select']: expected one of {list(SELECT_NAMES)} or None, "
                         f"got {sampling['select']!r}")
    return {k: v if k == "select" else _CHECKS[k](f"sampling['{k}']", v) for k, v in sampling.items()}


def check_call_settings(settings: dict, defaults: dict, output_type: str) -> dict:
    """A call's planning settings (keys of :data:`PAPER_SAMPLING`): each None takes its value from
    ``defaults`` (the folder's, else the paper's), then every value is checked under the argument's name."""
    if output_type not in OUTPUT_TYPES:
        raise ValueError(f"output_type: expected one of {list(OUTPUT_TYPES)}, got {output_type!r}")
    pick = {k: defaults[k] if v is None else v for k, v in settings.items()}
    return {k: check_select(v) if k == "select" else _CHECKS[k](k, v) for k, v in pick.items()}


def check_future_settings(future: dict, config: VegaConfig, generate: bool) -> dict:
    """The future-image settings of a call: ``num_inference_steps``, ``timestep_shift``, ``scales`` (text,
    image, action), checked when ``generate``; ``index``: the future step the prompt names (or None)."""
    out = dict(future, index=future_frame_index(config, future["frame_index"]))
    if generate:
        if config.world_model == "none":
            raise ValueError("generate_future_image: this model has no world model (config.world_model='none')")
        out["num_inference_steps"] = check_steps("future_num_inference_steps", future["num_inference_steps"])
        out["timestep_shift"] = check_shift("future_timestep_shift", future["timestep_shift"])
        out["scales"] = tuple(check_scale(f"future_{k}_guidance_scale", v)
                              for k, v in zip(("text", "image", "action"), future["scales"]))
    return out


def future_frame_index(config: VegaConfig, value) -> int | None:
    """The future step (0 = +0.5 s) named in the prompt: only for ``world_model="random_frame"`` (default: the
    plan end); None for the other world models, whose frame is fixed."""
    if value is None:
        return config.action_horizon - 1 if config.world_model == "random_frame" else None
    index = _integer(value)
    if index is None or not 0 <= index < config.action_horizon:
        raise ValueError(f"future_frame_index: expected an integer in [0, {config.action_horizon}), got {value!r}")
    if config.world_model != "random_frame":
        raise ValueError(f"future_frame_index: only used with config.world_model='random_frame' (this model "
                         f"predicts {config.world_model!r}); pass None")
    return index

