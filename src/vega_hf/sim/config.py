"""``SimConfig`` (everything tunable about InstructScene-Sim) and the intent names.

Units: metres, seconds, radians unless a name says ``_deg``. Image sizes are (width, height) in pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

# -- intents: what an instruction can ask for. Each feasible intent of a scene has one expert future. ------
KEEP_LANE = "keep_lane"  # cruise: careful driving in the lane along the default route (the default future)
ACCELERATE = "accelerate"
DECELERATE = "decelerate"
STOP = "stop"  # at a stop line, behind a vehicle, or on request
TURN_LEFT = "turn_left"
TURN_RIGHT = "turn_right"
GO_STRAIGHT = "go_straight"  # through an intersection
CHANGE_LANE_LEFT = "change_lane_left"
CHANGE_LANE_RIGHT = "change_lane_right"
FOLLOW_LEAD = "follow_lead"
OVERTAKE = "overtake"
INTENTS = (KEEP_LANE, ACCELERATE, DECELERATE, STOP, TURN_LEFT, TURN_RIGHT, GO_STRAIGHT,
           CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, FOLLOW_LEAD, OVERTAKE)

# The labels of vega_hf.data.instructions that an intent's expert future must produce. Only the axes an
# intent determines are listed (a left turn may speed up or slow down). keep_lane is the careful default
# driver, so it only promises to stay in its lane; follow_lead cannot be told apart from keep_lane by poses.
INTENT_LABELS: dict[str, dict[str, tuple[str, ...]]] = {
    KEEP_LANE: {"lane_change": ("none",)},
    ACCELERATE: {"speed": ("accelerate",), "lane_change": ("none",)},
    DECELERATE: {"speed": ("decelerate",), "lane_change": ("none",)},
    STOP: {"speed": ("stop", "stay_stopped"), "lane_change": ("none",)},
    TURN_LEFT: {"turn": ("left",)},
    TURN_RIGHT: {"turn": ("right",)},
    GO_STRAIGHT: {"turn": ("straight",), "lane_change": ("none",)},
    CHANGE_LANE_LEFT: {"lane_change": ("left",)},
    CHANGE_LANE_RIGHT: {"lane_change": ("right",)},
    FOLLOW_LEAD: {"lane_change": ("none",)},
    OVERTAKE: {"lane_change": ("left",), "speed": ("accelerate",)},
}


def labels_agree(intent: str, labels: dict) -> bool:
    """True when ``labels`` ({speed, turn, lane_change}) satisfy every axis that ``intent`` determines."""
    if intent not in INTENT_LABELS:
        raise ValueError(f"intent must be one of {INTENTS}, got {intent!r}")
    return all(labels[axis] in allowed for axis, allowed in INTENT_LABELS[intent].items())


# Instruction sources an example may use (vega_hf.data.schema.INSTRUCTION_SOURCES): "rule_based" renders the
# annotator's labels, "sim" an intent-specific phrase; "default" examples pair the default instruction with
# the default (keep_lane) future.
DEFAULT_INSTRUCTION_MIX = {"rule_based": 0.6, "sim": 0.4}


@dataclass
class SimConfig:
    """Knobs of the world, the camera and the example mixture."""

    # camera (CAM_F0-like pinhole, 16:9)
    image_width: int = 256
    image_height: int = 144
    fov_deg: float = 64.0  # horizontal field of view (nuPlan CAM_F0: about 64 degrees)
    camera_position: tuple[float, float, float] = (1.7, 0.0, 1.55)  # in the ego frame (rear axle, z up)
    camera_pitch_deg: float = 3.0  # positive = looking down
    near_plane: float = 0.3  # m
    draw_distance: float = 160.0  # m; objects farther than this are not drawn
    # world
    p_intersection: float = 0.45  # 4-way intersection scenes
    p_t_junction: float = 0.2  # T-junction scenes; the rest are road sections
    lane_width_range: tuple[float, float] = (3.3, 3.8)
    max_lanes: int = 3  # per direction
    p_parking: float = 0.5  # a parking strip along a road side
    max_attempts: int = 30  # rejection sampling of a consistent scene
    # examples
    instruction_mix: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_INSTRUCTION_MIX))
    p_default_example: float = 0.5  # chance that a scene also yields a (default instruction, default future) example
    intents: tuple[str, ...] = INTENTS  # intents to plan; others are never offered

    def __post_init__(self):
        if self.image_width < 8 or self.image_height < 8:
            raise ValueError(f"image_width/image_height must be >= 8, got {self.image_width}x{self.image_height}")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"fov_deg must be in [10, 150], got {self.fov_deg}")
        if self.near_plane <= 0:
            raise ValueError(f"near_plane must be > 0, got {self.near_plane}")
        if not (0 <= self.p_intersection and 0 <= self.p_t_junction and self.p_intersection + self.p_t_junction <= 1):
            raise ValueError("p_intersection and p_t_junction must be >= 0 and sum to <= 1")
        lo, hi = self.lane_width_range
        if not 2.8 <= lo <= hi <= 4.5:
            raise ValueError(f"lane_width_range must satisfy 2.8 <= lo <= hi <= 4.5, got {self.lane_width_range}")
        if not 1 <= self.max_lanes <= 3:
            raise ValueError(f"max_lanes must be 1, 2 or 3, got {self.max_lanes}")
        unknown = [k for k in self.instruction_mix if k not in ("rule_based", "sim")]
        if unknown or not self.instruction_mix or min(self.instruction_mix.values()) < 0 or sum(
                self.instruction_mix.values()) <= 0:
            raise ValueError("instruction_mix must map 'rule_based' / 'sim' to non-negative weights with a "
                             f"positive sum, got {self.instruction_mix}")
        if not 0 <= self.p_default_example <= 1:
            raise ValueError(f"p_default_example must be in [0, 1], got {self.p_default_example}")
        bad = [i for i in self.intents if i not in INTENTS]
        if bad or KEEP_LANE not in self.intents:
            raise ValueError(f"intents must be a subset of {INTENTS} containing {KEEP_LANE!r}, got {self.intents}")
        self.camera_position = tuple(float(v) for v in self.camera_position)
        self.lane_width_range = (float(lo), float(hi))
        self.intents = tuple(self.intents)

    def to_dict(self) -> dict:
        return asdict(self)
