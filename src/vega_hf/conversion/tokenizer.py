"""The Qwen2 tokenizer of a release, with Vega's two action markers added inside the padded embedding.

Qwen2.5 has 151665 tokens (its added specials end at ``<|file_sep|>`` 151664) while the embedding has
152064 rows; ``<|action_start|>`` / ``<|action_end|>`` are appended as the next two ids (151665, 151666), so
the embedding is not resized and their rows are the existing (untrained) padding rows. As in the authors'
release, the markers are ordinary text tokens: their full-width rows feed the und expert (architecture.md §5).
A tokenizer that already carries both markers (the authors' release) is kept as it is.
"""

from __future__ import annotations

from pathlib import Path

from ..models.vega.configuration_vega import SPECIAL_TOKENS

ACTION_TOKENS = (SPECIAL_TOKENS["action_start"], SPECIAL_TOKENS["action_end"])
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "merges.txt")


def load_release_tokenizer(src):
    """Load the tokenizer files of a release folder offline (``AutoTokenizer``, local files only)."""
    from transformers import AutoTokenizer

    src = Path(src)
    if not any((src / f).is_file() for f in ("tokenizer.json", "vocab.json")):
        raise ValueError(f"--src {src} has no tokenizer files (expected tokenizer.json or vocab.json + merges.txt)")
    try:
        return AutoTokenizer.from_pretrained(str(src), local_files_only=True)
    except Exception as err:  # tokenizers / json errors name no file
        raise ValueError(f"--src {src}: its tokenizer files cannot be loaded ({type(err).__name__}: {err})") from err


def add_action_tokens(tokenizer, vocab_size: int) -> dict[str, int]:
    """Add the action markers if missing; return the ``<name>_token_id`` values of every Vega special token.

    Raises ``ValueError`` when a Qwen2 marker is missing, or when a marker id would fall outside the
    ``vocab_size`` rows of the embedding (the embedding is never resized here).
    """
    missing = [t for t in ACTION_TOKENS if t not in tokenizer.get_vocab()]
    if missing:
        before = len(tokenizer)
        tokenizer.add_tokens(missing, special_tokens=True)
        got = [tokenizer.convert_tokens_to_ids(t) for t in missing]
        if got != list(range(before, before + len(missing))):
            raise ValueError(f"action tokens got ids {got}, expected {list(range(before, before + len(missing)))}")
    ids, absent = {}, []
    vocab = tokenizer.get_vocab()
    for name, token in SPECIAL_TOKENS.items():
        if token not in vocab:
            absent.append(token)
        ids[f"{name}_token_id"] = vocab.get(token)
    if absent:
        raise ValueError(f"the release tokenizer lacks the special tokens {absent} (expected a Qwen2 tokenizer)")
    if len(tokenizer) > vocab_size:
        raise ValueError(f"tokenizer has {len(tokenizer)} tokens with the action markers but the embedding has only "
                         f"{vocab_size} rows (llm_config.json vocab_size)")
    return ids
