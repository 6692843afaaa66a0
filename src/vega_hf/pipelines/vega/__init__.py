"""``VegaPipeline``: instruction-conditioned planning and future-image generation (architecture.md §8).

- :mod:`.pipeline_vega`: the diffusers ``DiffusionPipeline`` (the call and its stages); :mod:`.pipeline_output`;
- :mod:`.prefix_cache`: the CFG contexts of a call, prefilled once into a KV cache;
- :mod:`.frame_cache`: per-frame VAE latents / ViT pixels reused across calls (a sliding window of frames);
- :mod:`.encoders`: one frame encoded alone with a batched call's bits (the frame cache's single-frame path);
- :mod:`.scheduling`: the sampling grid, set on the pipeline's own scheduler;
- :mod:`.guidance`: nested classifier-free guidance and the best-of-N choice;
- :mod:`.input_checks`: every argument checked before any model work, and the planning defaults;
- :mod:`.output_checks`: velocities, callback tensors and plans checked (never a non-finite plan);
- :mod:`.folder`: the saved folder format (components by public name, the loader shim, 0.1 folders).
"""
