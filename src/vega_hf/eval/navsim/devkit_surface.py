"""The part of the NAVSIM devkit that ``VegaAgent`` relies on, described so the devkit and its stand-in compare.

:func:`describe_surface` imports every entry of :data:`SURFACE` from whichever ``navsim`` / ``nuplan`` is importable
(the real devkit, or tests/navsim_standin in the tests) and returns a JSON-able description: constructor
parameters, dataclass fields, abstract methods, the attributes an agent instance gets, and the few behaviours the
agent depends on. :func:`compare_surface` lists where a stand-in departs from a recorded devkit description.

tools/navsim_devkit_check records the devkit's description (tests/fixtures/navsim_devkit/*.json);
tests/test_navsim_standin_fixture.py checks the stand-in against it, so neither can drift unnoticed.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from typing import NamedTuple

AGENTS = "navsim.agents.abstract_agent"
DATACLASSES = "navsim.common.dataclasses"
SAMPLING = "nuplan.planning.simulation.trajectory.trajectory_sampling"


class Entry(NamedTuple):
    """One devkit type the agent touches.

    role: "base" (the agent subclasses it), "built" (the agent constructs it: the stand-in must match exactly) or
    "read" (the agent only reads attributes: the stand-in may hold a subset of the fields).
    used: attributes the agent reads or passes; optional: attributes it reads only where the devkit has them.
    """

    module: str
    role: str
    used: tuple = ()
    optional: tuple = ()


SURFACE = {
    "AbstractAgent": Entry(AGENTS, "base", ("requires_scene",)),
    "TrajectorySampling": Entry(SAMPLING, "built", ("num_poses", "time_horizon", "interval_length")),
    "Trajectory": Entry(DATACLASSES, "built", ("poses", "trajectory_sampling")),
    "SensorConfig": Entry(DATACLASSES, "built", ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1",
                                                 "cam_r2", "cam_b0", "lidar_pc")),
    "AgentInput": Entry(DATACLASSES, "read", ("ego_statuses", "cameras")),
    "EgoStatus": Entry(DATACLASSES, "read", ("ego_pose",)),
    "Cameras": Entry(DATACLASSES, "read", ("cam_f0",)),
    "Camera": Entry(DATACLASSES, "read", ("image",)),
    "Scene": Entry(DATACLASSES, "read", ("scene_metadata",)),
    "SceneMetadata": Entry(DATACLASSES, "read", ("initial_token",), ("corresponding_original_initial_token",)),
}
# Methods of AbstractAgent the agent overrides: their devkit signatures are how the devkit calls the agent.
AGENT_METHODS = ("name", "get_sensor_config", "initialize", "compute_trajectory")


def _params(fn) -> list[dict]:
    """Parameters of a callable (``self`` dropped) as {name, kind, required}; annotations are left out on purpose."""
    out = []
    for p in inspect.signature(fn).parameters.values():
        if p.name == "self":
            continue
        out.append({"name": p.name, "kind": p.kind.name.lower(), "required": p.default is inspect.Parameter.empty
                    and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)})
    return out


def _fields(cls) -> list[dict]:
    return [{"name": f.name, "required": f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
            for f in dataclasses.fields(cls) if f.init]


def _instance_attributes(cls) -> list[str]:
    """Attributes the base constructor sets, from an instance of a throw-away concrete subclass (None for every
    required argument: the devkit's constructor only stores them)."""
    import torch

    stubs = {name: (lambda self, *a, **k: None) for name in getattr(cls, "__abstractmethods__", ())}
    concrete = type("_Probe", (cls,), stubs)
    args = {p["name"]: None for p in _params(cls.__init__) if p["required"]}
    attrs = set(vars(concrete(**args)))
    if issubclass(cls, torch.nn.Module):  # nn.Module's own bookkeeping is no part of the devkit's interface
        attrs -= set(vars(torch.nn.Module()))
    return sorted(attrs)


def _describe(cls, entry: Entry) -> dict:
    import torch

    desc = {"module": entry.module, "role": entry.role}
    if dataclasses.is_dataclass(cls):
        desc["kind"] = "dataclass"
        desc["fields"] = _fields(cls)
    else:
        desc["kind"] = "class"
        desc["init"] = _params(cls.__init__)
    if entry.role == "base":
        desc["torch_module"] = issubclass(cls, torch.nn.Module)
        desc["abstract_methods"] = sorted(getattr(cls, "__abstractmethods__", ()))
        desc["methods"] = {m: _params(getattr(cls, m)) for m in AGENT_METHODS}
        desc["instance_attributes"] = _instance_attributes(cls)
    return desc


def _sampling_dict(s) -> dict:
    return {k: getattr(s, k) for k in ("num_poses", "time_horizon", "interval_length")}


def _behaviour(types: dict) -> dict:
    """What the agent counts on beyond names: the 4 s / 0.5 s sampling is 8 poses, a Trajectory defaults to it, and a
    Trajectory of the wrong length is refused when built (not only later, in scoring)."""
    import numpy as np

    ts, traj = types["TrajectorySampling"], types["Trajectory"]
    try:
        traj(np.zeros((7, 3)), ts(time_horizon=4, interval_length=0.5))
        rejects = False
    except (AssertionError, ValueError):
        rejects = True
    return {"sampling_4s_0.5s": _sampling_dict(ts(time_horizon=4, interval_length=0.5)),
            "trajectory_default_sampling": _sampling_dict(traj(np.zeros((8, 3))).trajectory_sampling),
            "trajectory_rejects_wrong_length": rejects}


def load_surface_types() -> dict:
    """{name: class} for every :data:`SURFACE` entry, imported from the importable devkit (or stand-in)."""
    return {name: getattr(importlib.import_module(e.module), name) for name, e in SURFACE.items()}


def api_version(abstract_agent=None) -> int:
    """2 where ``AbstractAgent.__init__`` takes ``trajectory_sampling`` (navsim 2.x, the main branch), else 1."""
    if abstract_agent is None:
        abstract_agent = load_surface_types()["AbstractAgent"]
    return 2 if "trajectory_sampling" in inspect.signature(abstract_agent.__init__).parameters else 1


def describe_surface() -> dict:
    """JSON-able description of the importable devkit's :data:`SURFACE` (see the module docstring)."""
    types = load_surface_types()
    return {"api_version": api_version(types["AbstractAgent"]),
            "types": {name: _describe(types[name], e) for name, e in SURFACE.items()},
            "behaviour": _behaviour(types)}


def _diff_items(where: str, dev: list[dict], std: list[dict]) -> list[str]:
    """Parameters / fields compared name by name, then item by item (so a report names the one that differs)."""
    dev_names, std_names = [d["name"] for d in dev], [d["name"] for d in std]
    if dev_names != std_names:
        return [f"{where}: devkit {dev_names} != stand-in {std_names}"]
    return [f"{where}.{d['name']}: devkit {d} != stand-in {s}" for d, s in zip(dev, std) if d != s]


def _compare_type(name: str, dev: dict, std: dict, entry: Entry) -> list[str]:
    out = []
    if dev["kind"] != std["kind"]:
        return [f"{name}: a {dev['kind']} in the devkit, a {std['kind']} in the stand-in"]
    if dev["role"] in ("base", "built"):  # the agent constructs these (or inherits the constructor): exact
        for key in ("init", "fields"):
            if key in dev:
                out.extend(_diff_items(f"{name}.{key}", dev[key], std.get(key, [])))
        for method, params in dev.get("methods", {}).items():
            out.extend(_diff_items(f"{name}.{method}()", params, std.get("methods", {}).get(method, [])))
        for key in ("torch_module", "abstract_methods", "instance_attributes"):
            if key in dev and dev[key] != std.get(key):
                out.append(f"{name}.{key}: devkit {dev[key]!r} != stand-in {std.get(key)!r}")
        return out
    dev_fields = {f["name"]: f for f in dev["fields"]}
    std_fields = {f["name"]: f for f in std["fields"]}
    for f in std_fields.values():  # read-only types: the stand-in may omit fields, but not invent or alter them
        if f["name"] not in dev_fields:
            out.append(f"{name}.{f['name']}: in the stand-in, not in the devkit")
        elif dev_fields[f["name"]]["required"] != f["required"]:
            out.append(f"{name}.{f['name']}: required={dev_fields[f['name']]['required']} in the devkit, "
                       f"{f['required']} in the stand-in")
    for attr in entry.used + entry.optional:
        if attr in dev_fields and attr not in std_fields:
            out.append(f"{name}.{attr}: the agent reads it and the devkit has it, the stand-in does not")
    for attr in entry.used:
        if attr not in dev_fields:
            out.append(f"{name}.{attr}: the agent reads it, the devkit has no such field")
    return out


def compare_surface(devkit: dict, standin: dict) -> list[str]:
    """Where ``standin`` departs from the recorded ``devkit`` description (empty: they agree), one line each."""
    out = []
    if devkit["api_version"] != standin["api_version"]:
        out.append(f"api_version: devkit {devkit['api_version']} != stand-in {standin['api_version']}")
    for name, entry in SURFACE.items():
        dev, std = devkit["types"].get(name), standin["types"].get(name)
        if dev is None:
            out.append(f"{name}: the agent uses it, the recorded devkit description lacks it (re-record)")
        elif std is None:
            out.append(f"{name}: missing from the stand-in")
        else:
            out.extend(_compare_type(name, dev, std, entry))
    for key, value in devkit["behaviour"].items():
        if standin["behaviour"].get(key) != value:
            out.append(f"behaviour {key}: devkit {value!r} != stand-in {standin['behaviour'].get(key)!r}")
    return out
