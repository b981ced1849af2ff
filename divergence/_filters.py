"""Private: the detector's Gaussian filtering of frames, its kernels and its noise gains.

The kernels: :func:`gaussian_kernel` and :func:`gaussian_derivative_kernel` (1-D, radius
``r = ceil(3 sigma)``), their 2-D products :func:`smoothing_kernel_2d` and
:func:`gradient_kernel_2d`, and :func:`autocorrelation`, the correlation of white noise filtered by
a kernel (the detector's error model). :func:`smooth` and :func:`gradients` filter one float32
frame with OpenCV's ``sepFilter2D`` (the detector's estimate of the global image motion on a few
quarter-resolution frames, the DIS baseline's flow derivatives).

What: :func:`smooth_and_gradients` gives, for a stack of float32 frames, every frame smoothed
(what :func:`smooth` gives) and, for a chosen subset of frames, the smoothed gradient (what
:func:`gradients` gives): the same float32 kernels, the same
``BORDER_REFLECT_101`` borders, equal to float32 rounding (docs/design.md §4, step 1:
``S_k = h * I_k`` and its spatial gradient).

Why: OpenCV applies three separable filters per gradient frame (``g x g``, ``d x g``,
``g x d``: six 1-D passes) and shares nothing between them. Here the separable passes share
work, five 1-D passes instead of six (two for a frame without gradient), in three loops:

- from the same input rows, ``V = g_y * I`` and ``U = d_y * I`` (vertical Gaussian and
  derivative);
- from ``V``, ``g_x * V`` (the smoothed row) and ``d_x * V`` (``dS/dx``);
- from ``U``, ``g_x * U`` (``dS/dy``).

(The ``dS/dy`` path ``d_y * (g_x * I)`` would need a ring buffer of horizontally filtered rows
and a copy of each input row into a padded buffer; ``g_x * (d_y * I)`` is the same filter and
needs neither.) The frame is streamed row by row: the padded ``V`` and ``U`` rows (2.6 KB at
W = 320) stay in the first-level cache; no full-image temporary is made. The symmetric Gaussian
and the antisymmetric derivative kernels are applied folded, ``g_0 a_0 + sum_j g_j (a_j +
a_-j)`` and ``sum_j d_j (a_j - a_-j)``: half the products, and a constant frame gives gradients
of exactly zero (``a_j - a_-j`` is exactly 0). Every innermost loop runs over the pixels of one
row, takes three taps at a time and has no branch or integer division; the reflected border
columns are written into the padded row buffers outside those loops, and reflected rows are
resolved once per row. Loops writing two arrays (V and U; smoothed and dS/dx) vectorise here
(AVX2 code, checked with ``inspect_asm``) and were faster than separate passes.

Accuracy: every output is two 1-D passes, each a float32 sum in which a term goes through at
most ``m = K + 2`` roundings (``K = 2 r + 1`` taps: pair sum, product, chain of additions; the
zero taps padding the count to a multiple of 3 add exact zeros to finite sums), so by the
standard bound ``|fl(sum c_j a_j) - sum c_j a_j| <= gamma_m sum |c_j a_j|`` (``gamma_m = m u /
(1 - m u)``, ``u = 2^-24``) it lies within ``2 gamma_m (1 + gamma_m) |k_x|_1 |k_y|_1 max|I|`` of
the exact real-number filter of the float32 kernels. OpenCV's float32 ``sepFilter2D`` obeys the
same bound, so the two differ by at most twice it (tests/test_filters.py asserts both). For
non-finite input the output is non-finite near it, but may be NaN where OpenCV gives inf.
"""

from __future__ import annotations

import functools

import cv2
import numba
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


@functools.lru_cache(maxsize=16)
def _float32_kernels(sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    # Built once per sigma (read-only): the detector filters every frame with them.
    g = gaussian_kernel(sigma_px).astype(np.float32)
    d = gaussian_derivative_kernel(sigma_px).astype(np.float32)
    g.flags.writeable = False
    d.flags.writeable = False
    return g, d


def smooth(frame: np.ndarray, sigma_px: float, out: np.ndarray | None = None) -> np.ndarray:
    """Separable Gaussian smoothing of one float32 frame (border: reflect), into ``out`` if
    given (float32, the frame's shape)."""
    g, _ = _float32_kernels(float(sigma_px))
    return cv2.sepFilter2D(frame, cv2.CV_32F, g, g, dst=out, borderType=cv2.BORDER_REFLECT_101)


def gradients(
    frame: np.ndarray,
    sigma_px: float,
    out_x: np.ndarray | None = None,
    out_y: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(dS/dx, dS/dy) in grey / px of the raw float32 frame smoothed at ``sigma_px`` (into
    ``out_x``, ``out_y`` if given)."""
    g, d = _float32_kernels(float(sigma_px))
    gx = cv2.sepFilter2D(frame, cv2.CV_32F, d, g, dst=out_x, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.sepFilter2D(frame, cv2.CV_32F, g, d, dst=out_y, borderType=cv2.BORDER_REFLECT_101)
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _reflect(i, n):
    # BORDER_REFLECT_101 for -n < i < 2 n - 1 (n >= 2 r + 1 and |offset| <= r guarantee it).
    if i < 0:
        return -i
    if i >= n:
        return 2 * n - 2 - i
    return i


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pad_ends(buf, r, w):
    # buf[r : r + w] holds a row; write its reflected (101) ends around it.
    for j in range(1, r + 1):
        buf[r - j] = buf[r + j]
        buf[r + w - 1 + j] = buf[r + w - 1 - j]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pass(src, c, off0, offp, offm, w, out):
    # One folded symmetric 1-D filter pass writing the w values of ``out``:
    #   out[x] = c[0] s(off0) + sum_j c[j] (s(offp[j-1]) + s(offm[j-1])),  s(o) = src[o + x].
    # Taps three at a time (the tap count is padded to a multiple of 3 with zero coefficients
    # on the centre sample, which add exact zeros to a finite sum): one loop per three taps
    # instead of one per tap cuts the loads and stores of ``out``. Every loop writes ``out``
    # only and reads views (an index that may be negative, to numba, blocks the vectoriser).
    s0 = src[off0 : off0 + w]
    c0 = c[0]
    for q in range(offp.shape[0] // 3):
        j = 3 * q
        a1 = src[offp[j] : offp[j] + w]
        b1 = src[offm[j] : offm[j] + w]
        a2 = src[offp[j + 1] : offp[j + 1] + w]
        b2 = src[offm[j + 1] : offm[j + 1] + w]
        a3 = src[offp[j + 2] : offp[j + 2] + w]
        b3 = src[offm[j + 2] : offm[j + 2] + w]
        c1 = c[j + 1]
        c2 = c[j + 2]
        c3 = c[j + 3]
        if q == 0:
            for x in range(w):
                out[x] = (
                    c0 * s0[x] + c1 * (a1[x] + b1[x]) + c2 * (a2[x] + b2[x]) + c3 * (a3[x] + b3[x])
                )
        else:
            for x in range(w):
                out[x] += c1 * (a1[x] + b1[x]) + c2 * (a2[x] + b2[x]) + c3 * (a3[x] + b3[x])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _dual_pass(src, g, d, off0, offp, offm, w, out_s, out_a):
    # _pass with g into out_s and, sharing the loads, the antisymmetric pass with d into out_a:
    #   out_a[x] = sum_j d[j] (s(offp[j-1]) - s(offm[j-1])).
    # This loop writes two arrays and still vectorises (checked: ymm code, and it was faster
    # than two separate passes at 320 x 210).
    s0 = src[off0 : off0 + w]
    g0 = g[0]
    for q in range(offp.shape[0] // 3):
        j = 3 * q
        a1 = src[offp[j] : offp[j] + w]
        b1 = src[offm[j] : offm[j] + w]
        a2 = src[offp[j + 1] : offp[j + 1] + w]
        b2 = src[offm[j + 1] : offm[j + 1] + w]
        a3 = src[offp[j + 2] : offp[j + 2] + w]
        b3 = src[offm[j + 2] : offm[j + 2] + w]
        g1 = g[j + 1]
        g2 = g[j + 2]
        g3 = g[j + 3]
        d1 = d[j + 1]
        d2 = d[j + 2]
        d3 = d[j + 3]
        if q == 0:
            for x in range(w):
                p1 = a1[x]
                m1 = b1[x]
                p2 = a2[x]
                m2 = b2[x]
                p3 = a3[x]
                m3 = b3[x]
                out_s[x] = g0 * s0[x] + g1 * (p1 + m1) + g2 * (p2 + m2) + g3 * (p3 + m3)
                out_a[x] = d1 * (p1 - m1) + d2 * (p2 - m2) + d3 * (p3 - m3)
        else:
            for x in range(w):
                p1 = a1[x]
                m1 = b1[x]
                p2 = a2[x]
                m2 = b2[x]
                p3 = a3[x]
                m3 = b3[x]
                out_s[x] += g1 * (p1 + m1) + g2 * (p2 + m2) + g3 * (p3 + m3)
                out_a[x] += d1 * (p1 - m1) + d2 * (p2 - m2) + d3 * (p3 - m3)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _filter_kernel(frames, g, d, r, grad_index, rows_first, smoothed, gx, gy):
    # g, d: the kernels folded about their centre, c[0] the centre tap, c[j] tap j (d[0] = 0),
    # zero-padded to 1 + a multiple of 3 taps; r: the true radius. rows_first: the outputs are
    # (H, N, W) and (H, F, W) instead of (N, H, W) and (F, H, W).
    n_frames, height, width = frames.shape
    n_taps = g.shape[0] - 1
    vbuf = np.empty(width + 2 * r, dtype=np.float32)  # V = g_y * I, one row, padded
    ubuf = np.empty(width + 2 * r, dtype=np.float32)  # U = d_y * I, one row, padded
    v = vbuf[r : r + width]
    u = ubuf[r : r + width]
    # Column offsets (in the padded buffers) and row offsets (in the flat frame) of the taps.
    hp = np.full(n_taps, r, dtype=np.int64)
    hm = np.full(n_taps, r, dtype=np.int64)
    for j in range(1, r + 1):
        hp[j - 1] = r + j
        hm[j - 1] = r - j
    vp = np.empty(n_taps, dtype=np.int64)
    vm = np.empty(n_taps, dtype=np.int64)
    for k in range(n_frames):
        flat = frames[k].reshape(height * width)
        fi = grad_index[k]
        for y in range(height):
            y0 = y * width
            for j in range(n_taps):
                if j < r:
                    vp[j] = _reflect(y + j + 1, height) * width
                    vm[j] = _reflect(y - j - 1, height) * width
                else:
                    vp[j] = y0
                    vm[j] = y0
            out_s = smoothed[y, k] if rows_first else smoothed[k, y]
            if fi < 0:
                _pass(flat, g, y0, vp, vm, width, v)
                _pad_ends(vbuf, r, width)
                _pass(vbuf, g, r, hp, hm, width, out_s)
                continue
            out_x = gx[y, fi] if rows_first else gx[fi, y]
            out_y = gy[y, fi] if rows_first else gy[fi, y]
            _dual_pass(flat, g, d, y0, vp, vm, width, v, u)
            _pad_ends(vbuf, r, width)
            _pad_ends(ubuf, r, width)
            _dual_pass(vbuf, g, d, r, hp, hm, width, out_s, out_x)
            _pass(ubuf, g, r, hp, hm, width, out_y)


def _folded(kernel: np.ndarray) -> np.ndarray:
    # Centre tap then taps 1 .. r of the right half, zero-padded to 1 + a multiple of 3 taps.
    r = kernel.shape[0] // 2
    n_taps = 3 * (-(-r // 3))
    out = np.zeros(1 + n_taps, dtype=np.float32)
    out[: r + 1] = kernel[r:]
    return out


def _check_out(name: str, arr: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if arr is None:
        return np.empty(shape, dtype=np.float32)
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"{name} must be a numpy array or None, got {type(arr).__name__}")
    if arr.dtype != np.float32 or arr.shape != shape:
        raise ValueError(
            f"{name} must be float32 of shape {shape}, got {arr.dtype} of shape {arr.shape}"
        )
    if not arr.flags.c_contiguous or not arr.flags.writeable:
        raise ValueError(f"{name} must be a writeable C-contiguous array, got one that is not")
    return arr


def smooth_and_gradients(
    frames: np.ndarray,
    sigma_px: float,
    gradient_frames: np.ndarray,
    out_smoothed: np.ndarray | None = None,
    out_gx: np.ndarray | None = None,
    out_gy: np.ndarray | None = None,
    *,
    rows_first: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame smoothed, and the smoothed gradient of the frames ``gradient_frames``.

    ``frames``: ``(N, H, W)`` float32 C-contiguous raw frames (grey), ``H, W >= 2 r + 1`` with the
    kernel radius ``r = max(1, ceil(3 sigma_px))``. ``sigma_px``: Gaussian standard deviation
    [px] (docs/design.md §4, step 1: ``S_k = h * I_k``). ``gradient_frames``: 1-D integer array of F
    strictly increasing frame indices in ``[0, N)``. ``out_*``: optional float32 C-contiguous
    outputs of the returned shapes (not overlapping ``frames``).

    Returns ``(smoothed, gx, gy)``: ``smoothed`` ``(N, H, W)`` float32, ``smoothed[k] ==
    smooth(frames[k], sigma_px)``; ``gx``, ``gy`` ``(F, H, W)`` float32 [grey / px],
    ``(gx[i], gy[i]) == gradients(frames[gradient_frames[i]], sigma_px)``, all to float32
    rounding (module docstring: the bound). ``rows_first``: return (and take as ``out_*``)
    ``(H, N, W)`` and ``(H, F, W)`` arrays instead, every frame's row y side by side (the layout
    :func:`divergence._accumulation.accumulate_blocks` reads row by row), the same values.
    """
    if not isinstance(frames, np.ndarray):
        raise ValueError(f"frames must be a 3-D (N, H, W) numpy array, got {type(frames).__name__}")
    if frames.ndim != 3:
        raise ValueError(f"frames must be a 3-D (N, H, W) numpy array, got ndim {frames.ndim}")
    if frames.dtype != np.float32:
        raise ValueError(f"frames must be float32, got {frames.dtype}")
    if not frames.flags.c_contiguous:
        raise ValueError("frames must be C-contiguous, got a non-contiguous array")
    try:
        sigma = float(sigma_px)
    except (TypeError, ValueError):
        sigma = float("nan")
    if not np.isfinite(sigma) or sigma <= 0.0:
        raise ValueError(f"sigma_px must be a positive finite number of pixels, got {sigma_px!r}")
    g, d = _float32_kernels(sigma)
    radius = g.shape[0] // 2
    n_frames, height, width = frames.shape
    if height < 2 * radius + 1 or width < 2 * radius + 1:
        raise ValueError(
            f"frames must be at least {2 * radius + 1} x {2 * radius + 1} px (2 r + 1, kernel "
            f"radius r = {radius} at sigma {sigma} px), got {height} x {width}"
        )
    idx = np.asarray(gradient_frames)
    if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
        raise ValueError(
            f"gradient_frames must be a 1-D integer array, got ndim {idx.ndim}, dtype {idx.dtype}"
        )
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_frames):
        raise ValueError(
            f"gradient_frames must lie in [0, {n_frames}), got values from {idx.min()} to "
            f"{idx.max()}"
        )
    if idx.size > 1 and np.any(np.diff(idx) <= 0):
        raise ValueError(f"gradient_frames must be strictly increasing, got {idx.tolist()}")
    n_grad = idx.shape[0]
    if rows_first:
        s_shape, g_shape = (height, n_frames, width), (height, n_grad, width)
    else:
        s_shape, g_shape = (n_frames, height, width), (n_grad, height, width)
    smoothed = _check_out("out_smoothed", out_smoothed, s_shape)
    gx = _check_out("out_gx", out_gx, g_shape)
    gy = _check_out("out_gy", out_gy, g_shape)
    outs = {"out_smoothed": smoothed, "out_gx": gx, "out_gy": gy}
    for name, arr in outs.items():
        if np.may_share_memory(arr, frames):
            raise ValueError(f"{name} must not overlap frames (rows are read after writing)")
    if np.may_share_memory(smoothed, gx) or np.may_share_memory(smoothed, gy):
        raise ValueError("out_smoothed must not overlap out_gx or out_gy")
    if n_grad and np.may_share_memory(gx, gy):
        raise ValueError("out_gx and out_gy must not overlap")
    grad_index = np.full(n_frames, -1, dtype=np.int64)
    grad_index[idx] = np.arange(n_grad, dtype=np.int64)
    _filter_kernel(
        frames, _folded(g), _folded(d), radius, grad_index, bool(rows_first), smoothed, gx, gy
    )
    return smoothed, gx, gy
