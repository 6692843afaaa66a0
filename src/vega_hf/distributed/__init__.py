"""Scale-out on Ray: shards of work as Ray actors, results streamed back in input order.

:func:`~vega_hf.distributed.ray_pool.ordered_map` is the one primitive every ``--ray-address`` command uses
(``vega-hf annotate vlm`` / ``rule-based``, ``vega-hf evaluate``, ``vega-hf instructscene build``): a pool of
actors, each building its worker once (one model per actor), runs shards; the driver receives shard ``i``'s
result only after shards ``0..i-1`` and alone writes the output, so the file is the same whatever the number of
workers, and a shard retried after a worker died is written once. Ray is imported only inside these
functions: a command without ``--ray-address`` never loads it.
"""

from .ray_pool import connect, ordered_map, shard_list

__all__ = ["connect", "ordered_map", "shard_list"]
