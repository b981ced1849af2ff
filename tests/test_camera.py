"""Intrinsics, projection and the OpenGL matrices, against the pinhole model worked by hand."""

import math

import numpy as np
import pytest

from robots.camera import (
    Intrinsics,
    check_pose,
    depth_from_zbuffer,
    look_along_x_pose,
    opengl_projection_matrix,
    opengl_view_matrix,
    project,
)


def test_default_is_the_papers_camera():
    k = Intrinsics.default()
    assert (k.width, k.height) == (320, 210)
    assert k.hfov_deg == pytest.approx(30.0)
    # 210 / 320 of the width at the same focal length: about 20 degrees.
    assert k.vfov_deg == pytest.approx(math.degrees(2 * math.atan(105 / k.fx)))
    assert 19.0 < k.vfov_deg < 21.0
    assert k.fx == k.fy == pytest.approx(160 / math.tan(math.radians(15)))
    assert (k.cx, k.cy) == (159.5, 104.5)
    np.testing.assert_array_equal(k.K, [[k.fx, 0, 159.5], [0, k.fy, 104.5], [0, 0, 1]])


def test_project_matches_the_pinhole_model():
    k = Intrinsics(width=100, height=80, fx=200.0, fy=180.0, cx=40.0, cy=30.0)
    uv = project(k, np.array([[0.1, -0.05, 2.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv, [[40 + 200 * 0.05, 30 - 180 * 0.025], [40, 30]])


def _clip_to_pixel(
    k: Intrinsics, proj: list[float], gl_point: np.ndarray
) -> tuple[float, float, float]:
    m = np.array(proj).reshape(4, 4).T  # column-major list
    clip = m @ np.append(gl_point, 1.0)
    ndc = clip[:3] / clip[3]
    u = (ndc[0] + 1) / 2 * k.width - 0.5
    v = (1 - ndc[1]) / 2 * k.height - 0.5
    return u, v, (ndc[2] + 1) / 2


@pytest.mark.parametrize(
    "k",
    [Intrinsics.default(), Intrinsics(width=200, height=150, fx=180.0, fy=190.0, cx=90.3, cy=80.7)],
)
def test_projection_matrix_lands_points_on_their_pixels_and_depth_inverts(k):
    rng = np.random.default_rng(0)
    proj = opengl_projection_matrix(k)
    cam = np.column_stack(
        [rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20), rng.uniform(0.05, 5, 20)]
    )
    expected = project(k, cam)
    for p_cv, (u_e, v_e) in zip(cam, expected, strict=True):
        gl = p_cv * np.array([1.0, -1.0, -1.0])
        u, v, d = _clip_to_pixel(k, proj, gl)
        assert (u, v) == pytest.approx((u_e, v_e), abs=1e-9)
        assert depth_from_zbuffer(np.array(d), k) == pytest.approx(p_cv[2], rel=1e-9)
    # Near and far planes map to depth-buffer 0 and 1.
    assert _clip_to_pixel(k, proj, np.array([0, 0, -k.near_m]))[2] == pytest.approx(0.0, abs=1e-12)
    assert _clip_to_pixel(k, proj, np.array([0, 0, -k.far_m]))[2] == pytest.approx(1.0)


def test_view_matrix_is_world_to_opengl_camera():
    pose = look_along_x_pose((0.2, -0.1, 0.5))
    view = np.array(opengl_view_matrix(pose)).reshape(4, 4).T
    # A world point 1 m ahead (+x) and 0.1 m up (+z) is at OpenGL (0, 0.1, -1).
    np.testing.assert_allclose(view @ [1.2, -0.1, 0.6, 1.0], [0.0, 0.1, -1.0, 1.0], atol=1e-12)
    # Camera x (right) is world -y.
    np.testing.assert_allclose(view @ [0.2, -0.3, 0.5, 1.0], [0.2, 0.0, 0.0, 1.0], atol=1e-12)


def test_scaled_intrinsics_cover_the_same_pixels():
    k = Intrinsics(width=100, height=80, fx=200.0, fy=180.0, cx=40.3, cy=30.1)
    k2 = k.scaled(3)
    point = np.array([[0.05, 0.02, 1.0]])
    u, v = project(k, point)[0]
    u3, v3 = project(k2, point)[0]
    assert ((u3 + 0.5) / 3 - 0.5, (v3 + 0.5) / 3 - 0.5) == pytest.approx((u, v))
    assert (k2.width, k2.height) == (300, 240)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(width=0, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0), "width"),
        (dict(width=10, height=10, fx=-1.0, fy=1.0, cx=0.0, cy=0.0), "fx"),
        (dict(width=10, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0, near_m=0.0), "near_m"),
        (dict(width=10, height=10, fx=1.0, fy=1.0, cx=0.0, cy=0.0, near_m=2.0, far_m=1.0), "far_m"),
    ],
)
def test_bad_intrinsics_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Intrinsics(**kwargs)


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="hfov_deg"):
        Intrinsics.from_fov(320, 210, 190.0)
    with pytest.raises(ValueError, match="in front"):
        project(Intrinsics.default(), np.array([[0.0, 0.0, -1.0]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project(Intrinsics.default(), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="rigid"):
        check_pose(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="4 x 4"):
        opengl_view_matrix(np.eye(3))
