"""Instruction annotations of NAVSIM scenes: the JSONL format, its reader/writer, and the authors' release format.

JSONL format (``vega-hf-annotations`` version 1): UTF-8, one JSON object per line, one line per scene token::

    {"v": 1,
     "token": "9c1b39dcbbf954cc",                 # scene token (current frame), required
     "log_name": "2021.06.09.17.23.18_veh-38_...", # or null
     "instructions": {"rule_based": "Speed up and keep going straight.",
                      "default": "Drive smoothly and safely according to the observations."},
     "labels": {"speed": "accelerate", "turn": "straight", "lane_change": "none"},   # or null
     "annotator": {"name": "rule_based", "version": "1"},
     "prompt_version": null,                       # VLM: the prompt file's version, e.g. "vlm_v1"
     "model_id": null,                             # VLM: the model id or path
     "extra": {}}                                  # free-form (VLM stage outputs, release texts, ...)

``instructions`` keys are instruction sources (``rule_based``, ``vlm``, ``default``, ``sim``; see
:data:`vega_hf.data.schema.INSTRUCTION_SOURCES`); a file may hold any subset. Several files (say one from
``annotate rule-based`` and one from ``annotate vlm``) are merged per token by :func:`read_annotations`.

Writes are crash-safe line appends: each line goes out in one ``os.write`` on an ``O_APPEND`` descriptor, and
a writer that finds an unterminated last line (a crash mid-write) cuts it off before appending, so the file
only ever holds whole lines and a resumed run re-annotates exactly the tokens that never got one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vega_hf.data.safe_pickle import load_pickle_file
from vega_hf.data.schema import LANE_CHANGE_LABELS, SPEED_LABELS, TURN_LABELS

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
# "sim": the intent phrasing of an InstructScene-Sim scene (trees written by ``vega-hf sim export-navsim``).
ANNOTATION_SOURCES = ("rule_based", "vlm", "default", "sim")
_LABEL_SETS = {"speed": SPEED_LABELS, "turn": TURN_LABELS, "lane_change": LANE_CHANGE_LABELS}


@dataclass
class AnnotationRecord:
    """One scene's instructions (see the module docstring for the JSON form)."""

    token: str
    instructions: dict[str, str] = field(default_factory=dict)
    labels: dict[str, str] | None = None
    log_name: str | None = None
    annotator: dict[str, str] = field(default_factory=dict)  # {"name": ..., "version": ...}
    prompt_version: str | None = None
    model_id: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.token, str) or not self.token:
            raise ValueError(f"annotation token must be a non-empty string, got {self.token!r}")
        if not isinstance(self.instructions, dict):
            raise ValueError(f"annotation {self.token}: instructions must be a dict source -> text")
        for src, text in self.instructions.items():
            if src not in ANNOTATION_SOURCES:
                raise ValueError(f"annotation {self.token}: instruction source must be one of {ANNOTATION_SOURCES}, got {src!r}")
            if not isinstance(text, str):
                raise ValueError(f"annotation {self.token}: instruction {src!r} must be a string, got {type(text).__name__}")
        if self.labels is not None:
            for key, allowed in _LABEL_SETS.items():
                if self.labels.get(key) not in allowed:
                    raise ValueError(f"annotation {self.token}: labels[{key!r}] must be one of {allowed}, "
                                     f"got {self.labels.get(key)!r}")

    def to_dict(self) -> dict:
        return {"v": FORMAT_VERSION, "token": self.token, "log_name": self.log_name, "instructions": self.instructions,
                "labels": self.labels, "annotator": self.annotator, "prompt_version": self.prompt_version,
                "model_id": self.model_id, "extra": self.extra}

    def to_json(self) -> str:
        """One line (no newline) of compact JSON; numpy values become plain numbers/lists."""
        return json.dumps(self.to_dict(), ensure_ascii=False, separators=(",", ":"), default=_json_default)

    @classmethod
    def from_dict(cls, d: dict) -> "AnnotationRecord":
        if not isinstance(d, dict):
            raise ValueError(f"an annotation line must be a JSON object, got {type(d).__name__}")
        if d.get("v", FORMAT_VERSION) != FORMAT_VERSION:
            raise ValueError(f"annotation format version {d.get('v')!r} is not supported (expected {FORMAT_VERSION})")
        if "token" not in d:
            raise ValueError("an annotation line needs a 'token'")
        return cls(token=d["token"], instructions=dict(d.get("instructions") or {}), labels=d.get("labels"),
                   log_name=d.get("log_name"), annotator=dict(d.get("annotator") or {}),
                   prompt_version=d.get("prompt_version"), model_id=d.get("model_id"), extra=dict(d.get("extra") or {}))


def token_seed(token: str, seed: int = 0) -> int:
    """A 63-bit seed from (seed, token): per-scene randomness that does not depend on scan order or sharding."""
    return int.from_bytes(hashlib.sha256(f"{int(seed)}:{token}".encode()).digest()[:8], "little") >> 1


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.generic,)):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


# -- reading -------------------------------------------------------------------------------------------------


def iter_annotation_file(path: str | os.PathLike) -> Iterator[AnnotationRecord]:
    """Records of one JSONL file in file order.

    An unterminated last line (a crash mid-append) is skipped with a warning; a bad complete line raises
    ValueError naming ``path:line``.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"annotation file {str(path)!r} does not exist")
    lines = path.read_bytes().split(b"\n")
    if lines[-1].strip():
        # No newline after it: an interrupted write, never a committed line (AnnotationWriter cuts it off too,
        # so reader and writer agree on which tokens are done).
        logger.warning("%s: ignoring an unterminated last line (interrupted write)", path)
    for n, raw in enumerate(lines[:-1], 1):
        if not raw.strip():
            continue
        try:
            record = AnnotationRecord.from_dict(json.loads(raw.decode("utf-8")))
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}:{n}: bad annotation line: {exc}") from exc
        yield record


def merge_records(old: AnnotationRecord, new: AnnotationRecord) -> AnnotationRecord:
    """Union of two records of one token: ``new`` wins per instruction source and per non-empty field."""
    if old.token != new.token:
        raise ValueError(f"cannot merge annotations of different tokens {old.token} and {new.token}")
    return AnnotationRecord(
        token=new.token, instructions={**old.instructions, **new.instructions}, labels=new.labels or old.labels,
        log_name=new.log_name or old.log_name, annotator=new.annotator or old.annotator,
        prompt_version=new.prompt_version or old.prompt_version, model_id=new.model_id or old.model_id,
        extra={**old.extra, **new.extra})


def read_annotations(paths) -> dict[str, AnnotationRecord]:
    """Token -> merged record over one or more JSONL files (or release pickles, by ``.pkl`` suffix), in order."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: dict[str, AnnotationRecord] = {}
    for path in paths:
        records = (read_release_annotations(path).values() if str(path).endswith(".pkl")
                   else iter_annotation_file(path))
        for rec in records:
            out[rec.token] = merge_records(out[rec.token], rec) if rec.token in out else rec
    return out


def annotated_tokens(path: str | os.PathLike) -> list[str]:
    """Tokens of a JSONL file in file order, repeats included (``[]`` for a missing file)."""
    if not Path(path).is_file():
        return []
    return [r.token for r in iter_annotation_file(path)]


# -- writing ---------------------------------------------------------------------------------------------------


class AnnotationWriter:
    """Append records to a JSONL file, one whole line per ``os.write`` (see the module docstring).

    Use as a context manager; ``fsync=True`` makes :meth:`flush` durable (call it once per batch).
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        self._repair_tail()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def _repair_tail(self):
        # Cut an unterminated last line left by a crash; it was never a committed record.
        if not self.path.is_file() or self.path.stat().st_size == 0:
            return
        with open(self.path, "rb+") as f:
            data = f.read()
            if data.endswith(b"\n"):
                return
            keep = data.rfind(b"\n") + 1
            logger.warning("%s: dropping %d bytes of an interrupted last line", self.path, len(data) - keep)
            f.truncate(keep)

    def write(self, record: AnnotationRecord) -> None:
        self.write_line(record.to_json())

    def write_line(self, text: str) -> None:
        """Append one line (``text`` must hold no newline) in one ``os.write``; other JSONL files use it too."""
        if "\n" in text:
            raise ValueError("write_line: text must be a single line")
        line = (text + "\n").encode("utf-8")
        written = os.write(self._fd, line)
        if written != len(line):  # pragma: no cover - regular files write whole buffers
            raise OSError(f"short write to {self.path}: {written} of {len(line)} bytes")

    def write_many(self, records: Iterable[AnnotationRecord]) -> None:
        for r in records:
            self.write(r)
        self.flush()

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            self.flush()
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# -- the authors' release format -------------------------------------------------------------------------------


def read_release_annotations(path: str | os.PathLike) -> dict[str, AnnotationRecord]:
    """Read the authors' release pickle ``{token: {"frame_paths", "trajectory", "texts"}}`` (safe unpickler).

    ``texts`` (a string or a list of strings) are the paper's pipeline outputs: the first is taken as the
    ``vlm`` instruction and all are kept in ``extra["texts"]``; ``frame_paths`` and ``trajectory`` are kept in
    ``extra`` as lists.
    """
    data = load_pickle_file(path)
    if not isinstance(data, dict):
        raise ValueError(f"release annotations {str(path)!r} must be a dict token -> entry, got {type(data).__name__}")
    out = {}
    for token, entry in data.items():
        if not isinstance(entry, dict) or "texts" not in entry:
            raise ValueError(f"release annotations {str(path)!r}: entry {token!r} must be a dict with 'texts'")
        texts = entry["texts"]
        texts = [texts] if isinstance(texts, str) else list(texts)
        if not texts or not all(isinstance(t, str) for t in texts):
            raise ValueError(f"release annotations {str(path)!r}: entry {token!r} 'texts' must be strings")
        extra = {"texts": texts}
        if entry.get("frame_paths") is not None:
            extra["frame_paths"] = [str(p) for p in entry["frame_paths"]]
        if entry.get("trajectory") is not None:
            extra["trajectory"] = np.asarray(entry["trajectory"], dtype=np.float64).tolist()
        out[str(token)] = AnnotationRecord(token=str(token), instructions={"vlm": texts[0].strip()},
                                           annotator={"name": "vega_release", "version": "1"}, extra=extra)
    return out
