"""Front-camera rendering with pillow + numpy: sky, ground, road, markings, stop lines, shaded boxes.

Painter's algorithm: the background (sky gradient above the horizon, verge below), then ground polygons in
a fixed order (sidewalks, asphalt, car parks, paint, vehicle shadows), then 3-D boxes (buildings,
vehicles, light poles and heads) far to near. Polygons are clipped against the near plane
(Sutherland-Hodgman for one plane, vectorised), faces are back-face culled and shaded by a fixed sun, and
far geometry fades towards the sky colour (a cheap depth cue). All vertices of a polygon set go through
one numpy transform per frame; only visible polygons reach pillow.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from vega_hf.sim.traffic import GREEN, RED, YELLOW

SKY_TOP, SKY_BOTTOM = np.array([110, 160, 220]), np.array([200, 220, 238])
VERGE = (96, 120, 78)
COLORS = {
    "sidewalk": (168, 166, 160), "roadblock": (78, 78, 82), "intersection": (78, 78, 82), "carpark": (96, 94, 96),
    "white": (235, 235, 230), "yellow": (225, 190, 40), "stop_line": (240, 240, 240), "shadow": (40, 40, 44),
}
SUN = np.array([0.4, 0.3, 0.86]) / np.linalg.norm([0.4, 0.3, 0.86])
LAMP_ON = {RED: (255, 40, 30), YELLOW: (255, 200, 0), GREEN: (40, 230, 80)}
LAMP_OFF = (45, 45, 45)


class PolySet:
    """Polygons concatenated for vectorised transforms: ``verts`` (N, 3), ``starts`` / ``ends`` per polygon."""

    def __init__(self, polys, colors):
        polys = [np.asarray(p, dtype=np.float64) for p in polys]
        polys = [np.concatenate([p, np.zeros((len(p), 1))], -1) if p.shape[1] == 2 else p for p in polys]
        lens = np.array([len(p) for p in polys], dtype=int)
        self.verts = np.concatenate(polys) if polys else np.zeros((0, 3))
        self.ends = np.cumsum(lens)
        self.starts = self.ends - lens
        self.colors = list(colors)


def box_faces(centers, sizes, yaws, z0):
    """Faces of oriented boxes.

    Args:
        centers: (B, 2) box centre; sizes: (B, 3) length, width, height; yaws: (B,); z0: (B,) bottom height.
    Returns:
        (B, 6, 4, 3) face vertices and (B, 6, 3) outward normals; faces: front, back, left, right, top, bottom.
    """
    hl, hw = sizes[:, 0] / 2, sizes[:, 1] / 2
    c, s = np.cos(yaws), np.sin(yaws)
    lx = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=float)
    ly = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=float)
    lz = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=float)
    x = centers[:, :1] + c[:, None] * lx * hl[:, None] - s[:, None] * ly * hw[:, None]
    y = centers[:, 1:2] + s[:, None] * lx * hl[:, None] + c[:, None] * ly * hw[:, None]
    z = z0[:, None] + lz * sizes[:, 2:3]
    corners = np.stack([x, y, z], -1)  # (B, 8, 3)
    idx = np.array([[0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5], [4, 5, 6, 7], [0, 3, 2, 1]])
    faces = corners[:, idx]  # (B, 6, 4, 3)
    fwd = np.stack([c, s, np.zeros_like(c)], -1)
    left = np.stack([-s, c, np.zeros_like(c)], -1)
    up = np.tile([0.0, 0.0, 1.0], (len(c), 1))
    normals = np.stack([fwd, -fwd, left, -left, up, -up], 1)
    return faces, normals


def clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Clip a camera-frame polygon (K, 3) to z >= near (Sutherland-Hodgman against one plane)."""
    nxt = np.roll(poly, -1, axis=0)
    inside, inside_n = poly[:, 2] >= near, nxt[:, 2] >= near
    denom = nxt[:, 2] - poly[:, 2]
    t = np.where(np.abs(denom) > 1e-12, (near - poly[:, 2]) / np.where(denom == 0, 1, denom), 0.0)
    cross = poly + t[:, None] * (nxt - poly)
    cand = np.stack([poly, cross], 1)  # per edge: its start vertex, then the crossing point
    mask = np.stack([inside, inside != inside_n], 1)
    return cand[mask]


class FrontRenderer:
    """Renders the front camera of one scene at any ego pose and time step."""

    def __init__(self, camera, cfg, world, tracks, signals):
        self.camera, self.cfg, self.tracks, self.signals = camera, cfg, tracks, signals
        self.near, self.far = cfg.near_plane, cfg.draw_distance
        self.background = _background(camera)
        ground = [(p.polygon, COLORS["sidewalk"]) for p in world.paint if p.kind == "sidewalk"]
        order = {"roadblock": 0, "intersection": 1, "carpark": 2}
        for a in sorted(world.areas, key=lambda a: order[a.area_type]):
            ground.append((a.polygon, COLORS[a.area_type]))
        # Long paint (solid lines, stop lines) joins the polygon set; the many 4-vertex dashes go through the
        # batched quad path (they never overlap each other, so their order does not matter).
        paint = [p for p in world.paint if p.kind != "sidewalk"]
        ground += [(p.polygon, COLORS[p.kind]) for p in paint if len(p.polygon) != 4]
        self.ground = PolySet([g[0] for g in ground], [g[1] for g in ground])
        quads = [p for p in paint if len(p.polygon) == 4]
        self.dashes = np.array([np.concatenate([p.polygon, np.zeros((4, 1))], -1) for p in quads]).reshape(-1, 4, 3)
        self.dash_colors = np.array([COLORS[p.kind] for p in quads], dtype=np.float64).reshape(-1, 3)
        # Static boxes (buildings, light poles and heads) never move: their faces are computed once.
        centers, sizes, yaws, z0, colors = _static_boxes(world)
        self.static = _faces_of(centers, sizes, yaws, z0, np.array(colors, dtype=np.float64).reshape(-1, 3))
        self.heads = world.light_heads
        self.lamps = np.array([[q for q, _ in _lamp_quads(h, None)] for h in self.heads]).reshape(-1, 3, 4, 3)
        self.head_xy = np.array([h.position[:2] for h in self.heads]).reshape(-1, 2)
        self.head_facing = np.array([h.facing for h in self.heads])
        # Vehicles are a body box and a darker cabin box; other objects are one box.
        agents = tracks.agents
        self.is_vehicle = np.array([a.category == "vehicle" for a in agents], dtype=bool)
        self.agent_size = np.array([a.size for a in agents], dtype=np.float64).reshape(-1, 3)
        self.agent_color = np.array([a.color for a in agents], dtype=np.float64).reshape(-1, 3)

    # -- transforms ---------------------------------------------------------------------------------------
    def _to_cam(self, pts, ego_pose):
        dx, dy = pts[..., 0] - ego_pose[0], pts[..., 1] - ego_pose[1]
        c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
        ego = np.stack([c * dx + s * dy, -s * dx + c * dy, pts[..., 2]], -1)
        return self.camera.ego_to_camera(ego)

    def _faded(self, colors, dist):
        """(N, 3) colours faded towards the horizon sky by distance (N,) -> list of int tuples."""
        f = np.clip((dist - 50.0) / 150.0, 0.0, 0.7)[:, None]
        out = np.clip(colors * (1 - f) + SKY_BOTTOM * f, 0, 255).astype(int)
        return [tuple(c) for c in out.tolist()]

    def _in_view(self, umin, umax, vmin, vmax):
        """Projected bounding box overlaps the image and is not smaller than about half a pixel."""
        w, h = self.camera.image_size
        return (umax >= 0) & (umin <= w) & (vmax >= 0) & (vmin <= h) & ((umax - umin > 0.5) | (vmax - vmin > 0.5))

    def _outside_frustum(self, cam, reduce_max):
        """True for polygons entirely beyond one side plane of the view frustum (also when partly behind the
        camera). ``reduce_max(values)`` gives each polygon's maximum of a per-vertex value."""
        k = self.camera.intrinsic
        w, h = self.camera.image_size
        tx, ty = (w / 2 + 1) / k[0, 0], (h / 2 + 1) / k[1, 1]
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        out = np.zeros(reduce_max(x).shape, dtype=bool)
        for val in (x - tx * z, -x - tx * z, y - ty * z, -y - ty * z):
            out |= -reduce_max(-val) > 0  # the minimum over the polygon's vertices is > 0
        return out

    def _clip_project(self, cam_poly):
        clipped = clip_near(cam_poly, self.near)
        return self.camera.project(clipped) if len(clipped) >= 3 else np.zeros((0, 2))

    def _draw_polyset(self, draw, ps: PolySet, ego_pose):
        if not len(ps.verts):
            return
        cam = self._to_cam(ps.verts, ego_pose)
        z = cam[:, 2]
        zmin = np.minimum.reduceat(z, ps.starts)
        zmax = np.maximum.reduceat(z, ps.starts)
        safe = np.where(z > self.near, z, 1.0)
        uv = self.camera.project(np.concatenate([cam[:, :2], safe[:, None]], -1))
        front = zmin >= self.near
        view = self._in_view(np.minimum.reduceat(uv[:, 0], ps.starts), np.maximum.reduceat(uv[:, 0], ps.starts),
                             np.minimum.reduceat(uv[:, 1], ps.starts), np.maximum.reduceat(uv[:, 1], ps.starts))
        outside = self._outside_frustum(cam, lambda v: np.maximum.reduceat(v, ps.starts))
        todo = np.nonzero((zmax > self.near) & (zmin < self.far) & (view | ~front) & ~outside)[0]
        fills = self._faded(np.array([ps.colors[i] for i in todo], dtype=np.float64).reshape(-1, 3),
                            np.maximum(zmin[todo], 0.0))
        for i, fill in zip(todo, fills):
            a, b = ps.starts[i], ps.ends[i]
            pts = uv[a:b] if front[i] else self._clip_project(cam[a:b])
            if len(pts) >= 3:
                draw.polygon(pts.ravel().tolist(), fill=fill)

    def _draw_quads(self, draw, quads, colors, depth, ego_pose):
        """Convex polygons (Q, K, 3) in the world with colours (Q, 3), drawn far (large ``depth``) to near."""
        if not len(quads):
            return
        cam = self._to_cam(quads, ego_pose)
        z = cam[..., 2]
        zmin, zmax = z.min(-1), z.max(-1)
        uv = self.camera.project(np.concatenate([cam[..., :2], np.where(z > self.near, z, 1.0)[..., None]], -1))
        front = zmin >= self.near
        view = self._in_view(uv[..., 0].min(-1), uv[..., 0].max(-1), uv[..., 1].min(-1), uv[..., 1].max(-1))
        outside = self._outside_frustum(cam, lambda v: v.max(-1))
        keep = np.nonzero((zmax > self.near) & (depth < self.far) & (view | ~front) & ~outside)[0]
        keep = keep[np.argsort(-depth[keep], kind="stable")]
        if not len(keep):
            return
        fills = self._faded(colors[keep], depth[keep])
        pts_all = uv[keep].reshape(len(keep), -1).tolist()
        for j, q in enumerate(keep):
            if front[q]:
                draw.polygon(pts_all[j], fill=fills[j])
            else:
                pts = self._clip_project(cam[q])
                if len(pts) >= 3:
                    draw.polygon(pts.ravel().tolist(), fill=fills[j])

    # -- frames -------------------------------------------------------------------------------------------
    def render(self, ego_pose, time_index: int) -> Image.Image:
        """The front image with the ego rear axle at global ``ego_pose`` (3,) and agents at ``TIMES[time_index]``."""
        from vega_hf.utils.geometry2d import oriented_box_corners

        img = self.background.copy()
        draw = ImageDraw.Draw(img)
        self._draw_polyset(draw, self.ground, ego_pose)
        cam_world = _camera_world_position(self.camera, ego_pose)
        if len(self.dashes):
            depth = np.linalg.norm(self.dashes[:, 0, :2] - cam_world[:2], axis=-1)
            self._draw_quads(draw, self.dashes, self.dash_colors, depth, ego_pose)
        poses = self.tracks.poses[:, time_index]
        veh = self.is_vehicle
        if veh.any():  # shadows on the ground, under everything 3-D
            sh = oriented_box_corners(poses[veh], self.agent_size[veh, 0] + 0.3, self.agent_size[veh, 1] + 0.3)
            sh = np.concatenate([sh, np.zeros(sh.shape[:-1] + (1,))], -1)
            dist = np.linalg.norm(poses[veh, :2] - cam_world[:2], axis=-1)
            self._draw_quads(draw, sh, np.tile(COLORS["shadow"], (len(sh), 1)).astype(float), dist, ego_pose)
        boxes = [self.static, self._agent_faces(poses)]
        quads, colors, depth = _visible_faces(boxes, cam_world)
        lq, lc, ld = self._lamps(time_index, cam_world)
        self._draw_quads(draw, np.concatenate([quads, lq]), np.concatenate([colors, lc]), np.concatenate([depth, ld]),
                         ego_pose)
        return img

    def _agent_faces(self, poses):
        size, veh = self.agent_size, self.is_vehicle
        length, width, height = size[:, 0], size[:, 1], size[:, 2]
        body = np.where(veh, 0.55 * height, 0.0)
        # body (vehicles from 0.25 m up) or the whole object
        b_size = np.stack([length, width, np.where(veh, body - 0.25, height)], -1)
        b_z0 = np.where(veh, 0.25, 0.0)
        c_poses = poses[veh]
        fwd = np.stack([np.cos(c_poses[:, 2]), np.sin(c_poses[:, 2])], -1)
        c_len = np.where(length[veh] < 7, 0.55 * length[veh], 0.97 * length[veh])
        c_center = c_poses[:, :2] - 0.08 * length[veh, None] * fwd
        c_size = np.stack([c_len, 0.9 * width[veh], height[veh] - body[veh]], -1)
        centers = np.concatenate([poses[:, :2], c_center])
        sizes = np.concatenate([b_size, c_size])
        yaws = np.concatenate([poses[:, 2], c_poses[:, 2]])
        z0 = np.concatenate([b_z0, body[veh]])
        colors = np.concatenate([self.agent_color, np.tile([60.0, 70.0, 85.0], (int(veh.sum()), 1))])
        return _faces_of(centers, sizes, yaws, z0, colors)

    def _lamps(self, time_index, cam_world):
        """The lit / dark lamp quads of every head facing the camera, drawn just after their head box."""
        if not len(self.heads):
            return np.zeros((0, 4, 3)), np.zeros((0, 3)), np.zeros(0)
        t = float(np.round((time_index - 15) * 0.1, 6))
        states = np.array([GREEN if self.signals is None else int(self.signals.state(h.signal, t)) for h in self.heads])
        facing = np.stack([np.cos(self.head_facing), np.sin(self.head_facing)], -1)
        seen = ((cam_world[:2] - self.head_xy) * facing).sum(-1) > 0
        colors = np.array([[LAMP_ON[lamp] if lamp == st else LAMP_OFF for lamp in (RED, YELLOW, GREEN)]
                           for st in states], dtype=np.float64)
        dist = np.linalg.norm(self.head_xy - cam_world[:2], axis=-1) - 1e-3
        quads = self.lamps[seen].reshape(-1, 4, 3)
        return quads, colors[seen].reshape(-1, 3), np.repeat(dist[seen], 3)


def _faces_of(centers, sizes, yaws, z0, colors):
    """Faces, normals, shaded colours (B, 6, 3) and centres of boxes, for :func:`_visible_faces`."""
    faces, normals = box_faces(np.asarray(centers, float).reshape(-1, 2), np.asarray(sizes, float).reshape(-1, 3),
                               np.asarray(yaws, float).reshape(-1), np.asarray(z0, float).reshape(-1))
    shade = 0.55 + 0.45 * np.clip(normals @ SUN, 0, 1)
    return faces, normals, np.minimum(colors[:, None, :] * shade[..., None], 255.0), np.asarray(centers).reshape(-1, 2)


def _visible_faces(boxes, cam_world):
    """Front-facing faces of every box set: (Q, 4, 3) quads, (Q, 3) colours, (Q,) depth = box distance."""
    quads, colors, depth = [], [], []
    for faces, normals, shaded, centers in boxes:
        if not len(faces):
            continue
        visible = (normals * (faces.mean(axis=2) - cam_world)).sum(-1) < 0  # (B, 6)
        b, f = np.nonzero(visible)
        quads.append(faces[b, f])
        colors.append(shaded[b, f])
        depth.append(np.linalg.norm(centers[b] - cam_world[:2], axis=-1))
    if not quads:
        return np.zeros((0, 4, 3)), np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(quads), np.concatenate(colors), np.concatenate(depth)


def _camera_world_position(camera, ego_pose):
    t = camera.sensor2ego_translation
    c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    return np.array([ego_pose[0] + c * t[0] - s * t[1], ego_pose[1] + s * t[0] + c * t[1], t[2]])


def _lamp_quads(head, state):
    """Three lamps (red top, yellow, green bottom) on the face of the head towards the approach."""
    c, s = np.cos(head.facing), np.sin(head.facing)
    front = head.position[:2] + 0.21 * np.array([c, s])
    side = np.array([-s, c]) * 0.13
    out = []
    for lamp, dz in ((RED, 0.32), (YELLOW, 0.0), (GREEN, -0.32)):
        z = head.position[2] + dz
        quad = np.array([[*(front + side), z + 0.13], [*(front - side), z + 0.13], [*(front - side), z - 0.13],
                         [*(front + side), z - 0.13]])
        out.append((quad, LAMP_ON.get(lamp) if lamp == state else LAMP_OFF))
    return out


def _static_boxes(world):
    centers, sizes, yaws, z0, colors = [], [], [], [], []
    for b in world.buildings:
        centers.append(b.pose[:2])
        sizes.append(b.size)
        yaws.append(b.pose[2])
        z0.append(0.0)
        colors.append(b.color)
    for head in world.light_heads:  # pole and mast arm
        centers.append(head.pole)
        sizes.append((0.22, 0.22, head.position[2] + 0.5))
        yaws.append(0.0)
        z0.append(0.0)
        colors.append((110, 110, 115))
        mid = (head.pole + head.position[:2]) / 2
        arm = head.position[:2] - head.pole
        centers.append(mid)
        sizes.append((float(np.hypot(*arm)) + 0.2, 0.15, 0.15))
        yaws.append(float(np.arctan2(arm[1], arm[0])))
        z0.append(head.position[2] + 0.45)
        colors.append((110, 110, 115))
    return (np.array(centers).reshape(-1, 2), np.array(sizes).reshape(-1, 3), np.array(yaws), np.array(z0), colors)


_BACKGROUNDS: dict = {}


def _background(camera) -> Image.Image:
    key = (camera.image_size, camera.intrinsic.tobytes(), camera.sensor2ego_rotation.tobytes(),
           camera.sensor2ego_translation.tobytes())
    if key not in _BACKGROUNDS:
        w, h = camera.image_size
        row = camera.horizon_row()
        y = np.arange(h)[:, None]
        f = np.clip(y / max(row, 1.0), 0, 1)[..., None]
        sky = SKY_TOP * (1 - f) + SKY_BOTTOM * f
        img = np.where((y >= row)[..., None], np.array(VERGE, float), sky)
        _BACKGROUNDS[key] = Image.fromarray(np.repeat(img, w, axis=1).astype(np.uint8), "RGB")
    return _BACKGROUNDS[key]
