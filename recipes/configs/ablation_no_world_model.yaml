# Paper ablation (§4.3): no future-frame prediction (action loss only; paper: 51.8 PDMS).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    world_model: none
training:
  output_dir: outputs/ablation_no_world_model
export:
  name: ablation_no_world_model
