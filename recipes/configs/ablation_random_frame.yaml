# Paper ablation (§4.3): the world model predicts a random one of the 8 future frames, named in the prompt
# (paper: 77.3 PDMS).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    world_model: random_frame
training:
  output_dir: outputs/ablation_random_frame
export:
  name: ablation_random_frame
