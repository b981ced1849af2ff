"""Layout families (robots.layouts): seeded, in their ranges, and passable by the arm itself."""

from __future__ import annotations

import itertools
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from control.trajectories import default_start_pose
from robots._arm_footprint import FOOTPRINT
from robots.layouts import (
    FAMILIES,
    THICKNESS_M,
    Box,
    FamilyRanges,
    _two_slabs,
    draw_layout,
    measure_arm_footprint,
    passable_route,
    plan_route,
)
from robots.textures import TEXTURE_FAMILIES

START = default_start_pose()
R = FamilyRanges()
HOUSING_HALF_M = 0.02  # [m] robots.arm.CameraMount().housing_width_m / 2


def _draw(family: str, seed: int):
    return draw_layout(family, seed, camera_start_world_T_camera=START)


def _distance_to_box(b: Box, s: float, t: float) -> float:
    ds = max(b.s - s, 0.0, s - b.far_s)
    dt = max(abs(t - b.t) - b.width_m / 2, 0.0)
    return math.hypot(ds, dt)


@pytest.mark.parametrize("family", FAMILIES)
def test_layouts_are_seeded_and_their_route_is_one_the_rule_could_drive(family):
    a, b, c = _draw(family, 3), _draw(family, 3), _draw(family, 4)
    assert a == b
    assert a.boxes != c.boxes
    x0, y0 = START[0, 3], START[1, 3]
    for seed in range(8):
        lay = _draw(family, seed)
        boxes = lay.boxes
        for i, p in enumerate(boxes):  # no two obstacles overlap
            for q in boxes[i + 1 :]:
                assert not (
                    p.s < q.far_s and q.s < p.far_s and abs(p.t - q.t) < (p.width_m + q.width_m) / 2
                )
        route = plan_route(boxes)
        assert [(p.s, p.t) for p in route] == passable_route(boxes)
        assert (route[0].s, route[0].t, route[0].heading_rad) == pytest.approx((0, 0, 0), abs=1e-9)
        s = np.array([p.s for p in route])
        t = np.array([p.t for p in route])
        heading = np.array([p.heading_rad for p in route])
        # Steps of route_step_m forward, each along the heading it is taken at, within 30 deg.
        assert np.allclose(np.diff(s), R.route_step_m)
        assert np.allclose(np.arctan2(np.diff(t), np.diff(s)), heading[1:], atol=1e-9)
        assert np.abs(heading).max() <= math.radians(30.0)
        assert np.abs(np.diff(heading)).max() <= math.atan(0.25) + 1e-9
        assert np.abs(t).max() <= R.workspace_half_width_m + 1e-9
        # The camera housing itself keeps clear (the arm behind it is the real-arm test's).
        clearance = min(
            _distance_to_box(bx, si, ti) for bx in boxes for si, ti in zip(s, t, strict=True)
        )
        assert clearance >= HOUSING_HALF_M + R.arm_margin_m - R.grid_m
        assert max(bx.far_s for bx in boxes) + R.finish_overshoot_m <= s[-1] <= R.reach_s_m
        world = [(x - x0, y - y0) for x, y in lay.route_m]
        assert world[0] == pytest.approx((0.0, 0.0)) and world[-1] == pytest.approx((s[-1], t[-1]))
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
    for seed in range(8):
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
        left, right, third = lay.boxes
        gap = (left.t - left.width_m / 2) - (right.t + right.width_m / 2)
        assert 0.26 <= gap <= 0.32 and 0.30 <= left.s <= 0.38
        assert 0.10 <= third.s - left.far_s <= 0.18
        assert 0.04 <= abs(third.t - (left.t + right.t) / 2) <= 0.08
        assert 3 <= len(_draw("clutter", seed).boxes) <= 6


def test_textures_come_from_every_family():
    seen = {b.texture for seed in range(20) for b in _draw("clutter", seed).boxes}
    assert seen == set(TEXTURE_FAMILIES)


def test_passability_is_decided_by_the_arm_not_by_a_point():
    # Between two slabs only the housing enters the gap (the run stops 2-7 cm past it): a gap
    # passes when wider than the housing plus the margins, not when narrower.
    needed = 2 * (HOUSING_HALF_M + FOOTPRINT["cell_m"] / 2 + R.arm_margin_m)  # 5.5 cm
    assert passable_route(_two_slabs(0.4, 0.4, 0.0, needed + 2 * R.grid_m, "bark")) is not None
    assert passable_route(_two_slabs(0.4, 0.4, 0.0, needed - 2 * R.grid_m, "bark")) is None
    # A wall across the whole workspace blocks; one off to the side does not.
    assert passable_route([Box(0.4, 0.0, 1.0, 0.03, "bark")]) is None
    assert passable_route([Box(0.4, 0.2, 0.1, 0.03, "bark")]) is not None
    # Beyond the arm's reach: no route, however open.
    assert passable_route([Box(R.reach_s_m - 0.05, 0.25, 0.05, 0.03, "bark")]) is None

    # A third obstacle 15 cm behind a 14 cm gap: the camera fits, the wrist (9 cm) and the links
    # behind it (21 cm) that follow it through the gap do not. A point camera with the housing's
    # clearance would pass: this straight line keeps 5 cm from every face.
    boxes = _two_slabs(0.35, 0.35, 0.0, 0.14, "bark")
    boxes.append(Box(0.35 + THICKNESS_M + 0.15, -0.07, 0.08, THICKNESS_M, "bark"))
    line = [(s, 0.02) for s in np.arange(0.0, 0.65, 0.005)]
    assert min(_distance_to_box(b, s, t) for b in boxes for s, t in line) >= 0.05
    assert passable_route(boxes) is None
    # The same behind a 30 cm opening passes.
    boxes[:2] = _two_slabs(0.35, 0.35, 0.0, 0.30, "bark")
    assert passable_route(boxes) is not None


def _follow_route_with_the_arm(lay) -> float:
    """Smallest clearance between the arm (every link and the housing) and the layout's
    obstacles while the camera follows the planned route (turning in place, then stepping)."""
    import pybullet as p

    from control.ik import initial_configuration, solve_trajectory
    from control.navigation import yawed
    from robots.arm import load_pinocchio, load_pybullet, set_configuration
    from robots.contacts import check_contacts

    def pose(s, t, heading):
        out = START.copy()
        out[:2, 3] = START[:2, 3] + (s, t)
        return yawed(out, heading)

    route = plan_route(lay.boxes)
    poses = [pose(0.0, 0.0, 0.0)]
    for a, b in itertools.pairwise(route):
        poses += [pose(a.s, a.t, h) for h in np.linspace(a.heading_rad, b.heading_rad, 4)[1:]]
        poses += [
            pose(a.s + f * (b.s - a.s), a.t + f * (b.t - a.t), b.heading_rad)
            for f in np.linspace(0.0, 1.0, 5)[1:]
        ]
    pin_arm = load_pinocchio()
    q = solve_trajectory(
        pin_arm.model,
        pin_arm.camera_frame_id,
        np.array(poses),
        initial_configuration(pin_arm, poses[0]),
    ).q
    client = p.connect(p.DIRECT)
    try:
        with tempfile.TemporaryDirectory() as assets:
            arm = load_pybullet(client, Path(assets))
            ids = []
            for ob in lay.scene.obstacles:
                half = [ob.size_m[2] / 2, ob.size_m[0] / 2, ob.size_m[1] / 2]
                shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
                orientation = p.getQuaternionFromEuler([0.0, 0.0, ob.yaw_rad])
                ids.append(
                    p.createMultiBody(
                        0.0, shape, -1, list(ob.center_m), orientation, physicsClientId=client
                    )
                )
            clearance = math.inf
            for qk in q:
                set_configuration(arm, qk)
                clearance = min(clearance, check_contacts(arm, tuple(ids)).min_clearance_m)
    finally:
        p.disconnect(client)
    return clearance


@pytest.mark.parametrize("family", FAMILIES)
def test_the_arm_itself_follows_the_route_without_touching_anything(family):
    # The independent check of the footprint model: the real arm (IK, every collision shape).
    for seed in (0, 5):
        assert _follow_route_with_the_arm(_draw(family, seed)) > 0.0


def test_the_footprint_table_covers_a_fresh_measurement_of_the_arm():
    cell = 0.01
    fresh = measure_arm_footprint(
        yaws_deg=(0.0, 20.0),
        positions_m=((0.40, 0.05),),
        cell_m=cell,
        depth_m=0.35,
        half_width_m=0.25,
    )
    table = FOOTPRINT["cell_m"]
    # The coarse probe is cell_m wide, the table's cell_m / 2 less: it touches that much sooner;
    # and a cell of either grid stands for points up to half a cell away.
    tolerance = table + (cell - table) / 2 + 1e-9
    for yaw, rows in zip(fresh["yaws_deg"], fresh["rows"], strict=True):
        k = FOOTPRINT["yaws_deg"].index(yaw)
        covered = {}
        for row, low, high in FOOTPRINT["rows"][k]:
            covered.setdefault(row, []).append((low * table, high * table))
        assert rows, "the arm must be found behind the camera"
        for row, low, high in rows:
            d = row * cell
            near = [
                iv
                for r in (round(d / table) - 1, round(d / table), round(d / table) + 1)
                for iv in covered.get(r, [])
            ]
            for t in np.arange(low, high + 1) * cell:
                assert any(a - tolerance <= t <= b + tolerance for a, b in near), (yaw, d, t)


def test_bad_requests_are_refused():
    with pytest.raises(ValueError, match="unknown layout family"):
        _draw("maze", 0)
    with pytest.raises(ValueError, match="non-negative integer"):
        _draw("gap", -1)
    tight = FamilyRanges(narrow_width_m=(0.01, 0.02), max_draws=3)
    with pytest.raises(ValueError, match="no passable narrow layout in 3 draws"):
        draw_layout("narrow", 0, camera_start_world_T_camera=START, ranges=tight)
