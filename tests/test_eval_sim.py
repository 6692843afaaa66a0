"""PDM scores of the sim's experts vs constant velocity on held-out scenes (issue 5, acceptance 3), and the
tracker's error on expert plans (acceptance 2)."""

import numpy as np
import pytest

scene_mod = pytest.importorskip("vega_hf.sim.scene")

from vega_hf.eval.baselines import constant_velocity_plan  # noqa: E402
from vega_hf.eval.pdm import score_plans  # noqa: E402
from vega_hf.eval.scene import prepare_scene  # noqa: E402
from vega_hf.eval.tracking import simulate_plans  # noqa: E402

SEEDS = range(1_000_000, 1_000_024)  # held out: far from the seeds the sim tests and training use


@pytest.fixture(scope="module")
def scenes():
    """The held-out scenes, generated once for the scoring fixture and the runner test."""
    return [scene_mod.generate_scene(seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def scored(scenes):
    expert, cv, errors = [], [], []
    for scene in scenes:
        g = scene.geometry
        plans = np.stack([scene.futures[intent][:8] for intent in scene.intents])
        for intent, plan in zip(scene.intents, plans):
            expert.append(score_plans(plan, prepare_scene(g, intent)).row(0))
        # one batched tracker run per scene (the tracker treats each plan independently)
        states = simulate_plans(plans, g.ego, g.ego_parameters)
        errors.extend(np.linalg.norm(states[:, 5::5, :2] - plans[..., :2], axis=-1).max(-1))
        speed = float(np.hypot(*scene.ego_velocity))
        cv.append(score_plans(constant_velocity_plan(speed), g, "default").row(0))
    return expert, cv, np.asarray(errors)


def test_expert_pdms_at_least_95_and_constant_velocity_clearly_lower(scored):
    expert, cv, _ = scored
    expert_pdms = np.mean([r["pdms"] for r in expert])
    cv_pdms = np.mean([r["pdms"] for r in cv])
    print(f"expert PDMS {100 * expert_pdms:.1f} ({len(expert)} plans), constant velocity {100 * cv_pdms:.1f}")
    assert expert_pdms >= 0.95
    assert cv_pdms <= expert_pdms - 0.10


def test_tracker_error_on_expert_plans(scored):
    errors = scored[2]
    print(f"tracker position error on {len(errors)} expert plans: max {errors.max():.2f} m, "
          f"mean {errors.mean():.2f} m, p95 {np.percentile(errors, 95):.2f} m")
    assert np.median(errors) < 1.0 and errors.max() < 2.5


def test_runner_on_sim_examples(scenes):
    pytest.importorskip("vega_hf.sim.examples")  # the sim's dataset rows (Scene.to_examples)
    from vega_hf.eval.baselines import constant_velocity_planner, expert_planner
    from vega_hf.eval.runner import EvalConfig, Method, evaluate

    examples = [ex for scene in scenes[:6] for ex in scene.to_examples(render=False)]
    res = evaluate(examples, [Method("expert", expert_planner), Method("cv", constant_velocity_planner)],
                   EvalConfig(progress=False))
    expert, cv = res.summary["expert"], res.summary["cv"]
    assert expert["n_scored"] == len(examples) and expert["pdm"]["pdms"] >= 0.95
    assert cv["pdm"]["pdms"] < expert["pdm"]["pdms"]
    assert expert["open_loop"]["ade"] == 0.0 and expert["instruction"]["all"] > cv["instruction"]["all"]
