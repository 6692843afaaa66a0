"""vega-hf: a Hugging Face-native implementation of Vega (vision-language-world-action driving model)."""

__version__ = "0.1.0"
