"""Training-step throughput of VegaModel: forward + backward tokens/s per attention backend.

Configs: ``tiny`` (the test model) and ``small`` (width 256, 4 layers, paper token layout: 4 history frames of
144 VAE + 144 ViT tokens, the prompt, the noisy / clean action blocks and the noisy future image: about
1.5 k tokens per sample). flex_attention has no backward on CPU (torch 2.13), so on CPU it is timed forward
only (compiled; the compile itself is excluded as warm-up).

    python benchmarks/bench_train_step.py [--samples 1] [--steps 5] [--skip-flex]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from helpers import INSTRUCTIONS, random_inputs  # noqa: E402

from vega_hf import VegaConfig, VegaModel  # noqa: E402
from vega_hf.models.vega.configuration_vega import PROMPT_TEMPLATE  # noqa: E402
from vega_hf.models.vega.tokenization import train_tokenizer  # noqa: E402
from vega_hf.models.vega.packing import pack
from vega_hf.models.vega.sequence import build_training_sample  # noqa: E402


def make_batch(config: VegaConfig, tokenizer, samples: int):
    g = torch.Generator().manual_seed(0)
    blocks = [build_training_sample(config, tokenizer, instruction=INSTRUCTIONS[i % len(INSTRUCTIONS)],
                                    generator=g, condition_dropout=False, **random_inputs(config, g))
              for i in range(samples)]
    return pack(blocks, config)


def time_steps(model, packed, steps: int, backward: bool) -> float:
    """Seconds per step: median over ``steps`` after three warm-up steps (the median resists other jobs on a
    shared CPU; the warm-up absorbs flex's compilation)."""
    def step():
        if backward:
            model.zero_grad(set_to_none=True)
            model(packed, generator=torch.Generator().manual_seed(0)).loss.backward()
        else:
            with torch.no_grad():
                model(packed, generator=torch.Generator().manual_seed(0))

    for _ in range(3):
        step()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1, help="samples packed per step")
    parser.add_argument("--steps", type=int, default=5, help="timed steps per case (tiny runs 4x as many)")
    parser.add_argument("--skip-flex", action="store_true", help="skip the (slow to compile) flex case")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    corpus = [PROMPT_TEMPLATE.format(instruction=i) for i in INSTRUCTIONS] + INSTRUCTIONS
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device cpu, fp32")
    print(f"{'config':<6} {'backend':<15} {'mode':<8} {'tokens':>7} {'ms/step':>9} {'tokens/s':>10}")
    for name in ("tiny", "small"):
        config = getattr(VegaConfig, name)()
        tokenizer = train_tokenizer(corpus * 2, vocab_size=config.vocab_size)
        packed = make_batch(config, tokenizer, args.samples)
        steps = args.steps * (4 if name == "tiny" else 1)
        backends = ["eager", "sdpa"] + ([] if args.skip_flex else ["flex_attention"])
        for impl in backends:
            config._attn_implementation = impl
            model = VegaModel(config).train()
            backward = impl != "flex_attention" or torch.cuda.is_available()
            sec = time_steps(model, packed, steps, backward)
            mode = "fwd+bwd" if backward else "fwd only"
            print(f"{name:<6} {impl:<15} {mode:<8} {packed.length:>7} {sec * 1e3:>9.1f} {packed.length / sec:>10.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
