"""The web demo (``vega-hf serve``, ``app.py`` on a Space): :mod:`.core` (inputs, checks, pictures; no gradio),
:mod:`.planner` (the loaded pipeline, scores and readings), :mod:`.app` (the Gradio page). Gradio is imported
only by :func:`vega_hf.serve.app.build_app` (``pip install 'vega-hf[serve]'``)."""
