"""``VegaPipeline``: instruction-conditioned planning and future-image generation (architecture.md §8).

- :mod:`.pipeline_vega`: the diffusers ``DiffusionPipeline`` (call, save / load);
- :mod:`.prefix_cache`: the CFG contexts of a call, prefilled once into a KV cache;
- :mod:`.guidance`: nested classifier-free guidance and the consensus plan choice;
- :mod:`.input_checks`: every argument checked before any model work, and the planning defaults.
"""
