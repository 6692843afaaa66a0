"""The example schema shared by every data source (InstructScene-Sim and InstructScene from NAVSIM).

Training and evaluation code read only these columns, so they never know which source they read.

One example = one (scene, instruction) pair:

| column | type | meaning |
|---|---|---|
| ``token`` | str | scene token (NAVSIM: token of the current frame, 16 hex chars; sim: derived from seed and index) |
| ``scene_id`` | str | log name (NAVSIM) or ``sim-<seed>`` (sim) |
| ``history_images`` | list of 4 images | front camera (CAM_F0) at t = -1.5, -1.0, -0.5, 0.0 s, oldest first |
| ``future_images`` | list of 8 images | front camera at t = +0.5 ... +4.0 s (index 7 is the +4 s world-model target) |
| ``poses`` | float64 (14, 3) | (x, y, heading) of frames t = -1.5 ... +5.0 s in the current ego frame; row 3 is (0, 0, 0) |
| ``instruction`` | str | the natural-language instruction |
| ``instruction_source`` | str | one of ``INSTRUCTION_SOURCES`` |
| ``labels`` | {speed, turn, lane_change}: str | closed-set labels of the future (rule-based annotator) |
| ``intent`` | str | sim: the intent the expert carried out; NAVSIM: "" |
| ``ego_status`` | {velocity (2), acceleration (2), driving_command (4)} | ego frame at t0, m/s and m/s^2; command one-hot (left, straight, right, unknown) |
| ``camera`` | {intrinsic (3, 3), sensor2ego_rotation (3, 3), sensor2ego_translation (3), image_size (2)} | CAM_F0 calibration; image_size = (width, height) of the stored images |
| ``geometry`` | str | ``SceneGeometry.to_json()`` or "" where unknown |

The plan the model learns is poses[4:12] (8 poses at 0.5 s); see :mod:`vega_hf.utils.poses` for the action deltas.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import datasets

NUM_HISTORY = 4
NUM_FUTURE_IMAGES = 8
NUM_POSES = 14  # 4 history (index 3 = t0) + 10 future
CURRENT_INDEX = 3
PLAN_SLICE = slice(4, 12)  # the 8 planned poses, t = +0.5 ... +4.0 s

INSTRUCTION_SOURCES = ("rule_based", "vlm", "default", "sim")

# Closed-set labels produced by vega_hf.data.instructions (the rule-based annotator).
SPEED_LABELS = ("accelerate", "decelerate", "stop", "keep_speed", "stay_stopped")
TURN_LABELS = ("left", "right", "straight")
LANE_CHANGE_LABELS = ("left", "right", "none")


def example_features() -> datasets.Features:
    """The ``datasets.Features`` of one example (see the module docstring)."""
    import datasets  # here, not at the top: the sim and the annotators import this module's labels only
    floats = lambda n: datasets.List(datasets.Value("float32"), length=n)  # noqa: E731
    return datasets.Features(
        {
            "token": datasets.Value("string"),
            "scene_id": datasets.Value("string"),
            "history_images": datasets.List(datasets.Image(), length=NUM_HISTORY),
            "future_images": datasets.List(datasets.Image(), length=NUM_FUTURE_IMAGES),
            "poses": datasets.Array2D(shape=(NUM_POSES, 3), dtype="float64"),
            "instruction": datasets.Value("string"),
            "instruction_source": datasets.Value("string"),
            "labels": {
                "speed": datasets.Value("string"),
                "turn": datasets.Value("string"),
                "lane_change": datasets.Value("string"),
            },
            "intent": datasets.Value("string"),
            "ego_status": {
                "velocity": floats(2),
                "acceleration": floats(2),
                "driving_command": datasets.List(datasets.Value("int8"), length=4),
            },
            "camera": {
                "intrinsic": datasets.Array2D(shape=(3, 3), dtype="float32"),
                "sensor2ego_rotation": datasets.Array2D(shape=(3, 3), dtype="float32"),
                "sensor2ego_translation": floats(3),
                "image_size": datasets.List(datasets.Value("int32"), length=2),
            },
            "geometry": datasets.Value("string"),
        }
    )
