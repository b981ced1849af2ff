"""Private: the detector's block-grid results back at the pixels, and the flow as a pixel shift.

When the fit runs on a grid of 2 x 2 pixel blocks, :func:`upsample2` interpolates its values back
to the pixels, bilinearly and zero where a block is not kept (what ``cv2.resize`` with
``INTER_LINEAR`` gives, block j's centre at pixel ``2 j + 1 / 2``); :func:`nearest2` gives each
pixel its block's flag. :func:`rounded_shift` rounds a flow (px / frame) to the int32 shift at
which the coarse-to-fine step samples the frames, ``x + m shift``. Each is one Numba pass
(single-threaded, compiled on first use and cached on disk), which tests/test_detector_fast.py
checks against a numpy statement of its definition."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _upsample2_kernel(values, keep, out):
    # values (n, h, w) float64, keep (n, h, w) bool: where(keep, values, 0) interpolated to
    # out (n, H, W), H <= 2 h, W <= 2 w: block j's centre at pixel 2 j + 1 / 2, so pixel 2 i
    # takes blocks i - 1, i with weights 1/4, 3/4 and pixel 2 i + 1 blocks i, i + 1 with 3/4,
    # 1/4; beyond the first and last centre the border block is replicated. Rows first, then
    # columns. Branch-free inner loops (they vectorise).
    n, h, w = values.shape
    height, width = out.shape[1:]
    z = np.empty(w)
    rows = np.empty((h, 2 * w))
    for k in range(n):
        for r in range(h):
            src = values[k, r]
            ok = keep[k, r]
            for q in range(w):
                z[q] = src[q] if ok[q] else 0.0
            dst = rows[r]
            dst[0] = z[0]
            dst[2 * w - 1] = z[w - 1]
            for i in range(1, w):
                dst[2 * i] = z[i - 1] * 0.25 + z[i] * 0.75
            for i in range(w - 1):
                dst[2 * i + 1] = z[i] * 0.75 + z[i + 1] * 0.25
        for big in range(height):
            i = big // 2
            dst = out[k, big]
            if big == 0 or big == 2 * h - 1:
                a = rows[0] if big == 0 else rows[h - 1]
                for x in range(width):
                    dst[x] = a[x]
                continue
            if big % 2 == 0:
                a = rows[i - 1]
                b = rows[i]
                for x in range(width):
                    dst[x] = a[x] * 0.25 + b[x] * 0.75
            else:
                a = rows[i]
                b = rows[i + 1]
                for x in range(width):
                    dst[x] = a[x] * 0.75 + b[x] * 0.25


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nearest2_kernel(mask, out):
    # out[k, p, q] = mask[k, p // 2, q // 2]
    n, height, width = out.shape
    for k in range(n):
        for big in range(height):
            src = mask[k, big // 2]
            dst = out[k, big]
            for q in range(width // 2):
                v = src[q]
                dst[2 * q] = v
                dst[2 * q + 1] = v
            if width % 2:
                dst[width - 1] = src[width // 2]


def nearest2(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    """Block grid ``(n, h, w)`` bool to pixels ``(n, height, width)``: pixel p takes block
    ``p // 2`` (``height <= 2 h``, ``width <= 2 w``)."""
    mask = np.ascontiguousarray(mask, dtype=bool)
    n, h, w = mask.shape
    if not (0 < height <= 2 * h and 0 < width <= 2 * w):
        raise ValueError(
            f"nearest2 needs an output of at most {2 * h} x {2 * w}, got {height} x {width}"
        )
    out = np.empty((n, height, width), dtype=bool)
    _nearest2_kernel(mask, out)
    return out


def upsample2(values: np.ndarray, keep: np.ndarray, height: int, width: int) -> np.ndarray:
    """Block grid ``(n, h, w)`` back to pixels ``(n, height, width)``, zero where not ``keep``.

    ``cv2.resize(np.where(keep, values, 0), (2 w, 2 h), interpolation=cv2.INTER_LINEAR)``
    cropped to ``height x width`` (block j's centre at pixel ``2 j + 1 / 2``), per image, in one
    compiled pass. ``height <= 2 h``, ``width <= 2 w``.
    """
    values = np.ascontiguousarray(values, dtype=np.float64)
    keep = np.ascontiguousarray(keep, dtype=bool)
    n, h, w = values.shape
    if keep.shape != values.shape or not (0 < height <= 2 * h and 0 < width <= 2 * w):
        raise ValueError(
            f"upsample2 needs keep of the values' shape {values.shape} and an output of at most "
            f"{2 * h} x {2 * w}, got keep {keep.shape} and {height} x {width}"
        )
    out = np.empty((n, height, width))
    _upsample2_kernel(values, keep, out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rounded_shift_kernel(flow, shift):
    for i in range(flow.shape[0]):
        shift[i] = np.int32(np.rint(flow[i]))


def rounded_shift(flow: np.ndarray) -> np.ndarray:
    """``np.rint(flow)`` as int32 (the integer shift of the coarse-to-fine step), one pass."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    if not np.abs(flow).max(initial=0.0) < 2**30:
        raise ValueError("flow must be finite and below 2^30 px / frame to be rounded to a shift")
    shift = np.empty(flow.shape, dtype=np.int32)
    _rounded_shift_kernel(flow.reshape(-1), shift.reshape(-1))
    return shift
