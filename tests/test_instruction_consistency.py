"""The sim expert follows its own instruction (issue 20): a row's instruction and stored labels describe what its
expert future shows over the plan horizon (+0.5 ... +4.0 s, the 8 poses a plan covers and the metric labels).

"The expert follows its own instruction" for one row means:

- the annotator's labels of the expert's 4 s future (:func:`vega_hf.eval.instruction.plan_labels`, what the
  instruction-following metric computes for a plan) equal the row's stored ``labels``, from which a
  rule-based instruction is rendered;
- those labels satisfy the row's intent (:func:`vega_hf.sim.config.labels_agree`), which a sim phrase states;
- a side ("left" / "right") named in the text is the side the labels show (turn or lane change), and a
  rule-based text names the side whenever the labels show one.

Rows are built without rendering (``render=False``): labels and text do not depend on the images.
"""

from __future__ import annotations

import functools
import re
from unittest import mock

import numpy as np
import pytest

from vega_hf.eval.instruction import plan_labels
from vega_hf.sim import SceneGeometry, generate_scene, labels_agree
from vega_hf.sim.dataset import TEST_SEED_START

FAST_SCENES = 60  # ~3-4 s on 2 cores; the slow run covers 400
SLOW_SCENES = 400


def _sides(text: str) -> set[str]:
    return set(re.findall(r"\b(left|right)\b", text.lower()))


def row_problems(row) -> list[str]:
    """Why a row's expert future does not follow the row's own instruction (empty: it does)."""
    poses = np.asarray(row["poses"], dtype=np.float64)
    shown = plan_labels(poses[4:12], poses[:4], row["ego_status"]["velocity"])
    problems = []
    if shown != row["labels"]:
        problems.append(f"stored labels {row['labels']} != the 4 s future's {shown}")
    if not labels_agree(row["intent"], shown):
        problems.append(f"the 4 s future {shown} does not do the intent {row['intent']}")
    if row["instruction_source"] != "default":
        label_sides = {shown["turn"], shown["lane_change"]} & {"left", "right"}
        text_sides = _sides(row["instruction"])
        if not text_sides <= label_sides or (row["instruction_source"] == "rule_based" and text_sides != label_sides):
            problems.append(f"text {row['instruction']!r} names {sorted(text_sides)}, the future shows "
                            f"{sorted(label_sides)}")
    return problems


@functools.lru_cache(maxsize=None)
def scene_rows(seed: int) -> tuple:
    """The dataset rows of test scene ``seed``, built once per process (scene 10000000 is also the first of the
    60-scene sample). Their ``geometry`` JSON is left empty: nothing here reads it, and serialising the scene's
    map for every scene was ~10 % of the test's time; the rows are otherwise the dataset's."""
    scene = generate_scene(seed)
    with mock.patch.object(SceneGeometry, "to_dict", lambda self: {}):
        return tuple(scene.to_examples(render=False))


def _consistency(seeds):
    rows = [r for seed in seeds for r in scene_rows(seed)]
    bad = [(r["scene_id"], r["intent"], r["instruction_source"], r["instruction"], p)
           for r in rows for p in [row_problems(r)] if p]
    return 1.0 - len(bad) / len(rows), len(rows), bad


def test_scene_10000000_follows_its_instructions():
    """The issue's example: keep_lane said "Make a right turn and slow down." while its 4 s future ran straight
    (and the 5 s labeller read the start of the turn at 4 s as a left lane change)."""
    rows = scene_rows(TEST_SEED_START)
    problems = [(r["intent"], r["instruction"], row_problems(r)) for r in rows if row_problems(r)]
    assert len(rows) >= 3 and not problems, problems
    keep = next(r for r in rows if r["intent"] == "keep_lane")
    assert keep["labels"]["lane_change"] == "none" and not _sides(keep["instruction"]), keep["instruction"]


def test_expert_follows_its_own_instruction():
    """>= 99 % of test rows. Measured 100 % (251 rows of the first 60 test scenes; 496 rows of 120; 789 rows of
    the 200 scenes of the default test split). Before issue 20 (labels and instructions read off 5 s, intents
    judged at +5 s) the same definition gave 94.5 % on these 60 scenes (256 rows), 89.5 % on 120, 87.8 % on the
    200 (817 rows, the issue's figure) and 87.1 % on 400."""
    rate, n, bad = _consistency(range(TEST_SEED_START, TEST_SEED_START + FAST_SCENES))
    assert n >= 3 * FAST_SCENES
    assert rate >= 0.99, (rate, n, bad[:10])


@pytest.mark.slow
def test_expert_follows_its_own_instruction_400_scenes():
    """The same bound over 400 test scenes (measured 100 %, 1572 rows); the 60-scene test covers it."""
    rate, n, bad = _consistency(range(TEST_SEED_START, TEST_SEED_START + SLOW_SCENES))
    assert rate >= 0.99, (rate, n, bad[:10])
