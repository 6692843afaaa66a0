"""The NAVSIM devkit side of evaluation: :mod:`.agent` (``VegaAgent``, submissions). Its hydra config is in
``vega_hf/navsim_configs`` (``'hydra.searchpath=[pkg://vega_hf.navsim_configs]' agent=vega_agent``)."""
