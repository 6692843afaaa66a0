"""Prompts and tokenizers: the prompt text, its token ids, marker checks, and an offline BPE tokenizer.

The prompt and marker ids follow architecture.md §5. :func:`offline_tokenizer` is for small Vega models
(tests, benchmarks, ``vega-hf plan --random-tiny``).

Nothing is downloaded: a real byte-level BPE (``tokenizers``, with Qwen2's normaliser / pre-tokeniser and the
ByteLevel decoder, see :func:`train_tokenizer`) is trained in well under a second on the prompt template filled
with a few driving instructions, and wrapped as a transformers ``PreTrainedTokenizerFast``. The special tokens
of architecture.md §5 get ids 0..6, the layout of ``VegaConfig.tiny()`` / ``VegaConfig.small()``. The 7B
model uses the real Qwen2.5 tokenizer instead.
"""

from __future__ import annotations

import re
import string

from .configuration_vega import DEFAULT_INSTRUCTION, PROMPT_TEMPLATE, SPECIAL_TOKENS, VegaConfig

# Qwen2's pre-tokenizer split pattern (numbers one digit at a time, contractions, words, punctuation runs).
_QWEN2_SPLIT = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"
                r"\s*[\r\n]+|\s+(?!\S)|\s+")

# A few instructions in the style of the paper's annotations; training corpus of the offline tokenizer.
SAMPLE_INSTRUCTIONS = (
    DEFAULT_INSTRUCTION,
    "Turn left at the next intersection.",
    "Turn right and keep a safe distance.",
    "Slow down and stop behind the car ahead.",
    "Change to the left lane, then accelerate.",
    "Keep the current lane and speed.",
    "Go straight through the intersection.",
    "Overtake the slow vehicle when it is safe.",
)


def offline_tokenizer(vocab_size: int = 320, instructions=SAMPLE_INSTRUCTIONS):
    """Train the small BPE tokenizer on the prompt template + ``instructions`` (deterministic).

    Args:
        vocab_size: upper bound of the vocabulary (special tokens included); must not exceed the config's
            ``vocab_size`` (320 for ``VegaConfig.tiny()``, 1024 for ``VegaConfig.small()``).
        instructions: the instruction texts of the training corpus.
    Returns:
        a ``transformers.PreTrainedTokenizerFast`` with the markers at ids 0..6.
    """
    instructions = list(instructions)
    if not instructions or not all(isinstance(t, str) and t.strip() for t in instructions):
        raise ValueError("instructions: expected a non-empty list of non-empty strings")
    if not isinstance(vocab_size, int) or vocab_size < 8:
        raise ValueError(f"vocab_size: expected an integer >= 8, got {vocab_size!r}")
    # The stripped template: the corpus (hence every merge) is the one of vega-hf 0.1, whose template had no
    # trailing space; the trailing space of the release's prompt is a byte-level token of its own anyway.
    corpus = [PROMPT_TEMPLATE.rstrip().format(instruction=i) for i in instructions] + instructions
    return train_tokenizer(corpus * 2, vocab_size=vocab_size)


def check_text(name: str, text) -> str:
    """``text`` if it is a string a tokenizer can encode (UTF-8: no lone surrogate such as ``"\\ud800"``), else
    ``ValueError`` naming ``name``."""
    if not isinstance(text, str):
        raise ValueError(f"{name}: expected a string, got {type(text).__name__}")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as err:
        raise ValueError(f"{name}: not valid UTF-8 text ({err.reason}: {text[err.start:err.end]!r} at position "
                         f"{err.start}); a lone surrogate usually comes from a mis-decoded file") from None
    return text


def _prompt_parts(config: VegaConfig, instruction: str | None, future_index: int | None) -> list[tuple[str, bool]]:
    """The prompt as ``(text, from_template)`` parts in order: template text, then the instruction wherever the
    template has ``{instruction}`` (``from_template=False``), then the future-frame sentence."""
    if instruction is None or not instruction.strip():
        instruction = config.default_instruction
    parts = []
    # VegaConfig allows no placeholder but a bare {instruction}, so literal + value is exactly str.format.
    for literal, field, _, _ in string.Formatter().parse(config.prompt_template):
        parts.append((literal, True))
        if field is not None:
            parts.append((instruction, False))
    if config.world_model == "random_frame" and future_index is not None:
        parts.append((config.future_frame_template.format(step=future_index + 1), True))
    return parts


def build_prompt(config: VegaConfig, instruction: str | None, future_index: int | None = None) -> str:
    """The prompt text (architecture.md §5); ``future_index`` (0 = +0.5 s) is named only for
    ``world_model="random_frame"``."""
    return "".join(text for text, _ in _prompt_parts(config, instruction, future_index))


def special_token_ids(config: VegaConfig, tokenizer) -> dict[str, int]:
    """Every special token of the config and the tokenizer: ``{text: id}``."""
    out = {t.content: i for i, t in getattr(tokenizer, "added_tokens_decoder", {}).items() if t.special}
    out.update({tok: getattr(config, f"{name}_token_id") for name, tok in SPECIAL_TOKENS.items()
                if getattr(config, f"{name}_token_id") is not None})
    return out


def _encode_text(tokenizer, text: str, **kwargs) -> dict:
    # split_special_tokens: special-token text is encoded as ordinary text (e.g. "<|im_end|>" as "<", "|", ...)
    # instead of becoming the marker id; text without such substrings encodes exactly as before.
    return tokenizer(text, add_special_tokens=False, split_special_tokens=True, **kwargs)


def _truncate_text(tokenizer, text: str, max_tokens: int) -> tuple[str, bool]:
    enc = _encode_text(tokenizer, text, return_offsets_mapping=True)
    if len(enc["input_ids"]) <= max_tokens:
        return text, False
    return text[: enc["offset_mapping"][max_tokens - 1][1]], True


def encode_prompt(config: VegaConfig, tokenizer, instruction: str | None, future_index: int | None = None,
                  strip: bool = False) -> list[int]:
    """Token ids of :func:`build_prompt` in which user text is only ever text; ``strip`` rstrips the prompt
    first (training, and inference with ``config.prompt_trailing_space=False``).

    Special-token text in the instruction (``"<|im_end|>"``, ``"<|action_start|>"``, ...) gets ordinary ids;
    special tokens written in the template itself stay special. The text between template markers is encoded as
    one string (the release tokenizes the filled prompt as one string), so ordinary instructions give exactly the
    ids of ``tokenizer(build_prompt(...))``.
    """
    specials = special_token_ids(config, tokenizer)
    markers = re.compile("(" + "|".join(map(re.escape, sorted(specials, key=len, reverse=True))) + ")")
    pieces, run = [], ""  # pieces: text runs (str) and template marker ids (int)
    for text, from_template in _prompt_parts(config, instruction, future_index):
        chunks = markers.split(text) if from_template and specials else [text]
        for j, chunk in enumerate(chunks):  # with a capture group, split alternates text, marker, text, ...
            if j % 2:
                pieces += [run, specials[chunk]]
                run = ""
            else:
                run += chunk
    pieces.append(run.rstrip() if strip else run)  # the prompt's end is its last text run
    ids, marker_ids = [], set(specials.values()) - {getattr(tokenizer, "unk_token_id", None)}
    for piece in pieces:
        if isinstance(piece, int):
            ids.append(piece)
        elif piece:
            run_ids = _encode_text(tokenizer, piece)["input_ids"]
            leaked = sorted(set(run_ids) & marker_ids)
            if leaked:  # a tokenizer that ignores split_special_tokens: refuse rather than obey the text
                raise ValueError(f"tokenizer: {type(tokenizer).__name__} turned prompt text into special token ids "
                                 f"{leaked}; use a tokenizer that supports split_special_tokens=True (a transformers "
                                 "fast tokenizer)")
            ids += run_ids
    return ids


def tokenize_prompt(config: VegaConfig, tokenizer, instruction: str | None,
                    future_index: int | None = None, training: bool = False) -> tuple[list[int], bool]:
    """Token ids of the instruction block: ``[im_start] + prompt + [im_end]`` (see :func:`encode_prompt`:
    the instruction is text, whatever it contains).

    Trailing whitespace: the release's training rstrips the formatted prompt, its inference does not (the
    template ends in a space, one more text token before ``<|im_end|>``). So ``training=True`` always strips
    and inference strips only with ``config.prompt_trailing_space=False``.

    The instruction is cut to ``config.max_instruction_tokens`` tokens (the whole prompt is then tokenized
    as one string, as the release does). Returns ``(ids, truncated)``; callers warn when truncated.
    """
    truncated = False
    if instruction is not None:
        check_text("instruction", instruction)
        if instruction.strip():
            instruction, truncated = _truncate_text(tokenizer, instruction, config.max_instruction_tokens)
    strip = training or not config.prompt_trailing_space
    ids = encode_prompt(config, tokenizer, instruction, future_index, strip=strip)
    return [config.im_start_token_id, *ids, config.im_end_token_id], truncated


def check_tokenizer(config: VegaConfig, tokenizer) -> None:
    """Raise ``ValueError`` when the tokenizer's marker ids differ from the config's."""
    bad = []
    for name, token in SPECIAL_TOKENS.items():
        want = getattr(config, f"{name}_token_id")
        if want is None:
            continue
        got = tokenizer.convert_tokens_to_ids(token)
        if got != want:
            bad.append(f"{token}: tokenizer {got}, config {name}_token_id {want}")
    if bad:
        raise ValueError("tokenizer and config disagree on special tokens: " + "; ".join(bad))
    if len(tokenizer) > config.vocab_size:
        raise ValueError(f"tokenizer has {len(tokenizer)} tokens but config.vocab_size is {config.vocab_size}")


def train_tokenizer(texts, vocab_size: int = 320):
    """Train a small byte-level BPE tokenizer offline (Qwen2 normaliser / pre-tokeniser) on ``texts``.

    The special tokens of :data:`SPECIAL_TOKENS` get ids 0..6 in that order, the layout of
    ``VegaConfig.tiny()`` / ``VegaConfig.small()``. Returns a ``transformers.PreTrainedTokenizerFast``.
    """
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = list(SPECIAL_TOKENS.values())
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(_QWEN2_SPLIT), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(list(texts), trainer)
    pad = SPECIAL_TOKENS["pad"]
    return PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=pad, pad_token=pad,
                                   extra_special_tokens=[t for t in specials if t != pad])
