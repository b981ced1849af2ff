"""Layout families (robots.layouts): seeded, in their ranges, and passable by a checked route."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.trajectories import default_start_pose
from robots.layouts import FAMILIES, Box, FamilyRanges, draw_layout, passable_route
from robots.textures import TEXTURE_FAMILIES

START = default_start_pose()
R = FamilyRanges()


def _draw(family: str, seed: int):
    return draw_layout(family, seed, camera_start_world_T_camera=START)


def _distance_to_box(b: Box, s: float, t: float) -> float:
    ds = max(b.s - s, 0.0, s - b.far_s)
    dt = max(abs(t - b.t) - b.width_m / 2, 0.0)
    return math.hypot(ds, dt)


@pytest.mark.parametrize("family", FAMILIES)
def test_layouts_are_seeded_and_their_route_is_clear(family):
    a, b, c = _draw(family, 3), _draw(family, 3), _draw(family, 4)
    assert a == b
    assert a.boxes != c.boxes
    x0, y0 = START[0, 3], START[1, 3]
    for seed in range(12):
        lay = _draw(family, seed)
        boxes = lay.boxes
        # No two obstacles overlap.
        for i, p in enumerate(boxes):
            for q in boxes[i + 1 :]:
                assert not (
                    p.s < q.far_s and q.s < p.far_s and abs(p.t - q.t) < (p.width_m + q.width_m) / 2
                )
        # The route: from the start, monotone, slope <= 1, clear of every footprint, past the end.
        route = [(x - x0, y - y0) for x, y in lay.route_m]
        assert route[0] == pytest.approx((0.0, 0.0), abs=R.grid_m)
        ds = np.diff([s for s, _ in route])
        dt = np.abs(np.diff([t for _, t in route]))
        assert np.all(ds > 0) and np.all(dt <= ds + 1e-9)
        clearance = min(_distance_to_box(bx, s, t) for bx in boxes for s, t in route)
        assert clearance >= R.clearance_m - 1e-9
        assert route[-1][0] > max(bx.far_s for bx in boxes)
        assert lay.finish_x_m == pytest.approx(x0 + max(bx.far_s for bx in boxes))
        assert len(lay.scene.obstacles) == len(boxes)
        for ob, bx in zip(lay.scene.obstacles, boxes, strict=True):
            assert ob.center_m[0] == pytest.approx(x0 + bx.s + bx.depth_m / 2)
            assert ob.center_m[1] == pytest.approx(y0 + bx.t)
            assert ob.center_m[2] == pytest.approx(START[2, 3])
            assert ob.texture == bx.texture


def _gap(lay) -> tuple[float, float]:
    right, left = lay.gap_y_m
    return left - right, (left + right) / 2 - START[1, 3]


def test_each_family_is_drawn_from_its_ranges():
    for seed in range(15):
        w, o = _gap(_draw("gap", seed))
        assert R.gap_width_m[0] <= w <= R.gap_width_m[1] and abs(o) <= R.gap_offset_m[1]
        w, o = _gap(_draw("narrow", seed))
        assert 0.06 <= w <= 0.09 and abs(o) <= 0.05
        lay = _draw("offset", seed)
        w, o = _gap(lay)
        d = lay.boxes[0].s
        assert R.offset_width_m[0] <= w <= R.offset_width_m[1]
        assert 0.08 <= abs(o) <= d * math.tan(math.radians(30)) + 1e-12
        left, right = _draw("staggered", seed).boxes
        assert 0.05 <= abs(left.s - right.s) <= 0.15
        lay = _draw("second-obstacle", seed)
        assert lay.gap_y_m is None and len(lay.boxes) == 3
        gap_centre = (lay.boxes[0].t + lay.boxes[1].t) / 2
        third = lay.boxes[2]
        assert 0.10 <= third.s - lay.boxes[0].far_s <= 0.20
        assert 0.04 <= abs(third.t - gap_centre) <= 0.08
        assert 3 <= len(_draw("clutter", seed).boxes) <= 6


def test_textures_come_from_every_family():
    seen = {b.texture for seed in range(40) for b in _draw("clutter", seed).boxes}
    assert seen == set(TEXTURE_FAMILIES)


def test_passability_is_decided_by_the_grown_footprints():
    c = R.clearance_m

    def slabs(width):
        return [
            Box(0.4, width / 2 + 0.5, 1.0, 0.03, "bark"),
            Box(0.4, -width / 2 - 0.5, 1.0, 0.03, "bark"),
        ]

    # A gap passes if it is wider than twice the clearance (plus a grid cell), not if narrower.
    assert passable_route(slabs(2 * c + 2 * R.grid_m)) is not None
    assert passable_route(slabs(2 * c - R.grid_m)) is None
    # A wall across the whole workspace blocks; one off to the side does not.
    assert passable_route([Box(0.4, 0.0, 1.0, 0.03, "bark")]) is None
    assert passable_route([Box(0.4, 0.2, 0.1, 0.03, "bark")]) is not None

    # A gap reached only by a slope steeper than 45 degrees is not passable.
    # The gap spans t = 0.13-0.21 m (free 0.155-0.185 m once grown); the slab to its right covers
    # the start line and reaches t = -0.27 m, so going around it is no way either.
    def offset_gap(s):
        return [Box(s, 0.71, 1.0, 0.03, "bark"), Box(s, -0.07, 0.4, 0.03, "bark")]

    assert passable_route(offset_gap(0.10)) is None  # 0.155 m aside within 0.075 m: too steep
    route = passable_route(offset_gap(0.30))  # within 0.275 m: a slope of 0.56
    assert route is not None
    assert 0.155 - 1e-9 <= dict(route)[0.30] <= 0.185 + 1e-9


def test_bad_requests_are_refused():
    with pytest.raises(ValueError, match="unknown layout family"):
        _draw("maze", 0)
    with pytest.raises(ValueError, match="non-negative integer"):
        _draw("gap", -1)
    tight = FamilyRanges(narrow_width_m=(0.01, 0.02), max_draws=3)
    with pytest.raises(ValueError, match="no passable narrow layout in 3 draws"):
        draw_layout("narrow", 0, camera_start_world_T_camera=START, ranges=tight)
