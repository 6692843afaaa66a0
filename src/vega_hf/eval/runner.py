"""The evaluation loop: plan every example with every method, score it, and summarise.

A *method* is a planner (see :mod:`vega_hf.eval.baselines` for the protocol) plus which instruction it gets:
the example's own, or the default instruction (the baseline that shows what the instruction adds). Each
method's chosen plan per example is scored with the PDM scorer on the example's ``geometry`` (against the
route of the example's intent; "default" when the intent has no route), labelled with the rule-based
annotator and compared with the labels of the ground-truth future over the same 4 s horizon (the
instruction describes that future; its stored labels, read off 5 s, are kept as ``instr_<axis>``).
Instruction following (``match_instructed``, summarised as ``followed``) counts only the axes the example's
instruction asks for (:func:`vega_hf.eval.instruction.instructed_axes`); ``match_all`` counts every axis.

Selection among N plans: ``select="first"`` takes the planner's own choice (its ``selected_index``) or plan
0; ``select="pdm"`` takes the best of the N by the PDM scorer, which reads the scene's ground-truth
geometry, so those rows are marked ``best_of_n_<metric>`` and must be reported as best-of-N (oracle).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..data.instructions import DEFAULT_INSTRUCTION
from ..sim.geometry import SceneGeometry
from .baselines import example_poses, example_velocity
from .instruction import (AXES, followed, instructed_axes, instruction_accuracy, label_matches, open_loop_errors,
                          plan_labels, scene_diversity)
from .pdm import METRIC_COLUMNS, PDMConfig, score_plans
from .scene import ScenePrimitives, prepare_scene

SELECTIONS = ("first", "pdm")
OPEN_LOOP_COLUMNS = ("l2_1s", "l2_2s", "l2_3s", "l2_4s", "ade", "fde")
PDM_COLUMNS = METRIC_COLUMNS + ("progress",)


@dataclass
class Method:
    """One row group of the results table."""

    name: str
    plan_fn: Callable
    instructions: str = "given"  # "given" (the example's) or "default" (DEFAULT_INSTRUCTION)
    num_trajectories: int = 1
    description: str = ""

    def __post_init__(self):
        if self.instructions not in ("given", "default"):
            raise ValueError(f"instructions: expected 'given' or 'default', got {self.instructions!r}")
        if int(self.num_trajectories) < 1:
            raise ValueError(f"num_trajectories: expected >= 1, got {self.num_trajectories}")


@dataclass
class EvalConfig:
    select: str = "first"
    select_metric: str = "pdms"
    batch_size: int = 8
    pdm: PDMConfig = field(default_factory=PDMConfig)
    progress: bool = True

    def __post_init__(self):
        if self.select not in SELECTIONS:
            raise ValueError(f"select: expected one of {SELECTIONS}, got {self.select!r}")
        if self.select_metric not in METRIC_COLUMNS:
            raise ValueError(f"select_metric: expected one of {METRIC_COLUMNS}, got {self.select_metric!r}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")


@dataclass
class EvalResult:
    rows: list[dict]  # one per (method, example), the per-example CSV
    summary: dict  # method name -> aggregated metrics
    plans: dict[str, np.ndarray]  # method name -> (B, 8, 3) chosen plans


def _batches(items: Iterable, size: int):
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _normalise_output(out, b: int, n: int, name: str):
    selected = None
    if isinstance(out, tuple):
        out, selected = out
    plans = np.asarray(out, dtype=np.float64)
    if plans.ndim != 4 or plans.shape[0] != b or plans.shape[2:] != (8, 3) or plans.shape[1] < 1:
        raise ValueError(f"planner {name!r}: expected plans of shape ({b}, N, 8, 3), got {plans.shape}")
    if selected is not None:
        selected = np.asarray(selected, dtype=np.int64).reshape(-1)
        if selected.shape[0] != b or (selected < 0).any() or (selected >= plans.shape[1]).any():
            raise ValueError(f"planner {name!r}: selected_index must hold {b} indices in [0, {plans.shape[1]})")
    return plans, selected


class _SceneCache:
    """Parsed geometry per example, prepared per (token, intent) once and shared by every method."""

    def __init__(self):
        self._cache: dict[tuple, ScenePrimitives | None] = {}

    def get(self, example) -> ScenePrimitives | None:
        text = example.get("geometry") or ""
        intent = example.get("intent") or "default"
        key = (str(example.get("token", "")), intent, hash(text))
        if key not in self._cache:
            if not text:
                self._cache[key] = None
            else:
                geometry = SceneGeometry.from_json(text)
                self._cache[key] = prepare_scene(geometry, intent if intent in geometry.routes else "default")
        return self._cache[key]


def _choose(plans_i, prim, planner_choice, config: EvalConfig):
    """Pick one of N plans -> (index, selection name, PDM row or None)."""
    n = len(plans_i)
    if config.select == "pdm" and n > 1 and prim is not None:
        res = score_plans(plans_i, prim, config=config.pdm)
        idx = int(np.argmax(getattr(res, config.select_metric)))
        return idx, f"best_of_n_{config.select_metric}", res.row(idx)
    idx = int(planner_choice) if planner_choice is not None else 0
    return idx, "planner" if planner_choice is not None else "first", None


def _example_row(method: Method, ex, instruction, plan, idx, selection, pdm_row, n) -> dict:
    poses = example_poses(ex)
    velocity = example_velocity(ex)
    pred = plan_labels(plan, poses[:4], velocity)
    # The instruction's labels were read off the 5 s ground-truth future (14 poses), but a plan covers 4 s:
    # a stop that completes at +4.5 s is still "decelerate" over 4 s. Compare like with like: the target is
    # the label of the ground-truth future over the plan horizon (the expert then scores 100 % by
    # construction); the dataset's 5 s labels are kept in the row as instr_<axis>.
    stored = dict(ex.get("labels") or {})
    target = plan_labels(poses[4:12], poses[:4], velocity) if np.isfinite(poses).all() else stored
    row = {
        "method": method.name, "token": ex.get("token", ""), "scene_id": ex.get("scene_id", ""),
        "intent": ex.get("intent", ""), "instruction_source": ex.get("instruction_source", ""),
        "instruction": instruction, "num_trajectories": n, "selected_index": idx, "selection": selection,
    }
    row.update(pdm_row if pdm_row is not None else {k: math.nan for k in PDM_COLUMNS})
    for axis in AXES:
        row[f"pred_{axis}"] = pred[axis]
        row[f"target_{axis}"] = target.get(axis, "")
        row[f"instr_{axis}"] = stored.get(axis, "")
    # Judged on what the example's instruction asked, whatever instruction this method was given.
    axes = instructed_axes(ex.get("instruction_source", ""), ex.get("intent", ""))
    row["instructed_axes"] = "+".join(axes)
    if set(AXES) <= set(target):
        matches = label_matches(pred, target) | {"instructed": followed(pred, target, axes)}
    else:
        matches = {k: math.nan for k in AXES + ("all", "instructed")}
    row.update({f"match_{k}": v for k, v in matches.items()})
    errors = open_loop_errors(plan[None], poses[4:12][None])
    row.update({k: float(v[0]) for k, v in errors.items()})
    return row


def _summarise(method: Method, rows: list[dict], plans: np.ndarray, config: EvalConfig) -> dict:
    def mean(key):
        vals = np.array([r[key] for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if vals.size else math.nan

    scored = [r for r in rows if np.isfinite(r["pdms"])]
    labelled = [r for r in rows if np.isfinite(r["match_all"])]
    preds = [{a: r[f"pred_{a}"] for a in AXES} for r in labelled]
    targets = [{a: r[f"target_{a}"] for a in AXES} for r in labelled]
    selections = sorted({r["selection"] for r in rows})
    return {
        "method": method.name,
        "description": method.description,
        "instructions": method.instructions,
        "num_trajectories": method.num_trajectories,
        "selection": selections[0] if len(selections) == 1 else ",".join(selections),
        "n": len(rows),
        "n_scored": len(scored),
        "pdm": {k: mean(k) for k in PDM_COLUMNS},
        "instruction": instruction_accuracy(preds, targets, [r["intent"] for r in labelled],
                                            [tuple(a for a in r["instructed_axes"].split("+") if a) for r in labelled]),
        "open_loop": {k: mean(k) for k in OPEN_LOOP_COLUMNS},
        "diversity": scene_diversity([r["token"] for r in rows], plans,
                                     [{a: r[f"pred_{a}"] for a in AXES} for r in rows]),
    }


@dataclass
class BatchResult:
    """One batch of examples planned and scored by every method (what a worker sends back)."""

    index: int
    rows: dict[str, list[dict]]  # method name -> one row per example of the batch
    plans: dict[str, np.ndarray]  # method name -> (B, 8, 3) chosen plans


def _plain(value):
    """numpy scalars -> Python numbers, so a row reads back from JSON (a resumed run) exactly as it was made."""
    return value.item() if isinstance(value, np.generic) else value


def seek_planners(methods: Sequence[Method], batch_index: int) -> None:
    """Put each planner's call counter where a single pass over the batches would have it at ``batch_index``.

    :class:`~vega_hf.eval.baselines.PipelinePlanner` seeds call ``k`` with ``seed + k`` (its ``calls`` counter) and is
    called once per method that uses it per batch; setting the counter from the batch index makes a batch's
    noise depend on its position in the split only, not on which worker runs it or on what ran before.
    """
    uses: dict[int, int] = {}
    for m in methods:
        uses[id(m.plan_fn)] = uses.get(id(m.plan_fn), 0) + 1
    for m in methods:
        if hasattr(m.plan_fn, "calls"):
            m.plan_fn.calls = batch_index * uses[id(m.plan_fn)]


def evaluate_batch(batch: list, methods: Sequence[Method], config: EvalConfig, index: int = 0,
                   cache: _SceneCache | None = None) -> BatchResult:
    """Plan and score one batch (the ``index``-th of the split, ``config.batch_size`` examples) by every method."""
    seek_planners(methods, index)
    cache = cache if cache is not None else _SceneCache()
    prims = [cache.get(ex) for ex in batch]
    picks = []  # per method: (texts, plans (B, N, 8, 3), [(index, selection, pdm row or None)] * B)
    for method in methods:
        texts = [ex["instruction"] if method.instructions == "given" else DEFAULT_INSTRUCTION for ex in batch]
        plans, selected = _normalise_output(method.plan_fn(batch, texts, method.num_trajectories),
                                            len(batch), method.num_trajectories, method.name)
        picks.append((texts, plans, [_choose(plans[i], prims[i], None if selected is None else selected[i],
                                             config) for i in range(len(batch))]))
    rows = {m.name: [] for m in methods}
    chosen = {m.name: [] for m in methods}
    for i, ex in enumerate(batch):
        # Every method's chosen plan of this example in one scorer call (EP is normalised per plan).
        todo = [m for m, (_, _, choice) in enumerate(picks) if choice[i][2] is None]
        if todo and prims[i] is not None:
            res = score_plans(np.stack([picks[m][1][i, picks[m][2][i][0]] for m in todo]), prims[i],
                              config=config.pdm)
            scored = {m: res.row(j) for j, m in enumerate(todo)}
        else:
            scored = {}
        for m, method in enumerate(methods):
            texts, plans, choice = picks[m]
            idx, selection, pdm_row = choice[i]
            pdm_row = pdm_row if pdm_row is not None else scored.get(m)
            row = _example_row(method, ex, texts[i], plans[i, idx], idx, selection, pdm_row, plans.shape[1])
            rows[method.name].append({k: _plain(v) for k, v in row.items()})
            chosen[method.name].append(plans[i, idx])
    return BatchResult(index, rows, {k: np.stack(v) for k, v in chosen.items()})


def summarise(methods: Sequence[Method], results: Iterable[BatchResult], config: EvalConfig) -> EvalResult:
    """The :class:`EvalResult` of batch results (taken in batch order, whatever order they come in)."""
    results = sorted(results, key=lambda r: r.index)
    rows = {m.name: [row for r in results for row in r.rows[m.name]] for m in methods}
    plans = {m.name: np.concatenate([r.plans[m.name] for r in results]) if results else np.zeros((0, 8, 3))
             for m in methods}
    summary = {m.name: _summarise(m, rows[m.name], plans[m.name], config) for m in methods}
    return EvalResult([r for m in methods for r in rows[m.name]], summary, plans)


def _check_methods(methods: Sequence[Method]) -> None:
    names = [m.name for m in methods]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"methods: expected at least one method with unique names, got {names}")


def evaluate(examples: Sequence | Iterable, methods: Sequence[Method], config: EvalConfig = EvalConfig(),
             total: int | None = None) -> EvalResult:
    """Plan, score and summarise every example with every method.

    Args:
        examples: rows of the example schema (dicts; a ``datasets.Dataset`` works).
        methods: what to compare (names must be unique).
        total: number of examples for the progress bar when ``examples`` has no ``len``.
    Returns:
        :class:`EvalResult` with per-example rows, a per-method summary and the chosen plans.
    """
    _check_methods(methods)
    from tqdm.auto import tqdm

    cache = _SceneCache()
    total = total if total is not None else (len(examples) if hasattr(examples, "__len__") else None)
    bar = tqdm(total=total, desc="evaluate", unit="example", disable=not config.progress)
    results = []
    for index, batch in enumerate(_batches(examples, config.batch_size)):
        results.append(evaluate_batch(batch, methods, config, index, cache))
        bar.update(len(batch))
    bar.close()
    return summarise(methods, results, config)


# -- resumable runs -------------------------------------------------------------------------------------------
# The progress file is JSONL: a header line {"fingerprint": {...}} then one line per finished batch
# {"batch": i, "rows": {method: [row, ...]}, "plans": {method: (B, 8, 3) nested lists}}, each one atomic append
# (vega_hf.data.annotations.AnnotationWriter). JSON keeps Python floats exactly (repr round trip, NaN included),
# so a resumed run writes the same CSV as an uninterrupted one.


def batch_slices(num_examples: int, batch_size: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of every batch of a split of ``num_examples``: the unit of work, resume and sharding."""
    return [(a, min(a + batch_size, num_examples)) for a in range(0, num_examples, batch_size)]


def take(examples, start: int, stop: int) -> list:
    """Examples ``start..stop`` as a list (``datasets.Dataset.select`` decodes only those rows)."""
    if hasattr(examples, "select"):
        return list(examples.select(range(start, stop)))
    return list(examples[start:stop])


def _result_to_json(r: BatchResult) -> str:
    import json

    return json.dumps({"batch": r.index, "rows": r.rows, "plans": {k: v.tolist() for k, v in r.plans.items()}},
                      separators=(",", ":"), default=_plain)


def read_progress(path, fingerprint: dict) -> dict[int, BatchResult]:
    """Finished batches of an interrupted run at ``path`` ({} when there is none).

    Raises:
        ValueError: the file was written by a run with other settings (its fingerprint differs).
    """
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return {}
    lines = path.read_bytes().split(b"\n")[:-1]  # an unterminated last line is an interrupted append
    if not lines:
        return {}
    header = json.loads(lines[0])
    if header.get("fingerprint") != json.loads(json.dumps(fingerprint)):
        raise ValueError(f"output: {str(path)!r} holds an interrupted run with other settings "
                         f"({header.get('fingerprint')}); delete it or rerun with those settings")
    done = {}
    for raw in lines[1:]:
        d = json.loads(raw)
        done.setdefault(int(d["batch"]), BatchResult(int(d["batch"]), d["rows"], {
            k: np.asarray(v, dtype=np.float64).reshape(-1, 8, 3) for k, v in d["plans"].items()}))
    return done


def evaluate_resumable(examples, methods: Sequence[Method], config: EvalConfig, progress_path, fingerprint: dict,
                       run_batches: Callable | None = None) -> EvalResult:
    """:func:`evaluate` that appends each finished batch to ``progress_path`` and skips the batches it holds.

    Args:
        examples: a ``datasets.Dataset`` or a list of rows.
        fingerprint: the settings of the run (JSON-able); a progress file of other settings is refused.
        run_batches: ``[(index, start, stop)] -> iterable of BatchResult`` in the same order (default: here, with
            ``methods``); the Ray path runs them on workers. ``methods`` is still used for the summary.
    Returns:
        The :class:`EvalResult` of every batch, finished now or earlier, in split order.
    """
    from tqdm.auto import tqdm

    from ..data.annotations import AnnotationWriter

    _check_methods(methods)
    done = read_progress(progress_path, fingerprint)
    todo = [(i, a, b) for i, (a, b) in enumerate(batch_slices(len(examples), config.batch_size)) if i not in done]
    if run_batches is None:
        cache = _SceneCache()
        run_batches = lambda work: (evaluate_batch(take(examples, a, b), methods, config, i, cache)  # noqa: E731
                                    for i, a, b in work)
    bar = tqdm(total=len(examples), initial=len(examples) - sum(b - a for _, a, b in todo), desc="evaluate",
               unit="example", disable=not config.progress)
    import json

    with AnnotationWriter(progress_path) as writer:  # cuts a torn last line first
        if writer.path.stat().st_size == 0:
            writer.write_line(json.dumps({"fingerprint": fingerprint}, separators=(",", ":")))
        for result in run_batches(todo):
            writer.write_line(_result_to_json(result))
            writer.flush()
            done[result.index] = result
            bar.update(sum(len(v) for v in list(result.rows.values())[:1]))
    bar.close()
    return summarise(methods, done.values(), config)
