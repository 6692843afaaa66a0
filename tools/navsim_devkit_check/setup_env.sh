#!/usr/bin/env bash
# Build one devkit environment for check_devkit.py (README.md here), outside the repository.
#   setup_env.sh NAVSIM_GIT_DIR NAVSIM_REF NUPLAN_GIT_DIR NUPLAN_REF DEST
# NAVSIM_GIT_DIR / NUPLAN_GIT_DIR: git directories (a clone's .git or a bare mirror) of autonomousvision/navsim and
# motional/nuplan-devkit. DEST gets navsim/, nuplan-devkit/ (sources, extracted with git archive) and venv/
# (--system-site-packages: this machine's torch and the editable vega-hf stay; the devkits go in with --no-deps).
set -euo pipefail
navsim_git=$1 navsim_ref=$2 nuplan_git=$3 nuplan_ref=$4 dest=$5
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$dest/navsim" "$dest/nuplan-devkit"
# Only the paths the install needs: the navsim repository's assets/ (images) may be missing from a partial mirror.
git --git-dir="$navsim_git" archive "$navsim_ref" navsim setup.py requirements.txt docs | tar -x -C "$dest/navsim"
git --git-dir="$nuplan_git" archive "$nuplan_ref" nuplan setup.py requirements.txt | tar -x -C "$dest/nuplan-devkit"
python -m venv --system-site-packages "$dest/venv"
"$dest/venv/bin/pip" install -q --no-deps -e "$dest/navsim" -e "$dest/nuplan-devkit"
"$dest/venv/bin/pip" install -q -r "$here/requirements-devkit.txt"
"$dest/venv/bin/python" -c "import torch, navsim.agents.abstract_agent, navsim.common.dataloader; print('devkit ok, torch', torch.__version__)"
echo "navsim $(git --git-dir="$navsim_git" rev-parse "$navsim_ref^{commit}") nuplan-devkit $(git --git-dir="$nuplan_git" rev-parse "$nuplan_ref^{commit}")"
