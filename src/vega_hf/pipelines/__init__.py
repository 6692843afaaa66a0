"""Pipelines of vega-hf (diffusers layout): ``pipelines.vega`` plans with a ``VegaModel``."""
