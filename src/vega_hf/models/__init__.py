"""Models of vega-hf: ``models.vega`` is the Vega Mixture-of-Transformers (transformers layout)."""
