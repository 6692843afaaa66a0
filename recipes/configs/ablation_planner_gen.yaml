# Paper ablation (§4.3): the action blocks run on the diffusion (gen) expert; no act expert (paper: 19.7 PDMS).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    planner_expert: gen
training:
  output_dir: outputs/ablation_planner_gen
export:
  name: ablation_planner_gen
