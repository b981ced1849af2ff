"""Analytic ground truth: the motion field, its directional divergence, camera twists, labels.

Everything here is computed from what a simulator knows exactly (a depth map, the intrinsics and the
camera motion between frames), never from images. The conventions are the package's
(:mod:`divergence`): OpenCV camera axes, depth Z along the optical axis in metres, pixel centres
``(u, v)``, flow ``(2, H, W)`` in px / frame with ``[0] = u``, twists ``(linear, angular)`` per
frame in the first frame's camera axes, directions phi from +x towards +y.

Perspective projection (docs/design.md §3, Longuet-Higgins & Prazdny). With normalised coordinates
``(xn, yn) = K^-1 (u, v, 1)`` and ``rho = 1 / Z`` a static point moves in the camera frame as
``dP/dt = -T - Omega x P``, so its normalised image velocity is::

    dxn = rho (xn Tz - Tx) + xn yn wx - (1 + xn^2) wy + yn wz
    dyn = rho (yn Tz - Ty) + (1 + yn^2) wx - xn yn wy - xn wz

and the pixel flow is ``A (dxn, dyn)`` with ``A = K[:2, :2]`` (for ``fx = fy = f`` this is the
formula of docs/design.md §3 with ``x = f xn``). The Jacobian ``J = d(u, v) / d(u, v)_px = A J_n
A^-1`` follows analytically from the formula; only ``grad rho`` is taken from the depth map, by
central differences of rho (exact on planes, where rho is affine in the pixel coordinates). The
paper's directional divergence (Sec. II) is ``D_phi = e^T J e`` with ``e = (cos phi, sin phi)`` in
pixel axes.

Spherical projection (the paper's image sphere, Sec. II). Each pixel's ray ``d = (xn, yn, 1) / |.|``
is a point of the image sphere of radius ``R_s = sqrt(|det A|)`` px (``= f`` for square pixels). Its
local frame is ``(e_x, e_y, d)``: ``e_x`` is the camera x axis projected onto the tangent plane and
normalised, ``e_y = d x e_x`` (so at the image centre ``e_x, e_y`` are the camera x, y axes and, for
pixels near the centre, close to the image axes). The spherical field is the velocity of the point
``R_s d`` on the sphere in that frame, ``R_s (e_x . dd/dt, e_y . dd/dt)`` px / frame, with
``dd/dt = -(T - (T.d) d) / range - Omega x d``. Its directional divergence at p is the derivative
along the great circle through p in direction ``e_phi = cos phi e_x + sin phi e_y`` of the field's
component along the (parallel-transported) direction. It equals the perspective ``D_phi`` at the
centre of a virtual camera whose optical axis is d and whose x, y axes are ``e_x, e_y`` (the
gnomonic chart at p is isometric to first order there and has vanishing Christoffel symbols),
which gives::

    D_phi = (N.d) (T.d) - (N.e_x cos phi + N.e_y sin phi) (T.e_x cos phi + T.e_y sin phi)

where ``N`` is the local tangent plane of the scene written as ``N . P = 1`` (``N.d = 1 / range``).
Rotation contributes exactly nothing (its Jacobian is antisymmetric at the chart centre: the paper's
``D_phi f_rot = 0``); ``T.d`` is the paper's ``v_perp`` and the second term is its ``f_par`` term.

Depth discontinuities. Two 4-neighbours are split by a depth edge when their inverse depths differ
by more than ``max_relative_jump`` of the larger one. A pixel touching a depth edge has no
derivative of rho: :func:`depth_discontinuities` marks it and every divergence returned here is NaN
exactly there (the motion field itself is defined everywhere).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Literal

import numpy as np

from divergence.hazard import HazardLevels, label_hazard
from divergence.poses import check_pose, check_pose_sequence

__all__ = [
    "DEFAULT_MAX_RELATIVE_JUMP",
    "accumulated_divergence",
    "camera_matrix",
    "camera_twist",
    "camera_twists",
    "depth_discontinuities",
    "directional_divergence",
    "flow_discontinuity_band",
    "ground_truth_labels",
    "motion_field",
    "se3_exp",
    "se3_log",
    "sphere_radius_px",
    "spherical_divergence_of_flow",
    "tangent_frames",
]

Projection = Literal["perspective", "spherical"]
_PROJECTIONS = ("perspective", "spherical")

# A relative jump of 1 / Z above this between 4-neighbours is a depth edge. A smooth plane changes
# rho by about tan(slant) / f per pixel, so with f >= 300 px only slants beyond ~86 deg look like
# edges; an obstacle 0.5 m in front of a 3 m background jumps by 83 %.
DEFAULT_MAX_RELATIVE_JUMP = 0.05  # [1] fraction of the larger inverse depth


# --------------------------------------------------------------------------------------------------
# Validation


def camera_matrix(intrinsics: object) -> np.ndarray:
    """The 3 x 3 camera matrix of ``intrinsics`` (an array, or an object with a ``K`` attribute).

    Raises ValueError unless it is finite, has last row ``(0, 0, 1)`` and an invertible upper-left
    2 x 2 block (pixels).
    """
    k = getattr(intrinsics, "K", intrinsics)
    try:
        k = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"intrinsics must be a 3 x 3 camera matrix, got {intrinsics!r}") from error
    if k.shape != (3, 3):
        raise ValueError(f"intrinsics K must have shape (3, 3), got shape {k.shape}")
    if not np.isfinite(k).all():
        raise ValueError(f"intrinsics K must be finite, got {k.tolist()}")
    if not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"intrinsics K must have last row (0, 0, 1), got {k[2].tolist()}")
    a = k[:2, :2]
    det = float(np.linalg.det(a))
    if abs(det) <= 1e-12 * max(1.0, float(np.abs(a).max()) ** 2):
        raise ValueError(
            f"intrinsics K must be invertible (det K[:2, :2] != 0), got K[:2, :2] = {a.tolist()}"
        )
    return k


def _check_depth(depth: object, name: str = "depth") -> np.ndarray:
    z = np.asarray(depth, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
        raise ValueError(f"{name} must be an (H, W) map with H, W >= 2, got shape {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError(f"{name} must be finite, got {int((~np.isfinite(z)).sum())} bad values")
    if (z <= 0).any():
        raise ValueError(
            f"{name} must be positive (metres along the optical axis), got minimum {z.min()!r}"
        )
    return z


def _check_vector(value: object, name: str, size: int = 3) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    return v


def _check_phis(phis: object) -> np.ndarray:
    p = np.asarray(phis, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(
            f"phis must be a non-empty 1-D sequence of angles (rad), got shape {p.shape}"
        )
    if not np.isfinite(p).all():
        raise ValueError(f"phis must be finite angles in radians, got {p.tolist()}")
    return p


def _check_projection(projection: str) -> str:
    if projection not in _PROJECTIONS:
        raise ValueError(f"projection must be one of {_PROJECTIONS}, got {projection!r}")
    return projection


def _check_jump(max_relative_jump: float) -> float:
    jump = float(max_relative_jump)
    if not np.isfinite(jump) or not 0.0 < jump < 1.0:
        raise ValueError(f"max_relative_jump must be in (0, 1), got {max_relative_jump!r}")
    return jump


def _check_pose(pose: object, name: str) -> np.ndarray:
    # A pinocchio.SE3 (or anything else) with a ``homogeneous`` 4 x 4 matrix is accepted as well.
    return check_pose(pose, name)


# --------------------------------------------------------------------------------------------------
# Geometry of the pixel grid


def _normalised_coordinates(k: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(xn, yn)`` = ``K^-1 (u, v, 1)`` for every pixel centre, each (H, W)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    a_inv = np.linalg.inv(k[:2, :2])
    du, dv = u - k[0, 2], v - k[1, 2]
    return a_inv[0, 0] * du + a_inv[0, 1] * dv, a_inv[1, 0] * du + a_inv[1, 1] * dv


def sphere_radius_px(intrinsics: object) -> float:
    """Radius ``R_s = sqrt(|fx fy|)`` (px) of the image sphere of ``projection="spherical"``."""
    k = camera_matrix(intrinsics)
    return float(np.sqrt(abs(np.linalg.det(k[:2, :2]))))


def tangent_frames(intrinsics: object, shape: tuple[int, int]) -> np.ndarray:
    """The local frame ``(e_x, e_y, d)`` of every pixel on the image sphere: shape (3, 3, H, W).

    ``[2]`` is the unit ray d through the pixel centre, ``[0]`` is the camera x axis projected onto
    the tangent plane at d and normalised, ``[1] = d x e_x``. Components are in camera axes.
    """
    k = camera_matrix(intrinsics)
    xn, yn = _normalised_coordinates(k, shape)
    norm = np.sqrt(xn**2 + yn**2 + 1.0)
    d = np.stack([xn, yn, np.ones_like(xn)]) / norm
    # e_x = (x - (x . d) d) / |.|, with |x - (x . d) d| = sqrt(1 - dx^2) > 0 because dz > 0.
    e_x = -d[0] * d
    e_x[0] += 1.0
    e_x /= np.sqrt(1.0 - d[0] ** 2)
    e_y = np.cross(d, e_x, axis=0)
    return np.stack([e_x, e_y, d])


# --------------------------------------------------------------------------------------------------
# Depth discontinuities and the gradient of inverse depth


def _depth_edges(rho: np.ndarray, max_relative_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Edges between horizontal (H, W-1) and vertical (H-1, W) neighbours with a jump in rho."""
    jump_u = np.abs(np.diff(rho, axis=1)) > max_relative_jump * np.maximum(rho[:, 1:], rho[:, :-1])
    jump_v = np.abs(np.diff(rho, axis=0)) > max_relative_jump * np.maximum(rho[1:], rho[:-1])
    return jump_u, jump_v


def _touching_edges(jump_u: np.ndarray, jump_v: np.ndarray) -> np.ndarray:
    h, w = jump_u.shape[0], jump_v.shape[1]
    mask = np.zeros((h, w), dtype=bool)
    mask[:, 1:] |= jump_u
    mask[:, :-1] |= jump_u
    mask[1:] |= jump_v
    mask[:-1] |= jump_v
    return mask


def depth_discontinuities(
    depth: np.ndarray, *, max_relative_jump: float = DEFAULT_MAX_RELATIVE_JUMP
) -> np.ndarray:
    """Pixels where the derivative of inverse depth is undefined: bool (H, W).

    depth: (H, W) metres along the optical axis. Two 4-neighbours a, b are split by a depth edge
    when ``|rho_a - rho_b| > max_relative_jump * max(rho_a, rho_b)`` with ``rho = 1 / Z``; both
    pixels of every such pair are marked. The divergence functions here return NaN exactly on this
    mask.
    """
    z = _check_depth(depth)
    jump = _check_jump(max_relative_jump)
    return _touching_edges(*_depth_edges(1.0 / z, jump))


def _rho_and_gradient(
    depth: np.ndarray, max_relative_jump: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``rho`` (1/m), ``d rho / du``, ``d rho / dv`` (1/(m px)) and the discontinuity mask.

    Central differences inside, one-sided at the image border (both exact where rho is affine).
    """
    rho = 1.0 / depth
    rho_v, rho_u = np.gradient(rho)
    mask = _touching_edges(*_depth_edges(rho, max_relative_jump))
    return rho, rho_u, rho_v, mask


# --------------------------------------------------------------------------------------------------
# Motion field and directional divergence


def motion_field(
    depth: np.ndarray,
    intrinsics: object,
    linear_velocity: Sequence[float] | np.ndarray,
    angular_velocity: Sequence[float] | np.ndarray,
    *,
    projection: Projection = "perspective",
) -> np.ndarray:
    """Motion field of a static scene seen by a moving camera: (2, H, W) px / frame.

    Parameters
    ----------
    depth : (H, W) array
        Depth in metres along the optical axis, positive and finite.
    intrinsics : (3, 3) array or object with ``.K``
        Camera matrix in pixels.
    linear_velocity, angular_velocity : (3,) arrays
        The camera's twist in its own (OpenCV) axes: T in m / frame, Omega in rad / frame.
    projection : {"perspective", "spherical"}
        ``"perspective"``: image-plane flow (docs/design.md §3, Longuet-Higgins & Prazdny), ``[0]``
        along u, ``[1]`` along v. ``"spherical"``: velocity on the image sphere of radius
        :func:`sphere_radius_px` in each pixel's tangent frame (:func:`tangent_frames`), ``[0]``
        along e_x, ``[1]`` along e_y (paper Sec. II).

    Returns
    -------
    (2, H, W) float64 array
        The flow in px / frame.

    Raises
    ------
    ValueError
        For a depth map that is not (H, W), finite and positive, a bad camera matrix, velocities
        that are not finite 3-vectors, or an unknown projection.

    Examples
    --------
    Approaching a fronto-parallel plane 2 m away at 1 cm / frame: the flow points away from the
    principal point and grows with the distance from it, ``(x, y) Tz / Z``.

    >>> import numpy as np
    >>> k = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    >>> flow = motion_field(np.full((48, 64), 2.0), k, [0, 0, 0.01], [0, 0, 0])
    >>> round(float(flow[0, 24, 42]), 6)  # 10 px right of the principal point
    0.05
    """
    z = _check_depth(depth)
    k = camera_matrix(intrinsics)
    t = _check_vector(linear_velocity, "linear_velocity")
    w = _check_vector(angular_velocity, "angular_velocity")
    _check_projection(projection)
    rho = 1.0 / z
    if projection == "perspective":
        xn, yn = _normalised_coordinates(k, z.shape)
        dxn = rho * (xn * t[2] - t[0]) + xn * yn * w[0] - (1.0 + xn**2) * w[1] + yn * w[2]
        dyn = rho * (yn * t[2] - t[1]) + (1.0 + yn**2) * w[0] - xn * yn * w[1] - xn * w[2]
        a = k[:2, :2]
        return np.stack([a[0, 0] * dxn + a[0, 1] * dyn, a[1, 0] * dxn + a[1, 1] * dyn])
    frames = tangent_frames(k, z.shape)
    d = frames[2]
    rho_range = rho * d[2]  # 1 / range = (1 / Z) * (Z / range), and d_z = Z / range
    # dd/dt = -(T - (T.d) d) / range - Omega x d; its tangential components need no projection of T.
    w_cross_d = np.cross(w[:, None, None], d, axis=0)
    velocity = -t[:, None, None] * rho_range - w_cross_d
    radius = sphere_radius_px(k)
    return radius * np.stack([np.einsum("ihw,ihw->hw", frames[i], velocity) for i in (0, 1)])


def _perspective_divergence(
    rho: np.ndarray,
    rho_u: np.ndarray,
    rho_v: np.ndarray,
    k: np.ndarray,
    t: np.ndarray,
    w: np.ndarray,
    phis: np.ndarray,
) -> np.ndarray:
    xn, yn = _normalised_coordinates(k, rho.shape)
    a = k[:2, :2]
    a_inv = np.linalg.inv(a)
    # d rho / d(xn, yn) = A^T d rho / d(u, v)
    g_x = a[0, 0] * rho_u + a[1, 0] * rho_v
    g_y = a[0, 1] * rho_u + a[1, 1] * rho_v
    m_x = xn * t[2] - t[0]
    m_y = yn * t[2] - t[1]
    # J_n = d(dxn, dyn) / d(xn, yn), derived from the field formula.
    j_n = np.empty((2, 2, *rho.shape))
    j_n[0, 0] = g_x * m_x + rho * t[2] + yn * w[0] - 2.0 * xn * w[1]
    j_n[0, 1] = g_y * m_x + xn * w[0] + w[2]
    j_n[1, 0] = g_x * m_y - yn * w[1] - w[2]
    j_n[1, 1] = g_y * m_y + rho * t[2] + 2.0 * yn * w[0] - xn * w[1]
    j_px = np.einsum("ij,jkhw,kl->ilhw", a, j_n, a_inv)
    c, s = np.cos(phis)[:, None, None], np.sin(phis)[:, None, None]
    return c * c * j_px[0, 0] + s * s * j_px[1, 1] + s * c * (j_px[0, 1] + j_px[1, 0])


def _spherical_divergence(
    rho: np.ndarray,
    rho_u: np.ndarray,
    rho_v: np.ndarray,
    k: np.ndarray,
    t: np.ndarray,
    phis: np.ndarray,
) -> np.ndarray:
    xn, yn = _normalised_coordinates(k, rho.shape)
    a = k[:2, :2]
    g_x = a[0, 0] * rho_u + a[1, 0] * rho_v
    g_y = a[0, 1] * rho_u + a[1, 1] * rho_v
    # Local tangent plane N . P = 1: rho = N . (xn, yn, 1) to first order.
    plane = np.stack([g_x, g_y, rho - g_x * xn - g_y * yn])
    frames = tangent_frames(k, rho.shape)
    n_local = np.einsum("fihw,ihw->fhw", frames, plane)  # (N.e_x, N.e_y, N.d)
    t_local = np.einsum("fihw,i->fhw", frames, t)  # (T.e_x, T.e_y, T.d)
    c, s = np.cos(phis)[:, None, None], np.sin(phis)[:, None, None]
    n_phi = n_local[0] * c + n_local[1] * s
    t_phi = t_local[0] * c + t_local[1] * s
    return n_local[2] * t_local[2] - n_phi * t_phi


def directional_divergence(
    depth: np.ndarray,
    intrinsics: object,
    linear_velocity: Sequence[float] | np.ndarray,
    angular_velocity: Sequence[float] | np.ndarray,
    phis: Sequence[float] | np.ndarray,
    *,
    projection: Projection = "perspective",
    max_relative_jump: float = DEFAULT_MAX_RELATIVE_JUMP,
) -> np.ndarray:
    """The paper's directional divergence ``D_phi`` (Sec. II) of the motion field.

    Parameters
    ----------
    depth, intrinsics, linear_velocity, angular_velocity, projection
        As for :func:`motion_field`.
    phis : (n,) array
        Directions in radians from +x towards +y (perspective: pixel axes; spherical: each pixel's
        ``e_x`` towards ``e_y``).
    max_relative_jump : float
        Relative jump of 1 / Z between 4-neighbours that counts as a depth edge.

    Returns
    -------
    (n, H, W) float64 array
        ``D_phi = e^T J e`` in 1 / frame; NaN exactly where :func:`depth_discontinuities` (with the
        same ``max_relative_jump``) is True.

    Raises
    ------
    ValueError
        As :func:`motion_field`, and for empty or non-finite phis or a jump outside (0, 1).

    Examples
    --------
    Approaching a surface at speed v from distance Z gives ``D_phi = v / Z`` in every direction
    (docs/design.md §3 item 2):

    >>> import numpy as np
    >>> k = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    >>> d = directional_divergence(np.full((48, 64), 2.0), k, [0, 0, 0.01], [0, 0, 0], [0, 1.0])
    >>> np.allclose(d, 0.005)
    True
    """
    z = _check_depth(depth)
    k = camera_matrix(intrinsics)
    t = _check_vector(linear_velocity, "linear_velocity")
    w = _check_vector(angular_velocity, "angular_velocity")
    p = _check_phis(phis)
    _check_projection(projection)
    jump = _check_jump(max_relative_jump)
    rho, rho_u, rho_v, mask = _rho_and_gradient(z, jump)
    if projection == "perspective":
        result = _perspective_divergence(rho, rho_u, rho_v, k, t, w, p)
    else:
        result = _spherical_divergence(rho, rho_u, rho_v, k, t, p)
    result[:, mask] = np.nan
    return result


def spherical_divergence_of_flow(
    flow: np.ndarray, intrinsics: object, phis: Sequence[float] | np.ndarray
) -> np.ndarray:
    """``D_phi`` on the image sphere of a measured perspective flow: (len(phis), H, W), 1 / frame.

    The reprojection that removes the perspective rotation residual (docs/design.md §3 item 1) from
    any dense flow (e.g. a DIS baseline), without knowing depth or motion. flow: (2, H, W) px /
    frame in the image. Each pixel's image velocity is mapped exactly to the velocity V of its point
    ``R_s d`` on the image sphere (a 3-vector tangent at d); D_phi is ``e_phi . dV/ds`` along the
    sphere direction ``e_phi = cos phi e_x + sin phi e_y`` (:func:`tangent_frames`), which equals
    the derivative of the field's component along the great circle, since the circle's tangent
    turns only towards the sphere's normal. dV/ds comes from central differences of V over the
    pixel grid (second-order one-sided at the border), so the result is exact to second order in
    the pixel size over R_s and the field's own scale; rotation gives zero to that order. There is
    no discontinuity mask: a flow jump gives a large value on the pixels beside it.
    """
    k = camera_matrix(intrinsics)
    f = np.asarray(flow, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != 2 or f.shape[1] < 2 or f.shape[2] < 2:
        raise ValueError(f"flow must have shape (2, H, W) with H, W >= 2, got shape {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError(f"flow must be finite, got {int((~np.isfinite(f)).sum())} bad values")
    p = _check_phis(phis)
    shape = f.shape[1:]
    a_inv = np.linalg.inv(k[:2, :2])
    radius = sphere_radius_px(k)
    xn, yn = _normalised_coordinates(k, shape)
    m = np.stack([xn, yn, np.ones_like(xn)])
    norm = np.sqrt((m * m).sum(axis=0))
    d = m / norm

    def to_sphere(m_dot: np.ndarray) -> np.ndarray:
        # d = m / |m|  =>  dd = (dm - (d . dm) d) / |m|, for m_dot (3, H, W) with m_dot[2] = 0
        return radius * (m_dot - (d * m_dot).sum(axis=0) * d) / norm

    m_dot = np.zeros((3, *shape))
    m_dot[0] = a_inv[0, 0] * f[0] + a_inv[0, 1] * f[1]
    m_dot[1] = a_inv[1, 0] * f[0] + a_inv[1, 1] * f[1]
    velocity = to_sphere(m_dot)
    edge_order = 2 if min(shape) >= 3 else 1
    d_velocity_dv, d_velocity_du = np.gradient(velocity, axis=(1, 2), edge_order=edge_order)
    # The sphere point's derivatives along the pixel axes: columns of A^-1 pushed onto the sphere.
    along_u = np.zeros((3, *shape))
    along_u[0], along_u[1] = a_inv[0, 0], a_inv[1, 0]
    along_v = np.zeros((3, *shape))
    along_v[0], along_v[1] = a_inv[0, 1], a_inv[1, 1]
    dp_du, dp_dv = to_sphere(along_u), to_sphere(along_v)
    frames = tangent_frames(k, shape)
    e_x, e_y = frames[0], frames[1]
    # G = [[e_x . dp/du, e_x . dp/dv], [e_y . dp/du, e_y . dp/dv]] maps (du, dv) to tangent steps.
    g00, g01 = (e_x * dp_du).sum(axis=0), (e_x * dp_dv).sum(axis=0)
    g10, g11 = (e_y * dp_du).sum(axis=0), (e_y * dp_dv).sum(axis=0)
    det = g00 * g11 - g01 * g10
    out = np.empty((p.size, *shape))
    for i, phi in enumerate(p):
        c, s = np.cos(phi), np.sin(phi)
        du = (g11 * c - g01 * s) / det  # pixel steps per unit arc length along e_phi
        dv = (-g10 * c + g00 * s) / det
        e_phi = c * e_x + s * e_y
        out[i] = (e_phi * (d_velocity_du * du + d_velocity_dv * dv)).sum(axis=0)
    return out


# --------------------------------------------------------------------------------------------------
# Rigid motions (numpy only: divergence/ never imports Pinocchio)


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _so3_log(r: np.ndarray) -> np.ndarray:
    axis_sin = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    sin_theta = float(np.linalg.norm(axis_sin))
    cos_theta = (float(np.trace(r)) - 1.0) / 2.0
    theta = float(np.arctan2(sin_theta, cos_theta))  # accurate at 0 and at pi, unlike arccos
    if theta < 1e-4:
        # theta / sin(theta) = 1 + theta^2 / 6 + O(theta^4)
        return axis_sin * (1.0 + theta**2 / 6.0)
    if sin_theta > 1e-3:
        return axis_sin * (theta / sin_theta)
    # Near pi the antisymmetric part vanishes; the symmetric part is cos I + (1 - cos) a a^T.
    b = ((r + r.T) / 2.0 - cos_theta * np.eye(3)) / (1.0 - cos_theta)
    i = int(np.argmax(np.diag(b)))
    axis = b[:, i] / np.linalg.norm(b[:, i])
    if axis @ axis_sin < 0:
        axis = -axis
    return axis * theta


def _left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    wx = _hat(w)
    if theta < 1e-4:
        coefficient = 1.0 / 12.0 + theta**2 / 720.0
    else:
        coefficient = (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta**2
    return np.eye(3) - 0.5 * wx + coefficient * (wx @ wx)


def se3_exp(twist: Sequence[float] | np.ndarray) -> np.ndarray:
    """``exp`` of a twist ``(linear (3,), angular (3,))`` (m, rad): the (4, 4) ``a_T_b``."""
    xi = _check_vector(twist, "twist", 6)
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    wx = _hat(w)
    if theta < 1e-4:
        a = 1.0 - theta**2 / 6.0
        b = 0.5 - theta**2 / 24.0
        c = 1.0 / 6.0 - theta**2 / 120.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
    transform = np.eye(4)
    transform[:3, :3] = np.eye(3) + a * wx + b * (wx @ wx)
    transform[:3, 3] = (np.eye(3) + b * wx + c * (wx @ wx)) @ v
    return transform


def se3_log(a_T_b: np.ndarray) -> np.ndarray:
    """``log6`` of a 4 x 4 transform: the twist ``(linear (3,), angular (3,))`` in frame a (m, rad).

    The same convention as ``pinocchio.log6`` (``linear`` then ``angular``); rotation angle in
    [0, pi].
    """
    t = _check_pose(a_T_b, "a_T_b")
    w = _so3_log(t[:3, :3])
    return np.concatenate([_left_jacobian_inverse(w) @ t[:3, 3], w])


def camera_twist(
    world_T_camera_a: np.ndarray, world_T_camera_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Camera motion from pose a to pose b: ``log6(world_T_camera_a^-1 world_T_camera_b)``.

    Poses: 4 x 4 homogeneous transforms (or objects with a ``homogeneous`` one, e.g. pinocchio.SE3),
    camera axes OpenCV, metres.

    Returns ``(linear (3,), angular (3,))`` in camera frame a's axes, metres and radians per frame
    interval (docs/design.md §2). For a camera moving with a constant twist xi, ``b = a exp(xi)``
    and this returns xi exactly: the velocity whose motion field :func:`motion_field` computes.
    """
    a = _check_pose(world_T_camera_a, "world_T_camera_a")
    b = _check_pose(world_T_camera_b, "world_T_camera_b")
    a_inv = np.eye(4)
    a_inv[:3, :3] = a[:3, :3].T
    a_inv[:3, 3] = -a[:3, :3].T @ a[:3, 3]
    xi = se3_log(a_inv @ b)
    return xi[:3], xi[3:]


def camera_twists(world_T_camera: np.ndarray) -> np.ndarray:
    """Twists between consecutive poses of a sequence (N, 4, 4): (N - 1, 6), ``[linear, angular]``.

    Row i is :func:`camera_twist` from pose i to pose i + 1, in camera frame i (m, rad per frame).
    """
    poses = np.asarray(world_T_camera, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] < 2:
        raise ValueError(
            "world_T_camera must be a sequence of at least two 4 x 4 poses (N, 4, 4), got "
            f"{poses.shape}"
        )
    poses = check_pose_sequence(poses, "world_T_camera")
    return np.stack([np.concatenate(camera_twist(a, b)) for a, b in itertools.pairwise(poses)])


# --------------------------------------------------------------------------------------------------
# Sequences: accumulation, labels, the flow-discontinuity band


def _check_sequence(
    depths: object, twists: object, frames: Sequence[int] | None
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    z = np.asarray(depths, dtype=np.float64)
    if z.ndim != 3:
        raise ValueError(f"depths must have shape (N, H, W), got shape {z.shape}")
    for i in range(z.shape[0]):
        _check_depth(z[i], f"depths[{i}]")
    xi = np.asarray(twists, dtype=np.float64)
    if xi.shape != (z.shape[0] - 1, 6):
        raise ValueError(
            f"twists must have shape (N - 1, 6) = ({z.shape[0] - 1}, 6) for {z.shape[0]} depth "
            "maps, "
            f"got shape {xi.shape}"
        )
    if not np.isfinite(xi).all():
        raise ValueError("twists must be finite")
    if frames is None:
        chosen = list(range(1, z.shape[0] - 1))
        if not chosen:
            raise ValueError(
                f"the default frames 1 .. N - 2 need at least 3 depth maps, got {z.shape[0]}"
            )
    else:
        chosen = [int(f) for f in frames]
        if not chosen:
            raise ValueError("frames must name at least one frame, got an empty sequence")
        bad = [f for f in chosen if not 0 <= f < z.shape[0]]
        if bad:
            raise ValueError(f"frames must lie in 0 .. {z.shape[0] - 1}, got {bad}")
    return z, xi, chosen


def _velocity_at(twists: np.ndarray, frame: int) -> np.ndarray:
    """Velocity at frame k: the mean of the twists into and out of k (a central difference)."""
    adjacent = [i for i in (frame - 1, frame) if 0 <= i < twists.shape[0]]
    return twists[adjacent].mean(axis=0)


def accumulated_divergence(
    depths: np.ndarray,
    intrinsics: object,
    twists: np.ndarray,
    phis: Sequence[float] | np.ndarray,
    *,
    frames: Sequence[int] | None = None,
    projection: Projection = "perspective",
    max_relative_jump: float = DEFAULT_MAX_RELATIVE_JUMP,
) -> np.ndarray:
    """Ground-truth ``D_phi`` accumulated over a sequence's frames: (len(phis), H, W), 1 / frame.

    depths: (N, H, W) metres; twists: (N - 1, 6) ``[linear, angular]`` from frame i to i + 1
    (:func:`camera_twists`). frames: the frames k to accumulate over. To score the detector pass
    the frames it measures, ``divergence.detector.central_frames(N)`` (``2 .. N - 3`` for its
    5-frame temporal stencil); the default ``1 .. N - 2`` is every frame with a neighbour on each
    side. At frame k the velocity is the mean of the twists into and out of k (just the one twist
    at the ends), which is what a central temporal difference measures on frame k's geometry when
    the motion is steady; the result is the mean over frames of
    ``D_phi(depth_k, velocity_k)``. Why the mean: the detector sums its least-squares moments over
    the frames before solving, so its slope is the moment-weighted mean of the per-frame slopes, and
    the weights (texture energy per frame) are the same from frame to frame of a steady sequence.
    An approach is not quite steady: the texture is magnified from frame to frame and its energy
    falls, so the detector's estimate leans to the earlier frames, where D is smaller (measured on
    an exact approach at D = 0.01 / frame: -0.66 % against this mean; docs/detector.md).
    NaN wherever any used frame has a depth discontinuity.
    """
    z, xi, chosen = _check_sequence(depths, twists, frames)
    k = camera_matrix(intrinsics)
    p = _check_phis(phis)
    _check_projection(projection)
    _check_jump(max_relative_jump)
    total = np.zeros((p.size, *z.shape[1:]))
    for frame in chosen:
        velocity = _velocity_at(xi, frame)
        total += directional_divergence(
            z[frame],
            k,
            velocity[:3],
            velocity[3:],
            p,
            projection=projection,
            max_relative_jump=max_relative_jump,
        )
    return total / len(chosen)


_DEFAULT_LEVELS = HazardLevels()


def ground_truth_labels(
    divergence: np.ndarray,
    *,
    speed_m_per_frame: float,
    levels: HazardLevels = _DEFAULT_LEVELS,
    discontinuities: np.ndarray | None = None,
) -> np.ndarray:
    """Hazard labels (H, W) uint8 from ground-truth ``D_phi`` (n_phi, H, W), by the shared rule.

    Uses :func:`divergence.hazard.label_hazard`. Pixels where D is NaN, or marked in
    ``discontinuities`` (bool (H, W)), are ``NO_INFORMATION``: the truth is undefined there, so a
    scorer must leave them out.
    """
    d = np.asarray(divergence, dtype=np.float64)
    if d.ndim != 3:
        raise ValueError(f"divergence must have shape (n_phi, H, W), got shape {d.shape}")
    informative = np.isfinite(d)
    if discontinuities is not None:
        mask = np.asarray(discontinuities)
        if mask.dtype != bool or mask.shape != d.shape[1:]:
            raise ValueError(
                f"discontinuities must be a bool (H, W) = {d.shape[1:]} mask, got {mask.dtype} "
                f"{mask.shape}"
            )
        informative &= ~mask[None]
    return label_hazard(
        d, speed_m_per_frame=speed_m_per_frame, levels=levels, informative=informative
    )


# A flow jump smaller than this across a depth edge is not a visible motion boundary: it is below
# what a gradient-based detector resolves per frame (its normal-flow noise is of this order).
DEFAULT_MIN_FLOW_JUMP_PX = 0.2  # [px / frame]
# The default half-width covers the edge's own blur in a rendered frame (2 x 2 supersampling, the
# detector's 1 px smoothing). Scoring a windowed estimator needs its window radius as well: the
# experiments pass experiments._harness.boundary_margin_px (window radius plus smoothing).
DEFAULT_BAND_WIDTH_PX = 3  # [px] half-width of the band


def flow_discontinuity_band(
    depths: np.ndarray,
    intrinsics: object,
    twists: np.ndarray,
    *,
    width_px: int = DEFAULT_BAND_WIDTH_PX,
    min_flow_jump_px: float = DEFAULT_MIN_FLOW_JUMP_PX,
    frames: Sequence[int] | None = None,
    max_relative_jump: float = DEFAULT_MAX_RELATIVE_JUMP,
) -> np.ndarray:
    """Band around the motion boundaries (docs/design.md §6, Fig. 4): bool (H, W).

    A motion boundary is a depth edge (as in :func:`depth_discontinuities`) across which the
    perspective flow (px / frame, velocity as in :func:`accumulated_divergence`) differs by more
    than ``min_flow_jump_px`` in magnitude of the vector difference, in any of ``frames`` (default
    ``1 .. N - 2``; pass the detector's ``central_frames(N)`` to score it). The band is every pixel
    within ``width_px`` (Euclidean, px) of a pixel of such an edge, united over the frames.
    """
    z, xi, chosen = _check_sequence(depths, twists, frames)
    k = camera_matrix(intrinsics)
    if isinstance(width_px, bool) or int(width_px) != width_px or width_px < 0:
        raise ValueError(
            f"width_px must be a non-negative whole number of pixels, got {width_px!r}"
        )
    jump_px = float(min_flow_jump_px)
    if not np.isfinite(jump_px) or jump_px < 0:
        raise ValueError(f"min_flow_jump_px must be finite and >= 0, got {min_flow_jump_px!r}")
    jump = _check_jump(max_relative_jump)
    edges = np.zeros(z.shape[1:], dtype=bool)
    for frame in chosen:
        velocity = _velocity_at(xi, frame)
        flow = motion_field(z[frame], k, velocity[:3], velocity[3:])
        depth_u, depth_v = _depth_edges(1.0 / z[frame], jump)
        flow_u = np.hypot(*np.diff(flow, axis=2)) > jump_px
        flow_v = np.hypot(*np.diff(flow, axis=1)) > jump_px
        edges |= _touching_edges(depth_u & flow_u, depth_v & flow_v)
    radius = int(width_px)
    if radius == 0:
        return edges
    offsets = np.arange(-radius, radius + 1)
    disk = offsets[:, None] ** 2 + offsets[None, :] ** 2 <= radius**2
    from scipy import ndimage  # here: importing it costs every run that never gets here 0.2 s

    return ndimage.binary_dilation(edges, structure=disk)
