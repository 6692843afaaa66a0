"""``python -m vega_hf``: the same as the ``vega-hf`` command."""

import sys

from vega_hf.commands.cli import main

sys.exit(main())
