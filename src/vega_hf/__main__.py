"""``python -m vega_hf``: the same as the ``vega-hf`` command."""

import sys

from vega_hf.cli import main

sys.exit(main())
