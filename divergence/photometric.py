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
robust standard deviations of the first (motion boundaries, occlusions, a wrong coarse flow),
on every other pixel of every other row.
This runs at half resolution (the coarse pass's frames): a gain is smooth, and 16 000 samples
per frame pair estimate g_0 to about ``sigma_t / (128 sqrt(16000))``, 1e-5 at 1 grey level.

What the flow gets wrong enters ``e`` as ``g_m . (w - u)``, and the regression reads the part of it
that correlates with ``S_m [1, X, Y]`` as a gain: with the coarse flow (the half-resolution pass)
the wall of the calibration study zooming at 0.005 / frame under a flicker gave a gain bias of
+4.0e-4 / frame and a vertical ramp of 2e-3 / frame per image width, where none was applied, and the
exact flow +1.2e-4 and 2.2e-4. The rest is the smoothing's commutator: for a flow with gradient A
the smoothed frames obey ``S_t + u . grad S = -sigma^2 A : Hess S`` (the detector's smoothing /
motion commutator), so ``e`` also holds ``-sigma^2 A : H_m`` (``H_m`` the mean Hessian of the two
samples), and ``sum S_m A : H_m`` is not zero (for a zoom, ``A : H = a Laplacian S`` and ``sum S
Laplacian S = -sum |grad S|^2`` up to the border); at half resolution sigma^2 is the Gaussian's plus
cv2.pyrDown's binomial (1 / 4 half-resolution px^2: on bark zooming at 0.015 / frame along the exact
flow, noise-free, the gain read from constant light is 2.8e-4 / frame without the commutator, 6.9e-5
with the Gaussian's sigma^2 alone, 1.4e-5 with both). The detector therefore ends with two
measurements along its fine pass's flow (``flow`` = that flow, ``commutator`` = its gradient, added
back to ``e``): on the wall the bias falls to +1.1e-4 and the ramp to 3.3e-4 (exact flow and the
commutator: +2.8e-5), on brick zooming at 0.005 / frame under a 1 %/frame gain from -1.9e-4 to
-1.4e-5, on bark from +5.0e-5 to +1.3e-5 (measured with the Gaussian's sigma^2 alone in the
commutator).

Normalisation. ``G_k = prod_{j < k} (1 + gamma_j)``, referred to the middle frame (G = 1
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

# [half-resolution px^2] second moment per axis of cv2.pyrDown's 5-tap binomial kernel
# (variance 1 full-resolution px^2) in half-resolution pixels.
PYRDOWN_VARIANCE_HALF_PX2 = 0.25


def estimate_gains(
    half_res: np.ndarray,
    flow_half: np.ndarray,
    sigma_px: float,
    margin: int,
    commutator: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pair affine gain rates ``(N - 1, 3)``: ``gamma_k = g_0 + g_x X + g_y Y`` between frames k
    and k+1 (module docstring), X, Y about the image centre in units of the image width.

    half_res: ``(N, h, w)`` float32 frames (any resolution; the detector passes its half-resolution
    frames). flow_half: ``(2, h, w)`` px / frame at that resolution. margin: px left out at the
    border (and the shifted samples must stay inside it; at least 1). commutator: ``(3, h, w)``
    ``sigma^2 (A_xx, A_xy + A_yx, A_yy)`` of the flow (sigma the smoothing at that resolution, A
    the flow gradient), or None: ``e`` then gets ``+ sigma^2 A : H_m`` (module docstring).
    """
    n = half_res.shape[0]
    if int(margin) < 1:
        raise ValueError(f"margin must be at least 1 px (central differences), got {margin!r}")
    frames = np.arange(n, dtype=np.int64)
    smoothed, gx, gy = _filters.smooth_and_gradients(
        np.ascontiguousarray(half_res, dtype=np.float32), sigma_px, frames
    )
    shift = np.rint(flow_half).astype(np.int64)
    gains = np.zeros((n - 1, 3))
    use = commutator is not None
    if use and np.shape(commutator) != (3, *half_res.shape[1:]):
        raise ValueError(
            f"commutator must have shape (3, {half_res.shape[1]}, {half_res.shape[2]}), got "
            f"{np.shape(commutator)}"
        )
    _gains_kernel(
        smoothed,
        gx,
        gy,
        shift,
        np.ascontiguousarray(flow_half, dtype=np.float64),
        int(margin),
        np.ascontiguousarray(commutator, dtype=np.float64) if use else np.zeros((3, 1, 1)),
        use,
        gains,
    )
    return gains


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve3(a, b):
    # Symmetric 3 x 3 system by cofactors; zeros where singular.
    k00 = a[1, 1] * a[2, 2] - a[1, 2] * a[1, 2]
    k01 = -(a[0, 1] * a[2, 2] - a[1, 2] * a[0, 2])
    k02 = a[0, 1] * a[1, 2] - a[1, 1] * a[0, 2]
    k11 = a[0, 0] * a[2, 2] - a[0, 2] * a[0, 2]
    k12 = -(a[0, 0] * a[1, 2] - a[0, 1] * a[0, 2])
    k22 = a[0, 0] * a[1, 1] - a[0, 1] * a[0, 1]
    det = a[0, 0] * k00 + a[0, 1] * k01 + a[0, 2] * k02
    out = np.zeros(3)
    if not det > 1e-12 * abs(a[0, 0] * a[1, 1] * a[2, 2]) or det == 0.0:
        return out
    out[0] = (k00 * b[0] + k01 * b[1] + k02 * b[2]) / det
    out[1] = (k01 * b[0] + k11 * b[1] + k12 * b[2]) / det
    out[2] = (k02 * b[0] + k12 * b[1] + k22 * b[2]) / det
    return out


@numba.njit(inline="always", error_model="numpy")
def _d5(a, k, y, x, dy, dx):
    # The 5-point central difference of a[k] at (y, x) along (dy, dx).
    return (
        8.0 * (np.float64(a[k, y + dy, x + dx]) - np.float64(a[k, y - dy, x - dx]))
        - (np.float64(a[k, y + 2 * dy, x + 2 * dx]) - np.float64(a[k, y - 2 * dy, x - 2 * dx]))
    ) / 12.0


@numba.njit(inline="always", error_model="numpy")
def _hessian_dot(gx, gy, k, y, x, c0, c1, c2):
    # sigma^2 A : Hess S at (y, x) of frame k, the Hessian by 5-point central differences of the
    # gradients (the detector's fine pass computes it the same way).
    hxx = _d5(gx, k, y, x, 0, 1)
    hyy = _d5(gy, k, y, x, 1, 0)
    hxy = 0.5 * (_d5(gx, k, y, x, 1, 0) + _d5(gy, k, y, x, 0, 1))
    return c0 * hxx + c1 * hxy + c2 * hyy


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _gains_kernel(smoothed, gx, gy, shift, flow, margin, commutator, use_commutator, gains):
    # Per frame pair k: least squares of e = S_{k+1}(x + s) - S_k(x) + g_m . r on S_m [1, X, Y]
    # over every other pixel of every other row whose shifted sample stays margin px inside;
    # then again without the samples whose residual about that fit exceeds 3 robust standard
    # deviations (1.4826 times the median absolute residual).
    n, h, w = smoothed.shape
    size = ((h - 2 * margin + 1) // 2 + 1) * ((w - 2 * margin + 1) // 2 + 1)
    e = np.empty(size)
    d = np.empty((size, 3))
    resid = np.empty(size)
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for k in range(n - 1):
        count = 0
        for y in range(margin, h - margin, 2):
            cy = (y - (h - 1) / 2.0) / w
            for x in range(margin, w - margin, 2):
                sx = shift[0, y, x]
                sy = shift[1, y, x]
                xs = x + sx
                ys = y + sy
                if not (margin <= xs < w - margin and margin <= ys < h - margin):
                    continue
                cx = (x - (w - 1) / 2.0) / w
                s0 = np.float64(smoothed[k, y, x])
                s1 = np.float64(smoothed[k + 1, ys, xs])
                gmx = 0.5 * (np.float64(gx[k, y, x]) + np.float64(gx[k + 1, ys, xs]))
                gmy = 0.5 * (np.float64(gy[k, y, x]) + np.float64(gy[k + 1, ys, xs]))
                e[count] = s1 - s0 + gmx * (flow[0, y, x] - sx) + gmy * (flow[1, y, x] - sy)
                if use_commutator:
                    c0 = commutator[0, y, x]
                    c1 = commutator[1, y, x]
                    c2 = commutator[2, y, x]
                    e[count] += 0.5 * (
                        _hessian_dot(gx, gy, k, y, x, c0, c1, c2)
                        + _hessian_dot(gx, gy, k + 1, ys, xs, c0, c1, c2)
                    )
                sm = 0.5 * (s0 + s1)
                d[count, 0] = sm
                d[count, 1] = sm * cx
                d[count, 2] = sm * cy
                count += 1
        coef = np.zeros(3)
        if count >= 100:
            limit = np.inf
            for rep in range(2):
                a[:] = 0.0
                b[:] = 0.0
                used = 0
                for i in range(count):
                    if rep == 1 and abs(resid[i]) > limit:
                        continue
                    for p in range(3):
                        b[p] += d[i, p] * e[i]
                        for q in range(p, 3):
                            a[p, q] += d[i, p] * d[i, q]
                    used += 1
                if used < 100:
                    break
                a[1, 0] = a[0, 1]
                a[2, 0] = a[0, 2]
                a[2, 1] = a[1, 2]
                coef = _solve3(a, b)
                for i in range(count):
                    resid[i] = e[i] - (coef[0] * d[i, 0] + coef[1] * d[i, 1] + coef[2] * d[i, 2])
                limit = 3.0 * 1.4826 * np.median(np.abs(resid[:count]))
        gains[k, 0] = coef[0]
        gains[k, 1] = coef[1]
        gains[k, 2] = coef[2]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _divide_kernel(frames, gains, mid, out):
    # out[k] = frames[k] / G_k, G_{k+1} = G_k (1 + gamma_k), G_mid = 1, gamma_k affine in
    # (X, Y); returns max 1 / G. One pass per pixel over the frames (products, no logarithms).
    n, height, width = frames.shape
    worst = 1.0
    g = np.empty(n)
    for y in range(height):
        cy = (y - (height - 1) / 2.0) / width
        for x in range(width):
            cx = (x - (width - 1) / 2.0) / width
            g[0] = 1.0
            for k in range(n - 1):
                gamma = gains[k, 0] + gains[k, 1] * cx + gains[k, 2] * cy
                g[k + 1] = g[k] * max(1.0 + gamma, 0.5)
            ref = g[mid]
            for k in range(n):
                inv = ref / g[k]
                worst = max(worst, inv)
                out[k, y, x] = np.float32(frames[k, y, x] * inv)
    return worst


def gain_fields(gains: np.ndarray, height: int, width: int) -> np.ndarray:
    """``G_k(x)`` ``(N, H, W)`` float32 from the per-pair rates, 1 at the middle frame.

    The middle frame is ``(N - 1) // 2`` (module docstring); the grid is ``H x W`` (X, Y as in
    :func:`estimate_gains`).
    """
    n = gains.shape[0] + 1
    inverse = np.empty((n, height, width), dtype=np.float32)
    _divide_kernel(np.ones((n, height, width), np.float32), gains, (n - 1) // 2, inverse)
    return (1.0 / inverse).astype(np.float32)


def normalise(
    frames: np.ndarray,
    half_res: np.ndarray,
    flow: np.ndarray,
    sigma_px: float,
    margin: int,
    commutator: np.ndarray | None = None,
    pixel_blur_px2: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Frames divided by their measured gain (module docstring).

    frames: ``(N, H, W)`` float32; half_res: the frames reduced once by ``cv2.pyrDown``; flow:
    ``(2, H, W)`` px / frame at full resolution (the coarse flow, or the fine pass's flow).
    commutator: None, or ``(3, H, W)`` ``(A_xx, A_xy + A_yx, A_yy)`` of that flow (its gradient,
    dimensionless, so the same at any resolution): the regression then takes the smoothing's
    commutator ``sigma^2 A : Hess S`` out of ``e`` (module docstring). pixel_blur_px2: the
    blur the full-resolution frames come with (px^2 per axis, the camera pixel's), part of that
    sigma^2. Returns the normalised
    frames ``(N, H, W)`` float32, the per-pair gain rates ``(N - 1, 3)`` and ``max 1 / G`` (the
    factor a given noise std must be scaled by).
    """
    _, height, width = frames.shape
    _, h, w = half_res.shape
    flow_half = np.stack(
        [cv2.resize(f.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) for f in flow]
    )
    flow_half[0] *= w / width
    flow_half[1] *= h / height
    terms = None
    if commutator is not None:
        # The half-resolution samples are blurred three times: by the camera's pixel, by
        # cv2.pyrDown's binomial [1 4 6 4 1] / 16 (variance 1 px^2 at full resolution, 1 / 4 at
        # half) and by the Gaussian; the commutator's sigma^2 is their second moment together.
        s2 = float(sigma_px) ** 2 + PYRDOWN_VARIANCE_HALF_PX2 + float(pixel_blur_px2) / 4.0
        terms = np.stack(
            [
                cv2.resize(np.asarray(c, np.float32), (w, h), interpolation=cv2.INTER_AREA) * s2
                for c in commutator
            ]
        )
    gains = estimate_gains(half_res, flow_half, sigma_px, margin, terms)
    out = np.empty_like(frames, dtype=np.float32)
    worst = _divide_kernel(
        np.ascontiguousarray(frames, dtype=np.float32), gains, (frames.shape[0] - 1) // 2, out
    )
    return out, gains, float(worst)
