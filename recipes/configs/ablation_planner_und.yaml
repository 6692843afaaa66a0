# Paper ablation (§4.3): the action blocks run on the VLM (und) expert; no act expert (paper: 77.6 PDMS).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    planner_expert: und
training:
  output_dir: outputs/ablation_planner_und
export:
  name: ablation_planner_und
