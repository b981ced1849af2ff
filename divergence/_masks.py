"""Private: the detector's per-pixel masks and its information test.

:func:`sampling_region` marks where a sample may be taken (the pixel and its shifted samples all
at least ``margin`` px inside the frame); :func:`block_counts` counts those pixels in each
``pool x pool`` block; :func:`faster_than` marks where the flow is longer than the detector's
limit; :func:`finish` applies the information test (D and its stderr set to NaN where there are
too few data, and which pixels are informative); :func:`all_finite` tells whether an input holds
only finite values. Each is one Numba pass (single-threaded, compiled on first use and cached on
disk), which tests/test_detector_fast.py checks against a numpy statement of its definition."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _region_kernel(shift, margin, half, region):
    # The samples x + m shift, m = -half .. half, lie on a segment: inside the (convex) margin
    # rectangle when its two ends (and the pixel, m = 0) are.
    height, width = region.shape
    x_hi = width - margin
    y_hi = height - margin
    for y in range(height):
        sx = shift[0, y]
        sy = shift[1, y]
        dst = region[y]
        row_ok = (margin <= y) & (y < y_hi)
        for x in range(width):
            xa = x + half * sx[x]
            xb = x - half * sx[x]
            ya = y + half * sy[x]
            yb = y - half * sy[x]
            inside = (
                row_ok
                & (margin <= x)
                & (x < x_hi)
                & (margin <= xa)
                & (xa < x_hi)
                & (margin <= xb)
                & (xb < x_hi)
                & (margin <= ya)
                & (ya < y_hi)
                & (margin <= yb)
                & (yb < y_hi)
            )
            dst[x] = np.uint8(1) if inside else np.uint8(0)


def sampling_region(shift: np.ndarray, margin: int, half: int) -> np.ndarray:
    """``(H, W)`` uint8: 1 where a sample may be taken, the pixel and its shifted samples
    ``x + m shift`` (m = -half .. half, ``shift`` ``(2, H, W)`` integer px) all at least
    ``margin`` px inside the frame."""
    shift = np.ascontiguousarray(shift, dtype=np.int32)
    region = np.empty(shift.shape[1:], dtype=np.uint8)
    _region_kernel(shift, int(margin), int(half), region)
    return region


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _block_counts_kernel(region, pool, out):
    height, width = region.shape
    for y in range(height):
        dst = out[y // pool]
        src = region[y]
        for x in range(width):
            dst[x // pool] += src[x]


def block_counts(region: np.ndarray, pool: int) -> np.ndarray:
    """``(ceil(H / pool), ceil(W / pool))`` float64: the nonzero pixels of the ``(H, W)`` uint8
    0/1 ``region`` in each ``pool x pool`` block (partial blocks at the far edges)."""
    region = np.ascontiguousarray(region, dtype=np.uint8)
    height, width = region.shape
    out = np.zeros((-(-height // pool), -(-width // pool)))
    _block_counts_kernel(region, int(pool), out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _faster_than_kernel(u, v, limit, out):
    for i in range(u.shape[0]):
        out[i] = np.hypot(np.float64(u[i]), np.float64(v[i])) > limit


def faster_than(flow: np.ndarray, limit_px: float) -> np.ndarray:
    """``(H, W)`` bool: where the flow ``(2, H, W)`` (px / frame) is longer than ``limit_px``."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    out = np.empty(flow.shape[1:], dtype=bool)
    _faster_than_kernel(flow[0].reshape(-1), flow[1].reshape(-1), float(limit_px), out.reshape(-1))
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _finish_kernel(d, se, enough, too_fast, z, d_caution, out_d, out_se, informative):
    # Planes (n_phi, P) and too_fast (P,): branch-free loops over the pixels (they vectorise).
    n_phi, size = d.shape
    nan = np.nan
    for j in range(n_phi):
        dj = d[j]
        sj = se[j]
        ej = enough[j]
        inf_j = informative[j]
        od = out_d[j]
        os = out_se[j]
        for p in range(size):
            v = dj[p]
            s = sj[p]
            size_v = abs(v)
            decided = (size_v >= z * s) | (size_v + z * s < d_caution)
            inf_j[p] = ej[p] & decided & ~too_fast[p]
        for p in range(size):
            od[p] = dj[p] if ej[p] else nan
        for p in range(size):
            os[p] = sj[p] if ej[p] else nan


def finish(
    d: np.ndarray,
    se: np.ndarray,
    enough: np.ndarray,
    too_fast: np.ndarray,
    significance: float,
    d_caution: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The detector's information test (module docstring of divergence.detector).

    ``d``, ``se``, ``enough`` ``(n_phi, H, W)``, ``too_fast`` ``(H, W)``. Returns D and its
    stderr, NaN where not ``enough``, and ``informative = enough & ~too_fast & (|D| >= z se |
    |D| + z se < D_caution)``.
    """
    d = np.ascontiguousarray(d, dtype=np.float64)
    se = np.ascontiguousarray(se, dtype=np.float64)
    n_phi = d.shape[0]
    out_d = np.empty_like(d)
    out_se = np.empty_like(se)
    informative = np.empty(d.shape, dtype=bool)
    _finish_kernel(
        d.reshape(n_phi, -1),
        se.reshape(n_phi, -1),
        np.ascontiguousarray(enough, dtype=bool).reshape(n_phi, -1),
        np.ascontiguousarray(too_fast, dtype=bool).reshape(-1),
        float(significance),
        float(d_caution),
        out_d.reshape(n_phi, -1),
        out_se.reshape(n_phi, -1),
        informative.reshape(n_phi, -1),
    )
    return out_d, out_se, informative


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})
def _all_finite_kernel(flat):
    # x * 0 is 0 for finite x and NaN for NaN or +-inf, and NaN survives the sum. The sum is
    # allowed to reassociate (no other fast-math flag: NaN is not assumed away), so it vectorises:
    # 4 times faster than a loop testing isfinite, 2 times faster than min() and max().
    zero = flat.dtype.type(0)
    acc = zero
    for i in range(flat.shape[0]):
        acc += flat[i] * zero
    return acc == zero


def all_finite(array: np.ndarray) -> bool:
    """True when every value of a float32 or float64 array is finite (one pass, no temporaries)."""
    return bool(_all_finite_kernel(np.ascontiguousarray(array).reshape(-1)))
