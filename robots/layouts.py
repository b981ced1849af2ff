"""Seeded obstacle layouts for the closed-loop gap run, in six families of rising difficulty.

Every layout is a :class:`robots.scene.Scene` (textured boxes 0.40 m tall, centred on the camera's
height, so the only way on is between or around them, and a distant wall) plus what a run is
judged by: the finish line the camera must pass (world x) and, for the families with one gap, the
gap's edges the camera must end between. Geometry is drawn in the start pose's frame: ``s``
forward along the start heading (world +x), ``t`` to the camera's left (world +y).

Families (:data:`FAMILIES`; ranges in :class:`FamilyRanges`):

- ``gap``: two slabs side by side, a gap of 10-16 cm centred up to 8 cm off the start heading;
- ``narrow``: the same with gaps from the camera housing's width plus 2 cm (6 cm) to 9 cm;
- ``offset``: a 12-16 cm gap 8 cm or more to one side, up to the bearing the rule's widest turn
  (30 degrees) reaches from the start;
- ``staggered``: the two slabs at different distances (5-15 cm apart in depth);
- ``second-obstacle``: a 26-32 cm opening between two slabs, then a third, narrower obstacle
  10-18 cm behind it, off the opening's centre, so the camera must turn again after passing;
- ``clutter``: 3-6 boxes of random width, depth and texture scattered in front of the camera.

Every drawn layout must be passable by the arm, checked geometrically when it is drawn
(:func:`plan_route`): a route of camera poses from the start to ``finish_overshoot_m`` beyond the
farthest far face (the run stops at the end of the first 5 cm step that ends 2 cm past it), in
2 cm steps with headings of 0, +-14 and +-26.6 degrees (within the navigation rule's 30 degree
limit; at most 14 degrees of turn, in place, per step), within the arm's reach, along which the
WHOLE ARM keeps ``arm_margin_m`` from every footprint: not only the camera housing (4 cm wide,
0-0.15 m behind the optical centre) but the wrist (9 cm wide, 0.15-0.20 m behind) and the links
behind it (21 cm and more across from about 0.20 m behind), as measured from the UR10 itself in
the obstacles' height band (:func:`measure_arm_footprint`; the table is robots/_arm_footprint.py).
A point camera with a clearance is not enough: after a gap the arm follows the camera through
it, so a layout that asks the camera to go on more than about 0.15 m past a gap narrower than the
wrist, or 0.20 m past one narrower than the links behind it, cannot be driven without contact.
A draw without a route is drawn again from the same generator, so a seed still gives one layout.
The route also serves the arm's reachability check before a run. Textures are drawn from every
family in ``robots.textures.TEXTURE_FAMILIES``.

The same family and seed give the same layout (``numpy.random.default_rng(seed)``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from robots.scene import Obstacle, Scene, _background_for, _derived_seed, _start_axis
from robots.textures import TEXTURE_FAMILIES

FAMILIES = ("gap", "narrow", "offset", "staggered", "second-obstacle", "clutter")
OBSTACLE_HEIGHT_M = 0.40  # [m] every obstacle: taller than the camera can see over
SLAB_WIDTH_M = 0.35  # [m] the two slabs of the gap families
THICKNESS_M = 0.03  # [m] slab depth along the start heading
BACKGROUND_DISTANCE_M = 2.5  # [m] the wall, far beyond the caution distance


@dataclass(frozen=True)
class FamilyRanges:
    """Where each family's parameters are drawn from (uniform)."""

    gap_width_m: tuple[float, float] = (0.10, 0.16)  # [m] gap, narrow-free families
    gap_offset_m: tuple[float, float] = (-0.08, 0.08)  # [m] gap centre, positive left
    distance_m: tuple[float, float] = (0.35, 0.45)  # [m] start to the (nearest) front face
    narrow_width_m: tuple[float, float] = (0.06, 0.09)  # [m] housing 0.04 m + 0.02 m and up
    narrow_offset_m: tuple[float, float] = (-0.05, 0.05)  # [m]
    offset_width_m: tuple[float, float] = (0.12, 0.16)  # [m]
    offset_min_m: float = 0.08  # [m] smallest |offset|; the largest is distance * tan(30 deg)
    max_turn_deg: float = 30.0  # [deg] the navigation rule's widest heading change per step
    stagger_m: tuple[float, float] = (0.05, 0.15)  # [m] depth between the two slabs' fronts
    # second-obstacle: an opening the arm's links behind the wrist (21 cm wide, 0.20 m and more
    # behind the camera) can follow the camera through, the third obstacle behind it
    second_gap_width_m: tuple[float, float] = (0.26, 0.32)  # [m]
    second_distance_m: tuple[float, float] = (0.30, 0.38)  # [m] start to the slabs' front faces
    second_behind_m: tuple[float, float] = (0.10, 0.18)  # [m] gap's far face to the third's front
    second_width_m: tuple[float, float] = (0.08, 0.12)  # [m] third obstacle's width
    second_shift_m: tuple[float, float] = (0.04, 0.08)  # [m] |third's centre - gap centre|
    clutter_count: tuple[int, int] = (3, 6)  # [-] obstacles, inclusive
    clutter_width_m: tuple[float, float] = (0.05, 0.15)  # [m]
    clutter_depth_m: tuple[float, float] = (0.03, 0.08)  # [m]
    clutter_s_m: tuple[float, float] = (0.30, 0.52)  # [m] front faces, along the start heading
    clutter_t_m: tuple[float, float] = (-0.20, 0.20)  # [m] centres, to the left
    workspace_half_width_m: float = 0.30  # [m] a route must stay within this of the start line
    arm_margin_m: float = 0.005  # [m] footprints grown by this against the arm's measured footprint
    grid_m: float = 0.005  # [m] cell of the passability grid
    route_step_m: float = 0.02  # [m] a route's step along the start heading
    # [m] a route ends this far beyond the farthest far face: the run stops at the end of the
    # first 5 cm step that ends 2 cm past it
    finish_overshoot_m: float = 0.07
    reach_s_m: float = 0.70  # [m] farthest the camera goes from the start (the arm's reach)
    max_draws: int = 200  # [-] redraws before giving up (ValueError)


@dataclass(frozen=True)
class Box:
    """A footprint in the start frame: front face at ``s`` (m), centre ``t`` (m), width, depth."""

    s: float  # [m] front face along the start heading
    t: float  # [m] centre, to the left
    width_m: float  # [m] along t
    depth_m: float  # [m] along s
    texture: str

    @property
    def far_s(self) -> float:
        """[m] the far face along the start heading."""
        return self.s + self.depth_m


@dataclass(frozen=True)
class Layout:
    """A drawn layout: the scene and what a run through it is judged by."""

    family: str
    seed: int  # [-] the layout's seed (geometry, textures)
    scene: Scene
    boxes: tuple[Box, ...]  # the obstacles' footprints in the start frame, scene order
    front_x_m: float  # [m] world x of the nearest front face
    finish_x_m: float  # [m] world x of the farthest far face: the camera must get past it
    gap_y_m: tuple[float, float] | None  # [m] world (right, left) edges the camera must end
    # between (families with one gap), else None
    route_m: tuple[tuple[float, float], ...]  # [m] world (x, y) of a passable route, start to end

    def geometry(self) -> dict:
        """The run's yardsticks (the keys ``experiments.gap_run.layout`` gives for two slabs)."""
        right, left = self.gap_y_m if self.gap_y_m is not None else (None, None)
        return {
            "front_x_m": self.front_x_m,
            "far_x_m": self.finish_x_m,
            "gap_left_y_m": left,
            "gap_right_y_m": right,
        }


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


def _texture(rng: np.random.Generator) -> str:
    return str(TEXTURE_FAMILIES[int(rng.integers(0, len(TEXTURE_FAMILIES)))])


def _two_slabs(
    left_s: float, right_s: float, offset: float, width: float, texture: str
) -> list[Box]:
    half = width / 2 + SLAB_WIDTH_M / 2
    return [
        Box(left_s, offset + half, SLAB_WIDTH_M, THICKNESS_M, texture),
        Box(right_s, offset - half, SLAB_WIDTH_M, THICKNESS_M, texture),
    ]


def _draw_boxes(family: str, rng: np.random.Generator, r: FamilyRanges) -> tuple[list[Box], bool]:
    """Footprints of one draw, and whether the family has a single gap to end in."""
    if family in ("gap", "narrow", "offset", "staggered", "second-obstacle"):
        d = _uniform(rng, r.second_distance_m if family == "second-obstacle" else r.distance_m)
        if family == "narrow":
            width, offset = _uniform(rng, r.narrow_width_m), _uniform(rng, r.narrow_offset_m)
        elif family == "offset":
            width = _uniform(rng, r.offset_width_m)
            far = d * math.tan(math.radians(r.max_turn_deg))
            offset = _uniform(rng, (r.offset_min_m, far)) * (1 if rng.random() < 0.5 else -1)
        elif family == "second-obstacle":
            width, offset = _uniform(rng, r.second_gap_width_m), _uniform(rng, r.gap_offset_m)
        else:
            width, offset = _uniform(rng, r.gap_width_m), _uniform(rng, r.gap_offset_m)
        texture = _texture(rng)
        left_s = right_s = d
        if family == "staggered":
            stagger = _uniform(rng, r.stagger_m)
            if rng.random() < 0.5:
                left_s += stagger
            else:
                right_s += stagger
        boxes = _two_slabs(left_s, right_s, offset, width, texture)
        if family == "second-obstacle":
            shift = _uniform(rng, r.second_shift_m) * (1 if rng.random() < 0.5 else -1)
            boxes.append(
                Box(
                    d + THICKNESS_M + _uniform(rng, r.second_behind_m),
                    offset + shift,
                    _uniform(rng, r.second_width_m),
                    THICKNESS_M,
                    _texture(rng),
                )
            )
            return boxes, False
        return boxes, True
    if family == "clutter":
        n = int(rng.integers(r.clutter_count[0], r.clutter_count[1] + 1))
        boxes = [
            Box(
                _uniform(rng, r.clutter_s_m),
                _uniform(rng, r.clutter_t_m),
                _uniform(rng, r.clutter_width_m),
                _uniform(rng, r.clutter_depth_m),
                _texture(rng),
            )
            for _ in range(n)
        ]
        return boxes, False
    raise ValueError(f"unknown layout family {family!r}; expected one of {', '.join(FAMILIES)}")


def _overlap(a: Box, b: Box) -> bool:
    return a.s < b.far_s and b.s < a.far_s and abs(a.t - b.t) < (a.width_m + b.width_m) / 2


def _arm_offsets(heading_rad: float, cell_m: float) -> np.ndarray:
    """(K, 2) int: the grid cells (ds, dt) the arm covers relative to the camera at this heading.

    The measured footprints (robots._arm_footprint) of the measured headings nearest below and
    above ``heading_rad`` are both taken (the union), each turned to ``heading_rad``; every
    measured cell contributes its four corners and centre, so turning leaves no holes.
    """
    from robots._arm_footprint import FOOTPRINT

    yaws = np.radians(FOOTPRINT["yaws_deg"])
    if not yaws[0] - 1e-9 <= heading_rad <= yaws[-1] + 1e-9:
        raise ValueError(
            f"heading {math.degrees(heading_rad):.1f} deg is outside the measured arm footprint "
            f"({FOOTPRINT['yaws_deg'][0]} to {FOOTPRINT['yaws_deg'][-1]} deg)"
        )
    near = np.flatnonzero(np.abs(yaws - heading_rad) < 1e-9)
    if near.size == 0:
        above = int(np.searchsorted(yaws, heading_rad))
        near = np.array([above - 1, above])
    cell = FOOTPRINT["cell_m"]
    corners = np.array([(0.0, 0.0), (-0.5, -0.5), (-0.5, 0.5), (0.5, -0.5), (0.5, 0.5)]) * cell
    points = []
    for k in near:
        for row, low, high in FOOTPRINT["rows"][k]:
            t = np.arange(low, high + 1) * cell
            d = np.full_like(t, row * cell)
            points.append(np.c_[d, t])
    pts = np.concatenate(points)
    pts = (pts[:, None, :] + corners[None]).reshape(-1, 2)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    # behind d along the heading, t to its left: offset -d (c, s) + t (-s, c) in (s, t)
    ds = -pts[:, 0] * c - pts[:, 1] * s
    dt = -pts[:, 0] * s + pts[:, 1] * c
    return np.unique(np.c_[np.round(ds / cell_m), np.round(dt / cell_m)].astype(int), axis=0)


@functools.lru_cache(maxsize=16)
def _arm_kernel(heading_rad: float, cell_m: float) -> np.ndarray:
    """The arm's cells at this heading as a centred 0/1 image (rows ds, columns dt; read only)."""
    cells = _arm_offsets(heading_rad, cell_m)
    a, b = np.abs(cells).max(axis=0)
    kernel = np.zeros((2 * a + 1, 2 * b + 1))
    kernel[cells[:, 0] + a, cells[:, 1] + b] = 1.0
    kernel.flags.writeable = False
    return kernel


@dataclass(frozen=True)
class RoutePoint:
    """A camera pose of a route: position in the start frame and heading (left positive)."""

    s: float  # [m] along the start heading
    t: float  # [m] to the left
    heading_rad: float  # [rad] from the start heading


def plan_route(
    boxes: tuple[Box, ...] | list[Box], ranges: FamilyRanges = FamilyRanges()
) -> list[RoutePoint] | None:
    """A route the arm can carry the camera along, from the start to the finish, or None.

    The camera moves in steps of ``route_step_m`` along the start heading, each with a lateral
    move of k grid cells, k in -2..2 (with the defaults headings 0, +-14.0 and +-26.6 degrees:
    within the navigation rule's 30 degree limit); the heading changes by at most one class per
    step, turning in place at the step's start. At every pose (and at the new heading before
    each step) the whole arm, as measured from above in the obstacles' height band
    (:func:`measure_arm_footprint`: the camera housing, the wrist and the links behind it),
    must keep ``arm_margin_m`` from every footprint; the camera stays within
    ``workspace_half_width_m`` of the start line and ends ``finish_overshoot_m`` beyond the
    farthest far face, at most ``reach_s_m`` from the start. Among the routes found, the one
    ending nearest the start line (then straightest) is returned.
    """
    from scipy.signal import correlate

    h, m = ranges.grid_m, ranges.arm_margin_m
    per_step = round(ranges.route_step_m / h)  # grid cells along s per step
    if not boxes:
        return [RoutePoint(0.0, 0.0, 0.0)]
    end_s = max(b.far_s for b in boxes) + ranges.finish_overshoot_m
    if end_s > ranges.reach_s_m:
        return None
    reach_back = 0.65  # [m] the footprint's depth behind the camera, and a margin
    lateral = ranges.workspace_half_width_m + 0.65
    s = np.arange(-reach_back, end_s + ranges.route_step_m + h, h)
    t = np.arange(-lateral, lateral + h / 2, h)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    occupied = np.zeros(ss.shape)
    for b in boxes:
        inside = (ss > b.s - m) & (ss < b.far_s + m) & (np.abs(tt - b.t) < b.width_m / 2 + m)
        occupied[inside] = 1.0
    classes = (-2, -1, 0, 1, 2)
    headings = [math.atan2(k * h, per_step * h) for k in classes]
    blocked = [
        correlate(occupied, _arm_kernel(heading, h), mode="same", method="fft") > 0.5
        for heading in headings
    ]
    i0 = int(np.argmin(np.abs(s)))
    cam_t = np.flatnonzero(np.abs(t) <= ranges.workspace_half_width_m + 1e-9)
    j0 = int(np.argmin(np.abs(t)))
    columns = list(range(i0, s.size, per_step))
    n_k = len(classes)
    free = np.stack([~blocked[k][np.ix_(columns, cam_t)] for k in range(n_k)], axis=-1)
    start_j = int(np.flatnonzero(cam_t == j0)[0])
    if not free[0, start_j, classes.index(0)]:
        return None
    reach = np.zeros(free.shape, dtype=bool)
    parent = np.full((*free.shape, 2), -1, dtype=int)  # (previous t index, previous class)
    reach[0, start_j, classes.index(0)] = True
    n_t = cam_t.size
    for c in range(1, len(columns)):
        for k, dk in enumerate(classes):
            for kp in (k - 1, k, k + 1):
                if not 0 <= kp < n_k:
                    continue
                # at (c-1, j'): arrived with class kp, turn to k in place, step to j' + dk
                ok = reach[c - 1, :, kp] & free[c - 1, :, k]
                src = np.flatnonzero(ok)
                dst = src + dk
                keep = (dst >= 0) & (dst < n_t)
                src, dst = src[keep], dst[keep]
                land = free[c, dst, k] & ~reach[c, dst, k]
                reach[c, dst[land], k] = True
                parent[c, dst[land], k] = np.c_[src[land], np.full(land.sum(), kp)]
        if not reach[c].any():
            return None
        if s[columns[c]] >= end_s - 1e-9:
            break
    else:
        return None
    ends = np.argwhere(reach[c])
    j, k = min(ends.tolist(), key=lambda e: (abs(t[cam_t[e[0]]]), abs(classes[e[1]])))
    route = []
    while c >= 0:
        route.append(RoutePoint(float(s[columns[c]]), float(t[cam_t[j]]), headings[k]))
        if c == 0:
            break
        j, k = parent[c, j, k]
        c -= 1
    return route[::-1]


def passable_route(
    boxes: tuple[Box, ...] | list[Box], ranges: FamilyRanges = FamilyRanges()
) -> list[tuple[float, float]] | None:
    """The (s, t) points of :func:`plan_route`'s route, or None if the arm has none."""
    route = plan_route(boxes, ranges)
    return None if route is None else [(p.s, p.t) for p in route]


def draw_layout(
    family: str,
    seed: int,
    *,
    camera_start_world_T_camera: np.ndarray,
    ranges: FamilyRanges = FamilyRanges(),
) -> Layout:
    """The layout of ``family`` for ``seed`` (redrawn until it is passable), as a Scene.

    Raises ValueError for an unknown family, a bad seed, or no passable draw in ``max_draws``.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown layout family {family!r}; expected one of {', '.join(FAMILIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"layout seed must be a non-negative integer, got {seed!r}")
    start = np.asarray(camera_start_world_T_camera, dtype=float)
    return _draw_layout(family, int(seed), tuple(start.ravel().tolist()), ranges)


@functools.lru_cache(maxsize=32)
def _draw_layout(family: str, seed: int, start: tuple, ranges: FamilyRanges) -> Layout:
    """draw_layout's work, kept for the layouts drawn last (a sweep runs every policy on one)."""
    position, axis = _start_axis(np.array(start).reshape(4, 4))
    rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
    for _ in range(ranges.max_draws):
        boxes, one_gap = _draw_boxes(family, rng, ranges)
        if any(_overlap(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1 :]):
            continue
        route = passable_route(boxes, ranges)
        if route is not None:
            break
    else:
        raise ValueError(f"no passable {family} layout in {ranges.max_draws} draws (seed {seed})")
    left = np.array([-axis[1], axis[0], 0.0])
    yaw = float(math.atan2(axis[1], axis[0]))

    def world(s: float, t: float) -> np.ndarray:
        return position + axis * s + left * t

    obstacles = []
    for k, b in enumerate(boxes):
        centre = world(b.s + b.depth_m / 2, b.t)
        name = ("left_slab", "right_slab")[k] if k < 2 and family != "clutter" else f"box{k}"
        obstacles.append(
            Obstacle(
                name=name,
                center_m=tuple(float(x) for x in centre),
                size_m=(b.width_m, OBSTACLE_HEIGHT_M, b.depth_m),
                yaw_rad=yaw,
                texture=b.texture,
                seed=_derived_seed(int(seed), k),
            )
        )
    wall_texture = "stone" if boxes[0].texture != "stone" else "brick"
    background = _background_for(
        position, BACKGROUND_DISTANCE_M, wall_texture, _derived_seed(int(seed), 99), (50.0, 25.0)
    )
    gap = None
    if one_gap:
        left_box, right_box = boxes[0], boxes[1]
        gap = (
            float(world(0.0, right_box.t + right_box.width_m / 2)[1]),
            float(world(0.0, left_box.t - left_box.width_m / 2)[1]),
        )
    step = max(1, len(route) // 12)
    sampled = route[::step] + ([route[-1]] if (len(route) - 1) % step else [])
    return Layout(
        family=family,
        seed=int(seed),
        scene=Scene(obstacles=tuple(obstacles), background=background),
        boxes=tuple(boxes),
        front_x_m=float(world(min(b.s for b in boxes), 0.0)[0]),
        finish_x_m=float(world(max(b.far_s for b in boxes), 0.0)[0]),
        gap_y_m=gap,
        route_m=tuple((float(world(s, t)[0]), float(world(s, t)[1])) for s, t in sampled),
    )


# ---------------------------------------------------------------------------- the arm's footprint

FOOTPRINT_YAWS_DEG = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)  # [deg] headings measured
# [m] camera (x, y) offsets from the start where the footprint is measured (the union is kept)
FOOTPRINT_POSITIONS_M = tuple(
    (s, t) for s in (0.20, 0.30, 0.40, 0.50, 0.60, 0.70) for t in (-0.20, -0.10, 0.0, 0.10, 0.20)
)


def measure_arm_footprint(
    *,
    yaws_deg: tuple[float, ...] = FOOTPRINT_YAWS_DEG,
    positions_m: tuple[tuple[float, float], ...] = FOOTPRINT_POSITIONS_M,
    cell_m: float = 0.005,
    depth_m: float = 0.60,
    half_width_m: float = 0.60,
) -> dict:
    """Where the arm is, seen from above in the obstacles' height band, behind the camera.

    For each heading in ``yaws_deg`` and each camera position in ``positions_m`` ((s, t) from
    the start pose, the camera looking along the heading), the arm is put there by IK (control.ik,
    from its seed branch, along a straight approach from the start and a turn in place) and a thin
    vertical probe (``cell_m`` square, as tall as the obstacles) is placed on a grid of ``cell_m``
    cells in the camera's heading frame, ``depth_m`` behind the optical centre and
    ``half_width_m`` to either side; a cell is the arm's if the probe touches any link or the
    camera housing (PyBullet ``getClosestPoints`` at distance 0). Returns, per heading, the
    union over positions as one interval of cells per row: ``{"cell_m", "yaws_deg", "rows":
    [[(row, t_low, t_high), ...] per heading]}`` (row = cells behind, t in cells, left positive).
    """
    import tempfile
    from pathlib import Path

    import pybullet as p

    from control.ik import IKError, initial_configuration, solve_trajectory
    from control.navigation import yawed
    from control.trajectories import default_start_pose
    from robots.arm import load_pinocchio, load_pybullet, set_configuration

    start = default_start_pose()
    pin_arm = load_pinocchio()
    client = p.connect(p.DIRECT)
    try:
        with tempfile.TemporaryDirectory(prefix="footprint-") as assets:
            arm = load_pybullet(client, Path(assets))
            half = [cell_m / 2, cell_m / 2, OBSTACLE_HEIGHT_M / 2]
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
            probe = p.createMultiBody(0.0, shape, -1, [9.0, 9.0, 9.0], physicsClientId=client)
            parts = [(arm.body_id, link) for link in arm.link_indices]
            parts.append((arm.housing_body_id, -1))
            rows_n = round(depth_m / cell_m) + 1
            cols = np.arange(-round(half_width_m / cell_m), round(half_width_m / cell_m) + 1)
            z = start[2, 3]
            out = []
            unreachable = []  # (yaw, s, t) the arm cannot reach: left out
            for yaw in yaws_deg:
                occupied = np.zeros((rows_n, cols.size), dtype=bool)
                for s, t in positions_m:
                    poses = []
                    for f in np.linspace(0.0, 1.0, 25):
                        pose = start.copy()
                        pose[:2, 3] = start[:2, 3] + f * np.array([s, t])
                        poses.append(pose)
                    end = poses[-1]
                    poses += [yawed(end, math.radians(a)) for a in np.linspace(0.0, yaw, 7)[1:]]
                    q0 = initial_configuration(pin_arm, poses[0])
                    try:
                        q = solve_trajectory(
                            pin_arm.model, pin_arm.camera_frame_id, np.array(poses), q0
                        )
                    except IKError:
                        unreachable.append((yaw, s, t))
                        continue
                    set_configuration(arm, q.q[-1])
                    c = poses[-1][:3, 3]
                    forward = np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw))])
                    left = np.array([-forward[1], forward[0]])
                    boxes = []
                    for body, link in parts:
                        lo, hi = p.getAABB(body, link, physicsClientId=client)
                        if (
                            hi[2] >= z - OBSTACLE_HEIGHT_M / 2
                            and lo[2] <= z + OBSTACLE_HEIGHT_M / 2
                        ):
                            boxes.append((body, link, np.array(lo[:2]), np.array(hi[:2])))
                    for i in range(rows_n):
                        for j, col in enumerate(cols):
                            xy = c[:2] - forward * i * cell_m + left * col * cell_m
                            near = [
                                (b, k)
                                for b, k, lo, hi in boxes
                                if np.all(xy >= lo - cell_m) and np.all(xy <= hi + cell_m)
                            ]
                            if not near or occupied[i, j]:
                                continue
                            p.resetBasePositionAndOrientation(
                                probe, [xy[0], xy[1], z], [0, 0, 0, 1], physicsClientId=client
                            )
                            occupied[i, j] = any(
                                p.getClosestPoints(
                                    b, probe, 0.0, linkIndexA=k, physicsClientId=client
                                )
                                for b, k in near
                            )
                rows = []  # runs of occupied cells, gaps of one cell closed
                for i in range(rows_n):
                    hit = cols[occupied[i]]
                    if hit.size:
                        breaks = np.flatnonzero(np.diff(hit) > 2)
                        lows = np.r_[hit[0], hit[breaks + 1]]
                        highs = np.r_[hit[breaks], hit[-1]]
                        rows += [(i, int(a), int(b)) for a, b in zip(lows, highs, strict=True)]
                out.append(rows)
    finally:
        p.disconnect(client)
    return {
        "cell_m": cell_m,
        "yaws_deg": list(yaws_deg),
        "rows": out,
        "positions_m": [list(x) for x in positions_m],
        "unreachable": unreachable,
    }


def footprint_module_source(footprint: dict) -> str:
    """The text of robots/_arm_footprint.py for a :func:`measure_arm_footprint` result."""
    lines = [
        '"""The UR10\'s footprint behind the camera, from above, in the obstacles\' height band.',
        "",
        "Made by `python -m robots.layouts --measure-footprint`",
        "(robots.layouts.measure_arm_footprint); do not edit. ``rows[k]``: (cells behind the",
        "optical centre, lowest and highest cell to the left) runs of the arm at heading",
        "``yaws_deg[k]``, cells of ``cell_m``.",
        '"""',
        "",
        "FOOTPRINT = {",
        f'    "cell_m": {footprint["cell_m"]!r},',
        f'    "yaws_deg": {[float(y) for y in footprint["yaws_deg"]]!r},',
        '    "rows": [',
    ]
    for rows in footprint["rows"]:
        lines.append("        [")
        for k in range(0, len(rows), 6):
            chunk = ", ".join(f"({i}, {a}, {b})" for i, a, b in rows[k : k + 6])
            lines.append(f"            {chunk},")
        lines.append("        ],")
    lines += ["    ],", "}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="python -m robots.layouts", description=__doc__)
    ap.add_argument(
        "--measure-footprint",
        action="store_true",
        help="measure the arm's footprint (about 80 s) and write --footprint-out",
    )
    ap.add_argument(
        "--footprint-out",
        type=Path,
        default=Path(__file__).with_name("_arm_footprint.py"),
        help="where the footprint module goes (default: robots/_arm_footprint.py)",
    )
    args = ap.parse_args(argv)
    if not args.measure_footprint:
        ap.print_help()
        return 0
    from divergence.files import write_bytes_atomically

    source = footprint_module_source(measure_arm_footprint())
    write_bytes_atomically(args.footprint_out, source.encode())
    print(f"wrote {args.footprint_out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
