"""Ray casting of synthetic scenes: a 32-beam spinning LiDAR and z-buffered cameras.

Both sensors cast rays from their own origin in a *z-up sensor frame* (the
LiDAR frame itself; for a camera, the ego axes moved to the camera centre) against
oriented boxes ``(x, y, z, l, w, h, yaw)`` given in that frame, the ground plane
``z = ground_z`` and, for cameras, the sky. Work stays vectorised by testing only
candidate (ray, box) pairs: a box's azimuth and elevation span for the LiDAR, its
projected pixel rectangle for a camera; the nearest hit per ray wins (occlusion).

Objects are cast as their *physical surface*, the annotation box shrunk by
:data:`SURFACE_INSET` per side (not at the bottom, which stays on the ground), so
that returns with range noise still fall inside the annotation box, as real
points fall inside nuScenes boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dgfusion.data.synthetic import scene as sc

HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)  # Velodyne HDL-32E, ring 0 lowest
SURFACE_INSET = 0.05  # [m] per side, at most 20% of a half size
SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])


@dataclass
class Surfaces:
    """Boxes in a sensor frame with what the sensors need to know about them (N rows).

    ``box (N, 7)``; ``reflectivity``, ``lidar_pass``, ``contrast (N,)``; ``colour (N, 3)``;
    ``pattern (N,)`` texture id; ``object_index (N,)`` the annotated object's row or -1.
    """

    box: np.ndarray
    reflectivity: np.ndarray
    lidar_pass: np.ndarray
    contrast: np.ndarray
    colour: np.ndarray
    pattern: np.ndarray
    object_index: np.ndarray


def scene_surfaces(scene: sc.Scene, t: float, pose: np.ndarray) -> Surfaces:
    """All boxes of ``scene`` at time ``t`` in the z-up frame ``pose = (x, y, z, yaw)`` (street frame)."""
    obj, cl = scene.objects, scene.clutter
    boxes = obj.boxes_at(t)
    inset = np.minimum(SURFACE_INSET, 0.2 * boxes[:, 3:6] / 2.0)
    boxes[:, 3:5] -= 2.0 * inset[:, :2]
    boxes[:, 5] -= inset[:, 2]  # the bottom stays on the ground
    boxes[:, 2] -= inset[:, 2] / 2.0
    n, m = len(boxes), len(cl.box)
    return Surfaces(
        box=to_frame(np.concatenate([boxes, cl.box]), pose),
        reflectivity=np.concatenate([obj.reflectivity, cl.reflectivity]),
        lidar_pass=np.concatenate([np.zeros(n), cl.lidar_pass]),
        contrast=np.concatenate([obj.contrast, np.ones(m)]),
        colour=np.concatenate([obj.colour, cl.colour]),
        pattern=np.concatenate([obj.pattern, cl.pattern]),
        object_index=np.concatenate([np.arange(n), np.full(m, -1)]),
    )


def to_frame(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes ``(N, 7)`` from the street frame into the z-up frame ``pose = (x, y, z, yaw)``."""
    c, s = np.cos(pose[3]), np.sin(pose[3])
    d = boxes[:, :3] - pose[:3]
    out = boxes.copy()
    out[:, 0] = c * d[:, 0] + s * d[:, 1]
    out[:, 1] = -s * d[:, 0] + c * d[:, 1]
    out[:, 2] = d[:, 2]
    out[:, 6] = boxes[:, 6] - pose[3]
    return out


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Number of points ``(M,)`` inside (or on) each box; points ``(N, >=3)`` and boxes in one frame."""
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    radius = np.linalg.norm(boxes[:, 3:5], axis=1) / 2.0
    lo = np.searchsorted(xs, boxes[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, boxes[:, 0] + radius, side="right")
    counts = np.zeros(len(boxes), np.int64)
    for m in np.flatnonzero(hi > lo):
        p = points[order[lo[m]:hi[m]], :3].astype(np.float64)
        d = p - boxes[m, :3]
        c, s = np.cos(boxes[m, 6]), np.sin(boxes[m, 6])
        inside = ((np.abs(c * d[:, 0] + s * d[:, 1]) <= boxes[m, 3] / 2) & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= boxes[m, 4] / 2)
                  & (np.abs(d[:, 2]) <= boxes[m, 5] / 2))
        counts[m] = int(inside.sum())
    return counts


@dataclass
class Hits:
    """Nearest box hit per ray: ``box (R,)`` surface row or -1, ``t (R,)`` ray parameter
    (inf when no box), ``normal (R, 3)`` in the sensor frame, ``local (R, 3)`` hit point in
    the box frame divided by the half sizes (in [-1, 1])."""

    box: np.ndarray
    t: np.ndarray
    normal: np.ndarray
    local: np.ndarray


def intersect(dirs: np.ndarray, ray: np.ndarray, boxes: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays from the origin ``dirs[ray]`` against ``boxes[box]`` (P pairs).

    Returns the entry ``t (P,)`` (inf where the ray misses) and the entry face ``axis (P,)``.
    """
    o, v = _in_box_frame(dirs, ray, boxes, box)
    near, far = [], []
    for k in range(3):
        inv = 1.0 / np.where(np.abs(v[k]) < 1e-12, 1e-12, v[k])
        half = boxes[box, 3 + k] / 2.0
        t1, t2 = (-half - o[k]) * inv, (half - o[k]) * inv
        near.append(np.minimum(t1, t2))
        far.append(np.maximum(t1, t2))
    t_in = np.maximum(np.maximum(near[0], near[1]), near[2])
    t_out = np.minimum(np.minimum(far[0], far[1]), far[2])
    axis = np.where(near[0] == t_in, 0, np.where(near[1] == t_in, 1, 2))
    return np.where((t_out >= t_in) & (t_in > 1e-6), t_in, np.inf), axis


def _in_box_frame(dirs, ray, boxes, box) -> tuple[tuple, tuple]:
    """Ray origins ``o`` (the sensor) and directions ``v`` in each box's frame, as component tuples."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    ox, oy = -(c * boxes[:, 0] + s * boxes[:, 1]), s * boxes[:, 0] - c * boxes[:, 1]
    cb, sb = c[box], s[box]
    d = dirs[ray]
    o = (ox[box], oy[box], -boxes[box, 2])
    v = (cb * d[:, 0] + sb * d[:, 1], -sb * d[:, 0] + cb * d[:, 1], d[:, 2])
    return o, v


def nearest(dirs, ray, boxes, box, num_rays: int, keep: np.ndarray | None = None) -> tuple[Hits, np.ndarray, np.ndarray]:
    """Cast candidate pairs and keep the nearest hit per ray.

    ``keep (P,)`` drops pairs before the test (beams passing through foliage).
    Returns the :class:`Hits` and, for every hit pair, ``(ray, box)`` (for visibility).
    """
    if keep is not None:
        ray, box = ray[keep], box[keep]
    t, axis = intersect(dirs, ray, boxes, box)
    hit = np.isfinite(t)
    ray, box, t, axis = ray[hit], box[hit], t[hit], axis[hit]
    best = np.full(num_rays, np.inf)
    np.minimum.at(best, ray, t)
    win = np.flatnonzero(t == best[ray])
    owner = np.full(num_rays, -1)
    owner[ray[win]] = win  # exact ties (touching faces) keep one pair
    first = owner[owner >= 0]
    r, bb, tf, ax = ray[first], box[first], t[first], axis[first]
    o, v = _in_box_frame(dirs, r, boxes, bb)
    local = np.stack([o[k] + tf * v[k] for k in range(3)], axis=1)
    sg = -np.sign(np.choose(ax, v))
    out = Hits(np.full(num_rays, -1), np.full(num_rays, np.inf), np.zeros((num_rays, 3)), np.zeros((num_rays, 3)))
    out.box[r] = bb
    out.t[r] = tf
    c, s = np.cos(boxes[bb, 6]), np.sin(boxes[bb, 6])
    nx, ny = np.where(ax == 0, sg, 0.0), np.where(ax == 1, sg, 0.0)
    out.normal[r] = np.stack([c * nx - s * ny, s * nx + c * ny, np.where(ax == 2, sg, 0.0)], axis=1)
    out.local[r] = local / (boxes[bb, 3:6] / 2.0)
    return out, ray, box


def _expand(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ranges ``start[i] .. start[i] + count[i] - 1`` flattened: ``(owner, value)``."""
    owner = np.repeat(np.arange(len(count)), count)
    offset = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    return owner, start[owner] + offset


# ----------------------------------------------------------------------------- LiDAR


@dataclass(frozen=True)
class LidarModel:
    """A spinning LiDAR: beam elevations [deg], azimuth steps per revolution, range noise."""

    elevations_deg: tuple[float, ...] = tuple(HDL32_ELEVATIONS_DEG)
    max_range: float = 100.0
    range_noise: float = 0.02  # [m], Gaussian along the beam


def lidar_scan(rng: np.random.Generator, model: LidarModel, surfaces: Surfaces, ground_z: float,
               street_pose: np.ndarray, azimuth_steps: int) -> np.ndarray:
    """One revolution: ``(P, 5)`` float32 points ``x, y, z, intensity (0-255), ring`` in the sensor frame.

    Rays hit the nearest surface (box or ground); each return is kept with
    probability ``reflectivity * (0.2 + 0.8 cos(incidence)) / 0.02``, falling with
    range squared beyond 30 m (clipped to [0, 1]), which is what makes dark
    objects (reflectivity < 0.01) holes.
    ``street_pose = (x, y, z, yaw)`` of the sensor locates ground hits on the
    street for their reflectivity (lane markings are bright).
    """
    elev = np.deg2rad(np.asarray(model.elevations_deg))
    nb, na = len(elev), azimuth_steps
    az = 2.0 * np.pi * (np.arange(na) + rng.uniform()) / na
    ce = np.cos(elev)[:, None]
    dirs = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(elev)[:, None], (nb, na))], -1).reshape(-1, 3)

    ray, box = _lidar_pairs(surfaces.box, elev, na, float(az[0]))
    keep = rng.random(len(ray)) >= surfaces.lidar_pass[box]
    hits, _, _ = nearest(dirs, ray, surfaces.box, box, nb * na, keep)

    t_ground = np.where(dirs[:, 2] < -1e-6, (ground_z / np.minimum(dirs[:, 2], -1e-6)), np.inf)
    on_box = hits.t <= t_ground
    t = np.where(on_box, hits.t, t_ground)
    valid = t < model.max_range
    reflectivity = np.where(on_box, surfaces.reflectivity[np.maximum(hits.box, 0)], 0.0)
    cos_inc = np.where(on_box, np.abs(np.einsum("ij,ij->i", hits.normal, dirs)), np.abs(dirs[:, 2]))
    ground_pts = dirs * np.where(np.isfinite(t_ground), t_ground, 0.0)[:, None]
    street_xy = _to_street(ground_pts[:, :2], street_pose)
    reflectivity = np.where(on_box, reflectivity, ground_reflectivity(street_xy))
    p_return = np.clip(reflectivity * (0.2 + 0.8 * cos_inc) / (0.02 * np.maximum(1.0, (t / 30.0) ** 2)), 0.0, 1.0)
    valid &= rng.random(len(t)) < p_return
    r = t[valid] + rng.normal(0.0, model.range_noise, int(valid.sum()))
    xyz = dirs[valid] * r[:, None]
    intensity = np.clip(np.round(255.0 * reflectivity[valid] * (0.3 + 0.7 * cos_inc[valid]) + rng.normal(0, 1.5, len(r))), 0, 255)
    ring = np.repeat(np.arange(nb), na)[valid]
    return np.concatenate([xyz, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)


def _lidar_pairs(boxes: np.ndarray, elev: np.ndarray, na: int, az0: float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate ``(ray, box)`` pairs: the beams and azimuth columns each box can reach."""
    corners = _bev_corners(boxes)  # (N, 4, 2)
    ac = np.arctan2(boxes[:, 1], boxes[:, 0])
    delta = np.arctan2(corners[..., 1], corners[..., 0]) - ac[:, None]
    delta = (delta + np.pi) % (2.0 * np.pi) - np.pi
    step = 2.0 * np.pi / na
    j0 = np.ceil((ac + delta.min(1) - az0) / step).astype(np.int64)
    j1 = np.floor((ac + delta.max(1) - az0) / step).astype(np.int64)
    # Horizontal distance from the sensor to the footprint, and to its farthest corner.
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    ox = np.abs(-c * boxes[:, 0] - s * boxes[:, 1])
    oy = np.abs(s * boxes[:, 0] - c * boxes[:, 1])
    dmin = np.hypot(np.maximum(ox - boxes[:, 3] / 2, 0.0), np.maximum(oy - boxes[:, 4] / 2, 0.0))
    inside = dmin == 0.0
    j0, j1 = np.where(inside, 0, j0), np.where(inside, na - 1, j1)
    dmax = np.linalg.norm(corners, axis=-1).max(1)
    zb, zt = boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2
    e_hi = np.where(zt > 0, np.arctan2(zt, dmin), np.arctan2(zt, dmax))
    e_lo = np.where(zb < 0, np.arctan2(zb, dmin), np.arctan2(zb, dmax))
    b0 = np.searchsorted(elev, e_lo, side="left")
    b1 = np.searchsorted(elev, e_hi, side="right")
    ncol = np.maximum(j1 - j0 + 1, 0) * (b1 > b0)
    owner, col = _expand(j0, ncol)
    sub, beam = _expand(b0[owner], (b1 - b0)[owner])
    box = owner[sub]
    return beam * na + col[sub] % na, box


def _bev_corners(boxes: np.ndarray) -> np.ndarray:
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    sx = np.array([1, 1, -1, -1]) * 0.5
    sy = np.array([1, -1, -1, 1]) * 0.5
    lx, ly = sx[None] * boxes[:, 3:4], sy[None] * boxes[:, 4:5]
    x = boxes[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    y = boxes[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], -1)


def _to_street(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[3]), np.sin(pose[3])
    return np.stack([pose[0] + c * xy[:, 0] - s * xy[:, 1], pose[1] + s * xy[:, 0] + c * xy[:, 1]], 1)


def ground_reflectivity(street_xy: np.ndarray) -> np.ndarray:
    """Asphalt 0.1, lane markings 0.6, parking strip 0.12, sidewalk 0.2, verge 0.15."""
    y = np.abs(street_xy[:, 1])
    out = np.where(y < sc.ROAD_HALF_WIDTH, 0.1, np.where(y < sc.SIDEWALK[0], 0.12, np.where(y < sc.BUILDING_Y, 0.2, 0.15)))
    return np.where(_marking(street_xy), 0.6, out)


def _marking(street_xy: np.ndarray) -> np.ndarray:
    """Lane markings: solid centre and edge lines, dashed lines between same-direction lanes."""
    y = street_xy[:, 1]
    solid = (np.abs(y) < 0.1) | (np.abs(np.abs(y) - 6.85) < 0.08)
    dashed = (np.abs(np.abs(y) - 3.5) < 0.08) & ((street_xy[:, 0] % 6.0) < 3.0)
    return solid | dashed


# ----------------------------------------------------------------------------- cameras


@dataclass
class Camera:
    """A pinhole camera: ``intrinsic (3, 3)``, ``rotation (3, 3)`` camera axes (x right,
    y down, z forward) into the z-up sensor frame, image ``size = (H, W)``; ``dirs
    (H * W, 3)`` are the pixel-centre ray directions in the sensor frame (row-major)."""

    intrinsic: np.ndarray
    rotation: np.ndarray
    size: tuple[int, int]
    dirs: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        h, w = self.size
        v, u = np.mgrid[0:h, 0:w]
        pix = np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(h * w)], 0)
        self.dirs = (self.rotation @ np.linalg.inv(self.intrinsic) @ pix).T


def render(camera: Camera, surfaces: Surfaces, ground_z: float, street_pose: np.ndarray,
           rng: np.random.Generator | None, num_objects: int) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Z-buffered render of one camera.

    Returns the ``(H, W, 3)`` uint8 image (None when ``rng`` is None: counts only)
    and, per annotated object, ``projected (num_objects,)`` pixels whose ray meets
    the object and ``visible (num_objects,)`` pixels where it is the nearest surface.
    """
    h, w = camera.size
    dirs = camera.dirs
    ray, box = _camera_pairs(camera, surfaces.box)
    hits, _, hit_box = nearest(dirs, ray, surfaces.box, box, h * w)
    obj = surfaces.object_index
    projected = np.bincount(obj[hit_box][obj[hit_box] >= 0], minlength=num_objects)[:num_objects]
    vis_obj = obj[np.maximum(hits.box, 0)]
    visible = np.bincount(vis_obj[(hits.box >= 0) & (vis_obj >= 0)], minlength=num_objects)[:num_objects]
    if rng is None:
        return None, projected, visible

    t_ground = np.where(dirs[:, 2] < -1e-9, ground_z / np.minimum(dirs[:, 2], -1e-9), np.inf)
    on_box = hits.box >= 0
    on_box &= hits.t <= t_ground
    on_ground = ~on_box & np.isfinite(t_ground)
    rgb = sky_colour(dirs)
    gp = dirs * np.where(on_ground, t_ground, 0.0)[:, None]
    dist = np.linalg.norm(gp[:, :2], axis=1)
    ground = ground_colour(_to_street(gp[:, :2], street_pose), dist)
    rgb = np.where(on_ground[:, None], ground, rgb)
    b = hits.box[on_box]
    boxes_rgb = shade_boxes(surfaces, b, hits.local[on_box], hits.normal[on_box])
    fog = np.exp(-hits.t[on_box] / 250.0)[:, None]
    rgb[on_box] = fog * boxes_rgb + (1 - fog) * np.array([200.0, 210.0, 225.0])
    rgb = rgb + rng.normal(0.0, 3.0, rgb.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w, 3), projected, visible


def _camera_pairs(camera: Camera, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate ``(pixel, box)`` pairs: the pixel rectangle of each box clipped to ``z > near``.

    The clipped box's vertices are its corners in front of the near plane and the
    points where its edges cross it, so their projections bound it exactly.
    """
    h, w = camera.size
    near = 0.05
    cam = _corners(boxes) @ camera.rotation  # (N, 8, 3): rows p^T R = (R^T p)^T, camera coordinates
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # (N, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    crosses = (za > near) != (zb > near)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(crosses, (near - za) / (zb - za), 0.0)
    cut = a + f[..., None] * (b - a)
    pts = np.concatenate([cam, cut], 1)
    ok = np.concatenate([cam[..., 2] > near, crosses], 1)
    z = np.where(ok, pts[..., 2], 1.0)
    uvw = pts @ camera.intrinsic.T
    u, v = uvw[..., 0] / z, uvw[..., 1] / z
    u0 = np.floor(np.where(ok, u, np.inf).min(1))
    u1 = np.floor(np.where(ok, u, -np.inf).max(1))
    v0 = np.floor(np.where(ok, v, np.inf).min(1))
    v1 = np.floor(np.where(ok, v, -np.inf).max(1))
    seen = ok.any(1)
    u0, v0 = np.where(seen, np.clip(u0, 0, w), 0), np.where(seen, np.clip(v0, 0, h), 0)
    u1, v1 = np.where(seen, np.clip(u1, -1, w - 1), -1), np.where(seen, np.clip(v1, -1, h - 1), -1)
    nu = np.maximum(u1 - u0 + 1, 0).astype(np.int64)
    nv = np.maximum(v1 - v0 + 1, 0).astype(np.int64)
    owner, row = _expand(v0.astype(np.int64), nv * (nu > 0))
    sub, col = _expand(u0.astype(np.int64)[owner], nu[owner])
    return row[sub] * w + col, owner[sub]


# Corner index pairs of the 12 box edges (corners 0-3 bottom, 4-7 top, see _corners).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def _corners(boxes: np.ndarray) -> np.ndarray:
    bev = _bev_corners(boxes)
    zb = (boxes[:, 2] - boxes[:, 5] / 2)[:, None, None]
    zt = (boxes[:, 2] + boxes[:, 5] / 2)[:, None, None]
    lower = np.concatenate([bev, np.broadcast_to(zb, bev.shape[:2] + (1,))], -1)
    upper = np.concatenate([bev, np.broadcast_to(zt, bev.shape[:2] + (1,))], -1)
    return np.concatenate([lower, upper], 1)


def sky_colour(dirs: np.ndarray) -> np.ndarray:
    up = np.clip(dirs[:, 2] / np.linalg.norm(dirs, axis=1) / 0.5, 0.0, 1.0)[:, None]
    return (1 - up) * np.array([205.0, 215.0, 232.0]) + up * np.array([85.0, 135.0, 210.0])


def ground_colour(street_xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Asphalt, markings, parking strip, tiled sidewalk, verge; fading into haze with distance."""
    x, y = street_xy[:, 0], np.abs(street_xy[:, 1])
    base = _ground_base(y)
    seam = (y >= sc.SIDEWALK[0]) & (y < sc.BUILDING_Y) & ((x % 1.5) < 0.06)
    base = np.where(seam[:, None], base * 0.8, base)
    marking = _marking(street_xy)
    centre = np.abs(street_xy[:, 1]) < 0.1
    base = np.where(marking[:, None], np.where(centre[:, None], [215.0, 190.0, 70.0], [225.0, 225.0, 225.0]), base)
    haze = (1 - np.exp(-dist / 120.0))[:, None]
    return (1 - haze) * base + haze * np.array([200.0, 210.0, 225.0])


def _ground_base(y: np.ndarray) -> np.ndarray:
    road = np.array(sc.BACKGROUND_RGB, float)
    parking = np.array([115.0, 112.0, 108.0])
    sidewalk = np.array([168.0, 163.0, 152.0])
    verge = np.array([120.0, 112.0, 88.0])
    out = np.where((y < sc.ROAD_HALF_WIDTH)[:, None], road, parking)
    out = np.where((y >= sc.SIDEWALK[0])[:, None], sidewalk, out)
    return np.where((y >= sc.BUILDING_Y)[:, None], verge, out)


def shade_boxes(surfaces: Surfaces, box: np.ndarray, local: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """RGB ``(P, 3)`` of box hits from their texture ``pattern``, Lambert shading and contrast.

    ``local`` is the hit in the box frame scaled to [-1, 1]: ``x`` along the length,
    ``z`` up. Textures: vehicles have dark windows and wheels, buses a window band,
    barriers red-white stripes, cones a white band, pedestrians head/torso/legs,
    buildings windows, hedges leaf noise.
    """
    rgb = surfaces.colour[box].copy()
    pattern = surfaces.pattern[box]
    side = np.abs(normal[:, 2]) < 0.5
    metric = local * (surfaces.box[box, 3:6] / 2.0)
    for pat in np.unique(pattern):
        idx = np.flatnonzero(pattern == pat)
        rgb[idx] = _texture(int(pat), rgb[idx], local[idx], metric[idx], side[idx])
    shade = 0.6 + 0.4 * np.clip(normal @ SUN, 0.0, 1.0)
    rgb *= shade[:, None]
    bg = 0.8 * np.array(sc.BACKGROUND_RGB, float)
    return bg + surfaces.contrast[box][:, None] * (rgb - bg)


_GLASS = np.array([45.0, 55.0, 70.0])
_DARK = np.array([30.0, 30.0, 32.0])


def _texture(pattern: int, base: np.ndarray, local: np.ndarray, metric: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Paint one texture (see :data:`dgfusion.data.synthetic.scene.CLASS_SPECS` pattern ids; 20 building, 21 pole, 22 hedge)."""
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    out = base.copy()
    if pattern in (1, 2, 3, 4, 5):  # vehicles: windows, then dark wheels and underbody
        if pattern == 1:
            out[side & (z > 0.15) & (z < 0.8) & (np.abs(x) < 0.6)] = _GLASS
        elif pattern == 2:
            cargo = x < 0.45
            out[cargo] = 0.5 * out[cargo] + 0.5 * np.array([210.0, 210.0, 215.0])
            out[side & (z > 0.2) & (x > 0.6)] = _GLASS
        elif pattern == 3:
            out[(z < -0.2) & (((x + z) * 3.0) % 1.0 < 0.5)] = _DARK
        elif pattern == 4:
            out[side & (z > -0.1) & (z < 0.6)] = _GLASS
        else:
            out[(z * 5.0) % 1.0 < 0.2] *= 0.6
        out[z < -0.6] = _DARK
    elif pattern == 6:  # barrier: red and white stripes
        out[((y * 2.0 + z) * 1.5) % 1.0 < 0.5] = [215.0, 30.0, 30.0]
    elif pattern == 7:  # motorcycle: dark wheels and engine
        out[z < -0.1] = _DARK
    elif pattern == 8:  # bicycle: a coloured frame with see-through-looking gaps
        out[~((((x * 2.5) % 1.0) < 0.35) | (((z * 2.5) % 1.0) < 0.35))] = [60.0, 60.0, 60.0]
    elif pattern == 9:  # pedestrian: head, clothes, trousers
        out[z > 0.75] = [225.0, 185.0, 150.0]
        out[z < -0.05] = [40.0, 45.0, 95.0]
    elif pattern == 10:  # traffic cone: white band
        out[(z > -0.1) & (z < 0.3)] = [240.0, 240.0, 240.0]
    elif pattern == 20:  # building: a window grid on the facades
        grid = side & ((metric[:, 2] % 3.0) > 1.0) & ((np.abs(metric[:, 0]) + np.abs(metric[:, 1])) % 3.0 > 1.2)
        out[grid] = [60.0, 70.0, 90.0]
    elif pattern == 22:  # hedge: leaf noise
        leaves = np.sin(metric[:, 0] * 7.3 + metric[:, 2] * 5.1) * np.sin(metric[:, 1] * 6.7 - metric[:, 2] * 8.3) > 0.3
        out[leaves] *= 0.6
    return out
