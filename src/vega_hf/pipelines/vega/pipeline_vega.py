"""VegaPipeline: instruction-conditioned planning (and optional future-image generation) with a cached prefix.

A diffusers ``DiffusionPipeline`` over four components: ``model`` (:class:`~vega_hf.VegaModel`), ``vae``
(diffusers ``AutoencoderKL``, FLUX layout), ``scheduler`` (``FlowMatchEulerDiscreteScheduler``; the call's
shift is set on it, and a swapped-in scheduler changes the grid, :mod:`.scheduling`) and ``tokenizer``.

One call (architecture.md §8), B scenes, N trajectories per scene, T = 8 steps:
  1. every history frame is resized once and goes through the VAE once (posterior mean by default);
  2. each scene's prefix (history + instruction) is prefilled once: one copy of the history shared by the
     cond / no-text contexts, plus the text-only no-image sequence and, with past-action guidance, the
     no-past-action sequence (:mod:`.prefix_cache`);
  3. Euler on the shifted grid (t = 1 is noise), each step ONE forward of the B x contexts x N noisy action
     blocks against the cache, nested CFG with per-token renorm (:mod:`.guidance`); a ``loss_type="epsilon"``
     model's outputs are first turned into velocities (``prediction_to_velocity``), here and for the image;
  4. best-of-N: ``select(scene, plans) -> index`` per scene, or ``select="medoid"`` (the consensus plan,
     :func:`~.guidance.medoid_index`); plan 0 without ``select``;
  5. optionally the future image: the chosen clean plan is appended to the cached contexts (one forward), then
     a second Euler loop runs only the image tokens of the cond / no-text / no-image / no-action contexts.
     The no-action context is the prefix before the plan (its noisy image at RoPE id r, as the release's
     inference_image); the nesting is the release's ``cfg_renorm_type="text_channel"`` (text renormed per token,
     then action, then image, :func:`~.guidance.guide_image`); defaults 50 points, shift 3, scales 4 / 2 / 2
     (the release's notebook).

Past actions (``config.history_actions="interleave"``): required, unless the model was trained with them as a
droppable condition (``config.past_actions_droppable``, the release's ``act_cond_dropout_prob``): then a call
without them plans from the context whose past-action blocks are dropped (what training saw with probability
``action_dropout_prob``), and a call with them adds a past-action guidance stage (``action_guidance_scale``,
the release's ``cfg_act_scale``, default 2; 1 evaluates no extra context and is plain conditional sampling).

Planning settings a call leaves out come from the folder's ``sampling`` (model_index.json; e.g. settings tuned
for a small model on a validation split), then from the paper (:data:`~.input_checks.PAPER_SAMPLING`; the
shift from the scheduler's config). After every denoising step ``callback_on_step_end(pipe, step, timestep,
tensors)`` may read or replace ``latents`` (the action loop) or ``future_image_latents`` (the image loop);
setting ``pipe._interrupt = True`` there stops denoising (the call returns the plans as they are, no image).

Outputs: trajectories (B, N, T, 3) poses (x, y, heading) in the current ego frame (metres, radians);
actions: the same plans as normalised per-step deltas. Never NaN / inf: a non-finite velocity, callback tensor or
plan raises a ValueError saying which (bounds of the arguments: :mod:`.input_checks`).
"""

from __future__ import annotations

import torch
from diffusers import AutoencoderKL, DiffusionPipeline, FlowMatchEulerDiscreteScheduler
from diffusers.image_processor import VaeImageProcessor
from diffusers.utils import logging, replace_example_docstring
from diffusers.utils.torch_utils import randn_tensor

from ...models.vega.action_space import actions_to_plan
from ...models.vega.image_processing import patchify, preprocess_frames, unpatchify, vae_decode, vae_encode
from ...models.vega.modeling_vega import VegaModel
from ...models.vega.packing import pack
from ...models.vega.sequence import clean_action_block, noisy_action_block, noisy_image_block
from ...models.vega.tokenization import check_tokenizer
from .encoders import encode_in_pairs
from .folder import FolderFormatMixin
from .frame_cache import FrameCacheMixin, encode_history_cached
from .guidance import as_velocity, choose_plans, guide_actions, guide_image
from .input_checks import (PAPER_SAMPLING, check_action_guidance, check_call_settings, check_future_settings,
                           check_generator, check_noise, check_request, check_sampling)
from .output_checks import check_callback, check_callback_output, check_plan_output, check_velocity_output
from .pipeline_output import VegaPipelineOutput
from .prefix_cache import CachedEvaluator, build_prefix, scene_sequences
from .scheduling import retrieve_timesteps

logger = logging.get_logger(__name__)

EXAMPLE_DOC_STRING = """
    Examples:
        ```py
        >>> import torch
        >>> from vega_hf import VegaPipeline, past_actions_from_poses

        >>> pipe = VegaPipeline.from_pretrained("path/to/vega-pipeline")  # e.g. vega_hf/assets/vega-sim
        >>> frames = [...]  # the 4 CAM_F0 frames, oldest first (t = -1.5, -1.0, -0.5, 0 s), PIL RGB images
        >>> past = past_actions_from_poses([[-15, 0, 0], [-10, 0, 0], [-5, 0, 0], [0, 0, 0]])  # 10 m/s, straight
        >>> out = pipe(frames, "Turn left at the next intersection.", past_actions=past,
        ...            generator=torch.Generator().manual_seed(0))
        >>> out.trajectories.shape  # (scenes, plans, 8 steps of 0.5 s, x / y / heading in the ego frame)
        (1, 9, 8, 3)
        ```
"""


class VegaPipeline(FrameCacheMixin, FolderFormatMixin, DiffusionPipeline):
    """Plan a driving trajectory (and optionally imagine the future front image) from 4 front-camera frames
    and an instruction. See the module docstring for the algorithm and :meth:`__call__` for the arguments."""

    model_cpu_offload_seq = "model->vae"
    _optional_components = []

    def __init__(self, model: VegaModel, vae: AutoencoderKL, scheduler: FlowMatchEulerDiscreteScheduler, tokenizer,
                 sampling: dict | None = None):
        super().__init__()
        self.register_modules(model=model, vae=vae, scheduler=scheduler, tokenizer=tokenizer)
        # Planning defaults of this folder (saved in model_index.json): keys of PAPER_SAMPLING.
        self.register_to_config(sampling=check_sampling(sampling))
        config = model.config
        check_tokenizer(config, tokenizer)
        factor = 2 ** (len(vae.config.block_out_channels) - 1)
        if vae.config.latent_channels != config.latent_channels or factor != config.vae_downsample:
            raise ValueError(f"vae: expected {config.latent_channels} latent channels and {config.vae_downsample}x "
                             f"downsampling (model config), got {vae.config.latent_channels} and {factor}x")
        self.image_processor = VaeImageProcessor(vae_scale_factor=factor)

    _callback_tensor_inputs = ["latents", "future_image_latents"]

    @property
    def sampling_defaults(self) -> dict:
        """The planning settings a call gets when it names none: the folder's ``sampling``, else the paper's,
        with the scheduler's configured shift as the paper-default ``timestep_shift``."""
        shift = self.scheduler.config.get("shift")
        base = {**PAPER_SAMPLING, **({"timestep_shift": float(shift)} if shift is not None else {})}
        return {**base, **(self.config.get("sampling") or {})}

    @property
    def interrupt(self) -> bool:
        """True once a callback set ``pipe._interrupt = True``: the remaining denoising steps are skipped."""
        return getattr(self, "_interrupt", False)

    @property
    def num_timesteps(self) -> int:
        """Model evaluations of the last denoising loop that started."""
        return getattr(self, "_num_timesteps", 0)

    # ------------------------------------------------------------------------------------------------ stages
    def encode_history(self, frames: list, sample: bool = False, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Resize every frame once (VAE and ViT sizes) and VAE-encode them, two frames per batch (their
        bits then do not depend on the call's other frames: :func:`~.encoders.encode_in_pairs`).

        Args:
            frames: B lists of K frames (checked by :func:`~vega_hf.pipelines.vega.input_checks.check_request`).
            sample: sample the VAE posterior (as the release does) instead of taking its mean; bypasses the
                frame cache (:meth:`enable_frame_cache`), which otherwise resizes / encodes only unseen frames.
        Returns:
            latents (B, K, C, h, w) model latents ``scale * (z - shift)`` and ViT pixels (B, K, 3, H, W) in
            [-1, 1], float32 on the CPU (where sequences are packed).
        """
        config, vae = self.model.config, self.vae
        if self.frame_cache is not None and not sample:  # only the posterior mean is a function of the frame
            return encode_history_cached(self.frame_cache, config, vae, frames)
        vae_px, vit_px = (torch.stack(x) for x in zip(*[preprocess_frames(f, config) for f in frames]))
        b, k = vae_px.shape[:2]
        if sample and isinstance(generator, (list, tuple)):  # one generator per scene
            lat = torch.stack([vae_encode(vae, vae_px[i].to(vae.device), True, generator[i]) for i in range(b)])
        elif sample:
            lat = vae_encode(vae, vae_px.flatten(0, 1).to(vae.device), True, generator).unflatten(0, (b, k))
        else:  # in pairs: the bits the frame cache gives (encoders.encode_in_pairs)
            lat = encode_in_pairs(vae, vae_px.flatten(0, 1).to(vae.device)).unflatten(0, (b, k))
        return lat.float().cpu(), vit_px

    def prepare_prefix(self, request, latents, pixels, contexts, future_index=None, use_kv_cache: bool = True):
        """Build and prefill the prefix of every scene (warning when an instruction is truncated).

        Returns (evaluator, context table) of :func:`vega_hf.pipelines.vega.prefix_cache.build_prefix`.
        """
        config = self.model.config
        scenes, past_actions = [], request.past_actions  # normalised once for the whole batch
        for b in range(request.batch_size):
            past = None if past_actions is None else past_actions[b]
            seqs, truncated = scene_sequences(config, self.tokenizer, latents=latents[b], pixels=pixels[b],
                                              instruction=request.instructions[b], past_actions=past,
                                              future_index=future_index, no_image="no_image" in contexts,
                                              no_past_action="no_past_action" in contexts)
            if truncated:
                logger.warning(f"instruction[{b}] is longer than config.max_instruction_tokens="
                               f"{config.max_instruction_tokens} tokens and was truncated to that length")
            scenes.append(seqs)
        return build_prefix(self.model, scenes, contexts, use_cache=use_kv_cache)

    def _place(self, evaluator, chunk):
        # The cached path keeps its chunk on the model's device for the whole loop; the reference joins it
        # with the CPU prefix every step.
        return chunk.to(self.model.device) if isinstance(evaluator, CachedEvaluator) else chunk

    def _step_end(self, callback, names, step, timestep, tensors: dict) -> dict:
        """Hand ``tensors`` (those of ``names`` present in this loop) to the callback; its dict replaces them."""
        if callback is None:
            return tensors
        out = callback(self, step, timestep, {k: v for k, v in tensors.items() if k in names})
        out = {k: v for k, v in (out or {}).items() if k in tensors}
        check_callback_output(out, tensors, step)
        return {**tensors, **out}

    def sample_actions(self, evaluator, table, noise, contexts, num_inference_steps, timestep_shift, text_scale,
                       image_scale, callback=None, callback_names=(), action_scale: float = 1.0) -> torch.Tensor:
        """Denoise the (B, N, T, A) action noise against the prefix; returns the normalised plans x0
        (``action_scale``: the past-action stage, used when ``contexts`` holds "no_past_action")."""
        config, sched = self.model.config, self.scheduler
        b, n, t, a = noise.shape
        c = len(contexts)
        timesteps = retrieve_timesteps(sched, num_inference_steps, timestep_shift, device=noise.device)
        self._num_timesteps = len(timesteps)
        rep = lambda x: x[:, None].expand(b, c, n, t, a).reshape(b * c * n, t, a)  # noqa: E731  (scene, ctx, traj)
        ids = [i for i in table.ids(contexts) for _ in range(n)]
        x = noise
        chunk = pack([[noisy_action_block(config, xi, float(sched.sigmas[0]))] for xi in rep(x).cpu()], config,
                     prefix=evaluator.state, contexts=ids)
        chunk = self._place(evaluator, chunk)
        with self.progress_bar(total=len(timesteps)) as bar:
            for i, ts in enumerate(timesteps):
                if self.interrupt:
                    break
                raw = evaluator.velocities(chunk).action.to(x.device).reshape(b, c, n, t, a)
                raw = as_velocity(raw, x[:, None], sched.sigmas[i], config.loss_type)
                parts = dict(zip(contexts, raw.unbind(1)))
                v = guide_actions(parts["cond"], parts.get("no_text"), parts.get("no_image"), text_scale, image_scale,
                                  v_nopast=parts.get("no_past_action"), action_scale=action_scale)
                check_velocity_output("action", i, raw, v)
                x = sched.step(v, ts, x).prev_sample
                x = self._step_end(callback, callback_names, i, ts, {"latents": x})["latents"]
                if i < len(timesteps) - 1:
                    chunk = chunk.with_noisy_actions(rep(x), float(sched.sigmas[i + 1]))
                bar.update()
        return x

    def _future_chunk(self, evaluator, table, plans, noise, names, with_plan, t0):
        """Append the clean plan to each context that conditions on it (one forward) and pack the noisy image
        block of every (scene, context); returns (extended evaluator, chunk)."""
        config, b = self.model.config, noise.shape[0]
        clean = pack([[clean_action_block(config, plans[i])] for i in range(b) for _ in with_plan], config,
                     prefix=evaluator.state, contexts=table.ids(with_plan))
        base = evaluator.state.num_contexts
        ext = evaluator.extend(self._place(evaluator, clean))
        seqs, ids = [], []
        for i in range(b):
            for j, name in enumerate(names):
                seqs.append([noisy_image_block(config, noise[i].cpu(), t0)])
                # no-action continues the cond prefix as it was before the plan (the release): image at RoPE id r
                ids.append(table.index[i]["cond"] if name == "no_action" else base + i * len(with_plan) + j)
        return ext, self._place(ext, pack(seqs, config, prefix=ext.state, contexts=ids))

    def sample_future_image(self, evaluator, table, plans, noise, num_inference_steps, timestep_shift, text_scale,
                            image_scale, action_scale, callback=None, callback_names=()) -> torch.Tensor:
        """Denoise the (B, C, h, w) future-image noise after the clean ``plans`` (B, T, A); returns latents."""
        config, sched = self.model.config, self.scheduler
        b, p, c = noise.shape[0], config.latent_patch_size, config.latent_channels
        with_plan = ["cond"] + (["no_text"] if text_scale > 1 else []) + (["no_image"] if image_scale > 1 else [])
        names = with_plan + (["no_action"] if action_scale > 1 else [])
        timesteps = retrieve_timesteps(sched, num_inference_steps, timestep_shift, device=noise.device)
        self._num_timesteps = len(timesteps)
        ext, chunk = self._future_chunk(evaluator, table, plans.float().cpu(), noise, names, with_plan,
                                        float(sched.sigmas[0]))
        x = torch.stack([patchify(z, p)[0] for z in noise.cpu()]).to(noise.device)  # (B, n_tok, D)
        grid = patchify(noise[0].cpu(), p)[1]
        n_tok, d = x.shape[1:]
        rep = lambda x: x[:, None].expand(b, len(names), n_tok, d).reshape(-1, d)  # noqa: E731
        as_latents = lambda x: torch.stack([unpatchify(xi, grid, p, c) for xi in x])  # noqa: E731
        with self.progress_bar(total=len(timesteps)) as bar:
            for i, ts in enumerate(timesteps):
                if self.interrupt:
                    break
                raw = ext.velocities(chunk).image.to(x.device).reshape(b, len(names), n_tok, d)
                raw = as_velocity(raw, x[:, None], sched.sigmas[i], config.loss_type)
                parts = dict(zip(names, raw.unbind(1)))
                v = guide_image(parts["cond"], parts.get("no_text"), parts.get("no_image"), parts.get("no_action"),
                                text_scale, image_scale, action_scale)
                check_velocity_output("image", i, raw, v)
                x = sched.step(v, ts, x).prev_sample
                if callback is not None:  # the callback sees (B, C, h, w) latents, as future_image_latents
                    z = self._step_end(callback, callback_names, i, ts, {"future_image_latents": as_latents(x)})
                    x = torch.stack([patchify(zi, p)[0] for zi in z["future_image_latents"]]).to(x.device)
                if i < len(timesteps) - 1:
                    chunk = chunk.with_noisy_latents(rep(x), float(sched.sigmas[i + 1]))
                bar.update()
        return as_latents(x)

    # ------------------------------------------------------------------------------------------------ inputs
    def check_inputs(self, images, instruction, past_actions, scenes, settings: dict, output_type: str,
                     generate_future_image: bool, future: dict, generator, latents, future_image_latents,
                     callback_on_step_end, callback_on_step_end_tensor_inputs, action_guidance_scale=None):
        """Check every argument before any model work (``ValueError`` naming the argument).

        Returns ``(request, settings, future, latents, future_image_latents, tensor_inputs)``: the per-scene
        inputs (:class:`~.input_checks.VegaRequest`), the resolved planning settings (with the effective
        ``action_guidance_scale``) and future-image settings, the checked initial noises and the callback's
        tensor names.
        """
        config = self.model.config
        settings = check_call_settings(settings, self.sampling_defaults, output_type)
        future = check_future_settings(future, config, generate_future_image)
        request = check_request(config, images, instruction, past_actions, scenes)
        settings["action_guidance_scale"] = check_action_guidance(action_guidance_scale, config,
                                                                  request.past_deltas is not None)
        b, n = request.batch_size, settings["num_trajectories"]
        check_generator(generator, b)
        latents = check_noise("latents", latents, (b, n, config.action_horizon, config.action_dim))
        shape = (b, *request.latent_shape(config))
        future_image_latents = check_noise("future_image_latents", future_image_latents, shape)
        names = check_callback(callback_on_step_end, callback_on_step_end_tensor_inputs, self._callback_tensor_inputs)
        return request, settings, future, latents, future_image_latents, names

    def prepare_latents(self, shape: tuple, generator, device, latents: torch.Tensor | None = None) -> torch.Tensor:
        """Initial noise (t = 1) of ``shape`` on ``device``: ``latents`` when given (already checked), else drawn
        from ``generator`` (one per scene allowed)."""
        if latents is not None:
            return latents.to(device=device, dtype=torch.float32)
        return randn_tensor(shape, generator=generator, device=device, dtype=torch.float32)

    # -------------------------------------------------------------------------------------------------- call
    @torch.no_grad()
    @replace_example_docstring(EXAMPLE_DOC_STRING)
    def __call__(self, images, instruction=None, num_inference_steps: int | None = None,
                 timestep_shift: float | None = None, text_guidance_scale: float | None = None,
                 image_guidance_scale: float | None = None, num_trajectories: int | None = None,
                 past_actions=None, generate_future_image: bool = False, generator=None, latents=None,
                 output_type: str = "np", select=None, scenes=None, future_image_latents=None,
                 future_num_inference_steps: int = 50, future_timestep_shift: float = 3.0,
                 future_text_guidance_scale: float = 4.0, future_image_guidance_scale: float = 2.0,
                 future_action_guidance_scale: float = 2.0, future_frame_index: int | None = None,
                 sample_history_latents: bool = False, use_kv_cache: bool = True, return_dict: bool = True,
                 callback_on_step_end=None, callback_on_step_end_tensor_inputs: list[str] | None = None,
                 action_guidance_scale: float | None = None):
        """Plan B scenes.

        Args:
            images: the K = ``config.num_history_frames`` front-camera frames of one scene, oldest first
                (t = -1.5, -1.0, -0.5, 0 s): PIL RGB images, (H, W, 3) uint8 arrays or (3, H, W) tensors
                (uint8 or float in [0, 1]), as a list or one (K, ...) array; or a batch: a list of such
                lists / a (B, K, ...) array. All frames of a call must have one size.
            instruction: a string (every scene), a list of B strings, or None (the default instruction); text
                only (marker text such as "<|im_end|>" is encoded as ordinary text). Longer than
                ``config.max_instruction_tokens`` tokens: truncated, with a warning.
            num_inference_steps / timestep_shift: points of the shifted action grid (2 ... 1000; N - 1 model
                evaluations) and its shift s in [0.01, 100] (20 and 3 in the paper), set on ``self.scheduler``.
            text_guidance_scale / image_guidance_scale: nested action CFG (1 ... 20; 1 switches a stage off; 4 and
                2 in the paper). Numpy scalars count as Python numbers.
            num_trajectories: N plans per scene from independent noise, sharing one prefix (1).
                These five and ``select``, when None, take the folder's ``sampling`` value, else the paper's
                (:attr:`sampling_defaults`).
            past_actions: with ``config.history_actions="interleave"``: raw past deltas (B, K-1, 3) (or
                (K-1, 3) for one scene), m / m / rad per 0.5 s step, each in the frame of the previous pose
                (|dx|, |dy| <= 50 m, |dtheta| <= pi); :func:`vega_hf.past_actions_from_poses` computes them.
                Required unless ``config.past_actions_droppable`` (then None plans from the context with the
                past actions dropped).
            generate_future_image: also generate the world-model frame after the chosen plan.
            generator: a torch.Generator or one per scene (draw order: history posterior when sampled,
                action noise, future-image noise).
            latents: initial action noise (B, N, T, A) (or (B * N, T, A)), t = 1.
            output_type: "np", "pt", "pil" (images as PIL) or "latent" (future image as model latents).
            select: ``select(scene, plans) -> int`` per scene; ``plans`` (N, T, 3) numpy poses; ``scene`` is
                ``scenes[b]`` or {"index", "instruction", "images"}. Or "medoid": the plan closest on average
                to the other N - 1 (:func:`~.guidance.medoid_index`).
            scenes: optional per-scene objects handed to ``select`` (e.g. a SceneGeometry for a scorer).
            future_image_latents: initial future-image noise (B, C, h, w) at the history latent size.
            future_num_inference_steps / future_timestep_shift: the image grid (50 points, shift 3).
            future_text/image/action_guidance_scale: nested CFG of the image (>= 1).
            future_frame_index: only for ``world_model="random_frame"``: the step (0 = +0.5 s) the prompt
                names (default: the plan end).
            sample_history_latents: sample the VAE posterior of the history frames (default: its mean).
            use_kv_cache: False runs the no-cache reference (every token recomputed each step; tests and
                benchmarks only).
            return_dict: False returns (trajectories, actions, selected_index, future_images).
            callback_on_step_end: ``fn(pipe, step, timestep, tensors) -> dict`` after every denoising step
                (or a diffusers ``PipelineCallback``); ``tensors`` holds those of
                ``callback_on_step_end_tensor_inputs`` present in the loop: ``latents`` (B, N, T, A) in the
                action loop, ``future_image_latents`` (B, C, h, w) in the image loop. Returned tensors replace
                them. Setting ``pipe._interrupt = True`` stops denoising.
            callback_on_step_end_tensor_inputs: default ``["latents"]``.
            action_guidance_scale: the past-action CFG stage (the release's ``cfg_act_scale``; 1 ... 20), nested
                between the text and the image stage; only for a ``config.past_actions_droppable`` model called
                with ``past_actions`` (otherwise off; > 1 refused for a model without the flag). None: 2 (the
                release's) for such a model, 1 otherwise; 1 switches it off (no extra context evaluated).

        Examples:
        """
        config = self.model.config
        settings = dict(num_inference_steps=num_inference_steps, timestep_shift=timestep_shift, select=select,
                        text_guidance_scale=text_guidance_scale, image_guidance_scale=image_guidance_scale,
                        num_trajectories=num_trajectories)
        future = dict(num_inference_steps=future_num_inference_steps, timestep_shift=future_timestep_shift,
                      scales=(future_text_guidance_scale, future_image_guidance_scale, future_action_guidance_scale),
                      frame_index=future_frame_index)
        request, settings, future, latents, future_image_latents, names = self.check_inputs(
            images, instruction, past_actions, scenes, settings, output_type, generate_future_image, future,
            generator, latents, future_image_latents, callback_on_step_end, callback_on_step_end_tensor_inputs,
            action_guidance_scale)
        self._interrupt = False
        b, n, t, a = request.batch_size, settings["num_trajectories"], config.action_horizon, config.action_dim
        s_text, s_img, f_scales = settings["text_guidance_scale"], settings["image_guidance_scale"], future["scales"]
        s_act = settings["action_guidance_scale"]

        # 1-2. History through the VAE once, prefix of every context prefilled once.
        hist_latents, hist_pixels = self.encode_history(request.frames, sample_history_latents, generator)
        act_ctx = (["cond"] + (["no_text"] if s_text > 1 else []) + (["no_image"] if s_img > 1 else [])
                   + (["no_past_action"] if s_act > 1 else []))
        needed = set(act_ctx)
        if generate_future_image:
            needed |= {name for name, s in zip(("no_text", "no_image"), f_scales[:2]) if s > 1}
        evaluator, table = self.prepare_prefix(request, hist_latents, hist_pixels, needed, future["index"],
                                               use_kv_cache)

        # 3. Actions.
        device = self._execution_device
        latents = self.prepare_latents((b, n, t, a), generator, device, latents)
        actions = self.sample_actions(evaluator, table, latents, [c for c in table.names if c in act_ctx],
                                      settings["num_inference_steps"], settings["timestep_shift"], s_text, s_img,
                                      callback_on_step_end, names, s_act).float().cpu()
        past = None if request.past_deltas is None else request.past_deltas[:, None]  # (B, 1, K-1, A): per plan
        trajectories = actions_to_plan(actions.double(), config, past)
        check_plan_output(actions, trajectories)  # never a NaN / inf plan, whatever went wrong upstream
        scene_info = [request.scenes[i] if request.scenes[i] is not None else {
            "index": i, "instruction": request.instructions[i] or config.default_instruction,
            "images": request.frames[i]} for i in range(b)]
        selected = choose_plans(settings["select"], scene_info, trajectories)

        # 4. Future image after the chosen plan, reusing the cached prefix (skipped after an interrupt).
        out_future = None
        if generate_future_image and not self.interrupt:
            noise = self.prepare_latents((b, *request.latent_shape(config)), generator, device, future_image_latents)
            chosen = actions[torch.arange(b), selected]
            out_future = self.sample_future_image(evaluator, table, chosen, noise, future["num_inference_steps"],
                                                  future["timestep_shift"], *f_scales, callback_on_step_end, names)
            if output_type != "latent":
                pixels = vae_decode(self.vae, out_future.to(self.vae.device)).float()
                out_future = self.image_processor.postprocess(pixels, output_type=output_type)
        self.maybe_free_model_hooks()

        if output_type in ("np", "pil"):
            trajectories, actions, selected = trajectories.numpy(), actions.numpy(), selected.numpy()
        else:
            trajectories = trajectories.float()
        if not return_dict:
            return trajectories, actions, selected, out_future
        return VegaPipelineOutput(trajectories=trajectories, actions=actions, selected_index=selected,
                                  future_images=out_future)
