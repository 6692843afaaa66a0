"""The Vega model (architecture.md §2-§7): what the network is and what it reads.

- :mod:`.configuration_vega`: ``VegaConfig`` / ``VegaExpertConfig`` (experts, presets, ablation switches);
- :mod:`.modeling_vega`: ``VegaModel``, a pure function of a packed sequence (training loss, KV-cached chunks);
- :mod:`.attention`: the Mixture-of-Transformers decoder layer (per-expert weights, one joint attention);
- :mod:`.embeddings`: timestep MLPs, sin-cos position tables, the ViT connector;
- :mod:`.kv_cache`: ``VegaKVCache``, the cached prefix of an inference call;
- :mod:`.packing`: ``Block`` / ``PackedSequence`` / ``pack``: masks, RoPE ids and expert routing of a sequence;
- :mod:`.sequence`: the sequence plan: history, prompt, action and image blocks of a sample or CFG context;
- :mod:`.action_space`: plans (poses) <-> normalised per-step deltas;
- :mod:`.image_processing`: resizing, VAE encode / decode, patches;
- :mod:`.tokenization`: the prompt, its token ids and an offline BPE tokenizer for small models.
"""
