# The embedded model until 2026-12-17 and the base of its successor (sim_vega_droppable.yaml, which
# recipes/train_sim.sh trains now) and of the ablation study (ablation_sim.yaml): a small Vega trained on
# InstructScene-Sim on a 2-core CPU in about 50 minutes, after recipes/train_sim.sh has built its tokenizer and VAE.
# Departures from the paper recipe, and why:
# - a small model from scratch (no BAGEL to start from): width 128 (act expert 64), 4 layers, a 2-layer
#   SigLIP; images at 128 px (VAE: 128x64 -> 8x4 latent tokens; ViT: 112x56 -> 8x4 patches);
# - lr 1e-3 with 300 warm-up steps, then a cosine decay to 0: a randomly initialised model trained for a few
#   thousand steps needs a far larger rate than fine-tuning a 7B (2e-5, 2500 warm-up steps, 200k steps), and
#   with a constant rate its loss plateaued after ~1200 of 3000 steps (first run of this recipe);
# - past ego actions interleaved with the history frames (history_actions: interleave, the paper's
#   interleaved-history variant, length 4 = the inference window): at 128 px the 4 history frames do not show
#   the ego speed well enough to plan with (a first run without them was 3 m off after 1 s, where constant
#   velocity is 0.35 m off, and followed 49 % of the speed instructions), and every speed instruction is
#   relative to the current speed;
# - actions as offsets from the ego's last 0.5 s of motion (action_prior: constant_velocity) rather than from
#   the dataset mean: with mean-centred actions a stopped car's plan sits 1.5 std from the centre and the
#   small model's plans for "stay stopped" crept forward (27 % right on the test split), and keep-speed plans
#   left the +-2 m/s band (32 of 116 speed misses); with the prior both are the all-zero plan. Alone it took
#   keep-speed from 73 to 84 % right but stay-stopped down to 5 % (plans still creep), hence:
# - dx companded below 2 m per step (action_dx_knee: sqrt(|dx| * 2 m)): a plan counts as stopped only when
#   every step is under 0.25 m, 0.17 of the linear dx scale, which the small model's plans missed (creeping);
#   companded, that band is 0.8 of the scale, while a normalised error at speed costs 1.2x as many metres
#   (stay-stopped 70 % right, instruction following 84.1 % instead of 78.7 %; README, "other runs");
# - EMA decay 0.998 (averaging horizon ~500 steps): 0.9999 averages over ~10k steps, longer than the whole
#   run, so the exported EMA would still be mostly the random initialisation;
# - 8 samples per step on one process (2 packs of 4), not 1 per GPU on 8 GPUs.
model:
  preset: small
  attn_implementation: sdpa
  config:
    num_hidden_layers: 4
    num_attention_heads: 4
    num_key_value_heads: 2
    head_dim: 32
    vocab_size: 1024
    max_position_embeddings: 4096
    und_config: {hidden_size: 128, intermediate_size: 512}
    gen_config: {hidden_size: 128, intermediate_size: 512}
    act_config: {hidden_size: 64, intermediate_size: 256}
    vision_config: {hidden_size: 64, intermediate_size: 128, num_hidden_layers: 2, num_attention_heads: 2,
                    image_size: 224, patch_size: 14, hidden_act: gelu_pytorch_tanh, layer_norm_eps: 1.0e-6,
                    vision_use_head: false}
    latent_channels: 16
    max_latent_size: 16
    vae_image_max_size: 128
    vit_image_max_size: 112
    max_instruction_tokens: 64
    history_actions: interleave
    interleave_length: 4
    action_prior: constant_velocity
    action_dx_knee: 2.0
    # dx in the companded space (knee 2 m): the train split's mean; the scale makes the constant-velocity
    # residuals (std 0.71 there) 0.81 wide in normalised units, as the residuals of linear dx / 1.48 m are.
    action_mean: [2.48, 0.0126, 0.0106]
    action_std: [0.87, 0.0655, 0.0563]
    # The shipped vega-sim was trained with vega-hf 0.1's conventions (action markers on the act expert, float
    # antialiased resize, ViT input from the full frame, stripped prompt); keep them so this recipe rebuilds it.
    # Delete these four lines to train with the authors' release conventions (VegaConfig's defaults).
    action_marker_expert: act
    image_resample: torch_bicubic_antialias
    vit_input: frame
    prompt_trailing_space: false
tokenizer:
  path: outputs/vega-sim/tokenizer
vae:
  path: outputs/vega-sim/vae
# recipes/train_sim.sh saves InstructScene-Sim "default" (2000 train + 200 test scenes) here first.
data:
  source: disk
  path: outputs/vega-sim/sim
  split: train
training:
  seed: 0
  max_steps: 3500
  batch_size: 8
  gradient_accumulation_steps: 2
  log_every: 25
  checkpoint_every: 500
  keep_checkpoints: 1
  output_dir: outputs/vega-sim/run
optim:
  lr: 1.0e-3
schedule:
  name: cosine
  warmup_steps: 300
ema:
  decay: 0.998
export:
  name: vega-sim
  dir: src/vega_hf/assets/vega-sim
  model_card: model_cards/vega-sim.md
  notes: >-
    Small model trained from scratch on InstructScene-Sim for the demo; the recipe departs from the paper's
    optimiser settings (see recipes/configs/sim_vega.yaml).
  # Planning defaults stored in the pipeline folder (model_index.json "sampling"), chosen with
  # recipes/tune_sampling.py on 300 validation scenes (seeds 20,000,000+, disjoint from train and test), not
  # on the test split: 9 plans per scene and the consensus (medoid) plan, text guidance 2 instead of the
  # paper's 4 (validation: 86.6 % followed, against 83.6 % with the paper's settings; README, "Planning settings").
  sampling: {num_trajectories: 9, select: medoid, text_guidance_scale: 2.0}
