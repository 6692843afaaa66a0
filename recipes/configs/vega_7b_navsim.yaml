# The paper's run (architecture.md §7): Vega-7B (BAGEL-7B-MoT und/gen experts + a fresh 256-wide act expert)
# fine-tuned on InstructScene (NAVSIM navtrain with instructions), 200k steps, one sample per GPU on 8 GPUs.
#   accelerate launch --config_file recipes/accelerate/fsdp_8gpu.yaml recipes/finetune.py \
#       --config recipes/configs/vega_7b_navsim.yaml
# Environment: VEGA_INIT = the pipeline folder written by `vega-hf convert bagel` (model/ with the act expert
# initialised, vae/ = FLUX autoencoder, tokenizer/ = Qwen2.5 + the two action tokens); OPENSCENE_DATA_ROOT =
# the OpenScene / NAVSIM data root; VEGA_ANNOTATIONS = the folder holding the instruction annotations.
# Activation checkpointing comes from the FSDP launcher config; with DDP or ZeRO-3 set
# model.activation_checkpointing=true instead.
model:
  pretrained: ${VEGA_INIT}
  attn_implementation: flex_attention
data:
  source: instructscene
  split: train
  instructscene:
    config_name: navtrain
    data_dir: ${OPENSCENE_DATA_ROOT}
    annotations:
      - ${VEGA_ANNOTATIONS}/navtrain_vlm.jsonl
      - ${VEGA_ANNOTATIONS}/navtrain_rule_based.jsonl
    instruction_source: mixture
  # The release samples the VAE posterior of every frame at every step, so latents are encoded on each GPU
  # (cheap next to the 7B forward) rather than precomputed.
  precompute_latents: false
  vae_sample: true
  num_proc: 16
training:
  seed: 0
  max_steps: 200000
  batch_size: 1
  gradient_accumulation_steps: 1
  log_every: 50
  checkpoint_every: 5000
  keep_checkpoints: 3
  output_dir: outputs/vega_7b_navsim
optim:
  lr: 2.0e-5
  betas: [0.9, 0.95]
  eps: 1.0e-15
  weight_decay: 0.0
  max_grad_norm: 1.0
schedule:
  name: constant_with_warmup
  warmup_steps: 2500
ema:
  enabled: true
  decay: 0.9999
export:
  name: vega-7b-navsim
  scheduler_shift: 3.0
