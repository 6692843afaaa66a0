# Base recipe of the ablation study on InstructScene-Sim (recipes/ablations.py; issue 20): the embedded model's
# recipe (sim_vega.yaml: width 128, 4 layers, interleaved past actions, constant-velocity action prior, companded
# dx) with the authors' release conventions instead of vega-hf 0.1's (the four lines sim_vega.yaml says to delete
# for that), and the paper's planning settings in the exported folders (export.sampling is replaced by {} on the
# command line: a base YAML's mapping cannot be emptied by a child). recipes/ablations.py sets, per run: the
# arm's model.config switches, training.seed, training.max_steps (--budget-steps, the same for every arm), the
# warm-up (300/3500 of the budget, as sim_vega.yaml's), logging / checkpoint intervals and the folders.
base: sim_vega.yaml
model:
  config:
    action_marker_expert: und
    image_resample: pil_bicubic
    vit_input: vae_image
    prompt_trailing_space: true
training:
  output_dir: outputs/ablations/train/unnamed
export:
  name: vega-sim ablation
  model_card: null
  notes: one run of the ablation study (recipes/ablations.py); not for use.
