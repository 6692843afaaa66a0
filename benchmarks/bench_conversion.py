"""Peak memory of `vega-hf convert bagel` (streaming) vs loading the whole checkpoint, MEASURED on this machine.

Builds a synthetic BAGEL-layout release (real key names; hidden 1024, 8 layers, bf16, ~0.5 GB) with the
test fixture builder, then in fresh processes samples /proc/self/status every 2 ms:
  * RssAnon: anonymous memory (tensors the process allocated) - what streaming must keep small;
  * RssFile: resident pages of the mmap-ed safetensors files (page cache, reclaimable by the kernel).
The comparison "load_all" materialises every tensor of the checkpoint at once (a non-streaming converter).
Numbers are peaks above the process baseline after imports. Run once; the CPU may be shared.

    python benchmarks/bench_conversion.py [--shard-mb 32]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LLM = dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=8, num_attention_heads=8, head_dim=128,
           num_key_value_heads=2, vocab_size=320, rope_theta=1e6, rms_norm_eps=1e-6, hidden_act="silu",
           max_position_embeddings=32768, model_type="qwen2", tie_word_embeddings=False)

CHILD = r'''
import json, sys, threading, time
sys.path.insert(0, "{tests}")
def status():
    out = {{}}
    for line in open("/proc/self/status"):
        k, _, v = line.partition(":")
        if k in ("RssAnon", "RssFile"):
            out[k] = int(v.split()[0]) * 1024
    return out
mode, src, out, shard = sys.argv[1:5]
import torch
from safetensors.torch import load_file
from vega_hf.conversion.bagel import convert_bagel
import diffusers.models.autoencoders.autoencoder_kl  # imported before the baseline
import transformers.models.qwen2.tokenization_qwen2
import vega_hf.pipelines.vega.pipeline_vega
base, peak, stop = status(), dict(RssAnon=0, RssFile=0), False
def sample():
    while not stop:
        s = status()
        for k in peak:
            peak[k] = max(peak[k], s[k] - base[k])
        time.sleep(0.002)
t = threading.Thread(target=sample); t.start(); t0 = time.time()
if mode == "stream":
    r = convert_bagel(src, out, act_sizes=(256, 1024), max_shard_size=int(shard) * 2**20)
    extra = dict(peak_live_tensor_bytes=r.peak_live_bytes, shards=len(r.shard_files))
else:
    # What a converter holding the state dict does: every tensor materialised (load_file maps lazily).
    sd = {{k: v.clone() for k, v in load_file(src + "/ema.safetensors").items()}}; extra = dict(tensors=len(sd))
stop = True; t.join()
print(json.dumps(dict(mode=mode, seconds=time.time() - t0, **peak, **extra)))
'''


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shard-mb", type=int, default=32)
    args = ap.parse_args()
    tests = ROOT / "tests"
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "release"
        build = (f"import sys, torch; sys.path.insert(0, {str(tests)!r}); "
                 f"from test_conversion_fixtures import write_release; "
                 f"write_release({str(src)!r}, dtype=torch.bfloat16, llm={LLM!r})")
        subprocess.run([sys.executable, "-c", build], check=True)
        size = (src / "ema.safetensors").stat().st_size
        code = CHILD.format(tests=tests)
        results = []
        for mode in ("stream", "load_all"):
            run = subprocess.run([sys.executable, "-c", code, mode, str(src), str(Path(tmp) / "out"),
                                  str(args.shard_mb)], check=True, capture_output=True, text=True)
            results.append(json.loads(run.stdout.strip().splitlines()[-1]))
    mb = lambda b: f"{b / 2**20:.0f} MiB"  # noqa: E731
    print(f"checkpoint: ema.safetensors {mb(size)} (bf16), max shard {args.shard_mb} MiB")
    for r in results:
        print(f"{r['mode']:>9}: peak RssAnon +{mb(r['RssAnon'])}, peak RssFile +{mb(r['RssFile'])}, "
              f"{r['seconds']:.1f} s" + (f", peak live tensors {mb(r['peak_live_tensor_bytes'])}, "
                                          f"{r['shards']} shards" if r["mode"] == "stream" else ""))


if __name__ == "__main__":
    main()
