# The no-world-model ablation of the embedded model: the same recipe and budget as sim_vega.yaml, without
# the future-image loss (world_model: none). Reported next to it in model_cards/vega-sim.md.
base: sim_vega.yaml
model:
  config:
    world_model: none
training:
  output_dir: outputs/vega-sim/run_no_world_model
export:
  name: vega-sim-no-world-model
  dir: outputs/vega-sim/no_world_model_pipeline
  model_card: null
