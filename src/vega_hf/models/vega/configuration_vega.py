"""Configuration of the Vega model: a Mixture-of-Transformers with three experts (architecture.md §2-§7).

``VegaConfig`` is the single source of truth: every module of :mod:`vega_hf.models.vega.modeling_vega` and every packing
rule of :mod:`vega_hf.models.vega.sequence` is built from it. One sub-config per expert (``und_config``,
``gen_config``, ``act_config``: hidden and MLP width) and one for the SigLIP vision encoder; the attention
geometry (layers, heads, KV heads, head_dim, RoPE) is shared by all experts.

Presets: :meth:`VegaConfig.vega_7b` (the paper model, BAGEL-7B-MoT + 256-wide act expert),
:meth:`VegaConfig.small` (width 256, 4 layers, paper token layout; benchmarks) and :meth:`VegaConfig.tiny`
(tests; forward + backward well under a second on a CPU).
"""

from __future__ import annotations


from transformers import AutoConfig, PreTrainedConfig, SiglipVisionConfig

from .config_checks import check_bool, check_choice, check_finite, check_positive, check_prob, check_template

# Expert names; the index in this tuple is the expert id stored per token in a packed sequence.
EXPERT_NAMES = ("und", "gen", "act")
PLANNER_EXPERTS = ("act", "und", "gen")  # act = action expert; und = "use VLM"; gen = "use diffusion"
WORLD_MODELS = ("none", "plan_end", "next_frame", "random_frame")
HISTORY_ACTIONS = ("none", "interleave")
# What the model's actions are offsets from (see processing_inputs.plan_to_actions): "mean" = the paper's
# (delta - action_mean) / action_std; "constant_velocity" = (delta - last past delta) / action_std, i.e. the
# residual over repeating the ego's last 0.5 s of motion (constant speed and yaw rate).
ACTION_PRIORS = ("mean", "constant_velocity")
LOSS_TYPES = ("velocity", "epsilon")  # velocity = code release (eps - x0); epsilon = paper's written loss

# Conventions of the authors' release (issue 16; architecture.md §4, §5) and of vega-hf 0.1. The defaults are the
# release's inference behaviour (what `vega-hf convert vega` / `convert bagel` write). A config.json without
# ``vega_hf_convention_version`` predates these fields and loads with LEGACY_CONVENTIONS (VegaConfig.from_dict),
# so folders saved by vega-hf 0.1 keep planning as they did.
ACTION_MARKER_EXPERTS = ("und", "act")  # und = release: markers are text tokens; act = vega-hf 0.1 routing
IMAGE_RESAMPLES = ("pil_bicubic", "torch_bicubic_antialias")
VIT_INPUTS = ("vae_image", "frame")
CONVENTION_VERSION = 2  # 1 = vega-hf 0.1 (implicit: the key is absent from its config.json files)
LEGACY_CONVENTIONS = {"action_marker_expert": "act", "image_resample": "torch_bicubic_antialias",
                      "vit_input": "frame", "prompt_trailing_space": False}

# Marker tokens, in the order `processing_vega.train_tokenizer` assigns ids 0..6 in small tokenizers.
SPECIAL_TOKENS = {
    "im_start": "<|im_start|>",
    "im_end": "<|im_end|>",
    "vision_start": "<|vision_start|>",
    "vision_end": "<|vision_end|>",
    "action_start": "<|action_start|>",
    "action_end": "<|action_end|>",
    "pad": "<|endoftext|>",
}

PROMPT_TEMPLATE = (
    "You are an intelligent driving agent. You have been given the front-view camera observations for the 3 "
    "past steps and the current step at 2 FPS (T=-1.5s, -1.0s, -0.5s, 0.0s). \n\nYour driving instruction is: "
    "{instruction} \nPredict the appropriate action for the next 8 steps. "
)  # the trailing space is the release's; training strips it, inference keeps it (prompt_trailing_space)
DEFAULT_INSTRUCTION = "Drive smoothly and safely according to the observations."
# world_model="random_frame" names the target frame in the prompt (paper ablation); step is 1-based (x 0.5 s).
FUTURE_FRAME_TEMPLATE = " Then predict the front-view image of future step {step}."

# NAVSIM navtrain statistics of the per-step deltas (dx m, dy m, dtheta rad per 0.5 s), architecture.md §6.
ACTION_MEAN = (2.2210, 0.0126, 0.0106)
ACTION_STD = (1.4761, 0.0655, 0.0563)


class VegaExpertConfig(PreTrainedConfig):
    """Width of one expert: its hidden size (the token width it lives at) and its SwiGLU MLP size."""

    model_type = "vega_expert"

    hidden_size: int = 3584
    intermediate_size: int = 18944


class VegaConfig(PreTrainedConfig):
    """Configuration of :class:`~vega_hf.models.vega.modeling_vega.VegaModel` (defaults = the 7B paper model).

    Groups of fields:
      * shared attention geometry: ``num_hidden_layers``, ``num_attention_heads``, ``num_key_value_heads``,
        ``head_dim``, ``rope_parameters`` (1-D RoPE, theta 1e6), ``rms_norm_eps``, ``vocab_size``, ``qk_norm``;
      * experts: ``und_config`` / ``gen_config`` / ``act_config`` (:class:`VegaExpertConfig`);
      * vision: ``vision_config`` (SigLIP; ``image_size // patch_size`` = crop-table side, 70 in the 7B);
      * latents: ``latent_channels`` (FLUX VAE: 16), ``latent_patch_size`` (2), ``max_latent_size``
        (64 tokens per side), ``vae_downsample`` (8);
      * images fed to the model: ``vae_image_max_size`` / ``vit_image_max_size`` (long side, pixels);
      * actions: ``action_dim`` (3), ``action_horizon`` (8 steps of 0.5 s), ``action_mean`` / ``action_std``,
        ``action_prior`` (what the normalised actions are offsets from: ``"mean"`` as in the paper, or
        ``"constant_velocity"``, the last past delta, which needs ``history_actions="interleave"``),
        ``action_dx_knee`` (None: dx linear; a length k in m: dx companded to ``sqrt(|dx| k)`` below k and
        ``(|dx| + k) / 2`` above, so that speeds near standstill get more of the action range; the mean / std
        of dx are then in that space),
        ``max_action_positions`` (32), ``num_history_frames`` (4);
      * prompt: ``prompt_template`` (``str.format`` text whose only placeholder is ``{instruction}``, at least
        once; literal braces as ``{{ }}``), ``default_instruction``, ``future_frame_template`` (only ``{step}``,
        required with ``world_model="random_frame"``), ``max_instruction_tokens`` and the special token ids;
      * ablation switches: ``planner_expert`` (which expert carries the action tokens of every action block,
        their markers being und text tokens; the act expert exists only when it is the planner),
        ``world_model`` (future-image target: none / +4 s / +0.5 s / a random step named in the prompt),
        ``history_actions`` and ``interleave_length`` (image-action pairs per training sequence: that many
        history frames with a 1-step clean action block after each but the last, the last frame's action
        being the plan), ``past_actions_droppable`` (see below);
      * training: condition-dropout probabilities, loss weights, ``loss_type``, ``image_timestep_shift``;
      * ``past_actions_droppable`` (False; absent in older config.json files): the model was trained with the
        interleaved past actions as a droppable CFG condition (the release's ``act_cond_dropout_prob``: with
        probability ``action_dropout_prob`` every past-action block and the clean action copy are dropped,
        their RoPE ids still advancing). The pipeline then plans without ``past_actions`` from that dropped
        context, and with them may guide on them (``action_guidance_scale``). Needs
        ``history_actions="interleave"``, ``action_prior="mean"`` (a constant-velocity plan cannot be decoded
        without the last past delta) and ``action_dropout_prob > 0``. False: a call without past actions is
        refused (models trained before the field, e.g. the embedded vega-sim);
      * conventions (defaults = the authors' release at inference, what ``vega-hf convert`` writes; the
        vega-hf 0.1 values in :data:`LEGACY_CONVENTIONS` only for models trained that way, e.g. the embedded
        vega-sim):

        - ``action_marker_expert``: ``"und"`` (release): ``<|action_start|>`` / ``<|action_end|>`` are ordinary
          text tokens (full-width text embedding, und expert q/k/v/o, norms, MLP, final norm) in every action
          block: training, inference and interleaved past actions; only the action latent tokens go to the
          planner expert. ``"act"``: the vega-hf 0.1 routing, the markers on the planner expert reading the first
          ``planner width`` columns of their text-embedding row;
        - ``image_resample``: ``"pil_bicubic"`` (release): PIL BICUBIC on uint8 images, sizes by the release's
          MaxLongEdgeMinShortEdgeResize rule (min short edge = max / 2, no upscaling, max-pixels cap);
          ``"torch_bicubic_antialias"``: antialiased float bicubic, long side = max size (``fit_size``);
        - ``vit_input``: ``"vae_image"`` (release inference): the ViT input is resized from the VAE-size image;
          ``"frame"``: from the full frame (the release's training path; training always does this);
        - ``prompt_trailing_space``: True (release inference): the formatted prompt is not rstripped, so the
          template's trailing space is a token before ``<|im_end|>``; False: stripped. Training always strips;
        - ``vega_hf_convention_version``: written on save (:data:`CONVENTION_VERSION`); absent in a loaded
          config.json -> the convention fields it lacks take the :data:`LEGACY_CONVENTIONS` values.

    Construction validates every field (``ValueError`` naming it): sizes are positive integers at most
    :data:`SIZE_LIMITS` (e.g. 1024 layers / heads, widths 65536, MLP 262144, vocab 4194304: far above the 7B),
    ``action_mean`` / ``action_std`` are finite (std > 0), and both templates parse.
    """

    model_type = "vega"
    sub_configs_defaults = {
        "und_config": VegaExpertConfig,
        "gen_config": VegaExpertConfig,
        "act_config": VegaExpertConfig,
        "vision_config": SiglipVisionConfig,
    }

    und_config: dict | PreTrainedConfig | None = None
    gen_config: dict | PreTrainedConfig | None = None
    act_config: dict | PreTrainedConfig | None = None
    vision_config: dict | PreTrainedConfig | None = None

    # Shared attention geometry.
    num_hidden_layers: int = 28
    num_attention_heads: int = 28
    num_key_value_heads: int = 4
    head_dim: int = 128
    rope_parameters: dict | None = None
    max_position_embeddings: int = 32768
    rms_norm_eps: float = 1e-6
    vocab_size: int = 152064
    qk_norm: bool = True
    hidden_act: str = "silu"
    attention_dropout: float = 0.0
    initializer_range: float = 0.02
    tie_word_embeddings: bool = False

    # Vision connector, latent and action geometry.
    connector_act: str = "gelu_pytorch_tanh"
    latent_channels: int = 16
    latent_patch_size: int = 2
    max_latent_size: int = 64
    vae_downsample: int = 8
    timestep_frequencies: int = 256
    vae_image_max_size: int = 256
    vit_image_max_size: int = 224
    action_dim: int = 3
    action_horizon: int = 8
    max_action_positions: int = 32
    action_mean: list | None = None
    action_std: list | None = None
    action_prior: str = "mean"
    action_dx_knee: float | None = None
    num_history_frames: int = 4

    # Prompt and special tokens (Qwen2.5 ids; the two action markers are appended at 151665 / 151666).
    prompt_template: str = PROMPT_TEMPLATE
    default_instruction: str = DEFAULT_INSTRUCTION
    future_frame_template: str = FUTURE_FRAME_TEMPLATE
    max_instruction_tokens: int = 256
    im_start_token_id: int = 151644
    im_end_token_id: int = 151645
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    action_start_token_id: int = 151665
    action_end_token_id: int = 151666
    pad_token_id: int | None = 151643

    # Ablation switches (paper §4.3).
    planner_expert: str = "act"
    world_model: str = "plan_end"
    history_actions: str = "none"
    interleave_length: int = 4
    past_actions_droppable: bool = False

    # Training (architecture.md §7).
    text_dropout_prob: float = 0.3
    vision_dropout_prob: float = 0.3
    action_dropout_prob: float = 0.1
    action_loss_weight: float = 1.0
    image_loss_weight: float = 1.0
    loss_type: str = "velocity"
    image_timestep_shift: float = 1.0

    # Conventions (issue 16; see the class docstring). Defaults = the release's inference behaviour.
    action_marker_expert: str = "und"
    image_resample: str = "pil_bicubic"
    vit_input: str = "vae_image"
    prompt_trailing_space: bool = True
    vega_hf_convention_version: int = CONVENTION_VERSION

    def __post_init__(self, **kwargs):
        if self.rope_parameters is None:
            self.rope_parameters = {"rope_type": "default", "rope_theta": 1_000_000.0}
        if self.und_config is None:
            self.und_config = {"hidden_size": 3584, "intermediate_size": 18944}
        if self.gen_config is None:
            self.gen_config = {"hidden_size": 3584, "intermediate_size": 18944}
        if self.act_config is None:
            self.act_config = {"hidden_size": 256, "intermediate_size": 1024}
        if self.vision_config is None:
            self.vision_config = _siglip_so400m()
        self.action_mean = list(ACTION_MEAN if self.action_mean is None else self.action_mean)
        self.action_std = list(ACTION_STD if self.action_std is None else self.action_std)
        super().__post_init__(**kwargs)
        self.validate_vega()

    # ------------------------------------------------------------------------------------------------ checks
    def validate_vega(self) -> None:
        """Raise ``ValueError`` naming the field and the allowed values for any invalid setting."""
        check_choice("planner_expert", self.planner_expert, PLANNER_EXPERTS)
        check_choice("world_model", self.world_model, WORLD_MODELS)
        check_choice("history_actions", self.history_actions, HISTORY_ACTIONS)
        check_choice("action_prior", self.action_prior, ACTION_PRIORS)
        if self.action_prior == "constant_velocity" and self.history_actions != "interleave":
            raise ValueError("VegaConfig.action_prior='constant_velocity' offsets the plan from the last past "
                             "action, so it needs history_actions='interleave' (got "
                             f"{self.history_actions!r})")
        check_choice("loss_type", self.loss_type, LOSS_TYPES)
        check_choice("action_marker_expert", self.action_marker_expert, ACTION_MARKER_EXPERTS)
        check_choice("image_resample", self.image_resample, IMAGE_RESAMPLES)
        check_choice("vit_input", self.vit_input, VIT_INPUTS)
        check_bool("prompt_trailing_space", self.prompt_trailing_space)
        check_positive("vega_hf_convention_version", self.vega_hf_convention_version)
        for name in ("num_hidden_layers", "num_attention_heads", "num_key_value_heads", "head_dim", "vocab_size",
                     "max_position_embeddings", "latent_channels", "latent_patch_size", "max_latent_size",
                     "vae_downsample", "action_dim", "action_horizon", "max_action_positions", "num_history_frames",
                     "max_instruction_tokens", "timestep_frequencies"):
            check_positive(name, getattr(self, name))
        for expert in EXPERT_NAMES:
            sub = self.expert_config(expert)
            check_positive(f"{expert}_config.hidden_size", sub.hidden_size)
            check_positive(f"{expert}_config.intermediate_size", sub.intermediate_size)
        for name in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "image_size",
                     "patch_size"):
            check_positive(f"vision_config.{name}", getattr(self.vision_config, name))
        check_template("prompt_template", self.prompt_template, "instruction", required=True)
        check_template("future_frame_template", self.future_frame_template, "step",
                        required=self.world_model == "random_frame")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(f"VegaConfig.num_attention_heads ({self.num_attention_heads}) must be a multiple of "
                             f"num_key_value_heads ({self.num_key_value_heads})")
        if self.head_dim % 2:
            raise ValueError(f"VegaConfig.head_dim must be even (RoPE rotates pairs), got {self.head_dim}")
        if not isinstance(self.interleave_length, int) or self.interleave_length < 2:
            raise ValueError("VegaConfig.interleave_length (image-action pairs per training sequence) must be an "
                             f"integer >= 2, got {self.interleave_length!r}")
        check_positive("interleave_length", self.interleave_length)
        if self.action_horizon > self.max_action_positions:
            raise ValueError(f"VegaConfig.action_horizon ({self.action_horizon}) must be <= max_action_positions "
                             f"({self.max_action_positions})")
        knee = self.action_dx_knee
        if knee is not None:  # a length in m
            check_finite("action_dx_knee", knee, positive=True)
        # A NaN / inf / zero statistic turns every plan into NaN without an error: refused here.
        for name in ("action_mean", "action_std"):
            if len(getattr(self, name)) != self.action_dim:
                raise ValueError(f"VegaConfig.{name} must have action_dim={self.action_dim} entries")
            for i, value in enumerate(getattr(self, name)):
                check_finite(f"{name}[{i}]", value, positive=name == "action_std")
        for name in ("text_dropout_prob", "vision_dropout_prob", "action_dropout_prob"):
            check_prob(name, getattr(self, name))
        self._check_past_actions_droppable()
        check_finite("image_timestep_shift", self.image_timestep_shift, positive=True)
        # The action tokens live at the planner width; with action_marker_expert="act" (vega-hf 0.1 only) the
        # markers do too and read the first `planner width` columns of their text-embedding row. (In the release
        # the markers are full-width und tokens.)
        if self.planner_hidden_size > self.und_config.hidden_size:
            raise ValueError(f"the planner expert ({self.planner_expert}) must not be wider than und_config "
                             f"({self.planner_hidden_size} > {self.und_config.hidden_size})")
        vc = self.vision_config
        if vc.image_size % vc.patch_size:
            raise ValueError("vision_config.image_size must be a multiple of vision_config.patch_size")
        stride = self.vae_downsample * self.latent_patch_size
        if self.vae_image_max_size < stride or self.vit_image_max_size < vc.patch_size:
            raise ValueError("vae_image_max_size / vit_image_max_size must hold at least one token")
        if self.vae_image_max_size // stride > self.max_latent_size:
            raise ValueError(f"vae_image_max_size / {stride} exceeds max_latent_size ({self.max_latent_size})")
        if self.vit_image_max_size // vc.patch_size > self.vit_max_patches_per_side:
            raise ValueError("vit_image_max_size / patch_size exceeds vision_config.image_size / patch_size")

    def _check_past_actions_droppable(self) -> None:
        check_bool("past_actions_droppable", self.past_actions_droppable)
        if not self.past_actions_droppable:
            return
        need = {"history_actions": ("interleave", "there are no past actions to drop otherwise"),
                "action_prior": ("mean", "a constant-velocity plan is an offset from the last past delta, which a "
                                 "call without past actions does not have")}
        for name, (value, why) in need.items():
            if getattr(self, name) != value:
                raise ValueError(f"VegaConfig.past_actions_droppable=True needs {name}={value!r} ({why}); got "
                                 f"{getattr(self, name)!r}")
        if not self.action_dropout_prob > 0:
            raise ValueError("VegaConfig.past_actions_droppable=True needs action_dropout_prob > 0 (the model must "
                             f"see the dropped context in training), got {self.action_dropout_prob!r}")

    @classmethod
    def from_dict(cls, config_dict: dict, **kwargs):
        """transformers' ``from_dict``; a dict without ``vega_hf_convention_version`` (a config.json saved by
        vega-hf 0.1) gets the :data:`LEGACY_CONVENTIONS` values for the convention fields it lacks."""
        if isinstance(config_dict, dict) and "vega_hf_convention_version" not in config_dict:
            config_dict = {**LEGACY_CONVENTIONS, **config_dict, "vega_hf_convention_version": 1}
        return super().from_dict(config_dict, **kwargs)

    # ------------------------------------------------------------------------------------- derived values
    def expert_config(self, name: str) -> VegaExpertConfig:
        """The sub-config of expert ``name`` (one of :data:`EXPERT_NAMES`)."""
        check_choice("expert name", name, EXPERT_NAMES)
        return getattr(self, f"{name}_config")

    @property
    def expert_names(self) -> tuple[str, ...]:
        """Experts that exist in the model: the act expert only when it is the planner."""
        return EXPERT_NAMES if self.planner_expert == "act" else EXPERT_NAMES[:2]

    @property
    def planner_hidden_size(self) -> int:
        """Width of the tokens of action blocks (the planner expert's hidden size)."""
        return self.expert_config(self.planner_expert).hidden_size

    @property
    def vit_max_patches_per_side(self) -> int:
        """Side of the ViT crop position table (70 in the 7B): position id = row * side + col."""
        return self.vision_config.image_size // self.vision_config.patch_size

    @property
    def latent_token_dim(self) -> int:
        """Channels of one VAE patch token: latent_channels * patch^2 (64 for FLUX with 2x2 patches)."""
        return self.latent_channels * self.latent_patch_size**2

    @property
    def vae_stride(self) -> int:
        """Pixels per VAE token side (8x VAE downsampling x 2x2 patches = 16)."""
        return self.vae_downsample * self.latent_patch_size

    @property
    def frames_per_sequence(self) -> int:
        """History frames in one training sequence: ``interleave_length`` with interleaved actions, else
        ``num_history_frames``."""
        return self.interleave_length if self.history_actions == "interleave" else self.num_history_frames

    @property
    def future_frame_index(self) -> int | None:
        """Index (0 = +0.5 s) of the world-model target frame for the deterministic modes; ``None`` for
        ``none`` and ``random_frame`` (sampled per sample by ``sequence.select_future_index``)."""
        return {"plan_end": self.action_horizon - 1, "next_frame": 0}.get(self.world_model)

    # ------------------------------------------------------------------------------------------ presets
    @classmethod
    def vega_7b(cls, **kwargs) -> "VegaConfig":
        """The paper model: BAGEL-7B-MoT geometry (Qwen2.5-7B und/gen experts, SigLIP so400m cut to 26
        layers) plus a fresh 256-wide act expert. These are the class defaults; ``kwargs`` override."""
        return cls(**kwargs)

    @classmethod
    def small(cls, **kwargs) -> "VegaConfig":
        """Benchmark model: width 256, 4 layers, paper image sizes (4 x (144 VAE + 144 ViT) history tokens)."""
        defaults = dict(
            num_hidden_layers=4, num_attention_heads=4, num_key_value_heads=2, head_dim=64, vocab_size=1024,
            und_config={"hidden_size": 256, "intermediate_size": 1024},
            gen_config={"hidden_size": 256, "intermediate_size": 1024},
            act_config={"hidden_size": 128, "intermediate_size": 512},
            vision_config=_tiny_siglip(hidden=64, layers=2, image_size=980),
            max_instruction_tokens=128, **_SMALL_TOKEN_IDS,
        )
        return cls(**{**defaults, **kwargs})

    @classmethod
    def tiny(cls, **kwargs) -> "VegaConfig":
        """Test model: 2 layers, width 32 (act 16), tiny SigLIP, VAE images 64x32 (8 tokens), ViT 56x28
        (8 patches). Special tokens at ids 0..6 (the layout of ``processing_vega.train_tokenizer``)."""
        defaults = dict(
            num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2, head_dim=8, vocab_size=320,
            max_position_embeddings=4096,
            und_config={"hidden_size": 32, "intermediate_size": 64},
            gen_config={"hidden_size": 32, "intermediate_size": 64},
            act_config={"hidden_size": 16, "intermediate_size": 32},
            vision_config=_tiny_siglip(hidden=16, layers=1, image_size=112),
            max_latent_size=8, vae_image_max_size=64, vit_image_max_size=56, max_instruction_tokens=96,
            **_SMALL_TOKEN_IDS,
        )
        return cls(**{**defaults, **kwargs})


# Special-token ids of tokenizers made by `processing_vega.train_tokenizer` (specials first, in SPECIAL_TOKENS order).
_SMALL_TOKEN_IDS = {f"{name}_token_id": i for i, name in enumerate(SPECIAL_TOKENS)}


def _siglip_so400m() -> dict:
    """SigLIP so400m/14 at 980 px (70 x 70 position table), 26 of its 27 layers, no pooling head (BAGEL)."""
    return dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=26, num_attention_heads=16,
                image_size=980, patch_size=14, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
                vision_use_head=False)


def _tiny_siglip(hidden: int, layers: int, image_size: int) -> dict:
    return dict(hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers, num_attention_heads=2,
                image_size=image_size, patch_size=14, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
                vision_use_head=False)


# Registered on import, so AutoConfig.from_pretrained of a saved folder needs no trust_remote_code.
AutoConfig.register(VegaConfig.model_type, VegaConfig, exist_ok=True)
AutoConfig.register(VegaExpertConfig.model_type, VegaExpertConfig, exist_ok=True)
