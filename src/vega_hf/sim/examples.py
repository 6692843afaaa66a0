"""Dataset rows from a scene, in the schema of :func:`vega_hf.data.schema.example_features`.

One row per feasible intent: the intent's expert future (poses, 8 future frames rendered along it with the
other traffic moving), labels from the rule-based annotator, and an instruction whose source is drawn
from ``SimConfig.instruction_mix``:

- ``"rule_based"``: the annotator's labels rendered by :func:`vega_hf.data.instructions.render_instruction`;
- ``"sim"``: an intent-specific phrase (e.g. "Overtake the slow car ahead."), chosen by how the expert
  carried the intent out (stop at the line / behind the lead / on request).

With probability ``SimConfig.p_default_example`` the scene adds one more row: the default instruction
(architecture.md section 5) with the default future (source ``"default"``, intent = the default intent).
Rows are deterministic given the scene's seed (or an explicit ``rng``).
"""

from __future__ import annotations

import json

import numpy as np

from vega_hf.data.instructions import DEFAULT_INSTRUCTION, render_instruction
from vega_hf.sim import config as C

SIM_PHRASES = {
    C.KEEP_LANE: ("Keep driving in your lane.", "Stay in your lane and follow the road.", "Just drive on carefully."),
    C.ACCELERATE: ("Speed up a bit.", "Go a little faster.", "Pick up the pace."),
    C.DECELERATE: ("Slow down a little.", "Take it slower.", "Reduce your speed, but keep moving."),
    C.STOP: ("Stop the car.", "Bring the car to a stop here.", "Pull up and stop."),
    C.TURN_LEFT: ("Turn left at the intersection.", "Take the next left.", "Make a left turn at the junction."),
    C.TURN_RIGHT: ("Turn right at the intersection.", "Take the next right.", "Make a right turn at the junction."),
    C.GO_STRAIGHT: ("Go straight through the intersection.", "Cross the intersection straight ahead.",
                    "Keep straight at the junction."),
    C.CHANGE_LANE_LEFT: ("Change into the left lane.", "Move one lane to the left.",
                         "Switch to the lane on your left."),
    C.CHANGE_LANE_RIGHT: ("Change into the right lane.", "Move one lane to the right.",
                          "Switch to the lane on your right."),
    C.FOLLOW_LEAD: ("Follow the car ahead.", "Stay behind the vehicle in front.", "Keep following the lead car."),
    C.OVERTAKE: ("Overtake the slow car ahead.", "Pass the vehicle in front on the left.", "Get past the car ahead."),
}
STOP_PHRASES = {
    "stop_line": ("Stop at the stop line.", "Come to a stop at the line ahead.", "Halt at the stop line."),
    "behind_lead": ("Stop behind the car in front.", "Pull up behind the vehicle ahead.",
                    "Come to a stop behind the car ahead."),
    "stay": ("Stay where you are.", "Keep waiting here.", "Don't move off yet."),
}


def sim_phrase(intent: str, note: str, rng: np.random.Generator) -> str:
    options = STOP_PHRASES.get(note, SIM_PHRASES[intent]) if intent == C.STOP else SIM_PHRASES[intent]
    return options[int(rng.integers(len(options)))]


def scene_examples(scene, rng=None, render: bool = True, include_default: bool | None = None) -> list[dict]:
    """Rows of one scene (see the module docstring). ``render=False`` leaves the image lists empty (for
    geometry-only uses; such rows do not satisfy the schema's fixed list lengths)."""
    cfg = scene.config
    if rng is None:
        rng = np.random.default_rng(np.random.SeedSequence([scene.seed, 0xE4A]))
    elif isinstance(rng, (int, np.integer)):
        rng = np.random.default_rng(int(rng))
    sources = sorted(cfg.instruction_mix)
    weights = np.array([cfg.instruction_mix[k] for k in sources], dtype=np.float64)
    weights /= weights.sum()
    if include_default is None:
        include_default = bool(rng.random() < cfg.p_default_example)
    history = scene.render_history() if render else []
    # The geometry JSON is the same for every row but its token: serialise once, then put each row's token in.
    placeholder = "@@TOKEN@@@@@@@@@"
    geometry = scene.geometry.to_dict()
    geometry["token"] = placeholder
    geometry_json = json.dumps(geometry, separators=(",", ":"))
    rows = [(intent, str(rng.choice(sources, p=weights))) for intent in scene.intents]
    if include_default:
        rows.append((scene.default_intent, "default"))
    out = []
    for index, (intent, source) in enumerate(rows):
        labels = scene.labels(intent)
        if source == "rule_based":
            text = render_instruction(labels, rng)
        elif source == "sim":
            text = sim_phrase(intent, scene.notes[intent], rng)
        else:
            text = DEFAULT_INSTRUCTION
        token = scene.token[:12] + f"{index:04x}"
        out.append({
            "token": token,
            "scene_id": f"sim-{scene.seed}",
            "history_images": history,
            "future_images": scene.render_future(intent) if render else [],
            "poses": scene.poses(intent).astype(np.float64),
            "instruction": text,
            "instruction_source": source,
            "labels": labels.as_dict(),
            "intent": intent,
            "ego_status": {
                "velocity": [float(v) for v in scene.ego_velocity],
                "acceleration": [float(v) for v in scene.ego_acceleration],
                "driving_command": list(scene.driving_commands[intent]),
            },
            "camera": scene.camera.as_dict(),
            "geometry": geometry_json.replace(f'"token":"{placeholder}"', f'"token":"{token}"', 1),
        })
    return out
