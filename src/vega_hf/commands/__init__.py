"""The ``vega-hf`` command line: :mod:`.cli` dispatches; one module per sub-command (demo, plan, sim,
evaluate, annotate, convert), each with ``add_arguments(parser)`` and ``main(args)``, imported only when its
command runs."""
