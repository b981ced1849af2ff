"""Exact synthetic sequences (tests and the benchmark fallback): a seeded texture under homographies.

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
    """K with square pixels and the principal point at the image centre (pixel-centre convention)."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def texture(seed: int, shape: tuple[int, int], *, sigma_px: float = 1.5, contrast: float = 40.0):
    """Gaussian-filtered white noise at SUPERSAMPLE x ``shape`` (sigma in output pixels), mean 128."""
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
    """Frames ``(N, H, W)`` float32: frame k at pixel x shows texture point ``H_k^-1 x + offset``."""
    s = SUPERSAMPLE
    to_fine = np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    shift = np.array([[1.0, 0.0, -offset_px[0]], [0.0, 1.0, -offset_px[1]], [0.0, 0.0, 1.0]])
    frames = []
    for h_k in homographies:
        h_fine = to_fine @ h_k @ shift @ np.linalg.inv(to_fine)
        big = cv2.warpPerspective(tex, h_fine, (width * s, height * s), flags=cv2.INTER_LINEAR)
        frames.append(cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA))
    return np.stack(frames)


def approach_homographies(k_matrix, n_frames, speed_m_per_frame, depth_m):
    """Approach along the optical axis to a fronto-parallel plane: scaling about the principal
    point by ``Z0 / (Z0 - k v)``; exact divergence ``v / (Z0 - k v)`` in every direction."""
    cx, cy = k_matrix[0, 2], k_matrix[1, 2]
    out = []
    for k in range(n_frames):
        s = depth_m / (depth_m - k * speed_m_per_frame)
        out.append(np.array([[s, 0.0, cx * (1 - s)], [0.0, s, cy * (1 - s)], [0.0, 0.0, 1.0]]))
    return out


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
