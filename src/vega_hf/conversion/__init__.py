"""Conversion of released checkpoints (BAGEL-7B-MoT, the authors' Vega, FLUX VAE) to vega-hf folders."""
