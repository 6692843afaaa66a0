"""The NAVSIM devkit side of evaluation: :mod:`.agent` (``VegaAgent``, ``plan_scenes``, ``write_submission``) and
:mod:`.devkit_surface` (what of the devkit the agent relies on, recorded for tests/navsim_standin). Its hydra config
is in ``vega_hf/navsim_configs``: ``'hydra.searchpath=[pkg://navsim.planning.script.config.common,``
``pkg://vega_hf.navsim_configs]' agent=vega_agent`` (the devkit's own ``common`` entry must stay on the list)."""
