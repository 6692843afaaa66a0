"""The options of the commands that scale out on Ray (``--ray-address``, ``--num-workers``, ``--gpus-per-worker``).

Nothing here imports Ray: :func:`gpus_per_worker` connects (and so imports it) only when asked and only with
``--ray-address`` given.
"""

from __future__ import annotations

import argparse


def add_ray_arguments(p: argparse.ArgumentParser, gpus: bool = False) -> None:
    """``--ray-address`` / ``--num-workers`` (and ``--gpus-per-worker``), shared by the scale-out commands."""
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="run on Ray: 'auto' (this node's cluster), host:port, ray://host:port or 'local' "
                        "(a one-node cluster started here); default: one process, no Ray")
    p.add_argument("--num-workers", type=int, default=None, metavar="N",
                   help="Ray workers (actors) with --ray-address (default 1)")
    if gpus:
        p.add_argument("--gpus-per-worker", type=float, default=None, metavar="G",
                       help="GPUs each Ray worker reserves (default: 1 when the cluster has GPUs, else 0)")


def ray_workers(args) -> int:
    """The worker count of ``--num-workers`` (1 by default); refused without ``--ray-address``."""
    n = getattr(args, "num_workers", None)
    for name, value in (("--num-workers", n), ("--gpus-per-worker", getattr(args, "gpus_per_worker", None))):
        if value is not None and getattr(args, "ray_address", None) is None:
            raise ValueError(f"{name}: only with --ray-address (without it everything runs in this process)")
    if n is None:
        return 1
    if n < 1:
        raise ValueError(f"--num-workers: expected >= 1, got {n}")
    return n


def gpus_per_worker(args) -> float:
    """``--gpus-per-worker``, or 1 when the connected Ray cluster has GPUs and 0 when it has none."""
    if getattr(args, "gpus_per_worker", None) is not None:
        if args.gpus_per_worker < 0:
            raise ValueError(f"--gpus-per-worker: expected >= 0, got {args.gpus_per_worker}")
        return float(args.gpus_per_worker)
    from vega_hf.distributed.ray_pool import connect

    return 1.0 if connect(args.ray_address).cluster_resources().get("GPU", 0) > 0 else 0.0
