"""An ordered, fault-tolerant map of shards over a pool of Ray actors.

Conventions:

- A *worker* is an object built on the actor from ``worker_factory(*worker_args)`` once (it may load a model)
  with a method ``run(shard) -> result``. Factories and shards travel by pickle (cloudpickle for the factory),
  so both must be importable / picklable on every node; the package must be installed on every node.
- Results come back in shard order: :func:`ordered_map` yields ``(index, result)`` for ``index = 0, 1, ...``
  as soon as every earlier shard is done, holding at most ``window`` shards submitted ahead of the next one to
  yield, so memory stays bounded whatever the input size.
- A worker process that dies (killed, out of memory, a node lost) is restarted by Ray (``max_restarts``) and
  its in-flight shards are retried (``max_task_retries``); the driver keeps one result per index, so a retried
  shard is never written twice. A shard that fails more often than that, or raises, stops the map with an
  error naming the shard; everything yielded before it has been written, so the command resumes from there.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator, Sequence

logger = logging.getLogger(__name__)

DEFAULT_MAX_RETRIES = 3


def shard_list(items: Sequence, size: int) -> list[list]:
    """``items`` cut into consecutive shards of ``size`` (the last may be shorter); order is kept."""
    if size < 1:
        raise ValueError(f"shard size must be >= 1, got {size}")
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


def connect(address: str | None):
    """Attach to a Ray cluster (or reuse the one this process already joined) and return the ``ray`` module.

    ``address``: ``"auto"`` (the cluster this node belongs to, e.g. started by ``ray start`` / ``ray up``),
    ``"ray://host:10001"`` (Ray Client), ``"host:6379"`` (a head node) or ``"local"`` (start a one-node
    cluster in this process, on 127.0.0.1, without the dashboard).
    """
    if not address or not isinstance(address, str):
        raise ValueError(f"--ray-address: expected 'auto', 'local', host:port or ray://host:port, got {address!r}")
    try:
        import ray
    except ImportError:
        raise ValueError("--ray-address needs Ray: pip install 'vega-hf[ray]'") from None
    if not ray.is_initialized():
        if address == "local":
            ray.init(include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=True)
        else:
            ray.init(address=address, log_to_driver=True)
    return ray


class _ShardActor:
    """Ray actor body: builds the worker once, then runs shards (see the module docstring)."""

    def __init__(self, worker_factory: Callable, worker_args: tuple):
        self.worker = worker_factory(*worker_args)

    def run(self, index: int, shard):
        return index, self.worker.run(shard)

    def pid(self) -> int:
        return os.getpid()


# Task mode: the worker of the current map, built once per Ray worker process (processes outlive tasks).
_TASK_WORKERS: dict[str, object] = {}


def _run_task(run_id: str, worker_factory: Callable, worker_args: tuple, index: int, shard):
    if run_id not in _TASK_WORKERS:
        _TASK_WORKERS.clear()  # a worker of an earlier map (its model, its data) is not needed any more
        _TASK_WORKERS[run_id] = worker_factory(*worker_args)
    return index, _TASK_WORKERS[run_id].run(shard)


def ordered_map(worker_factory: Callable, worker_args: tuple, shards: Iterable, *, address: str,
                num_workers: int, num_cpus: float = 1, num_gpus: float = 0, resources: dict | None = None,
                max_retries: int = DEFAULT_MAX_RETRIES, window: int | None = None,
                actors: bool = True) -> Iterator[tuple[int, object]]:
    """Run ``worker.run(shard)`` for every shard on ``num_workers`` workers; yield ``(index, result)`` in order.

    Args:
        worker_factory: class or function building a worker (``worker_factory(*worker_args)``).
        shards: any iterable, consumed lazily (only ``window`` shards ahead of the next result are pulled).
        address: see :func:`connect`.
        num_workers: actors (each one worker, e.g. one model per GPU), or tasks in flight.
        num_cpus, num_gpus, resources: what each actor / task reserves (``num_gpus=1``: one GPU per actor, Ray
            sets ``CUDA_VISIBLE_DEVICES`` for it; ``num_gpus=2`` for a model sharded over two GPUs).
        max_retries: restarts of a dead actor and retries of its in-flight shard (tasks: retries).
        window: shards submitted beyond the next to yield (default: ``2 * num_workers`` for actors, one
            running and one queued each; ``num_workers`` for tasks).
        actors: True: ``num_workers`` actors, each building its worker once (models on GPUs). False: Ray
            tasks, each process building the worker on its first shard and keeping it (CPU work: the pooled
            processes are reused, so nothing is imported or built twice on one process).
    Raises:
        ValueError: bad ``num_workers`` / ``address``.
        RuntimeError: a shard failed (its exception or the worker's death after ``max_retries`` retries).
    """
    if not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"--num-workers: expected a whole number >= 1, got {num_workers!r}")
    ray = connect(address)
    window = (2 if actors else 1) * num_workers if window is None else max(1, int(window))
    options = {"num_cpus": num_cpus, "num_gpus": num_gpus, "resources": resources or None}
    if actors:
        actor_cls = ray.remote(_ShardActor).options(**options, max_restarts=max_retries, max_task_retries=max_retries)
        pool = [actor_cls.remote(worker_factory, tuple(worker_args)) for _ in range(num_workers)]
        submit = lambda i, shard: pool[i % num_workers].run.remote(i, shard)  # noqa: E731
    else:
        import uuid

        task = ray.remote(_run_task).options(**options, max_retries=max_retries, retry_exceptions=False)
        run_id, pool = uuid.uuid4().hex, []
        submit = lambda i, shard: task.remote(run_id, worker_factory, tuple(worker_args), i, shard)  # noqa: E731
    pending: dict = {}  # object ref -> shard index
    done: dict[int, object] = {}
    next_out, next_in = 0, 0
    source = iter(shards)
    exhausted = False
    try:
        while True:
            # Keep the window full; shard i goes to actor i % num_workers, so each actor's queue is in order.
            while not exhausted and next_in < next_out + window:
                try:
                    shard = next(source)
                except StopIteration:
                    exhausted = True
                    break
                ref = submit(next_in, shard)
                pending[ref] = next_in
                next_in += 1
            while next_out in done:
                yield next_out, done.pop(next_out)
                next_out += 1
            if not pending:
                if exhausted and next_out == next_in:
                    return
                continue
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                index = pending.pop(ref)
                try:
                    got_index, result = ray.get(ref)
                except Exception as exc:  # RayTaskError, ActorDiedError after the retries
                    raise RuntimeError(f"shard {index} failed on its Ray worker: {exc}") from exc
                done.setdefault(got_index, result)  # one result per shard, whatever was retried
    finally:
        for ref in pending:  # an early stop (--max-scenes reached, an error): drop the work still queued
            try:
                ray.cancel(ref)
            except Exception:  # pragma: no cover - already finished or gone
                pass
        for actor in pool:
            try:
                ray.kill(actor)
            except Exception:  # pragma: no cover - an actor already gone
                pass
