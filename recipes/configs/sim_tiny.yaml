# Smoke run of the whole recipe in a few minutes on a CPU: the tiny test model (2 layers, width 32) on
# InstructScene-Sim "tiny" (8 train scenes at 64x36), an offline BPE tokenizer and an untrained tiny
# FLUX-layout AutoencoderKL. It checks the plumbing (data, packing, EMA, checkpoints, export), not quality.
#   accelerate launch --config_file recipes/accelerate/cpu.yaml recipes/finetune.py --config recipes/configs/sim_tiny.yaml
model:
  preset: tiny
  attn_implementation: sdpa
tokenizer:
  offline_vocab_size: 320
vae:
  random:
    in_channels: 3
    out_channels: 3
    latent_channels: 16
    block_out_channels: [8, 16, 16, 16]
    down_block_types: [DownEncoderBlock2D, DownEncoderBlock2D, DownEncoderBlock2D, DownEncoderBlock2D]
    up_block_types: [UpDecoderBlock2D, UpDecoderBlock2D, UpDecoderBlock2D, UpDecoderBlock2D]
    layers_per_block: 1
    norm_num_groups: 8
    use_quant_conv: false
    use_post_quant_conv: false
    scaling_factor: 0.3611
    shift_factor: 0.1159
    sample_size: 64
data:
  source: sim
  sim_config: tiny
  split: train
training:
  max_steps: 40
  batch_size: 4
  gradient_accumulation_steps: 2
  log_every: 5
  checkpoint_every: 20
  output_dir: outputs/sim_tiny
# A random tiny model learns nothing in 40 steps at the paper's 2e-5: a larger rate and a short warm-up make
# the loss curve move; the small EMA decay makes the exported EMA differ from the initial weights.
optim:
  lr: 1.0e-3
schedule:
  warmup_steps: 5
ema:
  decay: 0.9
export:
  name: vega-sim-tiny (smoke test)
  notes: tiny smoke-test model; not for use.
