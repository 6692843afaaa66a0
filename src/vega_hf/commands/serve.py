"""``vega-hf serve``: the Gradio web demo on the embedded model, or on any pipeline folder.

    vega-hf serve                                  # http://127.0.0.1:7860, the embedded vega-sim model
    vega-hf serve --pipeline DIR --host 0.0.0.0 --port 8080

Two tabs: plan one scene (sim by seed, or four uploaded frames + past poses) under an instruction, and compare
several instructions on one scene. Needs gradio (``pip install 'vega-hf[serve]'``); ``app.py`` at the
repository root runs the same app on a Hugging Face Space.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pipeline", default=None, help="VegaPipeline folder (default: the embedded vega-sim)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    parser.add_argument("--port", type=int, default=7860, help="port (default 7860)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--share", action="store_true", help="also open a public gradio.live link (needs network)")


def main(args) -> int:
    if not 0 < args.port < 65536:
        raise ValueError(f"--port: expected 1 ... 65535, got {args.port}")
    try:
        import gradio  # noqa: F401
    except ImportError:
        raise ValueError("vega-hf serve needs gradio: pip install 'vega-hf[serve]'") from None
    from ..serve.app import build_app, launch

    demo = build_app(args.pipeline, args.device)
    print(f"vega-hf serve: http://{args.host}:{args.port} (Ctrl-C stops)")
    launch(demo, args.host, args.port, share=args.share)
    return 0
