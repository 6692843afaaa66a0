"""Hydra configs for the NAVSIM devkit: add ``'hydra.searchpath=[pkg://vega_hf.navsim_configs]'`` and use
``agent=vega_agent`` (see :mod:`vega_hf.eval.navsim.agent`)."""
