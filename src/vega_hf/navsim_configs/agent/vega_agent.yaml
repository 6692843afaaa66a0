# VegaAgent for the NAVSIM devkit (v1 and v2). Use with
#   run_pdm_score.py 'hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://vega_hf.navsim_configs]' \
#       agent=vega_agent \
#       agent.pipeline_path=/path/to/vega-pipeline worker=sequential ...
# Instructions by scene token need agent.annotations=FILE and agent.requires_scene=true.
_target_: vega_hf.VegaAgent  # the public name: stays valid when modules move
_convert_: all

pipeline_path: ???
annotations: null            # vega-hf JSONL annotations, the authors' release .pkl, or JSON {token: text}
instruction_source: vlm      # which instruction of an annotation record to use (vlm, rule_based, default)
requires_scene: false        # true to receive the Scene (its token) for the annotation lookup
num_trajectories: 1
device: null                 # null: cuda if available
torch_dtype: bfloat16
seed: 0
pipeline_kwargs: {}
frame_cache: 8                # frames whose VAE features are reused along a log (exact); 0: off

trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: all
  time_horizon: 4
  interval_length: 0.5
