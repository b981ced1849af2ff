"""Exact synthetic sequences (tests, the benchmark fallback): a seeded texture under homographies.

Planar scenes give exact homographies: frame k is the texture under H_k (texture pixel -> frame
pixel). Rendering is supersampled: the texture is made at ``SUPERSAMPLE`` times the resolution,
warped there (bilinear, far below its band limit) and area-averaged down, so interpolation error is
negligible against the motions tested.
"""

from __future__ import annotations

import cv2
import numpy as np

SUPERSAMPLE = 4


def camera_matrix(width: int, height: int, hfov_deg: float = 30.0) -> np.ndarray:
    """K with square pixels, the principal point at the image centre (pixel-centre convention)."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def texture(seed: int, shape: tuple[int, int], *, sigma_px: float = 1.5, contrast: float = 40.0):
    """Gaussian-filtered white noise at SUPERSAMPLE x ``shape`` (sigma in output px), mean 128."""
    rng = np.random.default_rng(seed)
    big = rng.standard_normal((shape[0] * SUPERSAMPLE, shape[1] * SUPERSAMPLE)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), sigma_px * SUPERSAMPLE)
    return (big / big.std() * contrast + 128.0).astype(np.float32)


def octave_texture(seed: int, shape: tuple[int, int], *, contrast: float = 40.0):
    """A second family: a sum of octaves (sigma 1.2, 2.4, 4.8 px) with equal contrast per octave."""
    rng = np.random.default_rng(seed)
    total = np.zeros((shape[0] * SUPERSAMPLE, shape[1] * SUPERSAMPLE), dtype=np.float32)
    for sigma in (1.2, 2.4, 4.8):
        layer = rng.standard_normal(total.shape).astype(np.float32)
        layer = cv2.GaussianBlur(layer, (0, 0), sigma * SUPERSAMPLE)
        total += layer / layer.std()
    return (total / total.std() * contrast + 128.0).astype(np.float32)


def render(homographies, tex: np.ndarray, width: int, height: int, offset_px: tuple[float, float]):
    """Frames ``(N, H, W)`` float32; frame k at pixel x shows the point ``H_k^-1 x + offset``."""
    s = SUPERSAMPLE
    to_fine = np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    shift = np.array([[1.0, 0.0, -offset_px[0]], [0.0, 1.0, -offset_px[1]], [0.0, 0.0, 1.0]])
    frames = []
    for h_k in homographies:
        h_fine = to_fine @ h_k @ shift @ np.linalg.inv(to_fine)
        big = cv2.warpPerspective(tex, h_fine, (width * s, height * s), flags=cv2.INTER_LINEAR)
        frames.append(cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA))
    return np.stack(frames)


def scaling_homography(k_matrix, scale):
    """Scaling by ``scale`` about the principal point (texture pixel -> frame pixel)."""
    cx, cy = k_matrix[0, 2], k_matrix[1, 2]
    s = float(scale)
    return np.array([[s, 0.0, cx * (1 - s)], [0.0, s, cy * (1 - s)], [0.0, 0.0, 1.0]])


def approach_homographies(k_matrix, n_frames, speed_m_per_frame, depth_m):
    """Approach along the optical axis to a fronto-parallel plane: scaling about the principal
    point by ``Z0 / (Z0 - k v)``; exact divergence ``v / (Z0 - k v)`` in every direction."""
    return [
        scaling_homography(k_matrix, depth_m / (depth_m - k * speed_m_per_frame))
        for k in range(n_frames)
    ]


def rotation_homographies(k_matrix, n_frames, axis, rad_per_frame):
    """Pure rotation about ``axis`` (camera frame): H = K R K^-1, exact for any scene."""
    k_inv = np.linalg.inv(k_matrix)
    out = []
    for k in range(n_frames):
        r, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * rad_per_frame * k)
        out.append(k_matrix @ r @ k_inv)
    return out


def translation_homographies(n_frames, px_per_frame):
    """Image translation (parallel motion past a fronto-parallel plane): D = 0 exactly."""
    dx, dy = px_per_frame
    return [
        np.array([[1.0, 0.0, dx * k], [0.0, 1.0, dy * k], [0.0, 0.0, 1.0]]) for k in range(n_frames)
    ]


def two_plane_approach(
    *,
    width: int = 320,
    height: int = 210,
    n_frames: int = 24,
    speed_m_per_frame: float = 0.003,
    obstacle_depth_m: float = 0.35,
    background_depth_m: float = 1.5,
    obstacle_half_size_m: tuple[float, float] = (0.06, 0.05),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Fig. 2 without a renderer: a fronto-parallel textured obstacle (a rectangle) in front of a
    fronto-parallel textured background, approached along the optical axis.

    Each layer is an exact homography of its texture (a scaling about the principal point); the
    obstacle's outline is drawn supersampled (anti-aliased). Returns ``frames (N, H, W)`` float32,
    ``depth_m (N, H, W)`` (Z of the visible layer at each pixel centre), ``obstacle (N, H, W)``
    bool (pixel centre on the obstacle) and ``K``.
    """
    k_matrix = camera_matrix(width, height)
    f, cx, cy = k_matrix[0, 0], k_matrix[0, 2], k_matrix[1, 2]
    margin = 100
    obstacle_tex = texture(seed, (height + 2 * margin, width + 2 * margin))
    background_tex = octave_texture(seed + 1, (height + 2 * margin, width + 2 * margin))
    offset = (float(margin), float(margin))
    obstacle = render(
        approach_homographies(k_matrix, n_frames, speed_m_per_frame, obstacle_depth_m),
        obstacle_tex,
        width,
        height,
        offset,
    )
    background = render(
        approach_homographies(k_matrix, n_frames, speed_m_per_frame, background_depth_m),
        background_tex,
        width,
        height,
        offset,
    )
    s = SUPERSAMPLE
    fine_y, fine_x = np.mgrid[0 : height * s, 0 : width * s].astype(np.float64)
    fine_x = (fine_x - (s - 1) / 2.0) / s - cx
    fine_y = (fine_y - (s - 1) / 2.0) / s - cy
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    x, y = x - cx, y - cy
    frames, depth, on_obstacle = [], [], []
    hx, hy = obstacle_half_size_m
    for k in range(n_frames):
        z_o = obstacle_depth_m - k * speed_m_per_frame
        z_b = background_depth_m - k * speed_m_per_frame
        inside_fine = (np.abs(fine_x) * z_o / f <= hx) & (np.abs(fine_y) * z_o / f <= hy)
        alpha = cv2.resize(
            inside_fine.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA
        )
        frames.append(alpha * obstacle[k] + (1.0 - alpha) * background[k])
        inside = (np.abs(x) * z_o / f <= hx) & (np.abs(y) * z_o / f <= hy)
        on_obstacle.append(inside)
        depth.append(np.where(inside, z_o, z_b))
    return {
        "frames": np.stack(frames).astype(np.float32),
        "depth_m": np.stack(depth),
        "obstacle": np.stack(on_obstacle),
        "K": k_matrix,
    }
