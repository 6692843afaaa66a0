"""Fine-tuning (``accelerate launch recipes/finetune.py``, full or LoRA), architecture.md §7.

- :mod:`.config`: the YAML recipe schema (``TrainConfig``) and overrides;
- :mod:`.data`: dataset rows -> packed training sequences (frame windows, latents, exact-resume sampler);
- :mod:`.loop`: the training loop (accelerate);
- :mod:`.components`: model, tokenizer, VAE, optimiser and schedule built from a config;
- :mod:`.ema`, :mod:`.lora`, :mod:`.checkpointing`: the weight EMA, LoRA adapters, resume state;
- :mod:`.export`: the EMA weights as a ``VegaPipeline`` folder; :mod:`.cards`: its model card;
- :mod:`.assets`: the tokenizer and VAE the embedded sim model trains for itself.
"""
