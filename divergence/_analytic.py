"""The paper's closed forms, and planar scenes to evaluate them on (private: tests and the figure).

Nothing here computes a motion field or differentiates one: these are transcriptions of the
formulas of Nelson & Aloimonos (1989), Sec. II, and of docs/design.md §3, in terms of scene geometry
(distance, slant, tilt, velocity components). They are the oracle the ground truth is checked
against.

A plane is written ``q . P = 1`` in camera coordinates (``q`` in 1 / m): its unit normal is
``q / |q|``, its distance from the camera centre ``1 / |q|``, and the normal facing the camera is
``-q / |q|``. Along a unit ray d the plane is at range ``1 / (q . d)`` (it must be positive).
"""

from __future__ import annotations

import numpy as np


def plane_through(normal: np.ndarray, point_m: np.ndarray) -> np.ndarray:
    """Plane vector q (1 / m) of the plane through ``point_m`` (camera frame, m) with ``normal``."""
    n = np.asarray(normal, dtype=np.float64)
    p = np.asarray(point_m, dtype=np.float64)
    return n / float(n @ p)


def plane_depth(q: np.ndarray, camera_matrix: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Depth map Z (H, W) m along the optical axis of the plane ``q . P = 1``, at pixel centres."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.solve(camera_matrix, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    # P = Z (xn, yn, 1) on the plane: Z = 1 / (q . (xn, yn, 1)).
    return (1.0 / (np.asarray(q) @ rays)).reshape(h, w)


def slant_tilt(
    q: np.ndarray, ray: np.ndarray, e_x: np.ndarray, e_y: np.ndarray
) -> tuple[float, float, float]:
    """The paper's local geometry of a plane at the point seen along the unit ray d (Fig. 1).

    Returns ``(range_m, slant_beta, tilt_alpha)``: the distance along the ray; beta, the angle
    between the surface normal and the local Z axis (the ray); alpha, the angle in the local
    ``(e_x, e_y)`` plane of the projection of the camera-facing normal (from e_x towards e_y).
    """
    q = np.asarray(q, dtype=np.float64)
    d = np.asarray(ray, dtype=np.float64)
    normal = -q / np.linalg.norm(q)  # faces the camera
    range_m = 1.0 / float(q @ d)
    beta = float(np.arccos(np.clip(abs(normal @ d), -1.0, 1.0)))
    alpha = float(np.arctan2(normal @ e_y, normal @ e_x))
    return range_m, beta, alpha


def paper_perpendicular(v_perp: float, distance_m: float) -> float:
    """``D_phi f_perp = v_perp / Z`` (Sec. II), independent of phi and of the surface."""
    return v_perp / distance_m


def paper_parallel(
    v_par: float, distance_m: float, slant_beta: float, tilt_alpha: float, phi: np.ndarray
) -> np.ndarray:
    """``D_phi f_par = tan(beta) v_par / Z [cos^2 phi cos alpha + cos phi sin phi sin alpha]``.

    phi and alpha are measured from the direction of the parallel translation (Sec. II: the formula
    is zero for phi perpendicular to it).
    """
    phi = np.asarray(phi, dtype=np.float64)
    return (
        np.tan(slant_beta)
        * v_par
        / distance_m
        * (np.cos(phi) ** 2 * np.cos(tilt_alpha) + np.cos(phi) * np.sin(phi) * np.sin(tilt_alpha))
    )


def paper_divergence(
    q: np.ndarray,
    ray: np.ndarray,
    e_x: np.ndarray,
    e_y: np.ndarray,
    linear_velocity: np.ndarray,
    phi: np.ndarray,
) -> np.ndarray:
    """The paper's ``D_phi`` on the image sphere at the point seen along ``ray`` of plane q.

    The translation splits into ``v_perp = T . d`` and the parallel part in the tangent plane; the
    result is ``D f_perp + D f_par`` (rotation adds nothing). phi from e_x towards e_y.
    """
    t = np.asarray(linear_velocity, dtype=np.float64)
    distance, beta, alpha = slant_tilt(q, ray, e_x, e_y)
    t_x, t_y = float(t @ e_x), float(t @ e_y)
    v_par = float(np.hypot(t_x, t_y))
    heading = float(np.arctan2(t_y, t_x))
    phi = np.asarray(phi, dtype=np.float64)
    return paper_perpendicular(float(t @ ray), distance) + paper_parallel(
        v_par, distance, beta, alpha - heading, phi - heading
    )


def perspective_rotation_residual(
    x_px: np.ndarray, y_px: np.ndarray, focal_px: float, angular_velocity: np.ndarray, phi: float
) -> np.ndarray:
    """``D_phi`` of a rotational field in a perspective image (square pixels, no skew).

    From docs/design.md §3's field, ``u_rot = (x y / f) wx - (f + x^2 / f) wy + y wz`` and
    ``v_rot = (f + y^2 / f) wx - (x y / f) wy - x wz``, differentiated by hand::

        D_phi = [wx (y (1 + sin^2 phi) + x sin phi cos phi)
                 - wy (x (1 + cos^2 phi) + y sin phi cos phi)] / f

    Roll wz cancels. Its maximum over phi is
    ``(3 |wx y - wy x| + |(wx, wy)| r) / (2 f) <= 2 |w| r / f``.
    """
    w = np.asarray(angular_velocity, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    return (
        w[0] * (y_px * (1.0 + s * s) + x_px * s * c) - w[1] * (x_px * (1.0 + c * c) + y_px * s * c)
    ) / focal_px


def z_min_bound(
    v_perp: float, v_par: float, d_min: float, radius_px: float, sphere_px: float
) -> float:
    """The paper's bound ``max(|2 v_perp / D|, |rho v_par / (r D)|)`` on Z_min (m), Sec. II.

    d_min: the least |D_phi| over the disk (1 / frame); radius_px: the disk radius r; sphere_px:
    the image-sphere radius (the paper's rho, here in px like r).
    """
    return max(abs(2.0 * v_perp / d_min), abs(sphere_px * v_par / (radius_px * d_min)))
