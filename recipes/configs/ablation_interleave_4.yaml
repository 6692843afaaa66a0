# Paper ablation (§4.3): interleaved image-action history of length 4 (the 4 history frames with the 3 past
# actions).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    history_actions: interleave
    interleave_length: 4
training:
  output_dir: outputs/ablation_interleave_4
export:
  name: ablation_interleave_4
