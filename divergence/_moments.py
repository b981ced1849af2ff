"""Private helpers of the detector: filter kernels, noise gains, windowed weighted least squares.

Nothing here is public. Arrays are float32 while frames are processed and float64 once moment
images are filtered (the windowed sums of ``w x^2`` cancel badly in float32).
"""

from __future__ import annotations

import cv2
import numpy as np


def gaussian_kernel(sigma_px: float) -> np.ndarray:
    """The 1-D normalised Gaussian that :func:`smooth` applies (radius ceil(3 sigma))."""
    radius = max(1, int(np.ceil(3.0 * sigma_px)))
    i = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (i / sigma_px) ** 2)
    return g / g.sum()


def gaussian_derivative_kernel(sigma_px: float) -> np.ndarray:
    """1-D derivative-of-Gaussian kernel for correlation, scaled so a unit ramp gives 1 (1 / px).

    Sampled ``-g'`` is used instead of a finite difference after smoothing: its frequency response
    is ``i k exp(-k^2 sigma^2 / 2)``, the smoothing's response times the exact derivative, so the
    spatial gradient has the same attenuation as the temporal difference of the smoothed frames.
    (Scharr after the Gaussian attenuates a wavenumber k by a further ``sin(k) / k``, which made the
    flow ``-S_t / g`` about 5 % too large at full resolution and 19 % at half resolution.)
    """
    radius = max(1, int(np.ceil(3.0 * sigma_px)))
    i = np.arange(-radius, radius + 1, dtype=np.float64)
    g = gaussian_kernel(sigma_px)
    k = i * g
    return k / (k * i).sum()


def smooth(frame: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian smoothing of one float32 frame (border: reflect)."""
    g = gaussian_kernel(sigma_px).astype(np.float32)
    return cv2.sepFilter2D(frame, cv2.CV_32F, g, g, borderType=cv2.BORDER_REFLECT_101)


def gradients(frame: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(dS/dx, dS/dy) in grey / px of the raw float32 frame smoothed at ``sigma_px``."""
    g = gaussian_kernel(sigma_px).astype(np.float32)
    d = gaussian_derivative_kernel(sigma_px).astype(np.float32)
    gx = cv2.sepFilter2D(frame, cv2.CV_32F, d, g, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.sepFilter2D(frame, cv2.CV_32F, g, d, borderType=cv2.BORDER_REFLECT_101)
    return gx, gy


def smoothing_kernel_2d(sigma_px: float) -> np.ndarray:
    """The 2-D smoothing kernel (outer product of :func:`gaussian_kernel`)."""
    g = gaussian_kernel(sigma_px)
    return np.outer(g, g)


def gradient_kernel_2d(sigma_px: float) -> np.ndarray:
    """The 2-D kernel taking a raw frame to dS/dx (rows y, columns x)."""
    return np.outer(gaussian_kernel(sigma_px), gaussian_derivative_kernel(sigma_px))


def _convolve_full(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0] + b.shape[0] - 1, a.shape[1] + b.shape[1] - 1))
    for i in range(b.shape[0]):
        for j in range(b.shape[1]):
            out[i : i + a.shape[0], j : j + a.shape[1]] += b[i, j] * a
    return out


def autocorrelation(kernel: np.ndarray) -> np.ndarray:
    """Normalised autocorrelation rho(delta) of white noise filtered by ``kernel`` (rho(0) = 1)."""
    flipped = kernel[::-1, ::-1]
    ac = _convolve_full(kernel, flipped)
    centre = ac[ac.shape[0] // 2, ac.shape[1] // 2]
    return ac / centre


def box_sum(image: np.ndarray, window_px: int) -> np.ndarray:
    """Sum over a ``window_px`` square centred on each pixel; outside the image counts as 0."""
    return cv2.boxFilter(
        image,
        cv2.CV_64F,
        (window_px, window_px),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )


def windowed_affine_fit(
    weight: np.ndarray,
    weighted_value: np.ndarray,
    weighted_square: np.ndarray,
    count: np.ndarray,
    cross: np.ndarray,
    perp_weight: np.ndarray,
    perp_value: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    window_px: int,
) -> dict[str, np.ndarray]:
    """Per-pixel least squares of ``y_i = g_e,i (a + bx (x - x_p) + by (y - y_p)) + g_p,i c``.

    The sums over frames, per pixel ``(H, W)``: ``weight = sum g_e^2``, ``weighted_value =
    sum g_e y``, ``weighted_square = sum y^2``, ``count``, ``cross = sum g_e g_p``, ``perp_weight
    = sum g_p^2``, ``perp_value = sum g_p y``; ``x``, ``y`` are the pixel coordinates ``(H, W)``.
    (g_e, g_p: the gradient along and across e_phi; y: the brightness change to explain; the
    along-flow is affine over the window, the across-flow c constant.) Because coordinates do not
    change from frame to frame, ``sum_window sum_frames w x^i y^j`` is the window sum of
    ``x^i y^j sum_frames w``: the frames are accumulated first and the window filtered once.

    The nuisance c is eliminated by its Schur complement, leaving a 3 x 3 system solved by
    cofactors. Returns float64 ``(H, W)`` images: ``a``, ``bx``, ``by`` (NaN where singular),
    ``m_inv_aa``, ``m_inv_xx``, ``m_inv_xy``, ``m_inv_yy`` (entries of the inverse normal matrix
    for (a, bx, by)), ``rss`` (residual sum of squares) and ``n`` (samples in the window).
    """
    w = weight.astype(np.float64)
    fw = weighted_value.astype(np.float64)
    xw = cross.astype(np.float64)
    s0 = box_sum(w, window_px)
    sx = box_sum(w * x, window_px)
    sy = box_sum(w * y, window_px)
    sxx = box_sum(w * (x * x), window_px)
    sxy = box_sum(w * (x * y), window_px)
    syy = box_sum(w * (y * y), window_px)
    f0 = box_sum(fw, window_px)
    fx = box_sum(fw * x, window_px)
    fy = box_sum(fw * y, window_px)
    c0 = box_sum(xw, window_px)
    cx = box_sum(xw * x, window_px)
    cy = box_sum(xw * y, window_px)
    pp = box_sum(perp_weight.astype(np.float64), window_px)
    hv = box_sum(perp_value.astype(np.float64), window_px)
    q = box_sum(weighted_square.astype(np.float64), window_px)
    n = box_sum(count.astype(np.float64), window_px)

    # Moments about the window centre p = (x, y): sum w (x' - x_p)^i (y' - y_p)^j.
    mx = sx - x * s0
    my = sy - y * s0
    mxx = sxx - 2.0 * x * sx + x * x * s0
    mxy = sxy - x * sy - y * sx + x * y * s0
    myy = syy - 2.0 * y * sy + y * y * s0
    rx = fx - x * f0
    ry = fy - y * f0
    kx = cx - x * c0
    ky = cy - y * c0

    # Eliminate c: M' = M - k k^T / pp, r' = r - k hv / pp, with k = (c0, kx, ky).
    with np.errstate(divide="ignore", invalid="ignore"):
        use = pp > 1e-12 * np.maximum(s0, 1e-300)
        ip = np.where(use, 1.0 / np.where(use, pp, 1.0), 0.0)
    a00 = s0 - c0 * c0 * ip
    a01 = mx - c0 * kx * ip
    a02 = my - c0 * ky * ip
    a11 = mxx - kx * kx * ip
    a12 = mxy - kx * ky * ip
    a22 = myy - ky * ky * ip
    b0 = f0 - c0 * hv * ip
    b1 = rx - kx * hv * ip
    b2 = ry - ky * hv * ip

    # Symmetric 3 x 3 inverse by cofactors.
    k00 = a11 * a22 - a12 * a12
    k01 = -(a01 * a22 - a12 * a02)
    k02 = a01 * a12 - a11 * a02
    k11 = a00 * a22 - a02 * a02
    k12 = -(a00 * a12 - a01 * a02)
    k22 = a00 * a11 - a01 * a01
    det = a00 * k00 + a01 * k01 + a02 * k02
    scale = a00 * a11 * a22  # det against the diagonal's product: a scale-free conditioning
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (n >= 4) & (scale > 0) & (det > 1e-9 * scale)
        inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
        a = (k00 * b0 + k01 * b1 + k02 * b2) * inv_det
        bx = (k01 * b0 + k11 * b1 + k12 * b2) * inv_det
        by = (k02 * b0 + k12 * b1 + k22 * b2) * inv_det
        c = (hv - c0 * a - kx * bx - ky * by) * ip
        rss = q - (a * f0 + bx * rx + by * ry + c * hv)
    return {
        "a": a,
        "bx": bx,
        "by": by,
        "m_inv_aa": k00 * inv_det,
        "m_inv_xx": k11 * inv_det,
        "m_inv_xy": k12 * inv_det,
        "m_inv_yy": k22 * inv_det,
        "rss": np.maximum(rss, 0.0),
        "n": n,
    }
