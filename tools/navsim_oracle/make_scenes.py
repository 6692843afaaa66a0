"""Write the hand-made oracle scenes to tests/fixtures/navsim_oracle/scenes.json (numpy only, no devkit).

    python tools/navsim_oracle/make_scenes.py [--out tests/fixtures/navsim_oracle/scenes.json]

Each scene is authored in its local frame (ego rear axle at the origin, heading +x at t0, see scene_kit.py)
and placed in the world by a per-scene rigid transform. The format is described in README.md here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from scene_kit import (LANE_W, T_KEYFRAMES, T_PLAN, T_REF, Obj, add, centerline, const, ego_history, junction_map,
                       lateral_shift, plan, poses_from_xy, rect, rigid, route_lanes, speed_path, straight_map, wrap)

T0_US = 10_000_000  # every devkit sample time (int(t * 1e6) of float seconds) is exact for this t0 (runner checks)
V = 8.0
# Objects "on the ego's line" sit AXIS m off it: the devkit's relative angle is arccos(dot(heading, unit
# vector)), and for an object exactly on the line the dot product can round above 1 (NaN angle, "not ahead",
# TTC ignores the object). Which way it rounds depends on the global coordinates' last bits, which no
# ego-frame scorer reproduces; s37 keeps such a case on purpose (a documented deviation).
AXIS = 0.03


def ref_wave(v=V, amp=0.15, accel=0.0, fy=None):
    """PDM-Closed stand-in: speed with a 1 s wave that vanishes at the 0.5 s knots (so 0.1 s poses differ
    from any 8-pose subsample) along the lane centre."""
    fx = add(speed_path(v, accel), lambda t: amp * np.sin(2 * np.pi * np.asarray(t)))
    return fx, (fy or const(0.0))


def brake_after(v0, t_brake, accel):
    """Cruise at v0, then brake at ``accel`` (< 0) from ``t_brake`` until standing."""
    def fx(t):
        t = np.asarray(t, dtype=np.float64)
        tb = np.clip(t - t_brake, 0.0, v0 / -accel)
        return v0 * np.minimum(t, t_brake) + v0 * tb + 0.5 * accel * tb ** 2
    return fx


def base(name, description, covers, **kw):
    s = {"name": name, "description": description, "covers": covers, "map": straight_map(),
         "route_roadblocks": ["11"], "tl_lane_ids": None, "centerline": centerline(), "v0": V, "history": None,
         "objects": [], "lights": {}, "ref": ref_wave(), "human": (speed_path(V), const(0.0)),
         "previous": None, "plans": {"agent": (speed_path(V), const(0.0))},
         "pose": (100.0, -50.0, 0.3), "t0_us": T0_US}
    s.update(kw)
    return s


def scenes():
    """The scene list (local frame). ``covers`` names what the scene is meant to exercise."""
    jm = junction_map()
    j_route = ["11", "21", "13"]
    red_all = [True] * 9
    S = []
    S.append(base("s01_follow_lane", "agent follows its lane at 8 m/s", ["all metrics 1"]))
    S.append(base("s02_stand_still", "ego at rest stays; PDM-Closed drives off -> EP 0", ["ep=0"], v0=0.0,
                  ref=ref_wave(v=0.0, amp=0.0, accel=2.0), human=(speed_path(0.0, 1.5), const(0.0)),
                  plans={"agent": (const(0.0), const(0.0))}))
    S.append(base("s03_hit_stopped_car", "agent drives through a car stopped in its lane; PDM-Closed stops",
                  ["nc=0", "ttc=0", "cause 2 (v2 EP unmasked, clipped)"],
                  objects=[Obj("car_stop", "vehicle", 26.0, AXIS)],
                  ref=(speed_path(V, -3.2), const(0.0)), human=(speed_path(V, -3.2), const(0.0))))
    S.append(base("s04_hit_cone", "agent clips a traffic cone at low speed (static object)",
                  ["nc=0.5", "cause 2"], v0=4.0, objects=[Obj("cone", "traffic_cone", 9.0, 0.9, size=(0.5, 0.5, 0.8))],
                  ref=ref_wave(v=6.0), human=(speed_path(4.0), const(-0.0)),
                  plans={"agent": (speed_path(4.0), const(0.0))}))
    S.append(base("s05_off_road", "agent swerves right off the road", ["dac=0"],
                  plans={"agent": (speed_path(V), lateral_shift(-4.0, 0.5, 2.0))}))
    onc = straight_map(y_shift=-2 * LANE_W)
    S.append(base("s06_oncoming_fast", "ego drives in the oncoming lane at 8 m/s", ["ddc=0", "lk=0"], map=onc,
                  centerline=centerline(y=-2 * LANE_W)))
    S.append(base("s07_oncoming_slow", "ego drives in the oncoming lane at 4 m/s", ["ddc=0.5"], v0=4.0, map=onc,
                  centerline=centerline(y=-2 * LANE_W), ref=ref_wave(v=4.0, amp=0.05),
                  human=(speed_path(4.0), const(0.0)), plans={"agent": (speed_path(4.0), const(0.0))}))
    S.append(base("s08_ddc_in_intersection", "agent moves onto the oncoming connector inside a long "
                  "intersection", ["cause 5 DDC intersections", "v1.1 ddc != v2 ddc"], map=junction_map(5.0, 70.0),
                  route_roadblocks=j_route, pose=(-20.0, 300.0, -1.2),
                  plans={"agent": (speed_path(V), lateral_shift(7.0, 0.3, 2.5)),
                         "stays": (speed_path(V), const(0.0))}))
    S.append(base("s09_red_light_run", "red light on the on-route connector; agent drives through",
                  ["tlc=0"], map=jm, route_roadblocks=j_route, lights={"2101": red_all},
                  ref=(speed_path(V, -2.6), const(0.0)), human=(speed_path(V, -2.6), const(0.0)),
                  plans={"agent": (speed_path(V, 1.0), const(0.0)), "stops": (speed_path(V, -2.6), const(0.0))}))
    S.append(base("s10_light_off_tl_route", "red light on connector 2102 that is on route_lane_ids but not in "
                  "the red-light lane set; agent drives through it", ["cause 5 tl_route (tlc=1)"], map=jm,
                  route_roadblocks=j_route, tl_lane_ids=["1101", "1102", "2101", "1301", "1302"],
                  lights={"2102": red_all}, plans={"agent": (speed_path(V, 1.0), lateral_shift(3.5, 0.2, 1.5))}))
    S.append(base("s11_light_on_tl_route_only", "red light on connector 2101 that is in the red-light lane set "
                  "but not in route_lane_ids", ["cause 5 tl_route (tlc=0)"], map=jm, route_roadblocks=["11", "13"],
                  tl_lane_ids=["1101", "1102", "2101", "2102", "1301", "1302"], lights={"2101": red_all},
                  plans={"agent": (speed_path(V, 1.0), const(0.0))}))
    S.append(base("s12_green_light", "red light until 2.5 s, green from 3 s (2 Hz statuses)", ["tlc=1", "tl timing"],
                  map=jm, route_roadblocks=j_route, lights={"2101": [True] * 6 + [False] * 3},
                  plans={"agent": (speed_path(V), const(0.0)), "fast": (speed_path(V, 2.0), const(0.0))}))
    S.append(base("s13_lane_offset", "agent drives 1 m left of the centerline", ["lk=0"],
                  plans={"agent": (speed_path(V), lateral_shift(1.0, 0.0, 1.0))}))
    S.append(base("s14_lane_change", "lane change into the left same-direction lane", ["lk=0", "ddc=1"],
                  plans={"agent": (speed_path(V), lateral_shift(LANE_W, 0.3, 2.5))}))
    S.append(base("s15_hard_brake", "agent brakes from 12 m/s to a stop", ["c=0", "hc=0", "ec=0"], v0=12.0,
                  ref=ref_wave(v=12.0), human=(speed_path(12.0), const(0.0)),
                  plans={"agent": (speed_path(12.0, -6.0), const(0.0))}))
    S.append(base("s16_history_accel", "logged history has harsh accelerations in its state fields (poses "
                  "at constant speed)", ["cause 5 ego states (hc=0, c=1)"],
                  history=ego_history(V, accel_fields=[-3.8, 2.2, -3.5, 0.0])))
    S.append(base("s17_history_yaw", "logged ego is turning at t0 (yaw rate, steering in the state)",
                  ["cause 5 ego states (initial yaw rate)"],
                  history=ego_history(V, yaw_rates=[0.0, 0.02, 0.04, 0.05], steer=0.02),
                  plans={"agent": (speed_path(V), lambda t: 0.1 * np.asarray(t) ** 2)}))
    S.append(base("s18_previous_plan_braking", "previous frame planned a hard stop, this frame keeps speed",
                  ["ec=0"], previous=(speed_path(V, -5.0), const(0.0))))
    S.append(base("s19_ttc_brake_in_time", "parked car ahead; the agent brakes hard at 1.5 s and stops short",
                  ["ttc=0", "nc=1"], objects=[Obj("parked", "vehicle", 23.8, AXIS)],
                  ref=(speed_path(V, -3.0), const(0.0)), human=(speed_path(V, -3.0), const(0.0)),
                  plans={"agent": (brake_after(V, 1.5, -7.0), const(0.0))}))
    S.append(base("s20_ttc_late", "stopped car far ahead: the TTC box reaches it after step 31 only",
                  ["v1 ttc=0, v2 ttc=1"], objects=[Obj("parked", "vehicle", 39.0, AXIS)],
                  ref=(speed_path(V, -1.8), const(0.0)), human=(speed_path(V, -1.8), const(0.0))))
    S.append(base("s21_cone_on_ego_t0", "a cone overlaps the ego box at t0", ["cause 4 (v1.1 nc=0.5, v2 nc=1)"],
                  objects=[Obj("cone_t0", "traffic_cone", 3.6, -0.9, size=(0.5, 0.5, 0.8))]))
    S.append(base("s22_car_on_ego_t0", "a moving car overlaps the ego's front at t0 and drives on ahead",
                  ["cause 4 (agent track)"], objects=[Obj("car_t0", "vehicle", 6.2, 0.3, vx=9.0)]))
    S.append(base("s23_human_off_road", "human and agent both leave the road; agent slower than PDM-Closed",
                  ["cause 3 (filter waives dac, not ep)"], human=(speed_path(V), lateral_shift(-4.0, 0.5, 2.0)),
                  plans={"agent": (speed_path(6.0), lateral_shift(-4.0, 0.5, 2.0))}, v0=7.0,
                  ref=ref_wave(v=8.5)))
    S.append(base("s24_human_oncoming", "human overtakes through the oncoming lane; agent too",
                  ["cause 3 (ddc waived)", "human filter"], human=(speed_path(V), lateral_shift(7.0, 0.3, 2.0)),
                  plans={"agent": (speed_path(7.0), lateral_shift(7.0, 0.3, 2.0)),
                         "stays": (speed_path(V), const(0.0))}))
    S.append(base("s25_human_hits_car", "human rear-ends a stopped car; agent too but slower than PDM-Closed",
                  ["cause 3 (nc waived, ep kept)"], objects=[Obj("car_stop", "vehicle", 30.0, AXIS)],
                  ref=(speed_path(9.0), lateral_shift(LANE_W, 0.3, 2.5)),
                  plans={"agent": (speed_path(7.0), const(0.0))}))
    S.append(base("s26_heading_wrap", "wrong-way truck in the next lane whose heading crosses +-pi between keyframes",
                  ["cause 5 interpolation (heading unwrap)"],
                  objects=[Obj("truck", "vehicle", 40.0, LANE_W, heading=np.pi, vx=-6.0,
                               size=(11.0, 2.5, 3.5), heading_fn=lambda k: wrap(np.pi + (0.12 if k % 2 else -0.12)))]))
    S.append(base("s27_single_keyframe", "a car annotated in one keyframe only (t = 1 s) sits in the lane",
                  ["cause 5 interpolation (one-keyframe object at every step)"],
                  objects=[Obj("ghost", "vehicle", 30.0, AXIS, vx=0.0, keyframes=[2])]))
    S.append(base("s28_late_object", "a car appears at t = 2 s, with its size growing in later keyframes",
                  ["cause 5 interpolation (absent before first keyframe, first-occurrence size)"],
                  objects=[Obj("late", "vehicle", 39.5, AXIS, vx=0.0, keyframes=list(range(4, 11)),
                               size_fn=lambda k: (4.0 + 1.5 * (k - 4), 2.0, 1.6))]))
    S.append(base("s29_lateral_fault", "agent drifts into a car driving alongside in the left lane",
                  ["nc=0 (lateral, multiple lanes)"], objects=[Obj("side", "vehicle", 2.0, LANE_W, vx=V)],
                  plans={"agent": (speed_path(V), lateral_shift(2.5, 0.3, 2.0))}))
    S.append(base("s30_rear_ended", "a faster car runs into the ego from behind", ["nc=1 with contact"],
                  objects=[Obj("chaser", "vehicle", -12.0, AXIS, vx=13.0)]))
    S.append(base("s31_both_slow", "ego creeps and PDM-Closed barely moves (< 5 m): EP 1", ["ep=1 by threshold"],
                  v0=0.5, ref=(speed_path(0.5, 0.1), const(0.0)), human=(speed_path(0.5), const(0.0)),
                  plans={"agent": (speed_path(0.8), const(0.0))}))
    cm = straight_map()
    cm["carparks"].append({"id": "41", "polygon": rect(5.0, 60.0, -12.0, -LANE_W / 2)})
    S.append(base("s32_carpark", "agent turns right into a car park", ["dac=1 off lanes", "ddc"], map=cm,
                  v0=5.0, ref=ref_wave(v=6.0), human=(speed_path(5.0), const(0.0)),
                  plans={"agent": (speed_path(5.0), lateral_shift(-6.0, 0.5, 2.5))}))
    S.append(base("s33_utm_coords", "s01 placed at UTM-like coordinates, heading near -pi",
                  ["large coordinates"], pose=(664512.25, 3997031.5, -3.05),
                  objects=[Obj("lead", "vehicle", 40.0, AXIS, vx=7.0), Obj("ped", "pedestrian", 20.0, -4.0, vy=0.5,
                                                                          size=(0.6, 0.6, 1.7))],
                  plans={"agent": (speed_path(V, 0.5), lateral_shift(0.3, 1.0, 2.0))}))
    S.append(base("s34_accelerate", "agent accelerates hard from 3 m/s", ["c=0 (accel)", "ep"], v0=3.0,
                  ref=ref_wave(v=5.0), human=(speed_path(3.0, 1.0), const(0.0)),
                  plans={"agent": (speed_path(3.0, 3.0), const(0.0))}))
    S.append(base("s35_keyframes_past_4s", "a bicycle annotated at 3.5 s in the lane and at 4.5 s beside it: one "
                  "keyframe (present throughout) in main's 4 s cache, interpolated 3.5-4.5 s in v1.1's 5 s cache",
                  ["cause 5 interpolation (horizon per version)", "v1.1 nc=1, v2 nc=0"],
                  objects=[Obj("bike", "bicycle", 0.0, 0.0, size=(1.8, 0.7, 1.7), keyframes=[7, 9],
                               pose_fn=lambda t: (20.0, AXIS if t < 4.0 else 8.0, np.pi / 2, 0.0, 8.0))]))
    S.append(base("s36_object_leaves", "a pedestrian stands in the lane until 1.5 s, then is no longer annotated",
                  ["cause 5 interpolation (absent after the last keyframe)"],
                  objects=[Obj("ped", "pedestrian", 25.0, 0.2, size=(0.7, 0.7, 1.8), keyframes=[0, 1, 2, 3])]))
    S.append(base("s37_dead_ahead_arccos", "a drifting generic object exactly on the ego's line: the devkit's "
                  "arccos of a dot product rounded above 1 makes it 'not ahead' at one TTC check (known deviation)",
                  ["devkit NaN relative angle (documented deviation)"],
                  objects=[Obj("debris", "generic_object", 20.0, 0.0, vx=3.0, size=(1.0, 1.0, 0.5))]))
    S.append(base("s38_moving_static_object", "a generic object drifting at 3 m/s (annotated velocity ignored: "
                  "static category) is hit", ["static velocity zeroed", "nc=0.5"],
                  objects=[Obj("debris", "generic_object", 20.0, AXIS, vx=3.0, size=(1.0, 1.0, 0.5))]))
    S.append(base("s39_log_timestamp", "s33's motion at a nuPlan-like t0 (1.6e15 us): the devkit's int(t * 1e6) "
                  "of float seconds drops a microsecond at some samples", ["devkit time truncation"],
                  t0_us=1_624_500_000_123_493, pose=(664512.25, 3997031.5, -3.05),
                  objects=[Obj("lead", "vehicle", 40.0, AXIS, vx=7.0)],
                  plans={"agent": (speed_path(V, 0.5), lateral_shift(0.3, 1.0, 2.0))}))
    return S


def to_json(s):
    """Place one local-frame scene in the world and serialise it."""
    apply_xy, rotate = rigid(s["pose"])
    th = s["pose"][2]

    def pose3(p):
        p = np.asarray(p, dtype=np.float64)
        return np.concatenate([apply_xy(p[..., :2]), wrap(p[..., 2:3] + th)], -1)

    def ring(poly):
        return apply_xy(np.asarray(poly)).tolist()

    m = s["map"]
    gmap = {k: [] for k in ("roadblocks", "roadblock_connectors", "intersections", "carparks")}
    for k in ("roadblocks", "roadblock_connectors"):
        for rb in m[k]:
            gmap[k].append({"id": rb["id"], "polygon": ring(rb["polygon"]),
                            "lanes": [{"id": ln["id"], "polygon": ring(ln["polygon"])} for ln in rb["lanes"]]})
    for k in ("intersections", "carparks"):
        gmap[k] = [{"id": a["id"], "polygon": ring(a["polygon"])} for a in m[k]]
    route = route_lanes(m, s["route_roadblocks"])
    hist = s["history"] or ego_history(s["v0"])
    ghist = []
    for h in hist:
        xy = apply_xy(np.array([h["x"], h["y"]]))
        ghist.append(dict(h, x=float(xy[0]), y=float(xy[1]), heading=float(wrap(h["heading"] + th))))
    keyframes = []
    for k in range(len(T_KEYFRAMES)):
        frame = []
        for o in s["objects"]:
            if o.keyframes is not None and k not in o.keyframes:
                continue
            x, y, h, vx, vy, size = o.at(k)
            p = pose3(np.array([x, y, h]))
            v = rotate(np.array([vx, vy]))
            frame.append({"token": o.token, "type": o.kind, "x": p[0], "y": p[1], "heading": p[2],
                          "length": size[0], "width": size[1], "height": size[2], "vx": v[0], "vy": v[1]})
        keyframes.append([{k2: (float(v2) if not isinstance(v2, str) else v2) for k2, v2 in f.items()}
                          for f in frame])
    lights = [[{"lane_id": lid, "red": bool(states[k])} for lid, states in sorted(s["lights"].items())]
              for k in range(9)]
    ref = pose3(poses_from_xy(*s["ref"], T_REF))
    prev_fx, prev_fy = s["previous"] or (speed_path(hist[2]["vx"]), const(0.0))
    # The previous plan is authored as motion from the previous frame's pose (history row 2, heading 0 in the
    # local frame), so local == that frame shifted by its x.
    prev = poses_from_xy(prev_fx, prev_fy, T_PLAN)
    out = {"name": s["name"], "description": s["description"], "covers": s["covers"], "t0_us": s["t0_us"],
           "exact_times": s["t0_us"] == T0_US,
           "ego_history": ghist, "map": gmap, "route_lane_ids": route,
           "tl_lane_ids": s["tl_lane_ids"] if s["tl_lane_ids"] is not None else route,
           "centerline": pose3(s["centerline"]).tolist(), "keyframes": keyframes, "traffic_lights": lights,
           "pdm_closed": ref.tolist(), "human_plan": plan(*s["human"]).tolist(), "previous_plan": prev.tolist(),
           "plans": {k: plan(*v).tolist() for k, v in s["plans"].items()}}
    return out


def rounded(obj, digits=6):
    """Round every float: the JSON numbers *are* the scene (the runner and the tests read the same values)."""
    if isinstance(obj, float):
        return round(obj, digits) + 0.0
    if isinstance(obj, list):
        return [rounded(v, digits) for v in obj]
    if isinstance(obj, dict):
        return {k: rounded(v, digits) for k, v in obj.items()}
    return obj


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="tests/fixtures/navsim_oracle/scenes.json")
    args = ap.parse_args()
    data = {"format": "vega-navsim-oracle-scenes/1",
            "conventions": "see tools/navsim_oracle/README.md (global frame; plans in the ego frame)",
            "scenes": [rounded(to_json(s)) for s in scenes()]}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=None, separators=(",", ":"))
        f.write("\n")
    os.replace(tmp, args.out)
    print(f"{len(data['scenes'])} scenes -> {args.out} ({os.path.getsize(args.out) / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
