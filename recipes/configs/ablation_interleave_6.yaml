# Paper ablation (§4.3): interleaved image-action history of length 6: frames 0-5 (4 history + 2 future
# frames) with 5 past actions, the plan = poses 6-13. The schema stores images up to frame 11 (+4 s), so the
# world-model target (the plan end, frame 13) falls back to frame 11, the latest stored image (+3 s after
# the window's last frame).
# Same run as vega_7b_navsim.yaml except for the switch below. The paper trains its ablations "shorter"
# without saying how long; training.max_steps is the base's, override it to match your budget.
base: vega_7b_navsim.yaml
model:
  config:
    history_actions: interleave
    interleave_length: 6
training:
  output_dir: outputs/ablation_interleave_6
export:
  name: ablation_interleave_6
