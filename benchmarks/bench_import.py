"""Start-up cost: ``import vega_hf``, ``from vega_hf import VegaPipeline`` and ``vega-hf --help``, against
``import torch`` for reference.

``import vega_hf`` and ``vega-hf --help`` should cost a small fraction of ``import torch`` (they import neither
torch nor transformers: the public API is lazy, and the CLI imports a command's module only when it runs);
``from vega_hf import VegaPipeline`` pays for torch, transformers and diffusers.

    python benchmarks/bench_import.py [--repeats 5]

Each case runs in a fresh interpreter (``sys.executable``, this checkout's ``src`` first on ``PYTHONPATH``),
once untimed to warm the file cache, then ``--repeats`` times, the cases alternating round by round (the
order reversed every other round) so that a change of load on a shared machine hits every case alike. Wall
times per case: median and minimum; the ratios divide by ``import torch``'s. The 1-minute load average is
printed before and after.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
CASES = {
    "import vega_hf": ["-c", "import vega_hf"],
    "from vega_hf import VegaPipeline": ["-c", "from vega_hf import VegaPipeline"],
    "vega-hf --help": ["-m", "vega_hf", "--help"],
    "import torch (reference)": ["-c", "import torch"],
}
REFERENCE = "import torch (reference)"


def run_once(args: list[str], env: dict) -> float:
    """Wall seconds of one fresh interpreter running ``args``; a failing case stops the benchmark."""
    start = time.perf_counter()
    result = subprocess.run([sys.executable, *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, check=False)
    elapsed = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"python {' '.join(args)} failed ({result.returncode}):\n{result.stderr}")
    return elapsed


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except (AttributeError, OSError):  # not reported on this OS
        return "n/a"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (default 5)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats: expected >= 1, got {args.repeats}")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(SRC), os.environ.get("PYTHONPATH")])))
    print(f"python {sys.version.split()[0]}, {usable_cores()} usable cores; "
          f"load average before (1, 5, 15 min): {load_average()}")
    names = list(CASES)
    for name in names:  # warm-up: the first start of an interpreter reads every file from disk
        run_once(CASES[name], env)
    times = {name: [] for name in names}
    for round_index in range(args.repeats):
        for name in names if round_index % 2 == 0 else names[::-1]:
            times[name].append(run_once(CASES[name], env))
    print(f"load average after: {load_average()}")
    ref_median, ref_min = statistics.median(times[REFERENCE]), min(times[REFERENCE])
    print(f"\n{'case':<34} {'median [s]':>10} {'min [s]':>8} {'median / torch':>15} {'min / torch':>12}")
    for name in names:
        median, best = statistics.median(times[name]), min(times[name])
        print(f"{name:<34} {median:>10.3f} {best:>8.3f} {median / ref_median:>15.2f} {best / ref_min:>12.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
