"""The Ray paths of ``vega-hf annotate`` (imported only with ``--ray-address``).

Rule-based: the split's log files, ``logs_per_shard`` at a time, are read and annotated by Ray workers; the
driver merges the shards in log order exactly as one reader would (a token already produced by an earlier
log is dropped and counted as a duplicate; ``--max-scenes`` keeps the first scenes in log order), so the JSONL
is the single-process one byte for byte. VLM: each batch of not yet annotated scenes (the batches one process
would make) goes to one of the VLM actors; :func:`vega_hf.data.vlm_annotate.annotate_scenes` appends the
records in batch order as they come back, so the file stays resumable exactly as before.
"""

from __future__ import annotations

import dataclasses

from tqdm.auto import tqdm

from vega_hf.data.navsim import NavsimReader, ScanStats
from vega_hf.distributed.ray_pool import ordered_map, shard_list


class RuleBasedWorker:
    """Reads and annotates a shard of log files with its own reader (no ``max_scenes``: the driver cuts)."""

    def __init__(self, root, data_split, scene_filter, camera_frames, max_gap_s, seed: int):
        scene_filter = dataclasses.replace(scene_filter, max_scenes=None)
        self.reader = NavsimReader(root, data_split, scene_filter, camera_frames=camera_frames, max_gap_s=max_gap_s)
        self.seed = seed

    def run(self, log_paths) -> dict:
        """-> {"records": [(token, JSON line)], "stats": ScanStats fields, "seen": tokens passing the filters}."""
        from vega_hf.commands.annotate import rule_based_record

        stats, seen, emitted, records = ScanStats(), set(), set(), []
        for path in log_paths:
            for scene in self.reader.iter_log(path, stats, seen, emitted):
                records.append((scene.token, rule_based_record(scene, self.seed).to_json() + "\n"))
        return {"records": records, "stats": dataclasses.asdict(stats), "seen": sorted(seen)}


def rule_based_lines_on_ray(reader: NavsimReader, seed: int, address: str, num_workers: int, logs_per_shard: int,
                            progress: bool = True) -> tuple[list[str], ScanStats]:
    """(JSONL lines, scan counts) of the rule-based annotation of ``reader``'s split, computed on Ray."""
    if logs_per_shard < 1:
        raise ValueError(f"--logs-per-shard: expected >= 1, got {logs_per_shard}")
    sf = reader.scene_filter
    logs = reader.log_paths()
    shards = shard_list(logs, logs_per_shard)
    args = (reader.root, reader.data_split, sf, reader.camera_frames, reader.max_gap_s, seed)
    total, lines, emitted, seen = ScanStats(), [], set(), set()
    cut = False
    bar = tqdm(total=len(logs), desc="rule-based annotation (logs)", unit="log", disable=not progress)
    for index, result in ordered_map(RuleBasedWorker, args, shards, address=address, num_workers=num_workers,
                                         actors=False):
        for name, value in result["stats"].items():
            setattr(total, name, getattr(total, name) + value)
        seen.update(result["seen"])
        for token, line in result["records"]:
            if token in emitted:  # produced by an earlier shard: what one reader would skip
                total.kept -= 1
                total.duplicate_token += 1
                continue
            emitted.add(token)
            lines.append(line)
            if sf.max_scenes is not None and len(lines) >= sf.max_scenes:
                cut = True
                break
        bar.update(len(shards[index]))
        if cut:
            break
    bar.close()
    if cut:
        total.kept = len(lines)  # the counts of the windows read past the cut stay in the other fields
    elif sf.tokens is not None:
        total.tokens_not_found = len(set(sf.tokens) - seen)
    return lines, total


def vlm_batches_on_ray(args, dtype, image_size, num_workers: int, gpus: float):
    """``run_batches`` for :func:`~vega_hf.data.vlm_annotate.annotate_scenes`: batches -> records, in order, on
    ``num_workers`` :class:`~vega_hf.data.vlm_annotate.VLMWorker` actors of ``gpus`` GPUs each."""
    from vega_hf.data.vlm_annotate import VLMWorker

    device_map = args.device_map if args.device_map is not None else ("auto" if gpus > 0 else None)
    worker_args = (args.model, dtype, device_map, args.prompts, image_size)

    def run(batches):
        for _, records in ordered_map(VLMWorker, worker_args, batches, address=args.ray_address,
                                      num_workers=num_workers, num_gpus=gpus):
            yield records

    return run
