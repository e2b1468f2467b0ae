"""Street scenes for the synthetic dataset: ego path, annotated objects, clutter.

Everything here lives in the *street frame*: x along the street (the ego drives
towards +x in the lane ``y = EGO_LANE_Y``), y to the left, z up, ground at
``z = 0``. A box row is ``(x, y, z, l, w, h, yaw)`` (z at the box centre,
``l`` along the heading, yaw counter-clockwise from +x); objects move with a
constant street-frame velocity, so ``centre(t) = centre0 + velocity * t``.
The writer (:mod:`dgfusion.data.synthetic`) maps the street frame to the global
frame with one rotation and offset per scene.

Street cross-section (y in metres): four lanes centred at -5.25, -1.75 (ego
lane, +x), +1.75, +5.25 (oncoming, -x); road edge at +-7; parking strips
centred at +-8.2; sidewalks +-[9.4, 12.5] with poles at +-10.3; buildings from +-13.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dgfusion.conventions import CLASS_NAMES

EGO_LANE_Y = -1.75
MAX_EGO_SPEED = 9.0  # [m/s]; the ego speed is uniform in [5, MAX_EGO_SPEED]
EGO_SIZE = (4.9, 2.0, 1.8)  # l, w, h of the ego car, kept clear of objects
ROAD_HALF_WIDTH = 7.0
PARKING_Y = 8.2
SIDEWALK = (9.4, 12.5)
BUILDING_Y = 13.5
POLE_Y = 10.3

HARDNESS = ("easy", "lidar_hard", "camera_hard")
# Kinds of hard instance: lidar_hard -> distant | small | dark; camera_hard -> dim | occluded.
HARD_KINDS = ("none", "distant", "small", "dark", "dim", "occluded")


@dataclass(frozen=True)
class ClassSpec:
    """What a detection class looks like: nuScenes category, mean size, surface."""

    category: str
    lwh: tuple[float, float, float]  # mean size, nuScenes-like
    reflectivity: float  # LiDAR surface reflectivity in [0, 1]
    colour: tuple[int, int, int]  # base RGB of its camera appearance
    pattern: int  # texture id, see sensors.shade_boxes
    eval_range: float  # the devkit's detection_cvpr_2019 class range [m]
    weight: float  # relative frequency in a scene


CLASS_SPECS: dict[str, ClassSpec] = {
    "car": ClassSpec("vehicle.car", (4.63, 1.95, 1.73), 0.35, (200, 35, 35), 1, 50.0, 12.0),
    "truck": ClassSpec("vehicle.truck", (6.9, 2.5, 2.85), 0.4, (35, 80, 210), 2, 50.0, 3.0),
    "construction_vehicle": ClassSpec("vehicle.construction", (6.4, 2.8, 3.2), 0.45, (235, 190, 20), 3, 50.0, 1.0),
    "bus": ClassSpec("vehicle.bus.rigid", (11.0, 2.95, 3.5), 0.4, (30, 160, 60), 4, 50.0, 1.0),
    "trailer": ClassSpec("vehicle.trailer", (12.0, 2.9, 3.8), 0.4, (140, 70, 170), 5, 50.0, 1.0),
    "barrier": ClassSpec("movable_object.barrier", (0.5, 2.5, 1.0), 0.6, (235, 235, 235), 6, 30.0, 5.0),
    "motorcycle": ClassSpec("vehicle.motorcycle", (2.1, 0.8, 1.47), 0.35, (245, 120, 20), 7, 40.0, 2.0),
    "bicycle": ClassSpec("vehicle.bicycle", (1.75, 0.6, 1.3), 0.3, (20, 205, 205), 8, 40.0, 2.0),
    "pedestrian": ClassSpec("human.pedestrian.adult", (0.73, 0.67, 1.77), 0.25, (225, 110, 175), 9, 40.0, 8.0),
    "traffic_cone": ClassSpec("movable_object.trafficcone", (0.41, 0.41, 1.05), 0.7, (255, 95, 0), 10, 30.0, 5.0),
}
assert tuple(CLASS_SPECS) == CLASS_NAMES

BACKGROUND_RGB = (100, 100, 104)  # asphalt: what a dim object blends into


@dataclass
class Objects:
    """The annotated objects of a scene (street frame, N rows).

    ``box0 (N, 7)`` at ``t = 0``, ``velocity (N, 2)`` [m/s], ``label (N,)`` class
    index, ``category``/``attribute`` nuScenes names (attribute ``""`` for none),
    ``reflectivity (N,)``, ``colour (N, 3)`` float RGB, ``pattern (N,)`` texture id,
    ``contrast (N,)`` (1 normal; small for dim objects, which fade into the road colour),
    ``hardness``/``hard_kind`` strings from :data:`HARDNESS` / :data:`HARD_KINDS`.
    """

    box0: np.ndarray
    velocity: np.ndarray
    label: np.ndarray
    category: list[str]
    attribute: list[str]
    reflectivity: np.ndarray
    colour: np.ndarray
    pattern: np.ndarray
    contrast: np.ndarray
    hardness: list[str]
    hard_kind: list[str]

    def boxes_at(self, t: float) -> np.ndarray:
        """``(N, 7)`` boxes at time ``t`` [s] after the scene start."""
        box = self.box0.copy()
        box[:, :2] += self.velocity * t
        return box


@dataclass
class Clutter:
    """Static unannotated boxes: buildings, poles, hedges (M rows).

    ``lidar_pass (M,)`` is the probability that a LiDAR beam passes through
    (foliage has gaps); cameras see every clutter box as opaque.
    """

    box: np.ndarray
    reflectivity: np.ndarray
    colour: np.ndarray
    pattern: np.ndarray
    lidar_pass: np.ndarray


@dataclass
class Scene:
    """One generated scene: ego motion, objects and clutter over ``duration`` seconds."""

    ego_speed: float
    duration: float
    objects: Objects
    clutter: Clutter

    def ego_xy(self, t: float) -> np.ndarray:
        """Street-frame position ``(2,)`` of the ego frame origin at time ``t``."""
        return np.array([self.ego_speed * t, EGO_LANE_Y])


def generate_scene(
    rng: np.random.Generator,
    duration: float,
    num_objects: int,
    lidar_hard_fraction: float,
    camera_hard_fraction: float,
) -> Scene:
    """A random street scene lasting ``duration`` seconds.

    The first 10 objects are one per detection class, placed near the ego path
    and easy where the hard fractions leave enough easy objects, so every class is
    seen in every scene. Hardness is assigned to exactly
    ``round(f * num_objects)`` instances per kind (a shuffled list), then each
    object is placed by its class and hardness (rejection sampling against
    overlap with everything placed so far, over the whole scene duration).
    """
    ego_speed = float(rng.uniform(5.0, MAX_EGO_SPEED))
    length = ego_speed * duration
    n_lidar = int(round(lidar_hard_fraction * num_objects))
    n_camera = int(round(camera_hard_fraction * num_objects))
    hardness = ["lidar_hard"] * n_lidar + ["camera_hard"] * n_camera
    hardness += ["easy"] * (num_objects - len(hardness))
    hardness = [hardness[i] for i in rng.permutation(num_objects)]
    # The one-per-class objects near the ego path are easy where the fractions allow,
    # so that every class is seen by both sensors in every scene.
    first = min(len(CLASS_NAMES), num_objects)
    easy_later = [i for i in range(first, num_objects) if hardness[i] == "easy"]
    for i in range(first):
        if hardness[i] != "easy" and easy_later:
            j = easy_later.pop()
            hardness[i], hardness[j] = hardness[j], hardness[i]

    names = list(CLASS_NAMES)
    weights = np.array([CLASS_SPECS[n].weight for n in names])
    extra = rng.choice(len(names), size=max(num_objects - len(names), 0), p=weights / weights.sum())
    classes = (names + [names[i] for i in extra])[:num_objects]

    placed = _Placer(duration, ego_speed)
    clutter = _static_clutter(rng, length)
    for row in clutter.box:
        placed.add(row, np.zeros(2))
    rows, hedges = [], []
    for i, (name, hard) in enumerate(zip(classes, hardness)):
        near_path = i < len(names)
        for _ in range(200 if near_path else 60):
            cand = _propose(rng, name, hard, ego_speed, length, near_path)
            if placed.free(cand["box"], cand["velocity"]):
                hedge = _hedge_for(cand["box"]) if cand["kind"] == "occluded" else None
                if hedge is not None and not placed.free(hedge, np.zeros(2)):
                    continue
                break
        else:
            continue  # no room: the scene simply has one object fewer
        placed.add(cand["box"], cand["velocity"])
        if hedge is not None:
            placed.add(hedge, np.zeros(2))
            hedges.append(hedge)
        rows.append(cand)
    return Scene(ego_speed, duration, _objects(rows), _with_hedges(clutter, hedges))


def _propose(rng, name: str, hard: str, ego_speed: float, length: float, near_path: bool) -> dict:
    """One candidate placement (not yet checked for overlap) of a ``name`` object of hardness ``hard``."""
    spec = CLASS_SPECS[name]
    kind = "none"
    if hard == "lidar_hard":
        options = ["dark"]
        if name in ("car", "truck", "bus", "motorcycle"):
            options.append("distant")
        if name in ("pedestrian", "traffic_cone", "bicycle", "barrier"):
            options.append("small")
        kind = options[rng.integers(len(options))]
    elif hard == "camera_hard":
        kind = "occluded" if name in ("pedestrian", "bicycle") and rng.random() < 0.7 else "dim"

    lwh = np.array(spec.lwh) * rng.uniform(0.9, 1.1, 3)
    category = spec.category
    if kind == "small":
        lwh = lwh * rng.uniform(0.65, 0.8)
        if name == "pedestrian":
            category = "human.pedestrian.child"
    # Where along the street the object is at mid-scene.
    x_mid = rng.uniform(0.1 * length - 12.0, 0.9 * length + 12.0) if near_path else rng.uniform(-40.0, length + 40.0)
    side = 1.0 if rng.random() < 0.5 else -1.0
    speed, yaw, attribute = 0.0, 0.0, ""

    if kind == "distant":
        # A vehicle far ahead of or behind the ego in its lane, keeping its speed.
        gap = rng.uniform(36.0, 46.0) if name != "motorcycle" else rng.uniform(30.0, 37.0)
        y, speed, yaw = EGO_LANE_Y, ego_speed, 0.0
        x_mid = ego_speed * 0.5 * (length / ego_speed) + side * gap
        attribute = "vehicle.moving"
    elif name in ("car", "truck", "bus", "motorcycle") and rng.random() < 0.65:
        lane = rng.choice([-5.25, 1.75, 5.25])
        speed = rng.uniform(4.0, 10.0)
        yaw = 0.0 if lane < 0 else np.pi
        y = lane
        attribute = "vehicle.moving" if name != "motorcycle" else "cycle.with_rider"
    elif name in ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle"):
        y = side * PARKING_Y
        yaw = (0.0 if side < 0 else np.pi) + rng.normal(0.0, 0.04)
        attribute = {"bus": "vehicle.stopped", "motorcycle": "cycle.without_rider"}.get(name, "vehicle.parked")
    elif name in ("barrier", "traffic_cone"):
        y = side * rng.uniform(ROAD_HALF_WIDTH - 0.7, ROAD_HALF_WIDTH + 0.4)
        yaw = np.pi / 2 + rng.normal(0.0, 0.05) if name == "barrier" else rng.uniform(-np.pi, np.pi)
    elif name == "bicycle":
        if rng.random() < 0.5 and kind != "occluded":
            # Cyclists ride at the outer edge of the outer lanes.
            y, speed, yaw, attribute = side * 6.3, rng.uniform(3.0, 5.5), 0.0 if side < 0 else np.pi, "cycle.with_rider"
            lwh[2] = max(lwh[2], 1.6)  # the rider is inside the box
        else:
            y, yaw, attribute = side * rng.uniform(9.8, 11.8), rng.uniform(-np.pi, np.pi), "cycle.without_rider"
    else:  # pedestrian: crossing the street, walking or standing on the sidewalk
        u = rng.random()
        if kind == "occluded":
            y = side * rng.uniform(SIDEWALK[0] + 1.2, SIDEWALK[1] - 0.4)
            yaw, attribute = rng.uniform(-np.pi, np.pi), "pedestrian.standing"
        elif u < 0.3:
            y, speed, yaw = rng.uniform(-6.0, 6.0), rng.uniform(0.8, 1.6), side * np.pi / 2
            attribute = "pedestrian.moving"
        elif u < 0.7:
            y, speed, yaw = side * rng.uniform(SIDEWALK[0] + 0.4, SIDEWALK[1] - 0.4), rng.uniform(0.8, 1.7), rng.choice([0.0, np.pi])
            attribute = "pedestrian.moving"
        else:
            y, yaw = side * rng.uniform(SIDEWALK[0] + 0.1, SIDEWALK[1] - 0.4), rng.uniform(-np.pi, np.pi)
            attribute = "pedestrian.standing"

    velocity = speed * np.array([np.cos(yaw), np.sin(yaw)])
    duration = length / ego_speed
    x0, y = x_mid - velocity[0] * 0.5 * duration, y - velocity[1] * 0.5 * duration
    box = np.array([x0, y, lwh[2] / 2.0, lwh[0], lwh[1], lwh[2], _wrap(yaw)])
    return {
        "box": box,
        "velocity": velocity,
        "label": CLASS_NAMES.index(name),
        "category": category,
        "attribute": attribute,
        "hardness": hard,
        "kind": kind,
        **_surface(rng, spec, kind),
    }


def _surface(rng, spec: ClassSpec, kind: str) -> dict:
    """Reflectivity, colour and contrast: dark objects absorb the beams, dim ones fade into the road."""
    colour = np.clip(np.array(spec.colour, float) + rng.normal(0.0, 12.0, 3), 0.0, 255.0)
    reflectivity = spec.reflectivity * rng.uniform(0.8, 1.2)
    if kind == "dark":
        reflectivity = rng.uniform(0.003, 0.01)
    contrast = rng.uniform(0.12, 0.25) if kind == "dim" else 1.0
    return {"reflectivity": reflectivity, "colour": colour, "pattern": spec.pattern, "contrast": contrast}


def _hedge_for(box: np.ndarray) -> np.ndarray | None:
    """A foliage hedge between a sidewalk object and the road, taller than 80% of the object."""
    side = np.sign(box[1])
    y = box[1] - side * (max(box[3], box[4]) / 2.0 + 0.55)
    h = 0.9 * box[5]
    return np.array([box[0], y, h / 2.0, max(box[3], box[4]) + 2.0, 0.6, h, 0.0])


def _static_clutter(rng, length: float) -> Clutter:
    """Buildings along both sides and poles at the road edge."""
    boxes, refl, colours, patterns = [], [], [], []
    for side in (-1.0, 1.0):
        x = -80.0
        while x < length + 80.0:
            l, h, depth = rng.uniform(10.0, 30.0), rng.uniform(6.0, 18.0), rng.uniform(6.0, 12.0)
            boxes.append([x + l / 2, side * (BUILDING_Y + depth / 2), h / 2, l, depth, h, 0.0])
            refl.append(rng.uniform(0.2, 0.5))
            colours.append(rng.choice([[170, 150, 120], [150, 90, 70], [130, 130, 135], [190, 180, 160]]))
            patterns.append(20)
            x += l + rng.uniform(0.0, 10.0)
        x = -80.0 + rng.uniform(0.0, 10.0)
        while x < length + 80.0:
            h = rng.uniform(4.0, 7.0)
            boxes.append([x, side * POLE_Y, h / 2, 0.25, 0.25, h, 0.0])
            refl.append(0.5)
            colours.append([80, 80, 85])
            patterns.append(21)
            x += rng.uniform(15.0, 30.0)
    n = len(boxes)
    return Clutter(
        np.array(boxes, float),
        np.array(refl, float),
        np.array(colours, float) + rng.normal(0.0, 6.0, (n, 3)),
        np.array(patterns, np.int64),
        np.zeros(n),
    )


def _with_hedges(clutter: Clutter, hedges: list[np.ndarray]) -> Clutter:
    if not hedges:
        return clutter
    k = len(hedges)
    return Clutter(
        np.concatenate([clutter.box, np.stack(hedges)]),
        np.concatenate([clutter.reflectivity, np.full(k, 0.3)]),
        np.concatenate([clutter.colour, np.tile([[45.0, 110.0, 40.0]], (k, 1))]),
        np.concatenate([clutter.pattern, np.full(k, 22)]),
        np.concatenate([clutter.lidar_pass, np.full(k, 0.85)]),
    )


def _objects(rows: list[dict]) -> Objects:
    return Objects(
        box0=np.array([r["box"] for r in rows], float).reshape(-1, 7),
        velocity=np.array([r["velocity"] for r in rows], float).reshape(-1, 2),
        label=np.array([r["label"] for r in rows], np.int64),
        category=[r["category"] for r in rows],
        attribute=[r["attribute"] for r in rows],
        reflectivity=np.array([r["reflectivity"] for r in rows], float),
        colour=np.array([r["colour"] for r in rows], float).reshape(-1, 3),
        pattern=np.array([r["pattern"] for r in rows], np.int64),
        contrast=np.array([r["contrast"] for r in rows], float),
        hardness=[r["hardness"] for r in rows],
        hard_kind=[r["kind"] for r in rows],
    )


class _Placer:
    """Rejects a new box whose BEV footprint meets a placed one at any time of the scene.

    Footprints are the street-frame axis-aligned hulls of the rotated boxes plus a
    margin; with constant velocities, the times when two hulls overlap along one
    axis form an interval, so an overlap exists iff the x and y intervals meet.
    """

    def __init__(self, duration: float, ego_speed: float) -> None:
        self.duration = duration
        self.centres: list[np.ndarray] = []
        self.extents: list[np.ndarray] = []
        self.velocities: list[np.ndarray] = []
        ego = np.array([0.0, EGO_LANE_Y, 0.9, EGO_SIZE[0], EGO_SIZE[1], EGO_SIZE[2], 0.0])
        ego[0] += 1.4  # the ego frame origin is the rear axle
        self.add(ego, np.array([ego_speed, 0.0]))

    def add(self, box: np.ndarray, velocity: np.ndarray) -> None:
        self.centres.append(box[:2].copy())
        self.extents.append(_half_extent(box) + 0.4)
        self.velocities.append(np.asarray(velocity, float))

    def free(self, box: np.ndarray, velocity: np.ndarray) -> bool:
        c = np.stack(self.centres)
        e = np.stack(self.extents)
        v = np.stack(self.velocities)
        dp = c - box[:2]
        dv = v - velocity
        reach = e + _half_extent(box)
        lo, hi = np.zeros(len(c)), np.full(len(c), self.duration)
        for k in range(2):
            moving = np.abs(dv[:, k]) > 1e-9
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-reach[:, k] - dp[:, k]) / dv[:, k]
                t2 = (reach[:, k] - dp[:, k]) / dv[:, k]
            a = np.where(moving, np.minimum(t1, t2), np.where(np.abs(dp[:, k]) < reach[:, k], -np.inf, np.inf))
            b = np.where(moving, np.maximum(t1, t2), np.where(np.abs(dp[:, k]) < reach[:, k], np.inf, -np.inf))
            lo, hi = np.maximum(lo, a), np.minimum(hi, b)
        return bool(np.all(lo > hi))


def _half_extent(box: np.ndarray) -> np.ndarray:
    """Half sizes ``(2,)`` of the street-axis-aligned hull of a box's footprint."""
    c, s = abs(np.cos(box[6])), abs(np.sin(box[6]))
    return np.array([c * box[3] + s * box[4], s * box[3] + c * box[4]]) / 2.0


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2.0 * np.pi) - np.pi)
