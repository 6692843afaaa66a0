"""Evaluation: PDM score (PDMS / EPDMS), instruction-following and open-loop metrics, the evaluate runner.

Public API:

- :func:`score_plans` ``(plans (P, 8, 3), geometry, intent="default", config=PDMConfig(), previous_states=None,
  human_plan=None) -> PDMResult`` — every NAVSIM v1.1 / v2 sub-metric and the totals per plan, with the
  devkit's behaviour of each version by default (:mod:`~vega_hf.eval.pdm` lists the options and the
  remaining deviations); :func:`best_of_n`; :func:`prepare_scene` to reuse one scene for many calls.
- :mod:`~vega_hf.eval.keyframes`: ``tracks_from_keyframes`` (the devkit's 2 Hz -> 10 Hz object
  interpolation) and ``traffic_light_from_keyframes``, to score NAVSIM-style annotations.
- :mod:`~vega_hf.eval.tracking`: ``interpolate_plan``, ``simulate_plans`` (LQR + kinematic bicycle).
- :mod:`~vega_hf.eval.instruction`: ``plan_labels``, ``instruction_accuracy``, ``open_loop_errors``,
  ``plan_diversity``, ``scene_diversity``.
- :mod:`~vega_hf.eval.runner`: ``evaluate(examples, methods, EvalConfig) -> EvalResult``; planners in
  :mod:`~vega_hf.eval.baselines`; tables in :mod:`~vega_hf.eval.tables`; ``vega-hf evaluate`` in
  :mod:`~vega_hf.commands.evaluate`.
"""

from .keyframes import KeyframeObject, traffic_light_from_keyframes, tracks_from_keyframes
from .pdm import ALL_COLUMNS, METRIC_COLUMNS, PDMConfig, PDMResult, best_of_n, score_plans
from .scene import ScenePrimitives, prepare_scene
from .tracking import interpolate_plan, simulate_plans

__all__ = [
    "ALL_COLUMNS", "METRIC_COLUMNS", "KeyframeObject", "PDMConfig", "PDMResult", "ScenePrimitives", "best_of_n",
    "interpolate_plan", "prepare_scene", "score_plans", "simulate_plans", "traffic_light_from_keyframes",
    "tracks_from_keyframes",
]
