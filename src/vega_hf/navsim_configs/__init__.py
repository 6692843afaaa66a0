"""Hydra configs for the NAVSIM devkit: use ``agent=vega_agent`` with
``'hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://vega_hf.navsim_configs]'`` (the search path
replaces the devkit's own list, so keep its ``common`` entry). See :mod:`vega_hf.eval.navsim.agent`."""
