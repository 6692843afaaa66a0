"""Validation helpers of :class:`~vega_hf.VegaConfig`: choices, positive and finite numbers, probabilities, the
prompt templates, and the size limits that keep a hostile config from allocating (or hanging) forever.
"""

from __future__ import annotations

import math
import string


# Upper bounds of the sizes, far above the 7B preset (its value in the comment): a config.json with
# num_hidden_layers=10**9 fails here, naming the field, instead of hanging while the model is built.
SIZE_LIMITS = {
    "num_hidden_layers": 1024,  # 28
    "num_attention_heads": 1024,  # 28
    "num_key_value_heads": 1024,  # 4
    "head_dim": 4096,  # 128
    "vocab_size": 1 << 22,  # 152064
    "max_position_embeddings": 1 << 22,  # 32768
    "latent_channels": 1024,  # 16
    "latent_patch_size": 64,  # 2
    "max_latent_size": 4096,  # 64
    "vae_downsample": 1024,  # 8
    "timestep_frequencies": 1 << 16,  # 256
    "action_dim": 64,  # 3
    "action_horizon": 4096,  # 8
    "max_action_positions": 4096,  # 32
    "num_history_frames": 256,  # 4
    "interleave_length": 256,  # 4
    "max_instruction_tokens": 1 << 16,  # 256
    **{f"{e}_config.hidden_size": 1 << 16 for e in ("und", "gen", "act")},  # 3584 / 3584 / 256
    **{f"{e}_config.intermediate_size": 1 << 18 for e in ("und", "gen", "act")},  # 18944 / 18944 / 1024
    "vision_config.hidden_size": 1 << 16,  # 1152
    "vision_config.intermediate_size": 1 << 18,  # 4304
    "vision_config.num_hidden_layers": 1024,  # 26
    "vision_config.num_attention_heads": 1024,  # 16
    "vision_config.image_size": 1 << 14,  # 980
    "vision_config.patch_size": 1024,  # 14
}


def check_choice(name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"VegaConfig.{name} must be one of {list(allowed)}, got {value!r}")


def check_bool(name: str, value) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"VegaConfig.{name} must be true or false, got {value!r}")


def check_positive(name: str, value) -> None:
    """A positive integer, at most ``SIZE_LIMITS[name]`` when the field has a limit."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"VegaConfig.{name} must be a positive integer, got {value!r}")
    limit = SIZE_LIMITS.get(name)
    if limit is not None and value > limit:
        raise ValueError(f"VegaConfig.{name} must be <= {limit} (a limit far above the 7B model's sizes), got {value}")


def check_finite(name: str, value, positive: bool = False) -> None:
    """A finite real number (> 0 with ``positive``); ``name`` may index into a list field."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and not value > 0):
        raise ValueError(f"VegaConfig.{name} must be a finite number{' > 0' if positive else ''}, got {value!r}")


def check_template(name: str, template, field: str, required: bool) -> None:
    """A ``str.format`` template whose only placeholder is ``{field}`` (required when ``required``): refused
    at construction rather than silently dropping the field or failing at call time. Literal braces: ``{{ }}``."""
    if not isinstance(template, str):
        raise ValueError(f"VegaConfig.{name} must be a string, got {type(template).__name__}")
    try:
        template.encode("utf-8")
        parts = list(string.Formatter().parse(template))
    except (UnicodeEncodeError, ValueError) as err:
        raise ValueError(f"VegaConfig.{name} is not a valid template ({err}); write literal braces as '{{{{' and "
                         f"'}}}}'") from None
    fields = [(f, conv, spec) for _, f, spec, conv in parts if f is not None]
    bad = [f"{{{f}{'!' + conv if conv else ''}{':' + spec if spec else ''}}}" for f, conv, spec in fields
           if (f, conv, spec) != (field, None, "")]
    if bad or (required and not fields):
        need = f"must contain {{{field}}} and no other placeholder" if required else \
            f"may contain no placeholder but {{{field}}}"
        raise ValueError(f"VegaConfig.{name} {need} (literal braces as '{{{{' and '}}}}'), got {template!r}"
                         + (f" with {bad}" if bad else ""))


def check_prob(name: str, value) -> None:
    if not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"VegaConfig.{name} must be a probability in [0, 1], got {value!r}")
