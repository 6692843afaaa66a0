"""Run ``VegaAgent`` inside a real NAVSIM devkit (v1.1 or main) and record the devkit surface it uses.

Run with the python of an environment that has navsim + nuplan-devkit installed (README.md here)::

    python tools/navsim_devkit_check/check_devkit.py --label v1.1 --work /tmp/navsim-check-v1.1 \\
        --fixture tests/fixtures/navsim_devkit/v1.1.json

Steps, all through the devkit's own code:

1. export sim scenes as an OpenScene tree (``python -m vega_hf sim export-navsim``);
2. write a hydra ``train_test_split`` for the tree; on navsim main also derive second-stage synthetic scenes
   from it with the devkit's ``Scene.save_to_disk`` (the two-stage layout of navhard / the 2025 leaderboard);
3. submission: compose the devkit's ``default_run_create_submission_pickle`` with ``agent=vega_agent`` (the
   project's yaml), let the devkit's ``run_test_evaluation`` load every scene with the agent's sensor config and
   call the agent, then write the plans with :func:`vega_hf.eval.navsim.agent.write_submission`;
4. reading: the devkit's ``run_pdm_score_from_submission.main`` reads that file and hands its trajectories to
   the scorer;
5. evaluation loop: the devkit's ``run_pdm_score.run_pdm_score`` worker with ``requires_scene=true`` and the
   exported annotations (the agent gets the ``Scene`` and looks its instruction up by token);
6. fixture: :func:`vega_hf.eval.navsim.devkit_surface.describe_surface` plus the submission keys the devkit
   writes and reads, to ``--fixture``;
7. ``summary.json`` / ``summary.md`` in ``--work``: the plans per scene, the submission and what was read.

What is replaced, and why: the tree has no nuPlan map (map name "sim"; the real maps are a large download and
the agent never reads them), and metric caching and the PDM scorer need one. So ``Scene._build_map_api`` returns
None, the metric cache is written by this script (probes.LogMetricCache, in the devkit's cache layout, read by the
devkit's own ``MetricCacheLoader``), and ``pdm_score`` in the two scripts runs only its map-free steps
(probes.map_free_pdm_score). On navsim main the submission scoring is stopped where it would aggregate real scores.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib
import importlib.metadata
import inspect
import json
import logging
import lzma
import os
import pickle
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import probes  # the tool's own module, next to this file

REPO = Path(__file__).resolve().parents[2]
PIPELINE = REPO / "src" / "vega_hf" / "assets" / "vega-sim"
SPLIT = "vega_sim"  # the hydra train_test_split this script writes
SCRIPTS = "navsim.planning.script"
TEAM = ["team_name=vega-hf devkit check", "authors=[vega-hf]", "email=none@example.com",
        "institution=vega-hf", "country=none"]
log = logging.getLogger("navsim_devkit_check")


# -- setup -------------------------------------------------------------------------------------------------
def export_tree(work: Path, num_scenes: int) -> Path:
    """The OpenScene tree of ``vega-hf sim export-navsim`` (navtest split -> data_split "test")."""
    tree = work / "openscene"
    if not (tree / "scene_filters" / "navtest.yaml").is_file():
        subprocess.run([sys.executable, "-m", "vega_hf", "sim", "export-navsim", "--out", str(tree),
                        "--split", "navtest", "--num-scenes", str(num_scenes)], check=True)
    return tree


def set_environment(work: Path, tree: Path) -> None:
    """The devkit's configs read these; set before any navsim import (v1.1 reads the maps root at import)."""
    os.environ["OPENSCENE_DATA_ROOT"] = str(tree)
    os.environ["NAVSIM_EXP_ROOT"] = str(work / "exp")
    os.environ["NUPLAN_MAPS_ROOT"] = str(work / "no-nuplan-maps")  # never read: the map builder is replaced
    (work / "exp").mkdir(parents=True, exist_ok=True)


def patch_map_builder() -> None:
    """Scenes of the tree name the map "sim", which nuPlan does not have; the agent never reads the map."""
    from navsim.common.dataclasses import Scene

    Scene._build_map_api = classmethod(lambda cls, map_name: None)


def write_split(hydra_dir: Path, tree: Path, filter_extra: dict | None = None, split_extra: dict | None = None):
    """``train_test_split=vega_sim``: the tree's scene filter (plus ``filter_extra`` keys) on data_split "test"."""
    from omegaconf import OmegaConf

    scene_filter = OmegaConf.load(tree / "scene_filters" / "navtest.yaml")
    for key, value in (filter_extra or {}).items():
        scene_filter[key] = value
    (hydra_dir / "train_test_split" / "scene_filter").mkdir(parents=True, exist_ok=True)
    OmegaConf.save(scene_filter, hydra_dir / "train_test_split" / "scene_filter" / f"{SPLIT}.yaml")
    split = OmegaConf.create({"defaults": [{"scene_filter": SPLIT}], "data_split": "test", **(split_extra or {})})
    OmegaConf.save(split, hydra_dir / "train_test_split" / f"{SPLIT}.yaml")


def compose(config_name: str, hydra_dir: Path, overrides: list[str]):
    """A devkit pdm_scoring config, with the project's agent yaml and this script's split on the search path.

    ``hydra.searchpath`` replaces the devkit's own list, so its ``common`` configs are named again.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    searchpath = (f"hydra.searchpath=[pkg://{SCRIPTS}.config.common,pkg://vega_hf.navsim_configs,"
                  f"file://{hydra_dir}]")
    with initialize_config_module(f"{SCRIPTS}.config.pdm_scoring", version_base=None):
        return hydra_compose(config_name, overrides=[searchpath, f"train_test_split={SPLIT}", *overrides])


def path_overrides(work: Path, tree: Path, api: int) -> list[str]:
    """Where this script's caches and scenes live ("++": set whether or not the config has the key)."""
    out = [f"++metric_cache_path={work / 'metric_cache'}"]
    if api == 2:  # synthetic scenes reuse the tree's blobs
        out += [f"++synthetic_scenes_path={work / 'synthetic_scenes'}",
                f"++synthetic_sensor_path={tree / 'sensor_blobs' / 'test'}"]
    return out


def agent_overrides(args, **extra) -> list[str]:
    out = ["agent=vega_agent", f"agent.pipeline_path={args.pipeline}", f"agent.torch_dtype={args.dtype}",
           f"agent.device={args.device}"]
    return out + [f"agent.{k}={v}" for k, v in extra.items()]


def scene_loader(cfg, sensor_config, api: int):
    """The devkit's ``SceneLoader`` for the composed config (its constructor differs between versions)."""
    from hydra.utils import instantiate
    from navsim.common.dataloader import SceneLoader

    kwargs = {"data_path": Path(cfg.navsim_log_path), "sensor_config": sensor_config,
              "scene_filter": instantiate(cfg.train_test_split.scene_filter)}
    if api == 1:
        return SceneLoader(sensor_blobs_path=Path(cfg.sensor_blobs_path), **kwargs)
    return SceneLoader(original_sensor_path=Path(cfg.original_sensor_path),
                       synthetic_sensor_path=Path(cfg.synthetic_sensor_path),
                       synthetic_scenes_path=Path(cfg.synthetic_scenes_path), **kwargs)


def make_synthetic_scenes(cfg, work: Path, sensor_config, count: int) -> dict[str, str]:
    """navsim main: second-stage scenes as the devkit stores them, one per original scene for the first ``count``.

    Each copies its original scene's frames under a new token, names the original's final frame as
    ``corresponding_original_scene`` (as navhard's do) and the original's token as
    ``corresponding_original_initial_token``. Returns synthetic token -> original token.
    """
    loader = scene_loader(cfg, sensor_config, 2)
    out_dir = work / "synthetic_scenes"
    out_dir.mkdir(parents=True, exist_ok=True)
    num_frames = loader._scene_filter.num_frames
    made = {}
    for token in sorted(loader.tokens_stage_one)[:count]:
        scene = loader.get_scene_from_token(token)
        syn = hashlib.sha1(f"synthetic:{token}".encode()).hexdigest()[:17]  # 17 hex digits, like navhard's
        meta = replace(scene.scene_metadata, initial_token=syn, scene_token=f"{syn}_scene",
                       corresponding_original_scene=loader.scene_frames_dicts[token][num_frames - 1]["token"],
                       corresponding_original_initial_token=token)
        replace(scene, scene_metadata=meta).save_to_disk(out_dir)
        made[syn] = token
    return made


def write_metric_cache(cfg, work: Path, api: int, synthetic: dict[str, str]) -> None:
    """One probes.LogMetricCache per token, in the devkit's layout (metadata csv; <...>/<token>/metric_cache.pkl)."""
    from navsim.common.dataclasses import SensorConfig

    loader = scene_loader(cfg, SensorConfig.build_no_sensors(), api)
    root = work / "metric_cache"
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    lines = ["file_name"]
    for token in loader.tokens:
        scene = loader.get_scene_from_token(token)  # synthetic ones via the devkit's Scene.load_from_disk
        meta = scene.scene_metadata
        cache = probes.LogMetricCache(token, meta.log_name, int(token in synthetic), probes.ego_state_from_scene(scene),
                                      np.asarray(scene.get_future_trajectory(8).poses, dtype=np.float64))
        path = root / meta.log_name / "vega_sim" / token / "metric_cache.pkl"
        path.parent.mkdir(parents=True, exist_ok=True)
        with lzma.open(path, "wb") as f:
            pickle.dump(cache, f)
        lines.append(str(path))
    (root / "metadata" / "vega_sim_metadata_node_0.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")


def describe_agent_input(agent_input) -> dict:
    """What the devkit loaded for the agent's sensor config, for the summary."""
    cams = agent_input.cameras
    loaded = sorted({name for c in cams for name, cam in vars(c).items() if getattr(cam, "image", None) is not None})
    pose = np.asarray(agent_input.ego_statuses[-1].ego_pose)
    return {"frames": len(cams), "cameras_with_images": loaded,
            "cam_f0_shape": list(np.asarray(cams[-1].cam_f0.image).shape),
            "lidar_loaded": any(getattr(li, "lidar_pc", None) is not None for li in agent_input.lidars),
            "ego_pose_dtype": str(np.asarray(agent_input.ego_statuses[0].ego_pose).dtype),
            "current_ego_pose": pose.round(6).tolist()}


# -- the three passes --------------------------------------------------------------------------------------
def submission_pass(args, work, tree, hydra_dir, api) -> dict:
    """The devkit's submission loop (requires_scene false, as on the leaderboard), then write_submission()."""
    from hydra.utils import instantiate

    from vega_hf.eval.navsim.agent import write_submission

    cfg = compose("default_run_create_submission_pickle", hydra_dir,
                  [*agent_overrides(args), *TEAM, "++experiment_name=vega_submission", *path_overrides(work, tree, api)])
    module = importlib.import_module(f"{SCRIPTS}.run_create_submission_pickle")
    agent = instantiate(cfg.agent)
    scene_filter = instantiate(cfg.train_test_split.scene_filter)
    if api == 1:
        stages = [module.run_test_evaluation(agent=agent, scene_filter=scene_filter, data_path=Path(cfg.navsim_log_path),
                                             sensor_blobs_path=Path(cfg.sensor_blobs_path))]
    else:
        stages = list(module.run_test_evaluation(
            cfg=cfg, agent=agent, scene_filter=scene_filter, data_path=Path(cfg.navsim_log_path),
            synthetic_sensor_path=Path(cfg.synthetic_sensor_path), original_sensor_path=Path(cfg.original_sensor_path),
            synthetic_scenes_path=Path(cfg.synthetic_scenes_path)))
    loader = scene_loader(cfg, agent.get_sensor_config(), api)
    expected = [set(loader.tokens)] if api == 1 else [set(loader.tokens_stage_one),
                                                      set(loader.reactive_tokens_stage_two)]
    for stage, tokens in zip(stages, expected):  # the devkit logs a failing scene and leaves it out: catch that
        if set(stage) != tokens:
            raise RuntimeError(f"the devkit's loop planned {sorted(stage)}, expected {sorted(tokens)}")
    header = {k.split("=")[0]: k.split("=", 1)[1] for k in TEAM}
    path = write_submission(stages[0], work / "submission.pkl", header["team_name"], ["vega-hf"], header["email"],
                            header["institution"], header["country"], second_stage=stages[1] if api == 2 else None)
    inputs = {t: describe_agent_input(loader.get_agent_input_from_token(t)) for t in sorted(loader.tokens)[:1]}
    if api == 2:
        inputs.update({t: describe_agent_input(loader.get_agent_input_from_token(t))
                       for t in sorted(loader.reactive_tokens_stage_two)[:1]})
    return {"path": str(path), "stages": [{t: s[t].poses.tolist() for t in sorted(s)} for s in stages],
            "agent_inputs": inputs, "sampling": [[s.trajectory_sampling.num_poses,
                                                   s.trajectory_sampling.interval_length]
                                                  for s in list(stages[0].values())[:1]]}


def reading_pass(work, tree, hydra_dir, api, submission: Path) -> dict:
    """The devkit's ``run_pdm_score_from_submission.main`` on our file (scorer map-free; see the module docstring)."""
    module = importlib.import_module(f"{SCRIPTS}.run_pdm_score_from_submission")
    out_dir = work / "exp" / "from_submission"
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = compose("default_run_pdm_score_from_submission", hydra_dir,
                  [f"submission_file_path={submission}", f"++output_dir={out_dir}", "++experiment_name=vega_from_submission",
                   *path_overrides(work, tree, api)])
    probes.CURRENT_PASS["name"] = "reading"
    probes.KeyRecorder.read.clear()
    module.pdm_score = probes.map_free_pdm_score
    module.pickle = probes.RecordingPickle(pickle)
    stopped = False
    if api == 2:
        module.create_scene_aggregators = probes.stop_before_aggregation
    try:
        module.main.__wrapped__(cfg)  # hydra.main's function itself, with the composed config
    except probes.StopAfterReading:
        stopped = True
    scored = sorted(k.split("/", 1)[1] for k in probes.RECORDS if k.startswith("reading/"))
    csvs = sorted(str(p) for p in out_dir.glob("*.csv"))
    return {"reader_keys": list(dict.fromkeys(probes.KeyRecorder.read)), "tokens_scored": scored,
            "stopped_before_aggregation": stopped, "csv": csvs}


def evaluation_pass(args, work, tree, hydra_dir, api) -> dict:
    """The devkit's per-scene evaluation worker with requires_scene=true and the exported annotations."""
    from navsim.common.dataclasses import SensorConfig

    from vega_hf.eval.navsim.agent import load_instructions

    annotations = tree / "annotations" / "navtest.jsonl"
    cfg = compose("default_run_pdm_score", hydra_dir,
                  [*agent_overrides(args, requires_scene="true", annotations=str(annotations)),
                   "++experiment_name=vega_pdm_score", "worker=sequential", *path_overrides(work, tree, api)])
    module = importlib.import_module(f"{SCRIPTS}.run_pdm_score")
    module.pdm_score = probes.map_free_pdm_score
    probes.CURRENT_PASS["name"] = "evaluation"
    matched = _capture_instruction_lookups()
    loader = scene_loader(cfg, SensorConfig.build_no_sensors(), api)
    data_points = [{"cfg": cfg, "log_file": log_file, "tokens": tokens}  # as the devkit's main distributes them
                   for log_file, tokens in loader.get_tokens_list_per_log().items()]
    rows = module.run_pdm_score(data_points)
    valid = [bool(np.all(r["valid"])) for r in rows]
    instructions = load_instructions(annotations, cfg.agent.instruction_source)
    return {"rows": len(rows), "all_valid": all(valid),
            "instructions": {t: {"looked_up_as": m, "text": instructions.get(m) if m else None}
                             for t, m in matched.items()}}


def _capture_instruction_lookups() -> dict:
    """scene token -> token whose annotation the agent used (None: the default), from the agent's debug log."""
    found = {}

    class Handler(logging.Handler):
        def emit(self, record):
            if "instruction of" in record.msg:
                found[record.args[0]] = record.args[1]
            elif "default instruction" in record.msg:
                found[record.args[0]] = None

    logger = logging.getLogger("vega_hf.eval.navsim.agent")
    logger.setLevel(logging.DEBUG)
    logger.addHandler(Handler())
    return found


# -- fixture and summary -----------------------------------------------------------------------------------
def writer_keys() -> list[str]:
    """The keys of the ``submission`` dict the devkit's run_create_submission_pickle.py writes (from its source)."""
    module = importlib.import_module(f"{SCRIPTS}.run_create_submission_pickle")
    tree = ast.parse(inspect.getsource(module))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict)
                and any(isinstance(t, ast.Name) and t.id == "submission" for t in node.targets)):
            return [k.value for k in node.value.keys if isinstance(k, ast.Constant)]
    raise RuntimeError("no `submission = {...}` in the devkit's run_create_submission_pickle.py")


def record_fixture(args, api: int, reading: dict) -> dict:
    from vega_hf.eval.navsim.devkit_surface import describe_surface

    surface = describe_surface()
    meta = {"label": args.label, "ref": args.ref, "commit": args.commit,
            "navsim_version": importlib.metadata.version("navsim"),
            "nuplan_devkit_version": importlib.metadata.version("nuplan-devkit"), "nuplan_devkit_ref": args.nuplan_ref,
            "recorded_by": "tools/navsim_devkit_check/check_devkit.py"}
    fixture = {"devkit": meta, **surface,
               "submission": {"format": "v1" if api == 1 else "v2", "writer_keys": writer_keys(),
                              "reader_keys": reading["reader_keys"]}}
    if args.fixture:
        Path(args.fixture).parent.mkdir(parents=True, exist_ok=True)
        Path(args.fixture).write_text(json.dumps(fixture, indent=1) + "\n", encoding="utf-8")
    return fixture


def summarise(args, api, tree, synthetic, submission, reading, evaluation, seconds) -> dict:
    """Per scene: the instruction, the plan's endpoint with and without it, the devkit-tracked offset, the ADE."""
    rows = []
    first = submission["stages"][0]
    second = submission["stages"][1] if api == 2 else {}
    for token in sorted(first) + sorted(second):
        ev = probes.RECORDS.get(f"evaluation/{token}", {})
        rd = probes.RECORDS.get(f"reading/{token}", {})
        plain = (first.get(token) or second.get(token))[-1]
        instr = evaluation["instructions"].get(token, {})
        rows.append({"token": token, "stage": "second (synthetic)" if token in synthetic else "first",
                     "original": synthetic.get(token), "instruction": instr.get("text"),
                     "looked_up_as": instr.get("looked_up_as"),
                     "plan_end_default_instruction": [round(v, 2) for v in plain],
                     "plan_end_with_instruction": [round(v, 2) for v in ev["poses"][-1]] if ev else None,
                     "ade_to_expert_m": round(ev["ade_to_expert_m"], 2) if ev else None,
                     "tracking_offset_m": round(max(ev.get("tracking_offset_m", 0), rd.get("tracking_offset_m", 0)), 3)})
    return {"label": args.label, "ref": args.ref, "commit": args.commit, "api_version": api,
            "navsim_version": importlib.metadata.version("navsim"), "tree": str(tree), "seconds": seconds,
            "submission": {"path": submission["path"], "tokens_per_stage": [len(s) for s in submission["stages"]],
                           "sampling": submission["sampling"], "reader_keys": reading["reader_keys"],
                           "tokens_scored_from_file": len(reading["tokens_scored"]),
                           "stopped_before_aggregation": reading["stopped_before_aggregation"],
                           "csv": reading["csv"]},
            "evaluation": {k: evaluation[k] for k in ("rows", "all_valid")},
            "agent_inputs": submission["agent_inputs"], "scenes": rows}


def markdown(summary: dict) -> str:
    s, ev = summary["submission"], summary["evaluation"]
    scored = ("stopped before aggregation" if s["stopped_before_aggregation"] else f"csv {s['csv']}")
    header = f"## navsim {summary['label']} ({summary['navsim_version']}, {summary['commit'] or summary['ref']})"
    lines = [header, "",
             (f"- submission: {s['path']}: {' + '.join(map(str, s['tokens_per_stage']))} plans, sampling "
              f"{s['sampling']}; the devkit's run_pdm_score_from_submission read {s['reader_keys']} and scored "
              f"{s['tokens_scored_from_file']} tokens ({scored})"),
             f"- evaluation loop (requires_scene=true): {ev['rows']} rows, all valid: {ev['all_valid']}",
             f"- agent inputs: {json.dumps(summary['agent_inputs'])}", "",
             ("| token | stage | instruction (looked up as) | plan end, default instr. | plan end, instruction "
              "| ADE to expert m | devkit tracking offset m |"),
             "|---|---|---|---|---|---|---|"]
    for r in summary["scenes"]:
        lookup = r["looked_up_as"] if r["looked_up_as"] != r["token"] else "own token"
        lines.append(f"| {r['token']} | {r['stage']} | {r['instruction']} ({lookup}) "
                     f"| {r['plan_end_default_instruction']} | {r['plan_end_with_instruction']} "
                     f"| {r['ade_to_expert_m']} | {r['tracking_offset_m']} |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--label", required=True, help="devkit name for the fixture and summary (v1.1, main)")
    p.add_argument("--work", type=Path, required=True, help="scratch folder (tree, caches, submission, summary)")
    p.add_argument("--fixture", help="write the devkit surface here (tests/fixtures/navsim_devkit/<label>.json)")
    p.add_argument("--ref", default=None, help="git ref the devkit was taken from (recorded)")
    p.add_argument("--commit", default=None, help="its commit (recorded)")
    p.add_argument("--nuplan-ref", default=None, help="nuplan-devkit ref (recorded)")
    p.add_argument("--num-scenes", type=int, default=2, help="sim scenes to export (each gives several logs)")
    p.add_argument("--synthetic", type=int, default=2, help="navsim main: second-stage scenes to derive")
    p.add_argument("--pipeline", type=Path, default=PIPELINE, help="VegaPipeline folder (default: the embedded one)")
    p.add_argument("--dtype", default="float32", help="agent.torch_dtype (float32: bfloat16 is slow on CPUs)")
    p.add_argument("--device", default="cpu")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args.work.mkdir(parents=True, exist_ok=True)
    start = time.time()
    tree = export_tree(args.work, args.num_scenes)
    set_environment(args.work, tree)
    from vega_hf.eval.navsim.agent import HAVE_NAVSIM, devkit_api_version

    if not HAVE_NAVSIM:
        raise SystemExit("navsim is not importable in this environment: see tools/navsim_devkit_check/README.md")
    patch_map_builder()
    api = devkit_api_version()
    hydra_dir = args.work / "hydra"
    write_split(hydra_dir, tree)
    synthetic = {}
    if api == 2:  # the two-stage layout: originals, then synthetic scenes made from them
        from hydra.utils import instantiate

        cfg = compose("default_run_pdm_score", hydra_dir, [*agent_overrides(args), "++experiment_name=x",
                                                            *path_overrides(args.work, tree, api)])
        synthetic = make_synthetic_scenes(cfg, args.work, instantiate(cfg.agent).get_sensor_config(), args.synthetic)
        # reactive_all_mapping: read by main's submission scoring before it aggregates (empty: nothing to pair)
        write_split(hydra_dir, tree, {"include_synthetic_scenes": True,
                                      "reactive_synthetic_initial_tokens": sorted(synthetic)},
                    {"reactive_all_mapping": []})
    cfg = compose("default_run_pdm_score", hydra_dir, ["++experiment_name=x", *path_overrides(args.work, tree, api)])
    write_metric_cache(cfg, args.work, api, synthetic)
    submission = submission_pass(args, args.work, tree, hydra_dir, api)
    reading = reading_pass(args.work, tree, hydra_dir, api, Path(submission["path"]))
    evaluation = evaluation_pass(args, args.work, tree, hydra_dir, api)
    record_fixture(args, api, reading)
    summary = summarise(args, api, tree, synthetic, submission, reading, evaluation, round(time.time() - start, 1))
    (args.work / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    (args.work / "summary.md").write_text(markdown(summary), encoding="utf-8")
    print(markdown(summary))
    ok = (evaluation["all_valid"] and len(reading["tokens_scored"]) == sum(map(len, submission["stages"])))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
