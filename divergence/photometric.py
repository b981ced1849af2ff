r"""Photometric normalisation: brightness that changes over the sequence (exposure, flicker, light).

Brightness constancy is the detector's premise. A camera that changes its exposure, a light that
flickers, or an illumination that drifts across the scene multiplies the brightness by a gain
``G_k(x)`` that changes from frame to frame; the temporal derivative then carries ``S d(ln G)/dk``,
about 1.3 grey levels per frame for a 1 %/frame gain at mid-grey, far above the noise's 0.28 at
1 grey level, and the same at every frame: it does not average. This module measures the gain and
divides it out before the detector's fine pass.

Model. Between frames k and k+1 the gain changes by a factor ``rho_k(x) = 1 + gamma_k(x)`` that is
smooth in space, taken affine over the image: ``gamma_k(x) = g_0 + g_x X + g_y Y`` (X, Y the pixel
coordinates about the image centre over the image width), which holds a global gain, a flicker
(any sequence of per-frame gains) and a slowly changing illumination ramp. With the local flow
w (the detector's coarse flow), s = round(w) and r = w - s, the smoothed frames obey

``S_{k+1}(x + s) - S_k(x) = -g_m . r + gamma_k(x) S_m + O(r^3, gamma r)``,

with ``g_m`` and ``S_m`` the means of the gradients and brightnesses of the two samples (the
trapezoid rule for the sub-pixel residual: its error is third order in r and has zero mean over a
texture; the texture seen at x + s in frame k+1 is the one at x - r in frame k). So
``e = S_{k+1}(x + s) - S_k(x) + g_m . r`` is regressed on ``S_m [1, X, Y]`` over the
image, by least squares, twice: the second time without the pixels whose residual exceeds 3
robust standard deviations of the first (motion boundaries, occlusions, a wrong coarse flow).
This runs at half resolution (the coarse pass's frames): a gain is smooth, and 16 000 samples
per frame pair estimate g_0 to about ``sigma_t / (128 sqrt(16000))``, 1e-5 at 1 grey level.

Normalisation. ``ln G_k = sum_{j < k} ln(1 + gamma_j)``, referred to the middle frame (G = 1
there), and every frame is divided by ``G_k(x)``. The noise of frame k becomes ``sigma_n / G_k``:
a given noise std is therefore scaled by ``max 1 / G`` (the error model's floor stays an upper
bound), an estimated one is measured on the normalised frames. Where the brightness does not
change, the estimated gains are of the order of their errors (1e-5 per frame) and the
normalisation changes the frames by far less than the noise.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from divergence import _filters

__all__ = ["estimate_gains", "normalise"]


def estimate_gains(
    half_res: np.ndarray, flow_half: np.ndarray, sigma_px: float, margin: int
) -> np.ndarray:
    """Per-pair affine gain rates ``(N - 1, 3)``: ``gamma_k = g_0 + g_x X + g_y Y`` between frames k
    and k+1 (module docstring), X, Y about the image centre in units of the image width.

    half_res: ``(N, h, w)`` float32 frames (any resolution; the detector passes its half-resolution
    frames). flow_half: ``(2, h, w)`` px / frame at that resolution. margin: px left out at the
    border (and the shifted samples must stay inside it).
    """
    n, h, w = half_res.shape
    frames = np.arange(n, dtype=np.int64)
    smoothed, gx, gy = _filters.smooth_and_gradients(
        np.ascontiguousarray(half_res, dtype=np.float32), sigma_px, frames
    )
    shift = np.rint(flow_half).astype(np.int64)
    rx = (flow_half[0] - shift[0]).astype(np.float64)
    ry = (flow_half[1] - shift[1]).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    xs = xx + shift[0]
    ys = yy + shift[1]
    inside = (
        (xx >= margin)
        & (xx < w - margin)
        & (yy >= margin)
        & (yy < h - margin)
        & (xs >= margin)
        & (xs < w - margin)
        & (ys >= margin)
        & (ys < h - margin)
    )
    inside[1::2] = False  # every other row and column: 4 times fewer samples, plenty
    inside[:, 1::2] = False
    xi, yi = xx[inside], yy[inside]
    xsi, ysi = xs[inside], ys[inside]
    rxi, ryi = rx[inside], ry[inside]
    cx = (xi - (w - 1) / 2.0) / w
    cy = (yi - (h - 1) / 2.0) / w
    gains = np.zeros((n - 1, 3))
    if xi.size < 100:
        return gains
    for k in range(n - 1):
        a = smoothed[k][yi, xi].astype(np.float64)
        b = smoothed[k + 1][ysi, xsi].astype(np.float64)
        gmx = 0.5 * (gx[k][yi, xi] + gx[k + 1][ysi, xsi])
        gmy = 0.5 * (gy[k][yi, xi] + gy[k + 1][ysi, xsi])
        e = b - a + (gmx * rxi + gmy * ryi)
        sm = 0.5 * (a + b)
        design = np.stack([sm, sm * cx, sm * cy], axis=1)
        keep = np.ones(e.size, dtype=bool)
        coef = np.zeros(3)
        for _ in range(2):
            d_kept = design[keep]
            coef = np.linalg.solve(d_kept.T @ d_kept, d_kept.T @ e[keep])
            resid = e - design @ coef
            spread = 1.4826 * np.median(np.abs(resid[keep]))
            keep = np.abs(resid) <= 3.0 * max(spread, 1e-12)
            if keep.sum() < 100:
                break
        gains[k] = coef
    return gains


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _divide_kernel(frames, gains, mid, out):
    # out[k] = frames[k] / G_k, ln G_k = sum_{j < k} ln(1 + gamma_j) - (the same at mid), gamma_j
    # affine in (X, Y); returns max 1 / G. One pass per pixel over the frames.
    n, height, width = frames.shape
    worst = 1.0
    logs = np.empty(n)
    for y in range(height):
        cy = (y - (height - 1) / 2.0) / width
        for x in range(width):
            cx = (x - (width - 1) / 2.0) / width
            logs[0] = 0.0
            for k in range(n - 1):
                gamma = gains[k, 0] + gains[k, 1] * cx + gains[k, 2] * cy
                logs[k + 1] = logs[k] + np.log1p(max(gamma, -0.5))
            ref = logs[mid]
            for k in range(n):
                inv = np.exp(ref - logs[k])
                worst = max(worst, inv)
                out[k, y, x] = np.float32(frames[k, y, x] * inv)
    return worst


def gain_fields(gains: np.ndarray, height: int, width: int) -> np.ndarray:
    """``G_k(x)`` ``(N, H, W)`` float32 from the per-pair rates, 1 at the middle frame
    ``(N - 1) // 2`` (module docstring), on an ``H x W`` grid (X, Y as in :func:`estimate_gains`)."""
    n = gains.shape[0] + 1
    inverse = np.empty((n, height, width), dtype=np.float32)
    _divide_kernel(np.ones((n, height, width), np.float32), gains, (n - 1) // 2, inverse)
    return (1.0 / inverse).astype(np.float32)


def normalise(
    frames: np.ndarray, half_res: np.ndarray, flow: np.ndarray, sigma_px: float, margin: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """Frames divided by their measured gain (module docstring).

    frames: ``(N, H, W)`` float32; half_res: the frames reduced once by ``cv2.pyrDown``; flow:
    ``(2, H, W)`` px / frame at full resolution (the coarse flow). Returns the normalised frames
    ``(N, H, W)`` float32, the per-pair gain rates ``(N - 1, 3)`` and ``max 1 / G`` (the factor a
    given noise std must be scaled by).
    """
    _, height, width = frames.shape
    _, h, w = half_res.shape
    flow_half = np.stack(
        [cv2.resize(f.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) for f in flow]
    )
    flow_half[0] *= w / width
    flow_half[1] *= h / height
    gains = estimate_gains(half_res, flow_half, sigma_px, margin)
    out = np.empty_like(frames, dtype=np.float32)
    worst = _divide_kernel(
        np.ascontiguousarray(frames, dtype=np.float32), gains, (frames.shape[0] - 1) // 2, out
    )
    return out, gains, float(worst)
