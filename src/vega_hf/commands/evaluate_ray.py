"""The Ray path of ``vega-hf evaluate`` (imported only with ``--ray-address``).

Each Ray actor loads the pipeline once (on its GPU when it has one) and builds the same methods as the driver
(without a pipeline, the baselines run as Ray tasks on pooled processes);
the driver sends it batches (their split index and rows) and appends the :class:`~vega_hf.eval.runner.BatchResult`
it gets back, in batch order, to the run's progress file.
"""

from __future__ import annotations

import argparse

from ..distributed.ray_pool import ordered_map
from ..eval.runner import _SceneCache, evaluate_batch, take


class EvalWorker:
    """The methods of one evaluate run, built on a worker (``settings``: the command's arguments as a dict)."""

    def __init__(self, settings: dict):
        from .cli import library_progress_bars, pipeline_loading_bar
        from .evaluate import _eval_config, _load_pipeline, build_methods

        args = argparse.Namespace(**settings)
        verbose = bool(getattr(args, "verbose", False))
        library_progress_bars(verbose)  # a worker on another node has not inherited the driver's environment
        if args.pipeline:
            pipeline_loading_bar(verbose)
        pipe = _load_pipeline(args.pipeline, args.device, args.dtype) if args.pipeline else None
        if pipe is not None:
            pipe.set_progress_bar_config(disable=True)  # its bars would interleave in the driver's log
        self.methods = build_methods(args, pipe)
        self.config = _eval_config(args)
        self.config.progress = False
        self.output = str(args.output)
        self.cache = _SceneCache()

    def run(self, shard):
        index, batch = shard
        return evaluate_batch(batch, self.methods, self.config, index, self.cache)


def batches_on_ray(args, examples, num_workers: int, gpus: float, worker_cls=None):
    """``run_batches`` for :func:`~vega_hf.eval.runner.evaluate_resumable` on ``num_workers`` actors
    (of ``worker_cls``, default :class:`EvalWorker`)."""
    worker_cls = worker_cls or EvalWorker
    settings = {k: v for k, v in vars(args).items() if not callable(v)}

    def run(work):
        shards = ((i, take(examples, a, b)) for i, a, b in work)
        for _, result in ordered_map(worker_cls, (settings,), shards, address=args.ray_address,
                                     num_workers=num_workers, num_gpus=gpus, actors=bool(args.pipeline)):
            yield result

    return run
