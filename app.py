"""Hugging Face Space entry point: the ``vega-hf serve`` demo on the embedded vega-sim model.

A Space runs ``python app.py``; its requirements.txt needs ``vega-hf[serve]`` (this repository) and torch.
Locally: ``python app.py`` (or ``vega-hf serve``) serves on http://127.0.0.1:7860.
"""

import os

from vega_hf.serve.app import build_app, launch

if __name__ == "__main__":
    on_space = bool(os.environ.get("SPACE_ID"))  # Spaces set SPACE_ID and route to 0.0.0.0:7860
    launch(build_app(os.environ.get("VEGA_HF_PIPELINE")), host="0.0.0.0" if on_space else "127.0.0.1", port=7860)
