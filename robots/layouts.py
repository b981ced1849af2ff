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
- ``second-obstacle``: a gap, then a third, narrower obstacle 10-20 cm behind it, off the gap's
  centre, so the camera must turn back after passing the gap;
- ``clutter``: 3-6 boxes of random width, depth and texture scattered in front of the camera.

Every drawn layout must have a passable route, checked geometrically when it is drawn
(:func:`passable_route`): a path monotone in ``s`` with slope at most 1 (45 degrees off the start
heading) through the free space between the obstacles' footprints grown by the camera housing's
half-width plus a margin (:attr:`FamilyRanges.clearance_m`). A draw without one is drawn again from
the same generator, so a seed still gives one layout. The route also serves the arm's reachability
check before a run. Textures are drawn from every family in ``robots.textures.TEXTURE_FAMILIES``.

The same family and seed give the same layout (``numpy.random.default_rng(seed)``).
"""

from __future__ import annotations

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
    second_behind_m: tuple[float, float] = (0.10, 0.20)  # [m] gap's far face to the third's front
    second_width_m: tuple[float, float] = (0.08, 0.12)  # [m] third obstacle's width
    second_shift_m: tuple[float, float] = (0.04, 0.08)  # [m] |third's centre - gap centre|
    clutter_count: tuple[int, int] = (3, 6)  # [-] obstacles, inclusive
    clutter_width_m: tuple[float, float] = (0.05, 0.15)  # [m]
    clutter_depth_m: tuple[float, float] = (0.03, 0.08)  # [m]
    clutter_s_m: tuple[float, float] = (0.30, 0.60)  # [m] front faces, along the start heading
    clutter_t_m: tuple[float, float] = (-0.20, 0.20)  # [m] centres, to the left
    workspace_half_width_m: float = 0.30  # [m] a route must stay within this of the start line
    clearance_m: float = 0.025  # [m] footprints grown by this: housing half-width 0.02 + 0.005
    grid_m: float = 0.005  # [m] cell of the passability grid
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
        d = _uniform(rng, r.distance_m)
        if family == "narrow":
            width, offset = _uniform(rng, r.narrow_width_m), _uniform(rng, r.narrow_offset_m)
        elif family == "offset":
            width = _uniform(rng, r.offset_width_m)
            far = d * math.tan(math.radians(r.max_turn_deg))
            offset = _uniform(rng, (r.offset_min_m, far)) * (1 if rng.random() < 0.5 else -1)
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


def passable_route(
    boxes: tuple[Box, ...] | list[Box], ranges: FamilyRanges = FamilyRanges()
) -> list[tuple[float, float]] | None:
    """A route (s, t) from the start (0, 0) past the farthest far face, or None if there is none.

    The route is monotone in ``s``, with slope ``|dt/ds| <= 1``, stays within
    ``workspace_half_width_m`` of the start line, and keeps ``clearance_m`` from every footprint
    (grid of ``grid_m``: a cell is blocked if its centre is within the grown footprint). Among the
    free cells of the last column it ends at the one nearest the start line.
    """
    if not boxes:
        return [(0.0, 0.0)]
    h, c = ranges.grid_m, ranges.clearance_m
    end_s = max(b.far_s for b in boxes) + 2 * c
    s = np.arange(0.0, end_s + h, h)
    t = np.arange(-ranges.workspace_half_width_m, ranges.workspace_half_width_m + h / 2, h)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    free = np.ones(ss.shape, dtype=bool)
    for b in boxes:
        free &= ~((ss > b.s - c) & (ss < b.far_s + c) & (np.abs(tt - b.t) < b.width_m / 2 + c))
    start = int(np.argmin(np.abs(t)))
    if not free[0, start]:
        return None
    reach = np.zeros(ss.shape, dtype=bool)
    reach[0, start] = True
    for i in range(1, s.size):
        prev = reach[i - 1]
        grown = prev.copy()
        grown[1:] |= prev[:-1]
        grown[:-1] |= prev[1:]
        reach[i] = grown & free[i]
        if not reach[i].any():
            return None
    j = int(np.flatnonzero(reach[-1])[np.argmin(np.abs(t[reach[-1]]))])
    route = [(float(s[-1]), float(t[j]))]
    for i in range(s.size - 1, 0, -1):
        candidates = [k for k in (j, j - 1, j + 1) if 0 <= k < t.size and reach[i - 1, k]]
        j = min(candidates, key=lambda k: abs(k - j))
        route.append((float(s[i - 1]), float(t[j])))
    return route[::-1]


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
    position, axis = _start_axis(camera_start_world_T_camera)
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
