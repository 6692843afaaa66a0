"""``VegaAgent``: a NAVSIM devkit agent that plans with a ``VegaPipeline`` (navsim.md §4).

The devkit is optional: without it this module still imports, ``HAVE_NAVSIM`` is False and ``VegaAgent``
raises an ImportError that says what to install. With it, ``VegaAgent`` subclasses the devkit's
``AbstractAgent`` and works with both constructors (navsim v1.1 ``(requires_scene)``, navsim main / 2.x
``(trajectory_sampling, requires_scene)``); tools/navsim_devkit_check runs it inside both devkits.

What the agent does per scene: takes the 4 CAM_F0 history frames (current last) from the ``AgentInput``,
picks the instruction (from an annotation file by scene token, which NAVSIM only hands over with
``requires_scene=True``, or by ``token=`` in an offline loop such as :func:`plan_scenes`; otherwise, or for tokens
without one, the default instruction), runs the pipeline and returns the chosen plan as a ``Trajectory`` of 8
poses at 0.5 s. ``compute_trajectory`` is overridden (the devkit's default would build features and call
``.numpy()`` on a CPU tensor). The scene is only read for its token, never for its future.

Run it with the devkit (the yaml ships in ``vega_hf/navsim_configs/agent/vega_agent.yaml``). ``hydra.searchpath``
replaces the devkit's own list, so it must keep the devkit's ``common`` configs::

    python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_pdm_score.py \\
        'hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://vega_hf.navsim_configs]' \\
        agent=vega_agent agent.pipeline_path=/path/to/vega-pipeline \\
        agent.annotations=/path/to/navtest_instructions.jsonl agent.requires_scene=true \\
        train_test_split=navtest worker=sequential experiment_name=vega_navtest

``worker=sequential`` keeps one pipeline on one GPU (a multi-process worker would load one per process).

Submissions: the devkit's ``run_create_submission_pickle.py`` refuses ``requires_scene=True`` agents, so every
scene gets the default instruction there. To submit with instructions, plan in your own loop with
:func:`plan_scenes` (tokens, no ``Scene``: building one needs the nuPlan maps) and call :func:`write_submission`,
which writes the v1.1 layout (``predictions``) or the navsim main layout (``first_stage_predictions`` /
``second_stage_predictions``), by default the one of the installed devkit.
"""

from __future__ import annotations

import inspect
import logging
import pickle
from pathlib import Path

import numpy as np

from ...data.instructions import DEFAULT_INSTRUCTION
from ...utils.io import atomic_open

logger = logging.getLogger(__name__)

try:  # the devkit, or tests/navsim_standin (a clearly named stand-in) in the tests
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig, Trajectory

    try:
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    except ImportError:  # pragma: no cover - the devkit always ships nuplan
        TrajectorySampling = None
    HAVE_NAVSIM = True
except ImportError:
    AbstractAgent, SensorConfig, Trajectory, TrajectorySampling = object, None, None, None
    HAVE_NAVSIM = False

NUM_HISTORY = 4
NUM_POSES, INTERVAL_S = 8, 0.5  # the plan grid of every Vega model: 8 poses 0.5 s apart (4 s)
SUBMISSION_KEYS = {"v1": ("predictions",), "v2": ("first_stage_predictions", "second_stage_predictions")}
NAVSIM_MISSING = ("the NAVSIM devkit is not installed: install navsim (github.com/autonomousvision/navsim) "
                  "and nuplan-devkit to use VegaAgent / write_submission")


def load_instructions(path, source: str = "vlm") -> dict[str, str]:
    """Token -> instruction text from a vega-hf JSONL annotation file (or release ``.pkl``) or a JSON mapping.

    For annotation records the ``source`` instruction is used, falling back to ``rule_based`` and then to
    any instruction the record has.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"annotations: expected an existing file, got {str(path)!r}")
    if path.suffix == ".json":
        import json

        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
            raise ValueError(f"annotations: {str(path)!r} must map token -> instruction string")
        return {str(k): v for k, v in data.items()}
    from ...data.annotations import read_annotations

    out = {}
    for token, rec in read_annotations(path).items():
        texts = rec.instructions
        text = texts.get(source) or texts.get("rule_based") or next(iter(texts.values()), None)
        if text:
            out[token] = text
    return out


def devkit_api_version() -> int:
    """2 for a devkit whose ``AbstractAgent`` takes ``trajectory_sampling`` (navsim main / 2.x), else 1 (v1.1)."""
    if not HAVE_NAVSIM:
        raise ImportError(NAVSIM_MISSING)
    return 2 if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters else 1


def _check_sampling(sampling) -> None:
    """Refuse a sampling other than Vega's plan grid now: the devkit's ``Trajectory`` asserts that the number of
    poses matches it, which would otherwise fail every scene, one by one, at scoring time."""
    if sampling is None:
        return
    num, dt = getattr(sampling, "num_poses", None), getattr(sampling, "interval_length", None)
    if num != NUM_POSES or dt is None or abs(float(dt) - INTERVAL_S) > 1e-9:
        raise ValueError(f"trajectory_sampling: Vega plans {NUM_POSES} poses {INTERVAL_S} s apart (time_horizon=4, "
                         f"interval_length=0.5), got num_poses={num}, interval_length={dt}")


def scene_tokens(scene) -> list[str]:
    """Tokens under which a scene's instruction may be annotated, best first.

    A scene's own ``initial_token``; for a navsim main synthetic (second-stage) scene, whose token no annotation
    file knows, also ``corresponding_original_initial_token``: the original scene of the same log and time.
    """
    meta = getattr(scene, "scene_metadata", None)
    names = ("initial_token", "corresponding_original_initial_token")
    return [t for t in (getattr(meta, n, None) for n in names) if t]


def _history_deltas(agent_input) -> np.ndarray:
    """(3, 3) action deltas between the 4 history poses (relative to the current frame), oldest first."""
    from ...utils.poses import past_actions_from_poses

    return past_actions_from_poses([s.ego_pose for s in agent_input.ego_statuses[-NUM_HISTORY:]])


class VegaAgent(AbstractAgent):
    """NAVSIM agent around a ``VegaPipeline`` (see the module docstring).

    Args:
        pipeline_path: folder written by ``VegaPipeline.save_pretrained``.
        trajectory_sampling: the devkit's ``TrajectorySampling`` (v2 constructor; optional on v1).
        requires_scene: ask the devkit for the ``Scene`` (needed to look up instructions by token).
        annotations: JSONL / ``.pkl`` annotation file or JSON {token: text}; None -> default instruction.
        instruction_source: which instruction of an annotation record to use ("vlm", "rule_based", ...).
        num_trajectories: plans sampled per scene (default: the pipeline's setting); the pipeline's ``select``
            picks one (plan 0 without one).
        device, torch_dtype: where and in which dtype the pipeline runs.
        seed: generator seed (the same scene gets the same plan).
        pipeline_kwargs: passed to every pipeline call (e.g. guidance scales, num_inference_steps).
        pipeline: an already built pipeline (tests, notebooks); skips loading ``pipeline_path``.
        frame_cache: frames whose VAE latents / ViT pixels the pipeline keeps (``enable_frame_cache``): the devkit
            plans a log's scenes in order and consecutive scenes share 3 of 4 history frames; exact (plans are
            bit-identical), 0 turns it off. Applied in :meth:`initialize` to a pipeline that has no cache yet.
    """

    def __init__(self, pipeline_path: str | None = None, trajectory_sampling=None, requires_scene: bool = False,
                 annotations: str | None = None, instruction_source: str = "vlm", num_trajectories: int | None = None,
                 device: str | None = None, torch_dtype: str = "bfloat16", seed: int = 0,
                 pipeline_kwargs: dict | None = None, pipeline=None, frame_cache: int = 8):
        if not HAVE_NAVSIM:
            raise ImportError(NAVSIM_MISSING)
        if pipeline_path is None and pipeline is None:
            raise ValueError("pipeline_path: expected a VegaPipeline folder (or pass pipeline=)")
        if num_trajectories is not None and int(num_trajectories) < 1:
            raise ValueError(f"num_trajectories: expected >= 1, got {num_trajectories}")
        if trajectory_sampling is None and TrajectorySampling is not None:
            trajectory_sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        _check_sampling(trajectory_sampling)
        if devkit_api_version() == 2:  # navsim main
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=requires_scene)
        else:  # navsim v1.1
            super().__init__(requires_scene=requires_scene)
        self._sampling = trajectory_sampling
        self.pipeline_path = pipeline_path
        self.annotations_path = annotations
        self.instruction_source = instruction_source
        self.num_trajectories = None if num_trajectories is None else int(num_trajectories)
        self.device_name = device
        self.torch_dtype = torch_dtype
        self.seed = int(seed)
        self.pipeline_kwargs = dict(pipeline_kwargs or {})
        self._pipe = pipeline
        self.frame_cache = int(frame_cache)
        self._instructions: dict[str, str] | None = None
        if annotations is not None and not requires_scene:
            logger.warning("VegaAgent: annotations are looked up by scene token, which the devkit only passes with "
                           "requires_scene=True; without it only token= (plan_scenes) finds them, every scene the "
                           "devkit plans gets the default instruction")

    # -- devkit interface ----------------------------------------------------------------------------------
    def name(self) -> str:
        return "vega_agent"

    def get_sensor_config(self):
        """CAM_F0 at the 4 history frames, nothing else."""
        return SensorConfig(cam_f0=list(range(NUM_HISTORY)), cam_l0=False, cam_l1=False, cam_l2=False,
                            cam_r0=False, cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=False)

    def get_sensor_modalities(self) -> list[str]:  # NAVSIM 1.0 asked for this instead of a SensorConfig
        return ["camera"]

    def initialize(self) -> None:
        """Load the pipeline (once per worker) and the instruction annotations."""
        if self._pipe is None:
            import torch

            from ...pipelines.vega.pipeline_vega import VegaPipeline

            device = self.device_name or ("cuda" if torch.cuda.is_available() else "cpu")
            dtype = getattr(torch, self.torch_dtype)
            self._pipe = VegaPipeline.from_pretrained(self.pipeline_path, dtype=dtype).to(device)
            self._pipe.set_progress_bar_config(disable=True)  # one bar per scene would flood the devkit's log
        if self.frame_cache > 0 and hasattr(self._pipe, "enable_frame_cache") and self._pipe.frame_cache is None:
            self._pipe.enable_frame_cache(max_frames=self.frame_cache)  # a log's scenes come in order
        self._load_instructions()

    def _load_instructions(self) -> dict[str, str]:
        if self._instructions is None:
            self._instructions = ({} if self.annotations_path is None
                                  else load_instructions(self.annotations_path, self.instruction_source))
        return self._instructions

    def instruction_for(self, scene=None, token: str | None = None) -> str:
        """The annotation of ``token``, else of the scene's tokens (:func:`scene_tokens`), else the default."""
        instructions = self._load_instructions()
        tokens = ([token] if token else []) + (scene_tokens(scene) if scene is not None else [])
        for t in tokens:
            if t in instructions:
                logger.debug("VegaAgent: scene %s -> instruction of %s", tokens[0], t)
                return instructions[t]
        logger.debug("VegaAgent: scene %s -> the default instruction", tokens[0] if tokens else None)
        return DEFAULT_INSTRUCTION

    def compute_trajectory(self, agent_input, scene=None, token: str | None = None):
        """Plan one scene on the pipeline's device -> ``Trajectory`` of 8 poses (x, y, heading) at 0.5 s.

        The devkit calls ``(agent_input)`` or, with ``requires_scene``, ``(agent_input, scene)``; an offline loop
        may pass the scene's ``token`` instead of a ``Scene`` for the instruction lookup.
        """
        if self._pipe is None:
            self.initialize()
        from PIL import Image

        cams = agent_input.cameras[-NUM_HISTORY:]
        if len(cams) != NUM_HISTORY or any(c.cam_f0 is None or c.cam_f0.image is None for c in cams):
            raise ValueError(f"agent_input: expected CAM_F0 images for {NUM_HISTORY} history frames")
        frames = [Image.fromarray(np.asarray(c.cam_f0.image, dtype=np.uint8)) for c in cams]
        kwargs = dict(self.pipeline_kwargs)
        config = getattr(getattr(self._pipe, "model", None), "config", None)
        if getattr(config, "history_actions", None) == "interleave" and "past_actions" not in kwargs:
            kwargs["past_actions"] = _history_deltas(agent_input)[None]
        import torch

        generator = torch.Generator("cpu").manual_seed(self.seed)
        out = self._pipe(images=[frames], instruction=[self.instruction_for(scene, token)],
                         num_trajectories=self.num_trajectories, generator=generator, **kwargs)
        traj = out.trajectories
        traj = traj.detach().float().cpu().numpy() if hasattr(traj, "detach") else np.asarray(traj)
        traj = np.asarray(traj, dtype=np.float64)
        traj = traj[:, None] if traj.ndim == 3 else traj
        selected = getattr(out, "selected_index", None)
        idx = 0 if selected is None else int(np.asarray(selected).reshape(-1)[0])
        poses = traj[0, idx]
        if self._sampling is not None and "trajectory_sampling" in inspect.signature(Trajectory).parameters:
            return Trajectory(poses, self._sampling)
        return Trajectory(poses)


def plan_scenes(agent: VegaAgent, scene_loader, tokens=None) -> dict:
    """Plan scenes of a devkit ``SceneLoader`` (v1.1 or main) -> {token: Trajectory}, instructions looked up by token.

    The offline way to a submission with instructions: no ``Scene`` is built (that needs the nuPlan maps) and
    ``requires_scene`` need not be set. ``tokens``: default every token of the loader; on navsim main pass
    ``scene_loader.tokens_stage_one`` and ``scene_loader.reactive_tokens_stage_two`` for the two stages. A failing
    scene raises (the devkit's own loop would log it and leave the token out of the submission).
    """
    tokens = list(scene_loader.tokens if tokens is None else tokens)
    return {t: agent.compute_trajectory(scene_loader.get_agent_input_from_token(t), token=t) for t in tokens}


def _checked_predictions(predictions: dict, name: str, allow_empty: bool = False) -> dict:
    """token -> devkit ``Trajectory`` from Trajectories or finite (8, 3) poses."""
    if not isinstance(predictions, dict) or not (predictions or allow_empty):
        raise ValueError(f"{name}: expected a non-empty dict token -> Trajectory or (8, 3) poses")
    out = {}
    for token, traj in predictions.items():
        poses = np.asarray(traj.poses if hasattr(traj, "poses") else traj, dtype=np.float64)
        if poses.shape != (NUM_POSES, 3) or not np.isfinite(poses).all():
            raise ValueError(f"{name}[{token!r}]: expected finite ({NUM_POSES}, 3) poses, got shape {poses.shape}")
        out[str(token)] = traj if hasattr(traj, "poses") else Trajectory(poses)
    return out


def write_submission(predictions: dict, path, team_name: str, authors, email: str, institution: str,
                     country: str, *, second_stage: dict | None = None, submission_format: str | None = None) -> Path:
    """Write a NAVSIM ``submission.pkl`` as the devkit's ``run_create_submission_pickle.py`` does.

    Args:
        predictions: token -> ``Trajectory`` or (8, 3) poses in the ego frame (navsim main: the first stage).
        path: output file (written through :func:`vega_hf.utils.io.atomic_open`).
        team_name, authors (str or list), email, institution, country: the submission header.
        second_stage: navsim main only: token -> plan for the second-stage (synthetic) scenes; default none.
        submission_format: "v1" (navsim v1.1: ``predictions``) or "v2" (navsim main: ``first_stage_predictions``
            and ``second_stage_predictions``); default the installed devkit's.
    Returns:
        the path. Structure: ``{"team_name", "authors", "email", "institution", "country / region", <keys>}``,
        each prediction key holding one dict token -> Trajectory inside a list (one seed), as the devkit's
        ``run_pdm_score_from_submission.py`` of that version reads it.
    """
    if not HAVE_NAVSIM:
        raise ImportError(NAVSIM_MISSING)
    if submission_format is None:
        submission_format = "v2" if devkit_api_version() == 2 else "v1"
    if submission_format not in SUBMISSION_KEYS:
        raise ValueError(f"submission_format: expected one of {sorted(SUBMISSION_KEYS)}, got {submission_format!r}")
    if submission_format == "v1" and second_stage is not None:
        raise ValueError("second_stage: the v1 submission (navsim v1.1) has one stage only")
    stages = [_checked_predictions(predictions, "predictions")]
    if submission_format == "v2":
        stages.append(_checked_predictions({} if second_stage is None else second_stage, "second_stage", True))
    submission = {"team_name": team_name, "authors": list(authors) if not isinstance(authors, str) else [authors],
                  "email": email, "institution": institution, "country / region": country}
    submission.update({key: [stage] for key, stage in zip(SUBMISSION_KEYS[submission_format], stages)})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        pickle.dump(submission, f)
    return path
