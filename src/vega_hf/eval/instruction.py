"""Instruction following and open-loop metrics.

Instruction following: the plan is labelled with the shared rule-based annotator
(:func:`vega_hf.data.instructions.classify_trajectory`) and the labels (speed, turn, lane change) are compared
with a target. The annotator reads a 2 Hz trajectory with the 4 history poses first; a plan covers 4 s
(8 poses), so the runner (:mod:`vega_hf.eval.runner`) labels the ground-truth future over the same 4 s as the
target. On InstructScene-Sim (data version >= 1.1.0) a row's stored labels and its instruction are read off
that same 4 s future, so the target is what the instruction states and ``followed`` means "does what was
asked" (the expert scores 100 %); NAVSIM rows' labels are read off their 5 s logs and stay in the row.

Two accuracies come out of the same labels:

- ``followed`` (instruction following): agreement on the axes the instruction asks for
  (:func:`instructed_axes`), over the examples whose instruction asks for something. A rule-based sentence
  states all three ("Turn left and slow down."); a sim phrase states what its intent determines ("Keep
  driving in your lane." says nothing of speed); the default instruction asks for nothing, so those
  examples are not counted. The method's own instruction does not matter: a planner given the default
  instruction is still judged on what the example's instruction asked.
- ``all``: agreement on every axis for every example (how often the plan ends up where the expert did,
  including choices no instruction made, such as how fast the default driver goes).

Diversity: how much plans made for different instructions on the same scene differ (mean pairwise ADE)
and how many distinct label sets they reach.

Open loop: L2 between plan and ground truth at 1, 2, 3, 4 s (the displacement at that instant, indices
1, 3, 5, 7 of the 8 poses at 0.5 s), ADE (mean over the 8 poses) and FDE (at 4 s).
"""

from __future__ import annotations

from collections import defaultdict
from itertools import combinations

import numpy as np

from ..data.instructions import classify_trajectory

AXES = ("speed", "turn", "lane_change")
L2_TIMES = {"l2_1s": 1, "l2_2s": 3, "l2_3s": 5, "l2_4s": 7}


def instructed_axes(instruction_source: str, intent: str = "") -> tuple[str, ...]:
    """The axes an example's instruction asks for (see the module docstring).

    Args:
        instruction_source: one of ``vega_hf.data.schema.INSTRUCTION_SOURCES``.
        intent: the sim intent of a "sim" example (its axes come from ``sim.config.INTENT_LABELS``).
    Returns:
        A subset of :data:`AXES` in that order: all of them for "rule_based", "vlm" and unknown sources
        (free text cannot be parsed, so nothing is excused), none for "default".
    """
    if instruction_source == "default":
        return ()
    if instruction_source == "sim":
        from ..sim.config import INTENT_LABELS

        if intent in INTENT_LABELS:
            return tuple(a for a in AXES if a in INTENT_LABELS[intent])
    return AXES


def plan_labels(plan, history=None, velocity=None) -> dict[str, str]:
    """Labels of one plan: {speed, turn, lane_change}.

    Args:
        plan: (8, 3) poses at t = 0.5 ... 4.0 s in the ego frame.
        history: (4, 3) poses at t = -1.5 ... 0 s (row 3 = (0, 0, 0)); zeros when unknown.
        velocity: (vx, vy) at t0, m/s (used for the current speed when given).
    """
    plan = np.asarray(plan, dtype=np.float64)
    if plan.shape != (8, 3):
        raise ValueError(f"plan: expected (8, 3) poses, got shape {plan.shape}")
    hist = np.zeros((4, 3)) if history is None else np.asarray(history, dtype=np.float64)
    if hist.shape != (4, 3):
        raise ValueError(f"history: expected (4, 3) poses, got shape {hist.shape}")
    return classify_trajectory(np.concatenate([hist, plan]), velocity=velocity, current_index=3).as_dict()


def label_matches(pred: dict, target: dict) -> dict[str, float]:
    """Per-axis agreement (1.0 / 0.0) and ``all`` (every axis agrees)."""
    out = {axis: float(pred[axis] == target[axis]) for axis in AXES}
    out["all"] = float(all(out[a] == 1.0 for a in AXES))
    return out


def followed(pred: dict, target: dict, axes) -> float:
    """1.0 when ``pred`` agrees with ``target`` on every axis in ``axes``; NaN when ``axes`` is empty."""
    return float(all(pred[a] == target[a] for a in axes)) if len(axes) else float("nan")


def _mean(values) -> float:
    vals = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    return float(vals.mean()) if vals.size else float("nan")


def instruction_accuracy(preds, targets, intents=None, instructed=None) -> dict:
    """Accuracy of predicted labels against target labels, per axis, overall and per intent.

    Args:
        preds, targets: sequences of {speed, turn, lane_change} dicts.
        intents: optional sequence of intent names (sim) to group by.
        instructed: optional sequence of axis tuples (:func:`instructed_axes`) per example; default: all axes.
    Returns:
        {"followed": accuracy on the instructed axes over the n_followed examples that have any,
        "n_followed": int, "speed", "turn", "lane_change", "all": float (every axis, every example),
        "per_intent": {intent: {"followed", "all": float, "n": int}}}
    """
    if len(preds) != len(targets):
        raise ValueError(f"preds and targets: expected equal lengths, got {len(preds)} and {len(targets)}")
    instructed = [AXES] * len(preds) if instructed is None else list(instructed)
    if len(instructed) != len(preds):
        raise ValueError(f"instructed: expected {len(preds)} axis tuples, got {len(instructed)}")
    if not preds:
        return {axis: float("nan") for axis in ("followed",) + AXES + ("all",)} | {"n_followed": 0, "per_intent": {}}
    matches = [label_matches(p, t) | {"followed": followed(p, t, ax)} for p, t, ax in zip(preds, targets, instructed)]
    out = {"followed": _mean(m["followed"] for m in matches),
           "n_followed": int(sum(np.isfinite(m["followed"]) for m in matches))}
    out |= {k: float(np.mean([m[k] for m in matches])) for k in AXES + ("all",)}
    groups = defaultdict(list)
    for m, intent in zip(matches, intents if intents is not None else [""] * len(matches)):
        groups[intent or "(none)"].append(m)
    out["per_intent"] = {k: {"followed": _mean(m["followed"] for m in v), "all": float(np.mean([m["all"] for m in v])),
                             "n": len(v)} for k, v in sorted(groups.items())}
    return out


def open_loop_errors(pred, target) -> dict[str, np.ndarray]:
    """L2 at 1/2/3/4 s, ADE and FDE (metres) per plan.

    Args:
        pred, target: (B, 8, 3) or (8, 3) poses at 0.5 s.
    Returns:
        dict of (B,) arrays: l2_1s, l2_2s, l2_3s, l2_4s, ade, fde.
    """
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if pred.shape != target.shape or pred.shape[-2:] != (8, 3):
        raise ValueError(f"pred and target: expected equal (B, 8, 3) shapes, got {pred.shape} and {target.shape}")
    d = np.linalg.norm(pred[..., :2] - target[..., :2], axis=-1).reshape(-1, 8)
    out = {name: d[:, i] for name, i in L2_TIMES.items()}
    out["ade"] = d.mean(-1)
    out["fde"] = d[:, -1]
    return out


def plan_diversity(plans_by_instruction) -> dict[str, float]:
    """How much plans for different instructions on one scene differ.

    Args:
        plans_by_instruction: (K, 8, 3) one plan per instruction, K >= 2.
    Returns:
        {"pairwise_ade": mean over pairs of the mean pose distance (m), "pairwise_fde": same at 4 s}
    """
    plans = np.asarray(plans_by_instruction, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[1:] != (8, 3) or len(plans) < 2:
        raise ValueError(f"plans_by_instruction: expected (K >= 2, 8, 3), got shape {plans.shape}")
    pairs = list(combinations(range(len(plans)), 2))
    d = np.stack([np.linalg.norm(plans[i, :, :2] - plans[j, :, :2], axis=-1) for i, j in pairs])
    return {"pairwise_ade": float(d.mean()), "pairwise_fde": float(d[:, -1].mean())}


def scene_diversity(tokens, plans, labels) -> dict[str, float]:
    """Diversity over a split: group examples by scene token and average over scenes with >= 2 instructions.

    Args:
        tokens: (B,) scene tokens; plans: (B, 8, 3) selected plans; labels: (B,) predicted label dicts.
    Returns:
        {"scenes": n, "pairwise_ade", "pairwise_fde", "distinct_label_fraction": mean of
        (#distinct predicted label sets / #instructions) per scene}
    """
    groups = defaultdict(list)
    for i, tok in enumerate(tokens):
        groups[tok].append(i)
    ade, fde, distinct = [], [], []
    for idx in groups.values():
        if len(idx) < 2:
            continue
        d = plan_diversity(np.asarray(plans)[idx])
        ade.append(d["pairwise_ade"])
        fde.append(d["pairwise_fde"])
        distinct.append(len({tuple(labels[i][a] for a in AXES) for i in idx}) / len(idx))
    if not ade:
        return {"scenes": 0, "pairwise_ade": float("nan"), "pairwise_fde": float("nan"),
                "distinct_label_fraction": float("nan")}
    return {"scenes": len(ade), "pairwise_ade": float(np.mean(ade)), "pairwise_fde": float(np.mean(fde)),
            "distinct_label_fraction": float(np.mean(distinct))}
