"""Ground truth against answers known without its formulas: moved 3D points, finite differences,
the paper's closed forms (Sec. II), exact zeros, and the bound on Z_min.

Scenes are planes at known poses (and smooth random surfaces for the bound), never rendered images.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from divergence import _analytic as analytic
from divergence import ground_truth as gt

SHAPE = (24, 32)
FOCAL = 300.0  # px: a 6 x 4.4 deg half field of view on the 32 x 24 test image
K = np.array([[FOCAL, 0.0, 15.5], [0.0, FOCAL, 11.5], [0.0, 0.0, 1.0]])
PHIS = np.linspace(0.0, np.pi, 8, endpoint=False)


def examples(n: int) -> settings:
    """Hypothesis settings: n examples, no deadline, the same examples on every run."""
    return settings(max_examples=n, deadline=None, derandomize=True)


slant = st.floats(0.0, np.radians(75.0))
angle = st.floats(-np.pi, np.pi)
distance = st.floats(0.3, 5.0)
# Speeds (m or rad per frame): exactly zero or at least 1e-5 in size, so that no product of them
# underflows (a norm of 1e-169 m / frame squares to zero; no rig moves that slowly).
speed = st.one_of(st.just(0.0), st.floats(1e-5, 0.05), st.floats(-0.05, -1e-5))
vector = st.tuples(speed, speed, speed).map(np.array)


def plane(beta: float, alpha: float, z0: float) -> np.ndarray:
    """Plane through (0, 0, z0), its normal tilted by beta from the optical axis (towards alpha).

    With beta <= 75 deg and a half field of view below 15 deg every pixel sees it in front, and with
    f = 300 px its inverse depth changes by under 2 % per pixel, well inside the 5 % edge rule.
    """
    normal = np.array([np.sin(beta) * np.cos(alpha), np.sin(beta) * np.sin(alpha), np.cos(beta)])
    return analytic.plane_through(normal, np.array([0.0, 0.0, z0]))


def twist_matrix(linear: np.ndarray, angular: np.ndarray) -> np.ndarray:
    m = np.zeros((4, 4))
    m[:3, :3] = [
        [0.0, -angular[2], angular[1]],
        [angular[2], 0.0, -angular[0]],
        [-angular[1], angular[0], 0.0],
    ]
    m[:3, 3] = linear
    return m


def back_projected_points(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.solve(k, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).reshape(3, h, w)
    return depth * rays


def moved_points(points: np.ndarray, linear, angular, epsilon: float) -> np.ndarray:
    """Static points in the camera frame after the camera moved by ``expm(epsilon xi)``."""
    camera_T_moved = scipy.linalg.expm(epsilon * twist_matrix(linear, angular))
    moved_T_camera = np.linalg.inv(camera_T_moved)
    return (
        np.einsum("ij,jhw->ihw", moved_T_camera[:3, :3], points) + moved_T_camera[:3, 3, None, None]
    )


def my_tangent_frames(ray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The documented local frame, rebuilt here: e_x = camera x projected, e_y = d x e_x."""
    e_x = np.array([1.0, 0.0, 0.0]) - ray[0] * ray
    e_x /= np.linalg.norm(e_x)
    return e_x, np.cross(ray, e_x)


def pixel_ray(k: np.ndarray, row: int, col: int) -> np.ndarray:
    ray = np.linalg.solve(k, [col, row, 1.0])
    return ray / np.linalg.norm(ray)


# ---------------------------------------------------------------------------------------------
# 6. The motion field against moved 3D points; D_phi against finite differences of the field


@examples(25)
@given(slant, angle, distance, vector, vector)
def test_perspective_field_matches_moved_points(beta, alpha, z0, linear, angular):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    points = back_projected_points(depth, K)
    eps = 1e-4

    def project(p):
        return np.einsum("ij,jhw->ihw", K, p / p[2])[:2]

    expected = (
        project(moved_points(points, linear, angular, eps))
        - project(moved_points(points, linear, angular, -eps))
    ) / (2 * eps)
    field = gt.motion_field(depth, K, linear, angular)
    assert field.shape == (2, *SHAPE)
    np.testing.assert_allclose(field, expected, rtol=0, atol=1e-7)


@examples(25)
@given(slant, angle, distance, vector, vector)
def test_spherical_field_matches_moved_points(beta, alpha, z0, linear, angular):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    points = back_projected_points(depth, K)
    eps = 1e-4
    radius = gt.sphere_radius_px(K)
    assert radius == pytest.approx(FOCAL)

    def on_sphere(p):
        return radius * p / np.linalg.norm(p, axis=0)

    velocity = (
        on_sphere(moved_points(points, linear, angular, eps))
        - on_sphere(moved_points(points, linear, angular, -eps))
    ) / (2 * eps)
    field = gt.motion_field(depth, K, linear, angular, projection="spherical")
    frames = gt.tangent_frames(K, SHAPE)
    for row, col in [(0, 0), (3, 29), (11, 15), (23, 31), (17, 4)]:
        ray = pixel_ray(K, row, col)
        e_x, e_y = my_tangent_frames(ray)
        np.testing.assert_allclose(frames[:, :, row, col], [e_x, e_y, ray], atol=1e-12)
        v = velocity[:, row, col]
        assert abs(v @ ray) < 1e-6  # the sphere point stays on the sphere
        np.testing.assert_allclose(field[:, row, col], [v @ e_x, v @ e_y], atol=1e-7)


def test_flow_with_non_square_pixels_and_skew_matches_moved_points():
    k = np.array([[120.0, 3.0, 14.0], [0.0, 90.0, 12.5], [0.0, 0.0, 1.0]])
    depth = analytic.plane_depth(plane(0.6, 2.0, 1.5), k, SHAPE)
    linear, angular = np.array([0.02, -0.01, 0.03]), np.array([0.01, -0.02, 0.015])
    points = back_projected_points(depth, k)
    eps = 1e-4

    def project(p):
        return np.einsum("ij,jhw->ihw", k, p / p[2])[:2]

    expected = (
        project(moved_points(points, linear, angular, eps))
        - project(moved_points(points, linear, angular, -eps))
    ) / (2 * eps)
    np.testing.assert_allclose(gt.motion_field(depth, k, linear, angular), expected, atol=1e-7)


def _finite_difference_divergence(q, k, linear, angular, phis, h=1e-3):
    """D_phi from central differences of the field, sampled h px off the grid (shifted cx, cy)."""

    def field_at(du, dv):
        shifted = k.copy()
        shifted[0, 2] -= du  # pixel u now sits at x + du
        shifted[1, 2] -= dv
        return gt.motion_field(analytic.plane_depth(q, shifted, SHAPE), shifted, linear, angular)

    d_du = (field_at(h, 0) - field_at(-h, 0)) / (2 * h)
    d_dv = (field_at(0, h) - field_at(0, -h)) / (2 * h)
    c, s = np.cos(phis)[:, None, None], np.sin(phis)[:, None, None]
    return c * c * d_du[0] + s * s * d_dv[1] + s * c * (d_dv[0] + d_du[1])


@examples(25)
@given(slant, angle, distance, vector, vector)
def test_perspective_divergence_matches_finite_differences_of_the_field(
    beta, alpha, z0, linear, angular
):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    d = gt.directional_divergence(depth, K, linear, angular, PHIS)
    assert d.shape == (PHIS.size, *SHAPE)
    np.testing.assert_allclose(
        d, _finite_difference_divergence(q, K, linear, angular, PHIS), rtol=0, atol=1e-8
    )


def test_divergence_with_non_square_pixels_and_skew_matches_finite_differences():
    k = np.array([[120.0, 3.0, 14.0], [0.0, 90.0, 12.5], [0.0, 0.0, 1.0]])
    q = plane(0.9, -1.0, 0.8)
    linear, angular = np.array([0.02, -0.01, 0.03]), np.array([0.01, -0.02, 0.015])
    d = gt.directional_divergence(analytic.plane_depth(q, k, SHAPE), k, linear, angular, PHIS)
    np.testing.assert_allclose(
        d, _finite_difference_divergence(q, k, linear, angular, PHIS), atol=1e-8
    )


def _geodesic_divergence(q, ray, e_x, e_y, linear, angular, phi, radius, h=1e-2):
    """D_phi on the sphere by differences along the great circle through d in direction e_phi.

    The field there is the velocity of the sphere point of each static plane point (rigid motion,
    dP/dt = -T - Omega x P), taken along the great circle's tangent, which is the parallel
    transport of e_phi.
    """
    e = np.cos(phi) * e_x + np.sin(phi) * e_y

    def component(s):
        angle_rad = s / radius
        d = np.cos(angle_rad) * ray + np.sin(angle_rad) * e
        tangent = -np.sin(angle_rad) * ray + np.cos(angle_rad) * e
        point = d / (q @ d)
        point_velocity = -linear - np.cross(angular, point)
        d_dot = (point_velocity - (d @ point_velocity) * d) / np.linalg.norm(point)
        return radius * d_dot @ tangent

    return (component(h) - component(-h)) / (2 * h)


@examples(25)
@given(slant, angle, distance, vector, vector)
def test_spherical_divergence_matches_differences_along_great_circles(
    beta, alpha, z0, linear, angular
):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    d = gt.directional_divergence(depth, K, linear, angular, PHIS, projection="spherical")
    for row, col in [(0, 0), (5, 27), (11, 15), (23, 31), (20, 2)]:
        ray = pixel_ray(K, row, col)
        e_x, e_y = my_tangent_frames(ray)
        expected = [
            _geodesic_divergence(q, ray, e_x, e_y, linear, angular, phi, FOCAL) for phi in PHIS
        ]
        np.testing.assert_allclose(d[:, row, col], expected, rtol=0, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# 1. Rotation


@examples(25)
@given(slant, angle, distance, vector)
def test_spherical_rotation_has_zero_divergence(beta, alpha, z0, angular):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    d = gt.directional_divergence(depth, K, [0.0, 0.0, 0.0], angular, PHIS, projection="spherical")
    assert np.abs(d).max() <= 1e-15
    # And independently of the formula, by differences of the rotational field on the sphere.
    ray = pixel_ray(K, 2, 30)
    e_x, e_y = my_tangent_frames(ray)
    zero = np.zeros(3)
    for phi in PHIS:
        assert abs(_geodesic_divergence(q, ray, e_x, e_y, zero, angular, phi, FOCAL)) < 1e-9


@examples(25)
@given(slant, angle, distance, speed)
def test_perspective_roll_has_zero_divergence(beta, alpha, z0, roll):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    d = gt.directional_divergence(depth, K, [0.0, 0.0, 0.0], [0.0, 0.0, roll], PHIS)
    assert np.abs(d).max() <= 1e-15
    fd = _finite_difference_divergence(q, K, np.zeros(3), np.array([0.0, 0.0, roll]), PHIS)
    assert np.abs(fd).max() < 1e-9


@examples(25)
@given(slant, angle, distance, speed, speed, speed)
def test_perspective_pan_tilt_residual_matches_closed_form_and_bound(beta, alpha, z0, wx, wy, wz):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    angular = np.array([wx, wy, wz])
    phis = np.linspace(0.0, np.pi, 36, endpoint=False)
    d = gt.directional_divergence(depth, K, [0.0, 0.0, 0.0], angular, phis)
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    x, y = u - K[0, 2], v - K[1, 2]
    for i, phi in enumerate(phis):
        expected = analytic.perspective_rotation_residual(x, y, FOCAL, angular, phi)
        np.testing.assert_allclose(d[i], expected, rtol=0, atol=1e-15)
    bound = 2.0 * np.hypot(wx, wy) * np.hypot(x, y) / FOCAL
    # Slack: the rounding of the roll terms (du/dy + dv/dx = wz - wz + ...) is a few ulp of |wz|,
    # and the bound is exactly 0 at the principal point.
    assert (
        np.abs(d) <= bound * (1 + 1e-12) + 8 * np.finfo(float).eps * np.abs(angular).max()
    ).all()


def test_pan_residual_reaches_the_bound_on_the_horizontal_axis():
    # u along +x at radius r, phi = 0, pan wy: D = -(2 r / f) wy exactly (docs/design.md §3 item 1).
    depth = np.full((3, 41), 2.0)
    k = np.array([[FOCAL, 0.0, 20.0], [0.0, FOCAL, 1.0], [0.0, 0.0, 1.0]])
    wy = 0.01
    d = gt.directional_divergence(depth, k, [0.0, 0.0, 0.0], [0.0, wy, 0.0], [0.0, np.pi / 2])
    r = np.arange(41) - 20.0
    np.testing.assert_allclose(d[0, 1], -2.0 * wy * r / FOCAL, atol=1e-15)
    np.testing.assert_allclose(d[1, 1], -wy * r / FOCAL, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# 2. Translation along the ray to a point


@examples(40)
@given(
    st.floats(0.0, np.radians(75.0)),
    angle,
    distance,
    st.floats(0.001, 0.05),
    st.integers(0, SHAPE[0] - 1),
    st.integers(0, SHAPE[1] - 1),
    vector,
)
def test_approach_along_the_ray_gives_v_over_z_for_every_phi(beta, alpha, z0, v, row, col, angular):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    ray = pixel_ray(K, row, col)
    distance_m = 1.0 / (q @ ray)
    linear = v * ray
    expected = v / distance_m
    perspective = gt.directional_divergence(depth, K, linear, [0.0, 0.0, 0.0], PHIS)
    np.testing.assert_allclose(perspective[:, row, col], expected, rtol=1e-12)
    spherical = gt.directional_divergence(depth, K, linear, angular, PHIS, projection="spherical")
    np.testing.assert_allclose(spherical[:, row, col], expected, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# 3. Translation parallel to a slanted plane


@examples(40)
@given(
    st.floats(0.0, np.radians(75.0)),
    angle,
    distance,
    st.floats(0.001, 0.05),
    angle,
    st.integers(0, SHAPE[0] - 1),
    st.integers(0, SHAPE[1] - 1),
)
def test_parallel_translation_follows_the_tan_beta_formula_on_the_sphere(
    beta, alpha, z0, v_par, heading, row, col
):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    ray = pixel_ray(K, row, col)
    e_x, e_y = my_tangent_frames(ray)
    direction = np.cos(heading) * e_x + np.sin(heading) * e_y  # parallel to the sphere at p
    d = gt.directional_divergence(
        depth, K, v_par * direction, [0.0, 0.0, 0.0], PHIS, projection="spherical"
    )
    distance_m, slant_beta, tilt_alpha = analytic.slant_tilt(q, ray, e_x, e_y)
    expected = analytic.paper_parallel(
        v_par, distance_m, slant_beta, tilt_alpha - heading, PHIS - heading
    )
    np.testing.assert_allclose(d[:, row, col], expected, rtol=1e-9, atol=1e-14)
    across = gt.directional_divergence(
        depth, K, v_par * direction, [0.0, 0.0, 0.0], [heading + np.pi / 2], projection="spherical"
    )
    assert abs(across[0, row, col]) < 1e-15


@examples(40)
@given(st.floats(0.0, np.radians(75.0)), angle, distance, vector, vector)
def test_any_motion_on_the_sphere_is_the_papers_perp_plus_par_sum(beta, alpha, z0, linear, angular):
    q = plane(beta, alpha, z0)
    depth = analytic.plane_depth(q, K, SHAPE)
    d = gt.directional_divergence(depth, K, linear, angular, PHIS, projection="spherical")
    for row, col in [(0, 0), (7, 21), (11, 15), (23, 31)]:
        ray = pixel_ray(K, row, col)
        e_x, e_y = my_tangent_frames(ray)
        expected = analytic.paper_divergence(q, ray, e_x, e_y, linear, PHIS)
        np.testing.assert_allclose(d[:, row, col], expected, rtol=1e-9, atol=1e-14)


@examples(40)
@given(st.floats(0.0, np.radians(75.0)), angle, distance, st.floats(0.001, 0.05), angle)
def test_parallel_translation_in_perspective_is_the_papers_value_at_the_axis_everywhere(
    beta, alpha, z0, v_par, heading
):
    # Odd sizes put a pixel centre on the optical axis, where the image plane is the local plane.
    k = np.array([[FOCAL, 0.0, 16.0], [0.0, FOCAL, 12.0], [0.0, 0.0, 1.0]])
    shape = (25, 33)
    q = plane(beta, alpha, z0)
    linear = v_par * np.array([np.cos(heading), np.sin(heading), 0.0])
    d = gt.directional_divergence(analytic.plane_depth(q, k, shape), k, linear, [0, 0, 0], PHIS)
    # plane() tilts the normal pointing away from the camera by alpha: the facing one is at
    # alpha + pi.
    expected = analytic.paper_parallel(v_par, z0, beta, alpha + np.pi - heading, PHIS - heading)
    np.testing.assert_allclose(d[:, 12, 16], expected, rtol=1e-9, atol=1e-14)
    # The translational flow is affine in the image on a plane, so D is the same at every pixel.
    np.testing.assert_allclose(d, np.broadcast_to(expected[:, None, None], d.shape), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# 4. The paper's bound on Z_min


@examples(60)
@given(
    st.floats(0.0, np.radians(89.0)),
    angle,
    distance,
    st.floats(0.0, 0.3),
    st.tuples(st.floats(0.05, 0.6), st.floats(0.05, 0.6), angle, angle),
    vector,
    vector,
    angle,
    st.integers(4, SHAPE[0] - 5),
    st.integers(4, SHAPE[1] - 5),
    st.floats(1.0, 4.0),
)
def test_z_min_bound_holds_on_random_smooth_scenes(
    beta, alpha, z0, amplitude, waves, linear, angular, phi, row, col, radius_px
):
    # A steep plane modulated by a smooth bump field: any positive smooth depth map is a scene.
    k = np.array([[FOCAL, 0.0, 15.5], [0.0, FOCAL, 11.5], [0.0, 0.0, 1.0]])
    normal = np.array([np.sin(beta) * np.cos(alpha), np.sin(beta) * np.sin(alpha), np.cos(beta)])
    q = analytic.plane_through(normal, [0.0, 0.0, z0])
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    rays = np.linalg.solve(k, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).reshape(3, *SHAPE)
    along = np.einsum("i,ihw->hw", q, rays)
    if (along <= 0).any():
        return  # the plane is not in front of every pixel: not a scene
    ku, kv, pu, pv = waves
    depth = (1.0 / along) * (1.0 + amplitude * np.sin(ku * u + pu) * np.sin(kv * v + pv))
    # Smooth by construction: no pixel pair is a depth edge, however steep the plane.
    d = gt.directional_divergence(
        depth, k, linear, angular, [phi], projection="spherical", max_relative_jump=0.999
    )[0]
    unit = rays / np.linalg.norm(rays, axis=0)
    ray = unit[:, row, col]
    in_disk = np.arccos(np.clip(np.einsum("i,ihw->hw", ray, unit), -1, 1)) * FOCAL <= radius_px
    values = np.abs(d[in_disk])
    if np.isnan(values).any() or values.min() == 0.0:
        return  # D undefined or not bounded away from zero in the disk: the bound says nothing
    ranges = (depth * np.linalg.norm(rays, axis=0))[in_disk]
    v_perp = float(linear @ ray)
    v_par = float(np.linalg.norm(linear - v_perp * ray))
    bound = analytic.z_min_bound(v_perp, v_par, float(values.min()), radius_px, FOCAL)
    assert ranges.min() <= bound


# ---------------------------------------------------------------------------------------------
# Spherical reprojection of a measured flow (removes the perspective rotation residual)


@examples(25)
@given(slant, angle, distance, vector)
def test_reprojected_rotation_flow_has_no_divergence_on_the_sphere(beta, alpha, z0, angular):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    flow = gt.motion_field(depth, K, [0.0, 0.0, 0.0], angular)  # checked against moved points
    d = gt.spherical_divergence_of_flow(flow, K, PHIS)
    assert d.shape == (PHIS.size, *SHAPE)
    # Central differences of a field varying on the scale R_s: error ~ |omega| (1 px / R_s)^2.
    omega = float(np.linalg.norm(angular))
    assert np.abs(d).max() <= 10.0 * omega / FOCAL**2 + 1e-15
    # ... where the perspective image leaves a residual up to 2 |omega| r / f from pan and tilt.
    perspective = gt.directional_divergence(depth, K, [0.0, 0.0, 0.0], angular, PHIS)
    if np.hypot(angular[0], angular[1]) >= 0.1 * omega > 0:
        assert np.abs(perspective).max() > 100.0 * np.abs(d).max()


@examples(25)
@given(slant, angle, distance, vector, vector)
def test_reprojected_flow_divergence_matches_the_spherical_ground_truth(
    beta, alpha, z0, linear, angular
):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    flow = gt.motion_field(depth, K, linear, angular)
    d = gt.spherical_divergence_of_flow(flow, K, PHIS)
    truth = gt.directional_divergence(depth, K, linear, angular, PHIS, projection="spherical")
    # Second-order differences: the error scales with the field's curvature, here ~ D (1 px / R_s)
    # times the plane's inverse-depth variation per pixel (under 2 % at slants <= 75 deg).
    scale = np.abs(truth).max() + float(np.linalg.norm(angular))
    np.testing.assert_allclose(d, truth, rtol=0, atol=1e-3 * scale + 1e-15)


def test_reprojection_rejects_bad_flow():
    with pytest.raises(ValueError, match=r"flow must have shape \(2, H, W\)"):
        gt.spherical_divergence_of_flow(np.zeros((3, *SHAPE)), K, PHIS)
    bad = np.zeros((2, *SHAPE))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="flow must be finite"):
        gt.spherical_divergence_of_flow(bad, K, PHIS)
    with pytest.raises(ValueError, match="non-empty"):
        gt.spherical_divergence_of_flow(np.zeros((2, *SHAPE)), K, [])


# ---------------------------------------------------------------------------------------------
# 5. Linearity


@examples(25)
@given(slant, angle, distance, vector, vector, vector, vector, st.sampled_from(gt._PROJECTIONS))
def test_divergence_and_field_of_a_combined_motion_are_the_sums(
    beta, alpha, z0, t1, w1, t2, w2, projection
):
    depth = analytic.plane_depth(plane(beta, alpha, z0), K, SHAPE)
    kw = {"projection": projection}
    combined = gt.directional_divergence(depth, K, t1 + t2, w1 + w2, PHIS, **kw)
    parts = gt.directional_divergence(depth, K, t1, w1, PHIS, **kw) + gt.directional_divergence(
        depth, K, t2, w2, PHIS, **kw
    )
    np.testing.assert_allclose(combined, parts, rtol=0, atol=1e-15)
    field = gt.motion_field(depth, K, t1 + t2, w1 + w2, **kw)
    field_parts = gt.motion_field(depth, K, t1, w1, **kw) + gt.motion_field(depth, K, t2, w2, **kw)
    np.testing.assert_allclose(field, field_parts, rtol=0, atol=1e-13)
    # D_phi = D_{phi + pi}
    flipped = gt.directional_divergence(depth, K, t1, w1, PHIS + np.pi, **kw)
    np.testing.assert_allclose(
        flipped, gt.directional_divergence(depth, K, t1, w1, PHIS, **kw), atol=1e-15
    )


# ---------------------------------------------------------------------------------------------
# Depth discontinuities


def _step_scene() -> np.ndarray:
    depth = np.full(SHAPE, 3.0)
    depth[6:18, 10:22] = 0.5  # a fronto-parallel box in front of a far wall
    return depth


def test_discontinuities_mark_both_sides_of_a_depth_step_and_nothing_else():
    mask = gt.depth_discontinuities(_step_scene())
    expected = np.zeros(SHAPE, dtype=bool)
    box = np.zeros(SHAPE, dtype=bool)
    box[6:18, 10:22] = True
    # pixels with a 4-neighbour on the other side of the box boundary
    for axis in (0, 1):
        for shift in (1, -1):
            expected |= box != np.roll(box, shift, axis=axis)
    expected[0] = expected[-1] = False  # np.roll wraps; the box does not touch the border
    expected[:, 0] = expected[:, -1] = False
    np.testing.assert_array_equal(mask, expected)
    assert not gt.depth_discontinuities(analytic.plane_depth(plane(1.2, 0.3, 1.0), K, SHAPE)).any()


def test_divergence_is_nan_exactly_on_discontinuities_and_exact_next_to_them():
    depth = _step_scene()
    linear = np.array([0.0, 0.0, 0.01])
    for projection in gt._PROJECTIONS:
        d = gt.directional_divergence(
            depth, K, linear, [0.0, 0.0, 0.0], PHIS, projection=projection
        )
        mask = gt.depth_discontinuities(depth)
        np.testing.assert_array_equal(np.isnan(d), np.broadcast_to(mask, d.shape))
    # Perspective, fronto-parallel, approach along the axis: D = Tz / Z everywhere it is defined.
    d = gt.directional_divergence(depth, K, linear, [0.0, 0.0, 0.0], PHIS)
    ok = ~np.isnan(d)
    np.testing.assert_allclose(d[ok], np.broadcast_to(0.01 / depth, d.shape)[ok], rtol=1e-12)


def test_jump_threshold_is_relative_to_inverse_depth():
    depth = np.full((4, 4), 1.0)
    depth[:, 2:] = 1.0 / 0.94  # rho jumps by 6 % of the larger rho
    assert gt.depth_discontinuities(depth).any()
    assert not gt.depth_discontinuities(depth, max_relative_jump=0.07).any()


# ---------------------------------------------------------------------------------------------
# Camera twists


@examples(50)
@given(
    st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array),
    st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array),
    st.floats(0.0, np.pi - 1e-3),
)
def test_se3_exp_then_log_is_identity_and_agrees_with_expm(linear, axis, theta):
    norm = np.linalg.norm(axis)
    angular = axis / norm * theta if norm > 1e-3 else np.zeros(3)
    xi = np.concatenate([linear, angular])
    transform = gt.se3_exp(xi)
    np.testing.assert_allclose(
        transform, scipy.linalg.expm(twist_matrix(linear, angular)), atol=1e-12
    )
    np.testing.assert_allclose(gt.se3_log(transform), xi, atol=1e-9)


@examples(50)
@given(
    st.tuples(*[st.floats(-2.0, 2.0)] * 3).map(np.array),
    st.tuples(*[st.floats(-4.0, 4.0)] * 3).map(np.array),
    st.tuples(*[st.floats(-2.0, 2.0)] * 6).map(np.array),
)
def test_camera_twist_agrees_with_pinocchio_log6(position, rotation_vector, xi):
    import pinocchio as pin  # tests may use Pinocchio; divergence/ never does

    world_T_a = gt.se3_exp(np.concatenate([position, rotation_vector]))
    world_T_b = world_T_a @ gt.se3_exp(xi)
    linear, angular = gt.camera_twist(world_T_a, world_T_b)
    a_T_b = pin.SE3(world_T_a).inverse() * pin.SE3(world_T_b)
    motion = pin.log6(a_T_b)
    np.testing.assert_allclose(linear, motion.linear, atol=1e-8)
    np.testing.assert_allclose(angular, motion.angular, atol=1e-8)
    np.testing.assert_allclose(
        gt.se3_exp(np.concatenate([linear, angular])), a_T_b.homogeneous, atol=1e-9
    )
    # pinocchio.SE3 poses are accepted as they are.
    from_se3 = gt.camera_twist(pin.SE3(world_T_a), pin.SE3(world_T_b))
    np.testing.assert_array_equal(np.concatenate(from_se3), np.concatenate([linear, angular]))


def test_log_near_half_turn_and_identity():
    for theta in (np.pi - 1e-7, np.pi - 1e-5, np.pi):
        xi = np.array([0.3, -0.1, 0.2, *(theta * np.array([2.0, -1.0, 2.0]) / 3.0)])
        np.testing.assert_allclose(
            gt.se3_exp(gt.se3_log(gt.se3_exp(xi))), gt.se3_exp(xi), atol=1e-9
        )
    np.testing.assert_array_equal(gt.se3_log(np.eye(4)), np.zeros(6))


def test_camera_twists_of_a_constant_velocity_sequence():
    xi = np.array([0.001, -0.002, 0.005, 0.003, -0.001, 0.002])
    poses = [gt.se3_exp(np.array([1.0, 2.0, 0.5, 0.1, 0.2, -0.3]))]
    for _ in range(4):
        poses.append(poses[-1] @ gt.se3_exp(xi))
    twists = gt.camera_twists(np.stack(poses))
    assert twists.shape == (4, 6)
    np.testing.assert_allclose(twists, np.broadcast_to(xi, (4, 6)), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Accumulation, labels, the flow-discontinuity band


def test_accumulated_divergence_of_an_approach_is_the_mean_of_v_over_z():
    n, step = 6, 0.02
    z = 1.0 - step * np.arange(n)  # fronto-parallel wall approached along the axis
    depths = np.stack([np.full(SHAPE, zi) for zi in z])
    twists = np.tile([0.0, 0.0, step, 0.0, 0.0, 0.0], (n - 1, 1))
    d = gt.accumulated_divergence(depths, K, twists, PHIS)
    np.testing.assert_allclose(d, np.mean(step / z[1:-1]), rtol=1e-12)
    d0 = gt.accumulated_divergence(depths, K, twists, PHIS, frames=[0, n - 1])
    np.testing.assert_allclose(d0, np.mean(step / z[[0, n - 1]]), rtol=1e-12)


def test_accumulated_truth_is_the_pooled_least_squares_slope_of_a_moment_summing_fit():
    # What the detector does (docs/design.md §4): fit f_phi = a + b s + c t over a window, with the
    # moments summed over frames before solving. On the exact field of an approach past a slanted
    # plane that pooled slope b must be the accumulated ground truth at the window centre.
    n, step = 7, 0.01
    q0 = plane(0.5, 0.8, 1.0)
    twist = np.array([0.002, -0.001, step, 0.002, 0.001, -0.003])
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ gt.se3_exp(twist))
    depths = []
    for pose in poses:
        # The same world plane seen from each pose: q_k . P_k = 1 with P_world = pose P_k.
        q_k = pose[:3, :3].T @ q0 / (1.0 - q0 @ pose[:3, 3])
        depths.append(analytic.plane_depth(q_k, K, SHAPE))
    depths = np.stack(depths)
    twists = gt.camera_twists(np.stack(poses))
    phis = np.array([0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4])
    truth = gt.accumulated_divergence(depths, K, twists, phis)
    row, col, half = 12, 16, 2
    dv, du = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    for i, phi in enumerate(phis):
        e = np.array([np.cos(phi), np.sin(phi)])
        s_along, t_across = du * e[0] + dv * e[1], -du * e[1] + dv * e[0]
        design = np.stack([np.ones(du.size), s_along.ravel(), t_across.ravel()], axis=1)
        normal_matrix, rhs = np.zeros((3, 3)), np.zeros(3)
        for k in range(1, n - 1):
            velocity = (twists[k - 1] + twists[k]) / 2
            flow = gt.motion_field(depths[k], K, velocity[:3], velocity[3:])
            window = flow[:, row - half : row + half + 1, col - half : col + half + 1]
            f_phi = (window[0] * e[0] + window[1] * e[1]).ravel()
            normal_matrix += design.T @ design
            rhs += design.T @ f_phi
        slope = np.linalg.solve(normal_matrix, rhs)[1]
        # On a plane the field is quadratic in the pixel position, and the least-squares slope of a
        # quadratic over a symmetric window is its derivative at the centre: exact agreement.
        assert slope == pytest.approx(truth[i, row, col], rel=1e-9)


def test_accumulated_velocity_at_a_frame_is_the_central_mean_of_its_twists():
    depths = np.stack([np.full(SHAPE, 2.0)] * 3)
    twists = np.array([[0, 0, 0.01, 0, 0, 0], [0, 0, 0.03, 0, 0, 0]], dtype=float)
    d = gt.accumulated_divergence(depths, K, twists, [0.0])
    np.testing.assert_allclose(d, 0.02 / 2.0, rtol=1e-12)


def test_accumulated_divergence_is_nan_where_any_frame_has_a_discontinuity():
    a, b = _step_scene(), np.full(SHAPE, 3.0)
    b[0:4, 0:4] = 0.5
    depths = np.stack([a, b, a])
    twists = np.zeros((2, 6))
    d = gt.accumulated_divergence(depths, K, twists, PHIS, frames=[0, 1])
    expected = gt.depth_discontinuities(a) | gt.depth_discontinuities(b)
    np.testing.assert_array_equal(np.isnan(d[0]), expected)


def test_ground_truth_labels_follow_time_to_contact_and_exclude_discontinuities():
    from divergence.hazard import Hazard, HazardLevels

    speed = 0.005
    depth = np.full(SHAPE, 3.0)
    depth[:, :8] = 0.4  # danger at 0.5 m, caution at 1 m (the shared levels)
    depth[:, 8:16] = 0.8
    d = gt.directional_divergence(depth, K, [0.0, 0.0, speed], [0.0, 0.0, 0.0], PHIS)
    mask = gt.depth_discontinuities(depth)
    labels = gt.ground_truth_labels(d, speed_m_per_frame=speed, levels=HazardLevels())
    assert (labels[:, :7] == Hazard.DANGER).all()
    assert (labels[:, 9:15] == Hazard.CAUTION).all()
    assert (labels[:, 17:] == Hazard.SAFE).all()
    assert (labels[mask] == Hazard.NO_INFORMATION).all()
    extra = np.zeros(SHAPE, dtype=bool)
    extra[0, 0] = True
    relabelled = gt.ground_truth_labels(d, speed_m_per_frame=speed, discontinuities=extra)
    assert relabelled[0, 0] == Hazard.NO_INFORMATION and relabelled[1, 0] == Hazard.DANGER


def test_flow_band_lights_up_around_a_box_under_parallel_motion_only():
    depths = np.stack([_step_scene()] * 3)
    edges = gt.depth_discontinuities(depths[0])
    parallel = np.tile([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], (2, 1))
    # flow jump across the box edge: f Tx (1/0.5 - 1/3) = 300 * 0.01 * 1.67 = 5 px / frame > 0.2
    band0 = gt.flow_discontinuity_band(depths, K, parallel, width_px=0)
    np.testing.assert_array_equal(band0, edges)
    band = gt.flow_discontinuity_band(depths, K, parallel, width_px=2)
    rows, cols = np.nonzero(edges)
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    distance_px = np.min(np.hypot(v[..., None] - rows, u[..., None] - cols), axis=-1)
    np.testing.assert_array_equal(band, distance_px <= 2)
    # Pure rotation: the flow does not depend on depth, so no motion boundary at all.
    rotation = np.tile([0.0, 0.0, 0.0, 0.01, -0.02, 0.03], (2, 1))
    assert not gt.flow_discontinuity_band(depths, K, rotation).any()
    # A jump below the stated size is not a boundary: 300 * 3e-4 * 1.67 = 0.15 px < 0.2.
    slow = np.tile([0.0003, 0.0, 0.0, 0.0, 0.0, 0.0], (2, 1))
    assert not gt.flow_discontinuity_band(depths, K, slow).any()


# ---------------------------------------------------------------------------------------------
# Bad input


class _Intrinsics:
    def __init__(self, k):
        self.K = k


def test_intrinsics_object_with_k_attribute_is_accepted():
    depth = np.full(SHAPE, 2.0)
    a = gt.motion_field(depth, _Intrinsics(K), [0.01, 0, 0], [0, 0.01, 0])
    np.testing.assert_array_equal(a, gt.motion_field(depth, K, [0.01, 0, 0], [0, 0.01, 0]))


@pytest.mark.parametrize(
    ("depth", "message"),
    [
        (np.full(SHAPE, 0.0), "positive"),
        (np.full(SHAPE, -1.0), "positive"),
        (np.full(SHAPE, np.nan), "finite"),
        (np.full(SHAPE, np.inf), "finite"),
        (np.full((5,), 1.0), "shape"),
        (np.full((1, 5), 1.0), "H, W >= 2"),
    ],
)
def test_bad_depth_is_rejected(depth, message):
    for call in (
        lambda: gt.motion_field(depth, K, [0, 0, 0], [0, 0, 0]),
        lambda: gt.directional_divergence(depth, K, [0, 0, 0], [0, 0, 0], PHIS),
        lambda: gt.depth_discontinuities(depth),
    ):
        with pytest.raises(ValueError, match=message):
            call()


@pytest.mark.parametrize(
    ("k", "message"),
    [
        (np.zeros((3, 3)), "last row"),
        (np.array([[100.0, 0, 1], [0, 0.0, 1], [0, 0, 1]]), "invertible"),
        (np.array([[100.0, 200, 1], [50, 100.0, 1], [0, 0, 1]]), "invertible"),
        (np.eye(2), "shape"),
        (np.array([[np.nan, 0, 1], [0, 1.0, 1], [0, 0, 1]]), "finite"),
    ],
)
def test_bad_intrinsics_are_rejected(k, message):
    with pytest.raises(ValueError, match=message):
        gt.directional_divergence(np.ones(SHAPE), k, [0, 0, 0], [0, 0, 0], PHIS)


def test_bad_velocities_phis_and_projection_are_rejected():
    depth = np.ones(SHAPE)
    with pytest.raises(ValueError, match="linear_velocity must be finite"):
        gt.motion_field(depth, K, [np.nan, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="angular_velocity must have shape"):
        gt.motion_field(depth, K, [0, 0, 0], [0, 0])
    with pytest.raises(ValueError, match="angular_velocity must be finite"):
        gt.directional_divergence(depth, K, [0, 0, 0], [0, np.inf, 0], PHIS)
    with pytest.raises(ValueError, match="non-empty"):
        gt.directional_divergence(depth, K, [0, 0, 0], [0, 0, 0], [])
    with pytest.raises(ValueError, match="projection"):
        gt.motion_field(depth, K, [0, 0, 0], [0, 0, 0], projection="fisheye")


def test_bad_sequences_and_poses_are_rejected():
    depths = np.ones((3, *SHAPE))
    with pytest.raises(ValueError, match=r"twists must have shape \(N - 1, 6\)"):
        gt.accumulated_divergence(depths, K, np.zeros((3, 6)), PHIS)
    with pytest.raises(ValueError, match="at least 3"):
        gt.accumulated_divergence(depths[:2], K, np.zeros((1, 6)), PHIS)
    with pytest.raises(ValueError, match="frames must lie"):
        gt.accumulated_divergence(depths, K, np.zeros((2, 6)), PHIS, frames=[3])
    bad = depths.copy()
    bad[1, 0, 0] = -1.0
    with pytest.raises(ValueError, match=r"depths\[1\] must be positive"):
        gt.accumulated_divergence(bad, K, np.zeros((2, 6)), PHIS)
    with pytest.raises(ValueError, match="must be a rigid transform"):
        gt.camera_twist(np.eye(4), np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="4 x 4"):
        gt.camera_twists(np.eye(4))
    with pytest.raises(ValueError, match="discontinuities must be a bool"):
        gt.ground_truth_labels(
            np.zeros((2, *SHAPE)), speed_m_per_frame=0.01, discontinuities=np.zeros(3)
        )
