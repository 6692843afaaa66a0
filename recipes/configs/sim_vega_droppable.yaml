# The embedded model since InstructScene-Sim 1.1.0 (src/vega_hf/assets/vega-sim): sim_vega.yaml's small
# Vega, trained with the authors' release conventions and the past ego actions as a droppable condition, so
# that `VegaPipeline(...)(frames, instruction)` plans from frames and instruction alone and, given the past
# poses, guides on them (action_guidance_scale, the release's cfg_act_scale).
#   bash recipes/train_sim.sh            (tokenizer -> VAE -> this recipe -> export -> evaluate)
# Departures from sim_vega.yaml, and why:
# - release conventions (action markers through und, PIL bicubic resize, ViT input from the VAE-sized image,
#   the inference prompt's trailing space): VegaConfig's defaults, as the ablation study trains;
# - past_actions_droppable with action_dropout_prob 0.1 (the release's act_cond_dropout_prob): every
#   past-action block is dropped together for one sample in ten, so the model learns both contexts;
# - action_prior: mean instead of constant_velocity: an offset from the last past delta cannot be decoded
#   when no past delta is given. dx stays companded (knee 2 m); mean and std are the 1.1.0 train split's
#   (7,899 examples, 8 steps each, in the companded space; measured by the session that trained it);
# - rare intents oversampled (data.oversample below).
base: sim_vega.yaml
model:
  config:
    action_marker_expert: und
    image_resample: pil_bicubic
    vit_input: vae_image
    prompt_trailing_space: true
    past_actions_droppable: true
    action_dropout_prob: 0.1
    action_prior: mean
    action_mean: [2.4946, -0.0016, -0.0024]
    action_std: [1.2721, 0.0637, 0.0492]
# Rare intents repeated per epoch (train split 1.1.0: 210 left turns, 358 right turns, 259 / 232 left / right
# lane changes, 726 stay-stopped, 487 stop of 7,899 rows); the previous model followed only 47 % of the left turns
# and 50 % of the lane changes asked.
data:
  oversample: {"turn:left": 3, "turn:right": 2, "lane_change:left": 3, "lane_change:right": 3, stay_stopped: 2,
               stop: 2}
training:
  output_dir: outputs/vega-sim/run_droppable
