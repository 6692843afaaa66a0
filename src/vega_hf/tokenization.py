"""An offline tokenizer for small Vega models (tests, benchmarks, ``vega-hf plan --random-tiny``).

Nothing is downloaded: a real byte-level BPE (``tokenizers``, with Qwen2's normaliser / pre-tokeniser and the
ByteLevel decoder, see :func:`vega_hf.processing_inputs.train_tokenizer`) is trained in well under a second on
the prompt template filled with a few driving instructions, and wrapped as a transformers
``PreTrainedTokenizerFast``. The special tokens of architecture.md §5 get ids 0..6, the layout of
``VegaConfig.tiny()`` / ``VegaConfig.small()``. The 7B model uses the real Qwen2.5 tokenizer instead.
"""

from __future__ import annotations

from .configuration_vega import DEFAULT_INSTRUCTION, PROMPT_TEMPLATE
from .processing_inputs import train_tokenizer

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
    corpus = [PROMPT_TEMPLATE.format(instruction=i) for i in instructions] + instructions
    return train_tokenizer(corpus * 2, vocab_size=vocab_size)
