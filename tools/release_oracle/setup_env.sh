#!/usr/bin/env bash
# Set up the release oracle OUTSIDE the repository: the authors' code (github zuosc19/Vega, extracted with
# `git archive` from a clone or bare mirror, never edited) and a virtualenv that keeps this machine's torch (CPU)
# and adds the versions their code was written against.
#
#   bash tools/release_oracle/setup_env.sh [VEGA_GIT_DIR] [ORACLE_DIR]
#
# VEGA_GIT_DIR: a clone's .git or a bare mirror of github.com/zuosc19/Vega (default /work/.mirror/zuosc19+Vega/repo)
# ORACLE_DIR:   where the sources (vega-release/) and the venv (release-venv/) go (default /work/oracle)
set -euo pipefail
VEGA_GIT=${1:-/work/.mirror/zuosc19+Vega/repo}
ORACLE=${2:-/work/oracle}
SRC=$ORACLE/vega-release
VENV=$ORACLE/release-venv

if [ ! -f "$SRC/inferencer.py" ]; then
  mkdir -p "$SRC"
  git --git-dir="$VEGA_GIT" archive HEAD | tar -x -C "$SRC"
fi
git --git-dir="$VEGA_GIT" rev-parse HEAD > "$SRC/.release_commit"   # recorded in oracle.json

if [ ! -x "$VENV/bin/python" ]; then
  python -m venv --system-site-packages "$VENV"   # this machine's torch stays in use
fi
PIP="$VENV/bin/pip"
# Their requirements.txt pins transformers 4.49 (their modeling_qwen2 / siglip copies import its internals);
# tokenizers / huggingface_hub in the ranges it accepts; einops, opencv and matplotlib are imported by their
# data modules.
"$PIP" install -q "transformers==4.49.0" "tokenizers>=0.21,<0.22" "huggingface_hub>=0.26,<1.0" \
  "einops==0.8.1" "numpy<2.3" "opencv-python-headless<4.13" matplotlib
# torchvision: only its PIL resize path is used. The wheel matching the installed torch (torchvision 0.X+15 for
# torch 2.X), without dependencies so pip keeps the CPU torch (release_patches stubs its CUDA-only C ops).
TORCH_MINOR=$("$VENV/bin/python" -c "import torch; print(int(torch.__version__.split('.')[1]))")
"$PIP" install -q --no-deps "torchvision==0.$((TORCH_MINOR + 15)).*"
"$VENV/bin/python" - <<'PY'
import sys, types
for n in ("torchvision._meta_registrations", "torchvision._autograd_registrations"):
    sys.modules[n] = types.ModuleType(n)
import torch, torchvision, transformers
print("oracle venv: torch", torch.__version__, "torchvision", torchvision.__version__,
      "transformers", transformers.__version__)
PY
echo "release sources: $SRC (commit $(cat "$SRC/.release_commit"))"
