"""The training recipe's configuration: YAML files -> :class:`TrainConfig` (typed sections, validated).

The sections are plain dataclasses; `draccus <https://github.com/dlwh/draccus>`_ decodes a dict into them (it
converts YAML's text numbers such as ``1e-3``, builds the tuples, refuses unknown keys and values it cannot
parse) and generates ``recipes/finetune.py --help`` from the fields, each field's trailing comment being its help
text. ``python recipes/finetune.py --help`` lists every option with its default.

A recipe YAML has the sections below (every key optional; defaults = the paper's run, architecture.md §7)::

    base: sim_tiny.yaml          # optional: a YAML this one extends (path relative to this file)
    model:      {preset, pretrained, config: {VegaConfig overrides}, attn_implementation,
                 activation_checkpointing}
    tokenizer:  {path | offline_vocab_size}
    vae:        {path, subfolder | random: {AutoencoderKL kwargs}}
    data:       {source: sim | instructscene | disk, split, sim_config, sim_overrides, instructscene, path,
                 cache_dir, max_examples, precompute_latents, vae_sample, num_proc, oversample}
    training:   {seed, max_steps, batch_size, gradient_accumulation_steps, log_every, checkpoint_every,
                 keep_checkpoints, output_dir, resume, mixed_precision}
    optim:      {lr, betas, eps, weight_decay, max_grad_norm}
    schedule:   {name, warmup_steps}
    ema:        {enabled, decay, update_every}
    lora:       {enabled, r, alpha, dropout, experts, modules, modules_to_save}
    export:     {enabled, dir, model_card, scheduler_shift, name, notes, sampling}

A section's dict is merged key by key over its base; ``model.config`` and the other free-form dicts are merged
recursively. Command-line overrides use dotted keys with YAML values: ``training.max_steps=2``,
``optim.betas=[0.9,0.99]``, ``model.config.world_model=none`` (``recipes/finetune.py`` also takes draccus's
``--training.max_steps 2``). Errors are ``ValueError``s naming the field and what it takes: an unknown key, a
value draccus cannot parse (``training.max_steps: ten``, ``optim.lr: [1, 2]``), and the kinds of value draccus
would quietly convert (:func:`check_kind`: a bool or null for a number, a number for a string, a string for a
list); value ranges and choices are each section's ``validate()``.

Batch terms: ``training.batch_size`` is the number of samples per process per optimiser step;
``gradient_accumulation_steps`` splits it into that many forward passes (each packs
``batch_size / gradient_accumulation_steps`` samples into one sequence). The global batch is
``batch_size x num_processes``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import yaml
from draccus.utils import DecodingError

PRESETS = ("tiny", "small", "vega_7b")
DATA_SOURCES = ("sim", "instructscene", "disk")
SCHEDULES = ("constant_with_warmup", "cosine", "linear")
RESUME = ("auto", "none")
EXPERTS = ("und", "gen", "act")
LORA_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass
class ModelSection:
    """The model to fine-tune."""

    preset: str = "vega_7b"  # tiny, small or vega_7b: VegaConfig.<preset>() when `pretrained` is not given
    pretrained: str | None = None  # a VegaModel folder, or a VegaPipeline folder (its model/ is used)
    config: dict = field(default_factory=dict)  # VegaConfig keyword overrides (ablation switches, widths)
    attn_implementation: str = "sdpa"  # eager, sdpa or flex_attention (no backward on CPU, torch 2.13)
    activation_checkpointing: bool = False  # recompute each decoder layer in the backward pass (less memory)

    def validate(self):
        if self.pretrained is None and self.preset not in PRESETS:
            raise ValueError(f"model.preset must be one of {list(PRESETS)} (or give model.pretrained), got {self.preset!r}")
        if self.attn_implementation not in ("eager", "sdpa", "flex_attention"):
            raise ValueError(f"model.attn_implementation must be eager, sdpa or flex_attention, got "
                             f"{self.attn_implementation!r}")


@dataclass
class TokenizerSection:
    """The text tokenizer."""

    path: str | None = None  # tokenizer folder (tokenizer.json ...); default: <model.pretrained>/tokenizer
    offline_vocab_size: int | None = None  # instead of a path: train an offline tokenizer this size (tests)

    def validate(self):
        if self.offline_vocab_size is not None and self.offline_vocab_size < 8:
            raise ValueError(f"tokenizer.offline_vocab_size must be >= 8, got {self.offline_vocab_size}")


@dataclass
class VaeSection:
    """The image VAE (frozen)."""

    path: str | None = None  # diffusers AutoencoderKL folder; default: <model.pretrained>/vae
    subfolder: str | None = None  # a subfolder of vae.path holding the VAE
    random: dict | None = None  # AutoencoderKL kwargs for a randomly initialised VAE (tests, smoke runs only)


@dataclass
class DataSection:
    """The training data."""

    source: str = "sim"  # sim (the built-in simulator), instructscene or disk (a saved datasets folder)
    split: str = "train"  # the dataset split to train on
    sim_config: str = "default"  # InstructSceneSim builder config
    sim_overrides: dict = field(default_factory=dict)  # InstructSceneSimConfig fields (num_train_scenes, ...)
    instructscene: dict = field(default_factory=dict)  # InstructScene builder kwargs (config_name, data_dir, ...)
    path: str | None = None  # data.source=disk: a datasets.save_to_disk folder
    cache_dir: str | None = None  # datasets cache (default: HF_HOME's)
    max_examples: int | None = None  # use only the first N rows (null: all)
    precompute_latents: bool = True  # VAE-encode every needed frame once before training (frozen VAE)
    vae_sample: bool = False  # sample the VAE posterior (release) instead of its mean; needs on-the-fly encoding
    num_proc: int | None = None  # processes for building the dataset
    # Repeat every row whose stored label is a key this many times per epoch ({stay_stopped: 3}): a rarer class
    # gets more gradient without changing the data. Keys: a speed label, or "turn:<label>" /
    # "lane_change:<label>" ("turn:left"); a row matching several keys takes the largest factor. Integers >= 1.
    oversample: dict = field(default_factory=dict)

    def validate(self):
        from ..data.schema import LANE_CHANGE_LABELS, SPEED_LABELS, TURN_LABELS

        if self.source not in DATA_SOURCES:
            raise ValueError(f"data.source must be one of {list(DATA_SOURCES)}, got {self.source!r}")
        if self.source == "disk" and not self.path:
            raise ValueError("data.path is required with data.source=disk")
        if self.vae_sample and self.precompute_latents:
            raise ValueError("data.vae_sample=true samples a new posterior draw every step: set "
                             "data.precompute_latents=false")
        if self.max_examples is not None and self.max_examples < 1:
            raise ValueError(f"data.max_examples must be >= 1, got {self.max_examples}")
        keys = [*SPEED_LABELS, *(f"turn:{v}" for v in TURN_LABELS), *(f"lane_change:{v}" for v in LANE_CHANGE_LABELS)]
        for label, factor in self.oversample.items():
            if label not in keys:
                raise ValueError(f"data.oversample: keys must be one of {keys}, got {label!r}")
            if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
                raise ValueError(f"data.oversample.{label} must be an integer >= 1, got {factor!r}")


@dataclass
class TrainingSection:
    """The optimisation loop."""

    seed: int = 0  # seeds the data order, initialisation and sampling
    max_steps: int = 200_000  # optimiser steps to train for
    batch_size: int = 1  # samples per process per optimiser step (paper: 1 per GPU on 8 GPUs)
    gradient_accumulation_steps: int = 1  # forward passes per optimiser step (batch_size is split across them)
    log_every: int = 10  # optimiser steps between rows of train_log.jsonl
    checkpoint_every: int = 1000  # optimiser steps between checkpoints
    keep_checkpoints: int = 2  # the newest checkpoints kept on disk
    output_dir: str = "outputs/finetune"  # checkpoints, logs and the exported pipeline
    resume: str = "auto"  # auto: the latest checkpoint in output_dir if any; none; or a checkpoint folder
    mixed_precision: str | None = None  # no, bf16 or fp16; null: the launcher's setting (accelerate config)

    def validate(self):
        for name in ("max_steps", "batch_size", "gradient_accumulation_steps", "log_every", "checkpoint_every",
                     "keep_checkpoints"):
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"training.{name} must be a positive integer, got {value!r}")
        if self.batch_size % self.gradient_accumulation_steps:
            raise ValueError(f"training.batch_size ({self.batch_size}) must be a multiple of "
                             f"training.gradient_accumulation_steps ({self.gradient_accumulation_steps})")
        if self.mixed_precision not in (None, "no", "bf16", "fp16"):
            raise ValueError(f"training.mixed_precision must be null, no, bf16 or fp16, got {self.mixed_precision!r}")

    @property
    def pack_size(self) -> int:
        """Samples packed into one forward pass."""
        return self.batch_size // self.gradient_accumulation_steps


@dataclass
class OptimSection:
    """AdamW and gradient clipping."""

    lr: float = 2e-5  # peak learning rate
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas (a YAML list: [0.9, 0.95])
    eps: float = 1e-15  # AdamW epsilon
    weight_decay: float = 0.0  # AdamW decoupled weight decay
    max_grad_norm: float = 1.0  # gradient clipping norm

    def validate(self):
        for name in ("lr", "eps", "weight_decay", "max_grad_norm"):
            if math.isnan(getattr(self, name)):  # draccus decodes .nan, and NaN passes every `<= 0` below
                raise ValueError(f"optim.{name} must be a number, got nan")
        if self.lr <= 0 or self.eps <= 0 or self.weight_decay < 0 or self.max_grad_norm <= 0:
            raise ValueError("optim: lr, eps and max_grad_norm must be > 0 and weight_decay >= 0")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optim.betas must be two numbers in [0, 1), got {self.betas}")


@dataclass
class ScheduleSection:
    """The learning-rate schedule."""

    name: str = "constant_with_warmup"  # or cosine, linear (paper: linear warm-up then constant)
    warmup_steps: int = 2500  # optimiser steps of linear warm-up from 0

    def validate(self):
        if self.name not in SCHEDULES:
            raise ValueError(f"schedule.name must be one of {list(SCHEDULES)}, got {self.name!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"schedule.warmup_steps must be >= 0, got {self.warmup_steps}")


@dataclass
class EmaSection:
    """The exponential moving average of the weights (what is exported)."""

    enabled: bool = True  # keep an EMA copy of the trained weights
    decay: float = 0.9999  # EMA decay per update
    update_every: int = 1  # optimiser steps between EMA updates

    def validate(self):
        if not 0.0 <= self.decay < 1.0:
            raise ValueError(f"ema.decay must be in [0, 1), got {self.decay}")
        if self.update_every < 1:
            raise ValueError(f"ema.update_every must be >= 1, got {self.update_every}")


@dataclass
class LoraSection:
    """LoRA adapters instead of full fine-tuning (peft)."""

    enabled: bool = False  # train LoRA adapters (recipes/finetune.py --lora)
    r: int = 16  # adapter rank
    alpha: int = 32  # adapter scaling numerator (scale = alpha / r)
    dropout: float = 0.0  # dropout on the adapter input
    experts: tuple[str, ...] = ("act", "gen")  # whose projections get adapters
    modules: tuple[str, ...] = LORA_MODULES  # which projections of those experts
    modules_to_save: tuple[str, ...] = ()  # other modules trained in full (e.g. act2embed, embed2act)

    def validate(self):
        bad = [e for e in self.experts if e not in EXPERTS]
        if bad or not self.experts:
            raise ValueError(f"lora.experts must be a non-empty subset of {list(EXPERTS)}, got {list(self.experts)}")
        bad = [m for m in self.modules if m not in LORA_MODULES]
        if bad or not self.modules:
            raise ValueError(f"lora.modules must be a non-empty subset of {list(LORA_MODULES)}, got {list(self.modules)}")
        if self.r < 1 or self.alpha <= 0 or not 0 <= self.dropout < 1:
            raise ValueError("lora: r must be >= 1, alpha > 0 and dropout in [0, 1)")


@dataclass
class ExportSection:
    """The VegaPipeline folder written at the end of training."""

    enabled: bool = True  # export the (EMA) pipeline when training ends
    dir: str | None = None  # default: <output_dir>/pipeline
    model_card: str | None = None  # default: <export dir>/README.md
    scheduler_shift: float = 3.0  # the pipeline's action grid shift (architecture.md §8)
    name: str = "vega"  # the model's name in the model card
    notes: str = ""  # free text for the model card (e.g. why the recipe departs from the paper)
    # Planning defaults stored in the pipeline folder (model_index.json "sampling"; keys of
    # pipeline_inputs.PAPER_SAMPLING); empty = the paper's settings.
    sampling: dict = field(default_factory=dict)

    def __post_init__(self):
        from ..pipelines.vega.input_checks import check_sampling

        try:
            self.sampling = check_sampling(self.sampling)
        except ValueError as err:
            raise ValueError(f"export.{err}") from None

    def validate(self):
        if math.isnan(self.scheduler_shift):  # draccus decodes .nan
            raise ValueError("export.scheduler_shift must be a number, got nan")


SECTIONS = {
    "model": ModelSection, "tokenizer": TokenizerSection, "vae": VaeSection, "data": DataSection,
    "training": TrainingSection, "optim": OptimSection, "schedule": ScheduleSection, "ema": EmaSection,
    "lora": LoraSection, "export": ExportSection,
}


@dataclass
class TrainConfig:
    model: ModelSection = field(default_factory=ModelSection)
    tokenizer: TokenizerSection = field(default_factory=TokenizerSection)
    vae: VaeSection = field(default_factory=VaeSection)
    data: DataSection = field(default_factory=DataSection)
    training: TrainingSection = field(default_factory=TrainingSection)
    optim: OptimSection = field(default_factory=OptimSection)
    schedule: ScheduleSection = field(default_factory=ScheduleSection)
    ema: EmaSection = field(default_factory=EmaSection)
    lora: LoraSection = field(default_factory=LoraSection)
    export: ExportSection = field(default_factory=ExportSection)
    source: str | None = None  # the YAML it came from (for the model card)

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict, source: str | None = None) -> "TrainConfig":
        """The config of a recipe dict (``read_yaml``'s), decoded by draccus and validated; any error is a
        ``ValueError`` naming the field and what it takes."""
        unknown = sorted(map(str, set(data) - set(SECTIONS) - {"base"}))
        if unknown:
            raise ValueError(f"unknown config section(s) {unknown}; expected {sorted(SECTIONS)}")
        sections = {name: _section_values(name, data) for name in SECTIONS}
        try:
            cfg = draccus.decode(cls, sections)
        except DecodingError as err:
            raise ValueError(_decoding_message(err, sections)) from None
        except draccus.ParsingError as err:  # a section's __post_init__ refused a value (export.sampling)
            raise ValueError(str(err.__cause__ or err)) from None
        for name in SECTIONS:
            section = getattr(cfg, name)
            if hasattr(section, "validate"):
                section.validate()
        cfg.source = source
        return cfg


# ------------------------------------------------------------------------------------------- value kinds
# draccus converts what it can: str(5) for a string field, int(True) for an integer, None for any field, a string
# split into a tuple of its letters. The YAML kind of each value is checked against its annotation first, so
# those are refused naming the field; draccus then parses (``ten``, ``2.5`` for an int, a tuple's length).

_KINDS = {bool: (bool,), int: (int, float, str), float: (int, float, str), str: (str,), dict: (dict,),
          tuple: (list, tuple)}
_TAKES = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a mapping"}
_PLURAL = {int: "integers", float: "numbers", str: "strings"}
_SHOWN = {bool: "a boolean", int: "an integer", float: "a number", str: "the string", list: "a list",
          tuple: "a list", dict: "a mapping"}


def _section_values(name: str, data: dict) -> dict:
    """``data[name]`` as a mapping of known keys whose values are of the right kind (absent or empty: {})."""
    values = data.get(name)
    if values is None:  # absent, or an empty `optim:` line
        return {}
    if not isinstance(values, dict):  # `optim: 0` or `optim: []` is no empty section either
        raise ValueError(f"config section {name!r} must be a mapping, got {shown(values)}")
    hints = typing.get_type_hints(SECTIONS[name])
    bad = sorted(f"{name}.{k}" for k in set(values) - set(hints))
    if bad:
        raise ValueError(f"unknown key(s) {bad}; {name} takes {sorted(hints)}")
    for key, value in values.items():
        check_kind(f"{name}.{key}", hints[key], value)
    return values


def _split_optional(hint) -> tuple:
    """``(T, True)`` for ``T | None``, else ``(hint, False)``."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return (args[0], True) if len(args) < len(typing.get_args(hint)) else (hint, False)


def _item_hint(hint, index: int):
    """The annotation of element ``index`` of a ``tuple[...]`` annotation."""
    items = typing.get_args(hint)
    return items[0] if items[-1] is Ellipsis else items[min(index, len(items) - 1)]


def check_kind(name: str, hint, value) -> None:
    """Raise ``ValueError`` naming ``name`` when ``value``'s YAML kind does not fit the annotation ``hint``
    (a bool or null for a number, a number or list for a string, a string for a list, ...)."""
    base, nullable = _split_optional(hint)
    if value is None and nullable:
        return
    origin = typing.get_origin(base) or base
    if value is None or isinstance(value, bool) != (origin is bool) or not isinstance(value, _KINDS[origin]):
        raise ValueError(_must_be(name, hint, value))
    if origin is tuple:
        for i, item in enumerate(value):
            check_kind(f"{name}[{i}]", _item_hint(base, i), item)


def _must_be(name: str, hint, value) -> str:
    """``"<name> must be <what hint takes>, got <value>"``."""
    base, nullable = _split_optional(hint)
    origin = typing.get_origin(base) or base
    if origin is tuple:
        items = typing.get_args(base)
        count = "" if items[-1] is Ellipsis else f"{len(items)} "
        takes = f"a list of {count}{_PLURAL[items[0]]}"
    else:
        takes = _TAKES[origin]
    quote = origin is str and isinstance(value, bool)
    hint_text = " (YAML reads yes/no/on/off as booleans: quote the word)" if quote else ""
    return f"{name} must be {takes}{' or null' if nullable else ''}, got {shown(value)}{hint_text}"


def _decoding_message(err: DecodingError, sections: dict) -> str:
    """draccus's error at ``section.key[.index]`` in this module's words."""
    path = list(err.key_path)
    if len(path) < 2:  # not reached: sections and keys are checked before decoding
        return f"config: {err}"
    section, key, *index = path
    hint, value = typing.get_type_hints(SECTIONS[section])[key], sections[section][key]
    if index:  # a tuple element
        hint, value = _item_hint(_split_optional(hint)[0], int(index[0])), value[int(index[0])]
    return _must_be(f"{section}.{key}" + "".join(f"[{i}]" for i in index), hint, value)


def shown(value) -> str:
    """``value`` with its YAML kind, shortened: ``a list [1, 2]``, ``the string 'ten'``, ``a boolean false``."""
    if value is None:
        return "null"
    text = str(value).lower() if isinstance(value, bool) else repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{_SHOWN.get(type(value), type(value).__name__)} {text}"


# ---------------------------------------------------------------------------------------------- loading


def deep_merge(base: dict, update: dict) -> dict:
    """``update`` merged over ``base`` (nested dicts merged key by key; other values replaced)."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def read_yaml(path, _seen: tuple = ()) -> dict:
    """A recipe YAML with its ``base`` chain resolved (base paths are relative to the including file)."""
    path = Path(path).resolve()
    if path in _seen:
        raise ValueError(f"config base chain loops: {' -> '.join(str(p) for p in (*_seen, path))}")
    if not path.is_file():
        raise ValueError(f"config: no such file {str(path)!r}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"config {str(path)!r} is not valid YAML: {_first_line(err)}") from None
    if not isinstance(data, dict):
        raise ValueError(f"config {str(path)!r} must hold a mapping at the top level")
    base = data.pop("base", None)
    if base is not None and not isinstance(base, str):
        raise ValueError(f"config {str(path)!r}: base must be a file name (a YAML next to this one), "
                         f"got {shown(base)}")
    if base:
        data = deep_merge(read_yaml(path.parent / base, (*_seen, path)), data)
    return data


def apply_overrides(data: dict, overrides) -> dict:
    """Apply ``key.sub=value`` strings (values parsed as YAML) to a config dict."""
    out = copy.deepcopy(data)
    for item in overrides or ():
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected dotted.key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) < 2 or not all(parts):
            raise ValueError(f"override {item!r}: expected section.key=value (e.g. training.max_steps=10)")
        node = out
        for part in parts[:-1]:
            if node.get(part) is None:  # absent, or an empty `optim:` line in the YAML
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {part!r} is not a mapping")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as err:
            raise ValueError(f"override {item!r}: the value is not valid YAML: {_first_line(err)}") from None
    return out


def _first_line(err: Exception) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def expand_env(data):
    """``${VAR}`` / ``$VAR`` in every string value replaced by the environment (unset ones are kept, and
    :func:`require_resolved` refuses them where the value is used)."""
    if isinstance(data, dict):
        return {k: expand_env(v) for k, v in data.items()}
    if isinstance(data, list):
        return [expand_env(v) for v in data]
    return os.path.expandvars(data) if isinstance(data, str) else data


def require_resolved(name: str, value):
    """Raise ``ValueError`` when a used config value still holds an unset ``${VAR}``."""
    texts = value if isinstance(value, (list, tuple)) else [value]
    for text in texts:
        if isinstance(text, str) and "$" in text:
            raise ValueError(f"{name}: {text!r} names an environment variable that is not set")
    return value


def load_train_config(path=None, overrides=None) -> TrainConfig:
    """Read a recipe YAML (or the defaults when ``path`` is None), apply ``overrides``, expand environment
    variables, validate."""
    data = read_yaml(path) if path is not None else {}
    data = expand_env(apply_overrides(data, overrides))
    return TrainConfig.from_dict(data, source=None if path is None else str(path))
