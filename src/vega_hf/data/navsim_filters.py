"""NAVSIM scene filters: which windows of a log become scenes.

Owns :class:`SceneFilter` (window shape, stride, route requirement, log and token lists; the fields of NAVSIM's
own ``SceneFilter``) and :func:`load_scene_filter`, which reads one from a devkit scene-filter YAML
(``navtrain.yaml`` ...) or from a plain token file (one token a line). The default window, 4 history + 10 future
frames at 2 Hz, is NAVSIM's. Slicing logs with a filter is :class:`vega_hf.data.navsim.NavsimReader`'s job.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

# NAVSIM's default window at 2 Hz: 4 history frames (the last one is the current frame) + 10 future frames.
NUM_HISTORY_FRAMES = 4
NUM_FUTURE_FRAMES = 10


@dataclass
class SceneFilter:
    """The fields of NAVSIM's ``SceneFilter`` that :class:`~vega_hf.data.navsim.NavsimReader` honours (same names
    and meaning)."""

    num_history_frames: int = NUM_HISTORY_FRAMES
    num_future_frames: int = NUM_FUTURE_FRAMES
    frame_interval: int | None = 1  # None -> num_frames (NAVSIM's default: non-overlapping windows)
    has_route: bool = True
    max_scenes: int | None = None
    log_names: list[str] | None = None
    tokens: list[str] | None = None

    def __post_init__(self):
        if self.num_history_frames < 1 or self.num_future_frames < 0:
            raise ValueError(f"num_history_frames must be >= 1 and num_future_frames >= 0, got "
                             f"{self.num_history_frames}, {self.num_future_frames}")
        if self.frame_interval is not None and self.frame_interval < 1:
            raise ValueError(f"frame_interval must be >= 1 or None, got {self.frame_interval}")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def stride(self) -> int:
        return self.num_frames if self.frame_interval is None else self.frame_interval


def _yaml_scalar(value, kind, name):
    # The YAML is read with BaseLoader (every scalar a string) so that a token such as 1234567890123456 or
    # 12e4567890abcdef stays a string; typed fields are converted here.
    if value is None or (isinstance(value, str) and value.strip().lower() in ("null", "~", "none", "")):
        return None
    if not isinstance(value, str):  # a list or mapping (str() of an alias-expanded one can be huge)
        raise ValueError(f"scene filter field {name!r} must be a {kind.__name__}, got a {type(value).__name__}")
    try:
        if kind is bool:
            v = value.strip().lower()
            if v not in ("true", "false"):
                raise ValueError(v)
            return v == "true"
        return kind(value)
    except (TypeError, ValueError):
        raise ValueError(f"scene filter field {name!r} must be a {kind.__name__}, got {value!r}") from None


def _str_list(value, name):
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "null", "~")):
        return None
    if not isinstance(value, list):
        raise ValueError(f"scene filter field {name!r} must be a list, got {type(value).__name__}")
    # BaseLoader gives str, list or dict; only strings are tokens / log names (a nested list, e.g. from an alias,
    # would otherwise become the token "['a', 'b']").
    bad = next((i for i, v in enumerate(value) if not isinstance(v, str)), None)
    if bad is not None:
        raise ValueError(f"scene filter field {name!r} item {bad} must be a string, got {type(value[bad]).__name__}")
    return [v.strip().strip("'\"") for v in value]


def load_scene_filter(path: str | os.PathLike) -> SceneFilter:
    """Read a NAVSIM scene-filter YAML (``navtrain.yaml`` ...) or a plain token file (one token a line).

    Returns a :class:`SceneFilter`. A plain token file gives the navtrain / navtest slicing (4 + 10 frames,
    stride 1, route required) with its tokens. Any problem (not UTF-8, malformed YAML, a field of the wrong type)
    raises ValueError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"scene_filter {str(path)!r} is not a file (expected a NAVSIM scene-filter YAML or a token list)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"scene_filter {str(path)!r} is not UTF-8 text: {exc}") from None
    if path.suffix.lower() not in (".yaml", ".yml"):
        return SceneFilter(tokens=_read_plain_tokens(text, path))
    try:
        return _filter_from_yaml(text)
    except ValueError as exc:
        raise ValueError(f"scene_filter {str(path)!r}: {exc}") from None


def _filter_from_yaml(text: str) -> SceneFilter:
    import yaml

    try:
        data = yaml.load(text, Loader=yaml.BaseLoader)
    except yaml.YAMLError as exc:  # scanner / parser / reader errors: say where, on one line
        raise ValueError(f"malformed YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise ValueError(f"expected a YAML mapping with a 'tokens' list, got {type(data).__name__}")
    defaults = SceneFilter()
    kw = {}
    for name, kind in (("num_history_frames", int), ("num_future_frames", int), ("frame_interval", int),
                       ("has_route", bool), ("max_scenes", int)):
        if name in data:
            kw[name] = _yaml_scalar(data[name], kind, name)
            if kw[name] is None and name in ("num_history_frames", "num_future_frames", "has_route"):
                kw[name] = getattr(defaults, name)
    kw["log_names"] = _str_list(data.get("log_names"), "log_names")
    kw["tokens"] = _str_list(data.get("tokens"), "tokens")
    return SceneFilter(**kw)


def _read_plain_tokens(text: str, path) -> list[str]:
    tokens = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip().lstrip("-").strip().strip("'\"")
        if not line:
            continue
        if any(c.isspace() for c in line):
            raise ValueError(f"token file {str(path)!r} line {n}: expected one token per line, got {line!r}")
        tokens.append(line)
    return tokens
