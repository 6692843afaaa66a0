# Paper ablation (§4.3): interleaved image-action history of length 2 (frames 2-3 with the 2 -> 3 action;
# paper Fig. 5 loss curves).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    history_actions: interleave
    interleave_length: 2
training:
  output_dir: outputs/ablation_interleave_2
export:
  name: ablation_interleave_2
