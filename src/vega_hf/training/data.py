"""Training data: dataset rows of the shared schema -> model tensors -> packed training sequences.

Data flow (one optimiser step, per process)::

    rows (data/schema.py) --VegaTrainingItems--> items: target actions, ViT pixels, VAE latents or pixels
    items --build_packed(..., generators)--> condition dropout + future-frame choice -> pack() -> PackedSequence

Frame window (:func:`frame_window`): a sample's history is ``config.frames_per_sequence`` consecutive frames
ending at frame ``current``; the plan is the 8 poses after ``current``, re-expressed in its frame.
Without interleaved actions that is the 4 stored history frames (current = t0 = frame 3). With
``history_actions="interleave"`` and length L the window is frames ``max(3, L-1) - L + 1 ... max(3, L-1)``:
L = 2 -> frames 2-3, L = 4 -> 0-3, L = 6 -> 0-5 (two future frames used as history, plan = poses 6-13).
The schema stores images of frames 0-11 only, so a world-model target past frame 11 (plan end for L = 6)
falls back to frame 11, the latest stored image (documented in recipes/configs/interleave_6.yaml).

Randomness: every random draw of a sample (condition dropout, the random future frame, the VAE posterior)
comes from a generator seeded by (seed, step, position of the sample in the global batch), and the noise of
a forward pass from one seeded by (seed, step, position of its first sample). So a run does not depend on
the global RNG, a resumed run redraws exactly what an uninterrupted one draws, and with one sample per forward
pass the draws do not depend on how the global batch is split over processes.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass

import numpy as np
import torch

from ..utils import poses as P
from ..models.vega.configuration_vega import VegaConfig
from ..data.schema import NUM_HISTORY, NUM_POSES
from ..models.vega.action_space import normalise, plan_to_actions
from ..models.vega.image_processing import preprocess_frames, resize_frame, vae_encode
from ..models.vega.packing import pack
from ..models.vega.sequence import build_training_sample

logger = logging.getLogger(__name__)

NUM_IMAGES = 12  # frames with a stored image: 4 history + 8 future (t = -1.5 ... +4.0 s)
LATENT_COLUMN = "vega_latents"


@dataclass(frozen=True)
class FrameWindow:
    """Which frames a training sample uses. Indices are scene frames: 0-3 history (3 = t0), 4-11 future."""

    frames: tuple[int, ...]  # history window, oldest first
    current: int  # the window's last frame: the sample's "now"
    targets: tuple[int, ...]  # world-model target frames, in future-index order (random_frame: index i -> i-th)

    @property
    def latent_frames(self) -> tuple[int, ...]:
        """Every frame that goes through the VAE: the window, then the targets."""
        return self.frames + self.targets


def frame_window(config: VegaConfig) -> FrameWindow:
    """The :class:`FrameWindow` of ``config`` (see the module docstring)."""
    k = config.frames_per_sequence
    if config.history_actions == "none":
        if k > NUM_HISTORY:
            raise ValueError(f"config.num_history_frames ({k}) exceeds the {NUM_HISTORY} stored history frames")
        current = NUM_HISTORY - 1
    else:
        current = max(NUM_HISTORY - 1, k - 1)
    if current + config.action_horizon > NUM_POSES - 1:
        raise ValueError(f"a window ending at frame {current} leaves no room for a {config.action_horizon}-step plan "
                         f"in the {NUM_POSES} stored poses (interleave_length <= 6 with an 8-step plan)")
    frames = tuple(range(current - k + 1, current + 1))
    last = NUM_IMAGES - 1
    if config.world_model == "none":
        targets = ()
    elif config.world_model == "random_frame":
        targets = tuple(f for f in range(current + 1, current + 1 + config.action_horizon) if f <= last)
    else:
        targets = (min(current + 1 + config.future_frame_index, last),)
    return FrameWindow(frames, current, targets)


def _images(example) -> list:
    images = list(example["history_images"]) + list(example["future_images"])
    if len(images) != NUM_IMAGES:
        raise ValueError(f"example {example.get('token', '?')!r}: expected 4 history + 8 future images, got "
                         f"{len(example['history_images'])} + {len(example['future_images'])}")
    return images


def example_targets(example, config: VegaConfig, window: FrameWindow) -> dict:
    """The action side of a row: ``target_actions`` (T, A) normalised plan deltas from the window's last frame
    and ``past_actions`` (K-1, A) (interleaved history only, else None), both float32 tensors."""
    poses = np.asarray(example["poses"], dtype=np.float64)
    if poses.shape != (NUM_POSES, 3):
        raise ValueError(f"example['poses'] must be ({NUM_POSES}, 3), got {poses.shape}")
    local = P.global_to_local(poses, poses[window.current])  # the sample's "now" becomes (0, 0, 0)
    plan = local[window.current + 1: window.current + 1 + config.action_horizon]
    past_deltas, out = None, {"past_actions": None}
    if config.history_actions == "interleave":
        hist = local[list(window.frames)]
        past_deltas = P.poses_to_deltas(hist[1:], start=hist[0])  # raw, the prior of action_prior="constant_velocity"
        out["past_actions"] = torch.as_tensor(normalise(past_deltas, config), dtype=torch.float32)
    out["target_actions"] = torch.as_tensor(plan_to_actions(plan, config, past_deltas), dtype=torch.float32)
    return out


class VegaTrainingItems(torch.utils.data.Dataset):
    """Rows -> model inputs, deterministic (no randomness here; see :func:`build_packed`).

    Each item: ``index``, ``instruction``, ``target_actions`` (T, A), ``past_actions`` (K-1, A) or None,
    ``vit_pixels`` (K, 3, H, W) in [-1, 1], and either ``latents`` (F, C, h, w) (precomputed, frames
    ``window.latent_frames``) or ``vae_pixels`` (F, 3, Hv, Wv) for encoding on the training device.
    """

    def __init__(self, rows, config: VegaConfig, window: FrameWindow | None = None):
        self.rows, self.config = rows, config
        self.window = window or frame_window(config)
        self.precomputed = LATENT_COLUMN in getattr(rows, "column_names", ())

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> dict:
        ex = self.rows[int(index)]
        cfg, win = self.config, self.window
        images = _images(ex)
        item = {"index": int(index), "instruction": ex["instruction"], **example_targets(ex, cfg, win)}
        # Training resizes the ViT input from the full frame (the release's training path, whatever
        # config.vit_input says about inference), with the config's resampling.
        item["vit_pixels"] = torch.stack([resize_frame(cfg, images[f], "vit") for f in win.frames])
        if self.precomputed:
            item["latents"] = torch.as_tensor(np.asarray(ex[LATENT_COLUMN], dtype=np.float32))
        else:
            item["vae_pixels"] = torch.stack([resize_frame(cfg, images[f], "vae") for f in win.latent_frames])
        return item


def collate_items(items: list[dict]) -> list[dict]:
    """Keep a batch as a list of items: samples are packed into one sequence later, not stacked."""
    return list(items)


class EpochSampler(torch.utils.data.Sampler):
    """A fresh seeded permutation per epoch (``set_epoch``); identical on every process, so accelerate's
    batch sharding gives each process a disjoint part of the same global batch.

    ``repeats`` (one int >= 1 per item, optional): item i appears ``repeats[i]`` times in every epoch's
    permutation (oversampling); the epoch then has ``sum(repeats)`` entries.
    """

    def __init__(self, num_items: int, seed: int = 0, repeats=None):
        self.num_items, self.seed, self.epoch = int(num_items), int(seed), 0
        if repeats is None:
            self.pool = None
        else:
            counts = torch.as_tensor(list(repeats), dtype=torch.long)
            if counts.shape != (self.num_items,) or bool((counts < 1).any()):
                raise ValueError(f"repeats must hold {self.num_items} integers >= 1, got shape "
                                 f"{tuple(counts.shape)} with minimum {int(counts.min()) if counts.numel() else None}")
            self.pool = torch.repeat_interleave(torch.arange(self.num_items), counts)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_items if self.pool is None else len(self.pool)

    def __iter__(self):
        g = torch.Generator().manual_seed(derive_seed(self.seed, self.epoch, 0, stream=7))
        order = torch.randperm(len(self), generator=g)
        return iter((order if self.pool is None else self.pool[order]).tolist())


def oversample_repeats(rows, factors: dict) -> list[int] | None:
    """Per-row repeat counts from ``{key: factor}`` (key: a speed label, "turn:<label>" or
    "lane_change:<label>") and the rows' stored ``labels``: the largest matching factor, else 1 (None if empty)."""
    if not factors:
        return None

    def repeats(labels) -> int:
        labels = labels or {}
        keys = (labels.get("speed"), f"turn:{labels.get('turn')}", f"lane_change:{labels.get('lane_change')}")
        return max(int(factors.get(k, 1)) for k in keys)

    return [repeats(labels) for labels in rows["labels"]]


def derive_seed(seed: int, step: int, index: int, stream: int = 0) -> int:
    """A 63-bit seed from (run seed, optimiser step, global sample position, stream id)."""
    return int(np.random.SeedSequence([int(seed), int(step), int(index), int(stream)]).generate_state(2, np.uint64)[0]
               >> np.uint64(1))


def sample_generator(seed: int, step: int, index: int, stream: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(seed, step, index, stream))


# ------------------------------------------------------------------------------------------------ packing


def encode_latents(vae, pixels: torch.Tensor, sample: bool = False, generator=None) -> torch.Tensor:
    """(F, 3, H, W) pixels -> (F, C, h, w) float32 model latents on the CPU (frozen VAE, no grad)."""
    with torch.no_grad():
        z = vae_encode(vae, pixels.to(vae.device, vae.dtype), sample=sample, generator=generator)
    return z.float().cpu()


def build_packed(items: list[dict], config: VegaConfig, tokenizer, window: FrameWindow, generators: list,
                 vae=None, vae_sample: bool = False, condition_dropout: bool = True):
    """Pack ``items`` (one forward pass) into a training sequence.

    ``generators[j]`` draws every random choice of item j: the VAE posterior (with ``vae_sample``), the
    random future frame (``world_model="random_frame"``) and the condition dropout.
    """
    if len(generators) != len(items):
        raise ValueError(f"generators: expected one per item ({len(items)}), got {len(generators)}")
    k = len(window.frames)
    samples = []
    for item, g in zip(items, generators):
        latents = item.get("latents")
        if latents is None:
            if vae is None:
                raise ValueError("items hold VAE pixels but no vae was given to encode them")
            latents = encode_latents(vae, item["vae_pixels"], vae_sample, g if vae_sample else None)
        future_latent, future_index = None, None
        if window.targets:
            i = int(torch.randint(len(window.targets), (), generator=g)) if config.world_model == "random_frame" else 0
            future_latent = latents[k + i]
            future_index = i if config.world_model == "random_frame" else None
        samples.append(build_training_sample(
            config, tokenizer, history_latents=latents[:k], history_pixels=item["vit_pixels"],
            instruction=item["instruction"], target_actions=item["target_actions"], future_latent=future_latent,
            future_index=future_index, past_actions=item["past_actions"], generator=g,
            condition_dropout=condition_dropout))
    return pack(samples, config)


# ---------------------------------------------------------------------------------------- precomputation


def vae_fingerprint(vae) -> str:
    """A content hash of the VAE's weights and config (part of the latent cache's fingerprint)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr(sorted(dict(vae.config).items())).encode())
    for name, tensor in sorted(vae.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()


def precompute_latents(rows, config: VegaConfig, vae, window: FrameWindow | None = None, batch_size: int = 32):
    """Add the column ``vega_latents`` (F, C, h, w) float32: posterior means of ``window.latent_frames``.

    The fingerprint covers the rows, the VAE weights, the frames, the image size and resampling, so a cached
    result is reused only for the same inputs (datasets caches next to the source's Arrow files).
    """
    import datasets

    window = window or frame_window(config)
    frames = list(window.latent_frames)
    if not frames:
        raise ValueError("precompute_latents: the frame window uses no frame")
    probe = preprocess_frames([_images(rows[0])[0]], config)[0]
    c = config.latent_channels
    shape = (len(frames), c, probe.shape[2] // config.vae_downsample, probe.shape[3] // config.vae_downsample)
    key = (f"{getattr(rows, '_fingerprint', '')}-{vae_fingerprint(vae)}-{frames}-{config.vae_image_max_size}"
           f"-{config.image_resample}")
    fingerprint = hashlib.blake2b(key.encode(), digest_size=16).hexdigest()

    def encode(history, future):
        pixels = torch.stack([resize_frame(config, (list(h) + list(f))[i], "vae")
                              for h, f in zip(history, future) for i in frames])
        z = encode_latents(vae, pixels).reshape(len(history), *shape)
        return {LATENT_COLUMN: z.numpy()}

    features = rows.features.copy()
    features[LATENT_COLUMN] = datasets.Array4D(shape=shape, dtype="float32")
    return rows.map(encode, input_columns=["history_images", "future_images"], batched=True, batch_size=batch_size,
                    features=features, new_fingerprint=fingerprint, desc="VAE latents")


# ------------------------------------------------------------------------------------------------ sources


def load_rows(data):
    """The rows of ``data`` (a :class:`~vega_hf.training.config.DataSection`) as a ``datasets.Dataset``."""
    import datasets

    if data.source == "sim":
        from ..sim.dataset import InstructSceneSim

        builder = InstructSceneSim(config_name=data.sim_config, cache_dir=data.cache_dir, **data.sim_overrides)
        builder.download_and_prepare(num_proc=data.num_proc)
        rows = builder.as_dataset(split=data.split)
    elif data.source == "instructscene":
        from ..data.instructscene import InstructScene
        from .config import require_resolved

        for key, value in data.instructscene.items():
            require_resolved(f"data.instructscene.{key}", value)
        builder = InstructScene(cache_dir=data.cache_dir, **data.instructscene)
        builder.download_and_prepare(num_proc=data.num_proc)
        rows = builder.as_dataset(split=data.split)
    else:
        rows = datasets.load_from_disk(data.path)
        if isinstance(rows, datasets.DatasetDict):
            if data.split not in rows:
                raise ValueError(f"data.split: {data.path!r} has splits {sorted(rows)}, got {data.split!r}")
            rows = rows[data.split]
    if data.max_examples is not None:
        rows = rows.select(range(min(data.max_examples, len(rows))))
    if len(rows) == 0:
        raise ValueError(f"data: the {data.source} split {data.split!r} is empty")
    return rows
