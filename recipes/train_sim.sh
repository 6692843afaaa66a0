#!/usr/bin/env bash
# Build the embedded vega-sim model from nothing on a CPU (about an hour on 2 cores):
#   1. InstructScene-Sim "default" (2000 train + 200 test scenes) into the datasets cache
#   2. a BPE tokenizer on its instruction corpus and the prompt template (recipes/train_tokenizer.py)
#   3. a small AutoencoderKL on its frames (recipes/train_vae.py)
#   4. a small Vega on it (recipes/finetune.py --config recipes/configs/sim_vega_droppable.yaml), exported as the
#      EMA pipeline into src/vega_hf/assets/vega-sim
#   5. `vega-hf evaluate` on the held-out test split, then the model card (model_cards/vega-sim.md); both
#      plan with the recipe's export.sampling (chosen on validation seeds by recipes/tune_sampling.py)
#   bash recipes/train_sim.sh [--with-ablation]   # also the no-world-model ablation, same budget, trained alongside
# The sim dataset is built once and saved to $OUT/sim: every later step reads that snapshot, so a change of
# the sim code during a run cannot mix two versions of the data. The dataset, tokenizer and VAE are reused
# when already present in $OUT (delete them to rebuild); training resumes from its latest checkpoint.
# Environment: VEGA_SIM_OUT (work folder, default outputs/vega-sim), VEGA_SIM_ASSET (where the pipeline goes,
# default src/vega_hf/assets/vega-sim), VEGA_SIM_THREADS (torch threads, default 2), VEGA_SIM_STEPS (Vega
# steps, default: the recipe's), VEGA_SIM_VAE_STEPS (default 800), VEGA_SIM_EVAL_EXAMPLES (test examples to
# score, default "all": the whole held-out split), VEGA_SIM_CARD (default model_cards/vega-sim.md).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${VEGA_SIM_OUT:-outputs/vega-sim}
THREADS=${VEGA_SIM_THREADS:-2}
EVAL_EXAMPLES=${VEGA_SIM_EVAL_EXAMPLES:-all}
ASSET=${VEGA_SIM_ASSET:-src/vega_hf/assets/vega-sim}
VAE_STEPS=${VEGA_SIM_VAE_STEPS:-800}
CARD=${VEGA_SIM_CARD:-model_cards/vega-sim.md}
steps=()
[[ -n "${VEGA_SIM_STEPS:-}" ]] && steps=(training.max_steps="$VEGA_SIM_STEPS" training.checkpoint_every="$VEGA_SIM_STEPS")
ABLATION=0
[[ "${1:-}" == "--with-ablation" ]] && ABLATION=1
export OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS TOKENIZERS_PARALLELISM=false
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 TRANSFORMERS_OFFLINE=1
mkdir -p "$OUT"
step() { echo "[$(date +%H:%M:%S)] $*"; }
max_examples=()
[[ "$EVAL_EXAMPLES" != "all" ]] && max_examples=(--max-examples "$EVAL_EXAMPLES")

step "1/5 InstructScene-Sim (default config: 2000 train + 200 test scenes) -> $OUT/sim"
[[ -f "$OUT/sim/dataset_dict.json" ]] || vega-hf sim build --config default --out "$OUT/sim" --num-proc 2

step "2/5 tokenizer -> $OUT/tokenizer"
[[ -f "$OUT/tokenizer/tokenizer.json" ]] || \
  python recipes/train_tokenizer.py --data "$OUT/sim" --vocab-size 1024 --out "$OUT/tokenizer"

step "3/5 VAE -> $OUT/vae"
[[ -f "$OUT/vae/config.json" ]] || \
  python recipes/train_vae.py --data "$OUT/sim" --image-size 128 --steps "$VAE_STEPS" --batch-size 16 --lr 2e-3 \
    --out "$OUT/vae"

train() {  # threads, config, output dir, extra overrides...
  local threads=$1 config=$2 run=$3; shift 3
  OMP_NUM_THREADS=$threads MKL_NUM_THREADS=$threads accelerate launch --config_file recipes/accelerate/cpu.yaml \
    --num_cpu_threads_per_process "$threads" recipes/finetune.py --config "$config" \
    tokenizer.path="$OUT/tokenizer" vae.path="$OUT/vae" data.source=disk data.path="$OUT/sim" \
    training.output_dir="$run" "${steps[@]}" "$@"
}
evaluate() {  # pipeline, output dir
  vega-hf evaluate --pipeline "$1" --dataset "$OUT/sim" --split test "${max_examples[@]}" \
    --output "$2" --no-progress
}

if [[ $ABLATION == 1 ]]; then
  # Both runs at once, each on half the threads: on a small CPU two single-threaded jobs finish sooner than
  # two two-threaded jobs one after the other (the tiny matrices of this model do not scale with threads).
  half=$(( THREADS > 1 ? THREADS / 2 : 1 ))
  step "4/5 Vega (recipes/configs/sim_vega_droppable.yaml) and, alongside, the no-world-model ablation (sim_vega.yaml's)"
  train "$half" recipes/configs/sim_vega_no_world_model.yaml "$OUT/run_no_world_model" \
    export.dir="$OUT/no_world_model_pipeline" > "$OUT/run_no_world_model.log" 2>&1 &
  ablation_pid=$!
  train "$half" recipes/configs/sim_vega_droppable.yaml "$OUT/run" export.dir="$ASSET"
  wait "$ablation_pid" || { echo "the ablation run failed: see $OUT/run_no_world_model.log" >&2; exit 1; }
else
  step "4/5 Vega (recipes/configs/sim_vega_droppable.yaml)"
  train "$THREADS" recipes/configs/sim_vega_droppable.yaml "$OUT/run" export.dir="$ASSET"
fi
step "5/5 evaluate on the held-out test split"
evaluate "$ASSET" "$OUT/eval"
cards=(--eval "vega-sim, InstructScene-Sim test split=$OUT/eval/summary.json")
if [[ $ABLATION == 1 ]]; then
  evaluate "$OUT/no_world_model_pipeline" "$OUT/eval_no_world_model"
  cards+=(--eval "ablation: no world model (same recipe and budget)=$OUT/eval_no_world_model/summary.json")
fi

python recipes/model_card.py --run-info "$ASSET/run_info.json" "${cards[@]}" \
  --description "The embedded model of vega-hf: a small Vega trained from scratch on InstructScene-Sim on a CPU \
by recipes/train_sim.sh. It powers \`vega-hf demo\`; it is a demonstration model, not a driving system." \
  --out "$CARD" --copy-to "$ASSET/README.md"
step "done: $ASSET, $CARD"
