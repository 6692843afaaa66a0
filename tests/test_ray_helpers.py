"""Ray workers for tests/test_ray_scaleout.py, in a module of their own so that a Ray worker process that
unpickles them imports nothing heavy (no torch, no transformers): an actor restarted after a kill is up in a
second. No tests here."""

import os
import signal
from pathlib import Path


def kill_once(marker: Path) -> None:
    """SIGKILL this worker process the first time (the marker file records that it happened). The marker's
    place comes from the run's own arguments: the workers' environment was fixed when the cluster started."""
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


class FakeVLMWorker:
    """A VLM worker without a model (records from the tokens; a light import, so restarts are quick): dies
    (SIGKILL) on its second batch, once; the marker sits at the path it is given."""

    def __init__(self, marker):
        self.marker, self.calls = Path(marker), 0

    def run(self, batch):
        self.calls += 1
        if self.calls == 2:
            kill_once(self.marker)
        return fake_records(batch)


def fake_records(batch):
    from vega_hf.data.annotations import AnnotationRecord

    return [AnnotationRecord(token=s.token, instructions={"vlm": f"drive {s.token[:6]}"}, log_name=s.log_name,
                             extra={"batch": [b.token for b in batch]}) for s in batch]


class SlowFirstWorker:
    """Shard i sleeps longer the smaller i is, so later shards finish first."""

    def __init__(self, total: int):
        self.total = total

    def run(self, shard: int):
        import time

        time.sleep(0.05 * (self.total - shard))  # 50 ms steps: far above the scheduling jitter of a local task
        return shard * shard


class FakeCLIVLMWorker(FakeVLMWorker):
    """:class:`FakeVLMWorker` with :class:`vega_hf.data.vlm_annotate.VLMWorker`'s arguments (what the command
    sends): no model is loaded; the kill marker sits beside the prompt file."""

    def __init__(self, model_id, dtype, device_map, prompts, image_size):
        super().__init__(Path(prompts).parent / "killed")


# What the pooled task workers of the module's commands import (torch, datasets, the eval runner, the readers).
WARM_MODULES = ("vega_hf.commands.annotate", "vega_hf.commands.annotate_ray", "vega_hf.commands.evaluate",
                "vega_hf.commands.evaluate_ray", "vega_hf.commands.instructscene", "vega_hf.data.instructscene")


def warm_worker(seconds: float) -> int:
    """Import :data:`WARM_MODULES` in this (pooled) Ray worker process, then hold it ``seconds`` so that a second
    call lands on the other process; -> this process's pid."""
    import importlib
    import time

    for name in WARM_MODULES:
        importlib.import_module(name)
    time.sleep(seconds)
    return os.getpid()
