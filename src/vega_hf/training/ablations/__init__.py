"""The ablation study on InstructScene-Sim (issue 20): the arms, the run plan, and running / resuming / gathering it.

- :mod:`.plan`: the arms (one row of a paper table each), :class:`Run`, :func:`plan_runs`, the comparisons and
  the dry-run listing;
- :mod:`.data`: the dataset, tokenizer and VAE (or the synthetic smoke data), the training fraction, the test
  examples;
- :mod:`.runs`: training (or resuming) and evaluating one run;
- :mod:`.study`: :class:`StudySettings`, the shards, the study driver :func:`run_study`;
- :mod:`.results`: :func:`gather`: the per-run rows, the paired-bootstrap comparisons, the CSVs;
- :mod:`.report`: ``ablations.md`` and the loss-curve PNGs.

This package re-exports the names the recipe (``recipes/ablations.py``) and the tests import.
"""

from .plan import ARMS, COMPARISONS, describe, plan_runs
from .results import _read_log, gather  # noqa: F401  (private, but tests/test_ablations.py reads logs with it)
from .study import StudySettings, run_study, shard_runs

__all__ = ["ARMS", "COMPARISONS", "StudySettings", "describe", "gather", "plan_runs", "run_study", "shard_runs"]
