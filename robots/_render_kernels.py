"""Compiled per-pixel passes of the renderer (numba), each equal bit for bit to its numpy form.

- :func:`block_mean_rgb_grey`: the s x s block means of the RGB samples and their rounding to
  uint8 in one pass over the supersampled image (was four numpy passes), then their grey level.
- :func:`slab_hits`: the slab test of every pixel ray against every scene box, nearest hit kept.

The numpy forms they replace are kept in tests/test_render_kernels.py as the oracle: the same
float32 block sums (exact for uint8 values), the same division, the grey level by the same
numpy matrix product (its rounding depends on the BLAS kernel, so it is not re-implemented), the
same IEEE operations and NaN rules of the slab method (``np.minimum``/``np.maximum`` propagate
NaN; a NaN entry never hits).
"""

from __future__ import annotations

import numba
import numpy as np

GREY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float64)  # [-] luma of R, G, B


@numba.njit(cache=True, nogil=True)
def _block_mean_kernel(rgba, s, mean_out, rgb_out):  # pragma: no cover - compiled
    h, w = rgb_out.shape[0], rgb_out.shape[1]
    scale = np.float32(s * s)
    for i in range(h):
        for j in range(w):
            for c in range(3):
                total = np.float32(0.0)
                for a in range(s):
                    for b in range(s):
                        total += np.float32(rgba[i * s + a, j * s + b, c])
                mean = np.float64(total / scale)
                mean_out[i, j, c] = mean
                rgb_out[i, j, c] = np.uint8(np.rint(mean))


def block_mean_rgb_grey(rgba_fine: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """(H*s, W*s, 4) uint8 -> rgb (H, W, 3) uint8 and grey (H, W) float32 of the block means.

    rgb is the block mean rounded half to even; grey is ``0.299 R + 0.587 G + 0.114 B`` of the
    unrounded block mean, formed in float64 (by numpy's matrix product, whose rounding the
    results have always had) and stored as float32.
    """
    rgba_fine = np.ascontiguousarray(rgba_fine, dtype=np.uint8)
    if rgba_fine.ndim != 3 or rgba_fine.shape[2] < 3:
        raise ValueError(f"rgba_fine must be (H, W, 3 or 4) uint8, got shape {rgba_fine.shape}")
    h, w = rgba_fine.shape[0] // s, rgba_fine.shape[1] // s
    mean = np.empty((h, w, 3), np.float64)
    rgb = np.empty((h, w, 3), np.uint8)
    _block_mean_kernel(rgba_fine, int(s), mean, rgb)
    grey = (mean @ GREY_WEIGHTS).astype(np.float32)
    return rgb, grey


@numba.njit(inline="always")
def _nan_min(a, b):  # pragma: no cover - compiled
    if a != a or b != b:
        return np.nan
    return a if a < b else b


@numba.njit(inline="always")
def _nan_max(a, b):  # pragma: no cover - compiled
    if a != a or b != b:
        return np.nan
    return a if a > b else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _slab_kernel(
    origins, directions, half_extents, labels_of_box, near, depth, labels
):  # pragma: no cover
    n_boxes = origins.shape[0]
    n = depth.shape[0]
    for k in range(n_boxes):
        for r in range(n):
            t_enter = -np.inf
            t_exit = np.inf
            for axis in range(3):
                inverse = 1.0 / directions[k, axis, r]
                t1 = (-half_extents[k, axis] - origins[k, axis]) * inverse
                t2 = (half_extents[k, axis] - origins[k, axis]) * inverse
                low = _nan_min(t1, t2)
                high = _nan_max(t1, t2)
                t_enter = low if axis == 0 else _nan_max(t_enter, low)
                t_exit = high if axis == 0 else _nan_min(t_exit, high)
            if t_enter <= t_exit and t_enter >= near and t_enter < depth[r]:
                depth[r] = t_enter
                labels[r] = labels_of_box[k]


def slab_hits(
    origins: np.ndarray,
    directions: np.ndarray,
    half_extents: np.ndarray,
    labels_of_box: np.ndarray,
    near_m: float,
    far_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest slab-method hit of N rays against B boxes, each ray in each box's frame.

    origins (B, 3), directions (B, 3, N), half_extents (B, 3) float64, labels_of_box (B,) int32.
    Returns depth (N,) float64 (``far_m`` where nothing is hit at or beyond ``near_m``) and
    labels (N,) int32 (-1 there). Boxes are tried in order; a later box wins only if nearer.
    """
    n = directions.shape[2]
    depth = np.full(n, float(far_m))
    labels = np.full(n, -1, dtype=np.int32)
    _slab_kernel(
        np.ascontiguousarray(origins, dtype=np.float64),
        np.ascontiguousarray(directions, dtype=np.float64),
        np.ascontiguousarray(half_extents, dtype=np.float64),
        np.ascontiguousarray(labels_of_box, dtype=np.int32),
        float(near_m),
        depth,
        labels,
    )
    return depth, labels
