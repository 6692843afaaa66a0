# Paper ablation (§4.3): the world model predicts the next frame (+0.5 s) instead of the plan end (paper: 77.9
# PDMS).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    world_model: next_frame
training:
  output_dir: outputs/ablation_next_frame
export:
  name: ablation_next_frame
