"""Private helpers of the detector: filter kernels, noise gains, windowed weighted least squares.

Nothing here is public. Arrays are float32 while frames are processed and float64 once moment
images are filtered (the windowed sums of ``w x^2`` cancel badly in float32). The per-frame work,
the fit and the small per-pixel passes run in Numba kernels (single-threaded, compiled on first
use and cached on disk): :func:`accumulate_blocks`, :func:`directional_fits`, :func:`upsample2`,
:func:`nearest2`, :func:`sampling_region`, :func:`block_counts`, :func:`flow_from_offsets`,
:func:`finish`, :func:`all_finite`; each kernel is tested against a numpy statement of its
definition (tests/test_detector_fast.py; the plain numpy fits, the oracles of
:func:`directional_fits`, are in tests/_fit_oracles.py).
The frames' smoothing and gradients are in :mod:`divergence._filters`. Speed: docs/detector.md."""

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


def box_sum(image: np.ndarray, window_px: int) -> np.ndarray:
    """Sum over a ``window_px`` square centred on each pixel; outside the image counts as 0."""
    return cv2.boxFilter(
        image,
        cv2.CV_64F,
        (window_px, window_px),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )


# ----------------------------------------------------------------------------- fused kernels
# Numba, single-threaded, compiled on first use and cached on disk (``cache=True``).

# Order of the per-block sums in the last axis of :func:`accumulate_blocks`'s output, the order
# of the arguments of the test oracles' windowed fits (tests/_fit_oracles.py).
BLOCK_SUMS = (
    "w",
    "value",
    "square",
    "n",
    "cross",
    "perp_weight",
    "perp_value",
    # Moments of the samples' offsets (dx, dy) = +-0.5 px from their 2 x 2 block's centre
    # (zero with pool 1): the fit then uses every sample at its own position, exactly.
    "w_dx",
    "w_dy",
    "w_dxdy",
    "value_dx",
    "value_dy",
    "cross_dx",
    "cross_dy",
    "cross_dxdy",
    "perp_weight_dx",
    "perp_weight_dy",
    "perp_weight_dxdy",
    "perp_value_dx",
    "perp_value_dy",
)
N_BLOCK_SUMS = len(BLOCK_SUMS)
# For each plain sum (BLOCK_SUMS[:7]): the index of its first offset moment (dx, then dy, then
# dx dy where it has one), -1 for none.
_FIRST_OFFSET = np.array([7, 10, -1, -1, 12, 15, 18], dtype=np.int64)
_HAS_DXDY = np.array([True, False, False, False, True, True, False])
# Sum over a 2 x 2 block of dx^2 (and of dy^2) per sample: (+-0.5)^2.
POOL2_OFFSET_VARIANCE = 0.25


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _accumulate_blocks_kernel(
    smoothed,
    gx,
    gy,
    frames,
    own_index,
    select_index,
    select_next,
    half,
    shift,
    flow,
    region,
    cos_phi,
    sin_phi,
    floor2,
    cos2_delta,
    pool,
    noise_grad2,
    commutator,
    use_commutator,
    out,
):
    # Written for the vectoriser: rows outer, frames inside, and every innermost loop runs over
    # the pixels of one row and writes a single array (LLVM vectorises such loops; loops writing
    # several arrays, or with data-dependent branches, stay scalar). A sample enters bin j
    # through a select instead of a branch. Per pixel and bin the seven products of BLOCK_SUMS
    # are formed from the sample itself, ``y = alpha g_e + beta g_p - S_t`` with the pixel's
    # shift terms alpha, beta (they do not change between frames), and summed over the frames
    # in a float32 row buffer ``acc`` (n_phi, 7, W): products of the quantities the fit uses,
    # so no sum cancels, and the buffer (36 KB at W = 320) stays in the first-level cache. Once
    # per image row it is added, in float64, to the block sums. No integer division in the
    # loops: a division by the runtime ``pool`` per element cost more than all the rest.
    # smoothed (H, N, W), gx and gy (H, F, W): the rows y of every frame side by side, so one
    # image row's data are contiguous (streams that the prefetcher follows).
    n_frames = frames.shape[0]
    n_grad = gx.shape[1]
    n_all = smoothed.shape[1]
    n_phi = cos_phi.shape[0]
    height, width = region.shape
    f32 = np.float32
    acc = np.zeros((n_phi, 7, width), dtype=f32)
    alpha = np.empty((n_phi, width), dtype=f32)
    beta = np.empty((n_phi, width), dtype=f32)
    v = np.empty((n_phi, width), dtype=f32)
    best = np.empty(width, dtype=f32)
    keep = np.empty(width, dtype=f32)
    t = np.empty(width, dtype=f32)
    ge = np.empty(width, dtype=f32)
    gp = np.empty(width, dtype=f32)
    yv = np.empty(width, dtype=f32)
    # Flat offsets of the samples x + m shift of frame 0 (frame k + m adds (k + m) W), m = -2,
    # -1, 1, 2 (clamped: outside the region, where they may leave the frame, the samples are
    # masked out anyway).
    offsets = np.empty((4, width), dtype=np.uint32)  # unsigned: no wraparound test, vectorises
    flat = smoothed.reshape(height * n_all * width)
    row_stride = n_all * width
    # The selecting gradient (floor and bin) of frame k - 1 at x - shift, when select_index[f]
    # >= 0: its flat offsets in gx, gy, and the gathered row.
    grad_offsets = np.empty(width, dtype=np.uint32)
    next_offsets = np.empty(width, dtype=np.uint32)
    flat_gx = gx.reshape(height * n_grad * width)
    flat_gy = gy.reshape(height * n_grad * width)
    grad_stride = n_grad * width
    sel_a = np.empty(width, dtype=f32)
    sel_b = np.empty(width, dtype=f32)
    cf = cos_phi.astype(f32)
    sf = sin_phi.astype(f32)
    c8 = f32(8.0 / 12.0)
    c1 = f32(1.0 / 12.0)
    floor2_32 = f32(floor2)
    cos2_32 = f32(cos2_delta)
    zero = f32(0.0)
    for y in range(height):
        reg = region[y]
        # Rows without samples are skipped. (Visiting only the region's span of a row was
        # 7 times slower: an index that may be negative, to numba, blocks vectorisation.)
        if not reg.any():
            continue
        acc[:] = 0.0
        for i in range(4):
            m = i - 2 if i < 2 else i - 1
            for x in range(width):
                xs = min(max(x + m * shift[0, y, x], 0), width - 1)
                ys = min(max(y + m * shift[1, y, x], 0), height - 1)
                offsets[i, x] = ys * row_stride + xs
        for x in range(width):
            xs = min(max(x - shift[0, y, x], 0), width - 1)
            ys = min(max(y - shift[1, y, x], 0), height - 1)
            grad_offsets[x] = ys * grad_stride + xs
        for x in range(width):
            xs = min(max(x + shift[0, y, x], 0), width - 1)
            ys = min(max(y + shift[1, y, x], 0), height - 1)
            next_offsets[x] = ys * grad_stride + xs
        for j in range(n_phi):
            c = cf[j]
            s = sf[j]
            al = alpha[j]
            for x in range(width):
                al[x] = c * f32(shift[0, y, x]) + s * f32(shift[1, y, x])
            be = beta[j]
            for x in range(width):
                be[x] = -s * (f32(shift[0, y, x]) - flow[0, y, x]) + c * (
                    f32(shift[1, y, x]) - flow[1, y, x]
                )
        for f in range(n_frames):
            a = gx[y, own_index[f]]
            b = gy[y, own_index[f]]
            k = frames[f]
            sa = a
            sb = b
            if select_index[f] >= 0:
                base_x = flat_gx[select_index[f] * width :]
                base_y = flat_gy[select_index[f] * width :]
                for x in range(width):
                    sel_a[x] = base_x[grad_offsets[x]]
                for x in range(width):
                    sel_b[x] = base_y[grad_offsets[x]]
                if select_next[f] >= 0:
                    # The mean of frame k - 1's gradient at x - shift and frame k + 1's at
                    # x + shift: the texture at -r and +r from the sample, its mean at 0.
                    next_x = flat_gx[select_next[f] * width :]
                    next_y = flat_gy[select_next[f] * width :]
                    for x in range(width):
                        sel_a[x] = (sel_a[x] + next_x[next_offsets[x]]) * f32(0.5)
                    for x in range(width):
                        sel_b[x] = (sel_b[x] + next_y[next_offsets[x]]) * f32(0.5)
                sa = sel_a
                sb = sel_b
            # Temporal derivative, 5-frame (half = 2) or 3-frame stencil, of the shifted frames.
            if half == 2:
                s_m2 = flat[(k - 2) * width :]
                s_m1 = flat[(k - 1) * width :]
                s_p1 = flat[(k + 1) * width :]
                s_p2 = flat[(k + 2) * width :]
                o_m2 = offsets[0]
                o_m1 = offsets[1]
                o_p1 = offsets[2]
                o_p2 = offsets[3]
                for x in range(width):
                    t[x] = (s_p1[o_p1[x]] - s_m1[o_m1[x]]) * c8 - (
                        s_p2[o_p2[x]] - s_m2[o_m2[x]]
                    ) * c1
            else:
                s_m1 = flat[(k - 1) * width :]
                s_p1 = flat[(k + 1) * width :]
                o_m1 = offsets[1]
                o_p1 = offsets[2]
                for x in range(width):
                    t[x] = (s_p1[o_p1[x]] - s_m1[o_m1[x]]) * f32(0.5)
            if use_commutator:
                # Smoothing and a non-translational motion do not commute: for an affine flow
                # with gradient A, d/dk (h * I) = -u . grad S - sigma^2 A : Hess S. The
                # stencil's S_t gets sigma^2 A : Hess S back (A from the coarse flow, the
                # Hessian by central differences of the smoothed gradients).
                a_up = gx[y + 1, own_index[f]]
                a_dn = gx[y - 1, own_index[f]]
                b_up = gy[y + 1, own_index[f]]
                b_dn = gy[y - 1, own_index[f]]
                cxx = commutator[0, y]
                cxy = commutator[1, y]
                cyy = commutator[2, y]
                half32 = f32(0.5)
                quarter = f32(0.25)
                for x in range(1, width - 1):
                    hxx = (a[x + 1] - a[x - 1]) * half32
                    hyy = (b_up[x] - b_dn[x]) * half32
                    hxy = ((a_up[x] - a_dn[x]) + (b[x + 1] - b[x - 1])) * quarter
                    t[x] += cxx[x] * hxx + cxy[x] * hxy + cyy[x] * hyy
            # Bin: the direction maximising (g . e_j)^2, the nearest orientation mod pi; ties
            # go to the lowest j (the equality test sees the same float32 values).
            if n_phi == 4:
                # The same rule in one pass for the paper's four directions: the four
                # (g . e_j)^2 in registers, the same float32 operations as the loops below.
                c0, c1_, c2, c3 = cf[0], cf[1], cf[2], cf[3]
                s0, s1, s2, s3 = sf[0], sf[1], sf[2], sf[3]
                for x in range(width):
                    ax = sa[x]
                    bx = sb[x]
                    p0 = c0 * ax + s0 * bx
                    p1 = c1_ * ax + s1 * bx
                    p2 = c2 * ax + s2 * bx
                    p3 = c3 * ax + s3 * bx
                    v0 = p0 * p0
                    v1 = p1 * p1
                    v2 = p2 * p2
                    v3 = p3 * p3
                    bst = max(max(max(v0, v1), v2), v3)
                    mag2 = ax * ax + bx * bx
                    ok = (reg[x] != 0) & (mag2 >= floor2_32) & (bst >= cos2_32 * mag2)
                    j = f32(3.0)
                    j = f32(2.0) if v2 == bst else j
                    j = f32(1.0) if v1 == bst else j
                    j = f32(0.0) if v0 == bst else j
                    keep[x] = j if ok else f32(-1.0)
            else:
                for j in range(n_phi):
                    c = cf[j]
                    s = sf[j]
                    vj = v[j]
                    for x in range(width):
                        p = c * sa[x] + s * sb[x]
                        vj[x] = p * p
                for x in range(width):
                    best[x] = v[0, x]
                for j in range(1, n_phi):
                    vj = v[j]
                    for x in range(width):
                        best[x] = max(best[x], vj[x])
                for x in range(width):
                    mag2 = sa[x] * sa[x] + sb[x] * sb[x]
                    ok = (reg[x] != 0) & (mag2 >= floor2_32) & (best[x] >= cos2_32 * mag2)
                    keep[x] = f32(n_phi) if ok else f32(-1.0)
                for jj in range(n_phi):
                    j = n_phi - 1 - jj
                    fj = f32(j)
                    vj = v[j]
                    for x in range(width):
                        keep[x] = fj if (keep[x] >= zero) & (vj[x] == best[x]) else keep[x]
            for j in range(n_phi):
                c = cf[j]
                s = sf[j]
                fj = f32(j)
                # The sample's g_e, g_p and y in bin j, zero outside it: the sums below then
                # need no mask.
                for x in range(width):
                    ge[x] = c * a[x] + s * b[x] if keep[x] == fj else zero
                for x in range(width):
                    gp[x] = c * b[x] - s * a[x] if keep[x] == fj else zero
                al = alpha[j]
                be = beta[j]
                for x in range(width):
                    yv[x] = al[x] * ge[x] + be[x] * gp[x] - t[x] if keep[x] == fj else zero
                r = acc[j, 0]
                for x in range(width):
                    r[x] += ge[x] * ge[x]
                r = acc[j, 1]
                for x in range(width):
                    r[x] += ge[x] * yv[x]
                r = acc[j, 2]
                for x in range(width):
                    r[x] += yv[x] * yv[x]
                r = acc[j, 3]
                for x in range(width):
                    r[x] += f32(1.0) if keep[x] == fj else zero
                r = acc[j, 4]
                for x in range(width):
                    r[x] += ge[x] * gp[x]
                r = acc[j, 5]
                for x in range(width):
                    r[x] += gp[x] * gp[x]
                r = acc[j, 6]
                for x in range(width):
                    r[x] += gp[x] * yv[x]
        # Errors in variables: y carries -nu . r (nu the gradient noise, r = flow - shift the
        # residual motion), correlated with the regressors g_e, g_p through nu, so that
        # E[sum g_e y] is short of sigma_g^2 sum r_e and E[sum g_p y] of sigma_g^2 sum r_p
        # (divergence.detector, change 6); added here, count times r, per pixel.
        if noise_grad2 > 0.0:
            eiv = f32(noise_grad2)
            for j in range(n_phi):
                c = cf[j]
                s = sf[j]
                cnt = acc[j, 3]
                al = alpha[j]
                be = beta[j]
                r = acc[j, 1]
                for x in range(width):
                    r[x] += eiv * cnt[x] * (c * flow[0, y, x] + s * flow[1, y, x] - al[x])
                r = acc[j, 6]
                for x in range(width):
                    r[x] -= eiv * cnt[x] * be[x]
        by = y // pool
        if pool == 1:
            for j in range(n_phi):
                for i in range(7):
                    r = acc[j, i]
                    o = out[by, j, i]
                    for x in range(width):
                        o[x] += np.float64(r[x])
            continue
        # Pool 2: the plain block sums and the moments of the samples' offsets (dx, dy = +-0.5
        # px) from their block's centre, sum A dx, sum A dy (and sum A dx dy for the weights),
        # in one pass per sum (BLOCK_SUMS order).
        dy = 0.5 if (y % 2) else -0.5
        half_w = width // 2
        for j in range(n_phi):
            for i in range(7):
                r = acc[j, i]
                o = out[by, j, i]
                first = _FIRST_OFFSET[i]
                if first < 0:  # square, n: no offset moments
                    for q in range(half_w):
                        o[q] += np.float64(r[2 * q]) + np.float64(r[2 * q + 1])
                    if width % 2:
                        o[half_w] += np.float64(r[width - 1])
                    continue
                ox = out[by, j, first]
                oy = out[by, j, first + 1]
                if _HAS_DXDY[i]:
                    oxy = out[by, j, first + 2]
                    for q in range(half_w):
                        ev = np.float64(r[2 * q])
                        od = np.float64(r[2 * q + 1])
                        total = ev + od
                        diff = 0.5 * (od - ev)
                        o[q] += total
                        ox[q] += diff
                        oy[q] += dy * total
                        oxy[q] += dy * diff
                    if width % 2:
                        ev = np.float64(r[width - 1])
                        o[half_w] += ev
                        ox[half_w] -= 0.5 * ev
                        oy[half_w] += dy * ev
                        oxy[half_w] -= 0.5 * dy * ev
                else:
                    for q in range(half_w):
                        ev = np.float64(r[2 * q])
                        od = np.float64(r[2 * q + 1])
                        total = ev + od
                        o[q] += total
                        ox[q] += 0.5 * (od - ev)
                        oy[q] += dy * total
                    if width % 2:
                        ev = np.float64(r[width - 1])
                        o[half_w] += ev
                        ox[half_w] -= 0.5 * ev
                        oy[half_w] += dy * ev


def accumulate_blocks(
    smoothed: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    frames: np.ndarray,
    half: int,
    shift: np.ndarray,
    flow: np.ndarray,
    region: np.ndarray,
    phis: np.ndarray,
    gradient_floor: float,
    bin_tolerance_rad: float,
    pool: int,
    *,
    rows_first: bool = False,
    noise_gradient_sigma: float = 0.0,
    commutator: np.ndarray | None = None,
    gradient_index: np.ndarray | None = None,
    select_index: np.ndarray | None = None,
    select_next: np.ndarray | None = None,
) -> np.ndarray:
    """Sums over frames and ``pool x pool`` pixel blocks of the brightness-constancy products.

    One fused pass over the samples (no full-image temporaries). ``smoothed`` ``(N, H, W)``
    float32 smoothed frames; ``gx``, ``gy`` ``(F, H, W)`` float32 gradients (grey / px) at the F
    central frames ``frames``; ``half``: 2 for the 5-frame temporal stencil
    ``S_t = (8 (S_{k+1} - S_{k-1}) - (S_{k+2} - S_{k-2})) / 12``, 1 for ``(S_{k+1} - S_{k-1}) / 2``,
    frame k+m sampled at ``x + m shift``; ``shift`` ``(2, H, W)`` int32 and ``flow`` ``(2, H, W)``
    float32 (px / frame); ``region`` ``(H, W)`` uint8, nonzero where samples may be taken (all
    shifted samples inside the frame). The brightness to explain in direction j is
    ``y = (e . shift) g_e + (e_perp . (shift - flow)) g_p - S_t``. A
    sample is kept when ``|g| >= gradient_floor`` and its bin, the direction ``phis[j]``
    maximising ``(g . e_j)^2`` (the nearest orientation mod pi), is within ``bin_tolerance_rad``
    of it (``g_e = g . e_j``, ``g_p = g . e_perp``, ``e_perp = (-sin, cos)``). Returns
    ``(ceil(H / pool), n_phi, 7, ceil(W / pool))`` float64: the sums of :data:`BLOCK_SUMS`,
    ``g_e^2, g_e y, y^2, 1, g_e g_p, g_p^2, g_p y`` (float32 over one pixel's frames, then
    float64 over the block). ``rows_first``: ``smoothed`` is ``(H, N, W)`` and ``gx``, ``gy`` are
    ``(H, F, W)`` (:func:`divergence._filters.smooth_and_gradients` with ``rows_first``: the
    kernel's layout, no copy); otherwise they are transposed into it here.
    ``noise_gradient_sigma``: sigma_g, the noise std of one gradient component; the sums
    ``g_e y`` and ``g_p y`` then get ``sigma_g^2 r_e`` and ``sigma_g^2 r_p`` per sample, with
    ``r = flow - shift`` (the errors-in-variables correction; 0: none).
    ``commutator``: ``(3, H, W)`` float32 ``sigma^2 (A_xx, A_xy + A_yx, A_yy)`` (A the flow
    gradient, sigma the smoothing): ``S_t`` then gets ``+ sigma^2 A : Hess S`` per sample, the
    Hessian by central differences of the gradients in x and y (rows y +- 1 must exist wherever
    ``region`` is set); None: no correction.
    """
    if pool not in (1, 2):
        raise ValueError(f"pool must be 1 or 2, got {pool!r}")
    f32 = np.float32
    if not rows_first:
        smoothed, gx, gy = (
            np.ascontiguousarray(np.asarray(a, dtype=f32).transpose(1, 0, 2))
            for a in (smoothed, gx, gy)
        )
    n_all = smoothed.shape[1]
    height, n_grad, width = gx.shape
    n_used = len(frames)
    own = np.arange(n_used) if gradient_index is None else np.asarray(gradient_index)
    select = np.full(n_used, -1) if select_index is None else np.asarray(select_index)
    after = np.full(n_used, -1) if select_next is None else np.asarray(select_next)
    if after.shape != (n_used,) or after.max(initial=-1) >= n_grad:
        raise ValueError(
            f"select_next must have one entry per frame ({n_used}) indexing the {n_grad} "
            f"gradient frames, got {after.tolist()}"
        )
    if own.shape != (n_used,) or select.shape != (n_used,):
        raise ValueError(
            f"gradient_index and select_index must have one entry per frame ({n_used}), got "
            f"shapes {own.shape} and {select.shape}"
        )
    if n_used and (own.min() < 0 or own.max() >= n_grad or select.max() >= n_grad):
        raise ValueError(
            f"gradient_index and select_index must index the {n_grad} gradient frames, got "
            f"{own.tolist()} and {select.tolist()}"
        )
    cos_phi, sin_phi = np.cos(phis), np.sin(phis)
    # Axis-aligned directions exactly: g_e = g_x or g_y, no rounding from cos(pi / 2).
    cos_phi[np.abs(cos_phi) < 1e-12] = 0.0
    sin_phi[np.abs(sin_phi) < 1e-12] = 0.0
    tiling = bin_tolerance_rad >= np.pi / (2 * len(phis)) - 1e-9
    cos2_delta = 0.0 if tiling else float(np.cos(bin_tolerance_rad) ** 2)
    out = np.zeros((-(-height // pool), len(phis), N_BLOCK_SUMS, -(-width // pool)))
    if not 1 <= half <= 2 or frames.min() < half or frames.max() >= n_all - half:
        raise ValueError(
            f"frames must lie {half} frames inside the {n_all} smoothed frames, got "
            f"{frames.min()} .. {frames.max()}"
        )
    _accumulate_blocks_kernel(
        np.ascontiguousarray(smoothed, dtype=f32),
        np.ascontiguousarray(gx, dtype=f32),
        np.ascontiguousarray(gy, dtype=f32),
        np.ascontiguousarray(frames, dtype=np.int64),
        np.ascontiguousarray(own, dtype=np.int64),
        np.ascontiguousarray(select, dtype=np.int64),
        np.ascontiguousarray(after, dtype=np.int64),
        int(half),
        np.ascontiguousarray(shift, dtype=np.int32),
        np.ascontiguousarray(flow, dtype=f32),
        np.ascontiguousarray(region, dtype=np.uint8),
        cos_phi,
        sin_phi,
        float(gradient_floor) ** 2,
        cos2_delta,
        int(pool),
        float(noise_gradient_sigma) ** 2,
        np.zeros((3, 1, 1), dtype=f32)
        if commutator is None
        else np.ascontiguousarray(commutator, dtype=f32),
        commutator is not None,
        out,
    )
    return out


@numba.njit(inline="always", error_model="numpy")
def _exact_moments(a0, adx, ady, adxdy, xq, yr, v):
    # Sums of A x^i y^j (i + j <= 2) over a block's samples at their own positions x = X + dx,
    # from the block sum a0 and the offset moments (sum A dx, sum A dy, sum A dx dy; sum A dx^2
    # = sum A dy^2 = v a0).
    ax = a0 * xq + adx
    ay = a0 * yr + ady
    axx = a0 * (xq * xq + v) + 2.0 * xq * adx
    axy = a0 * (xq * yr) + xq * ady + yr * adx + adxdy
    ayy = a0 * (yr * yr + v) + 2.0 * yr * ady
    return a0, ax, ay, axx, axy, ayy


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _moment_images_kernel(blocks, j, x, y, v, m):
    # blocks (H, n_phi, N_BLOCK_SUMS, W) float64, sums in BLOCK_SUMS order (accumulate_blocks'
    # layout), j the direction; x (W,), y (H,) the block centres; v the per-sample offset
    # variance (0.25 with pool 2, 0 with pool 1); m (4, H, W, 4): the 16 images whose window
    # sums the fit needs, four 4-channel images for cv2.boxFilter, every sample at its own
    # position (the offset moments of BLOCK_SUMS).
    height = blocks.shape[0]
    width = blocks.shape[3]
    for r in range(height):
        yr = y[r]
        sums = blocks[r, j]
        for q in range(width):
            xq = x[q]
            w0, wx, wy, wxx, wxy, wyy = _exact_moments(
                sums[0, q], sums[7, q], sums[8, q], sums[9, q], xq, yr, v
            )
            fw = sums[1, q]
            xw = sums[4, q]
            m[0, r, q, 0] = w0
            m[0, r, q, 1] = wx
            m[0, r, q, 2] = wy
            m[0, r, q, 3] = wxx
            m[1, r, q, 0] = wxy
            m[1, r, q, 1] = wyy
            m[1, r, q, 2] = fw
            m[1, r, q, 3] = fw * xq + sums[10, q]
            m[2, r, q, 0] = fw * yr + sums[11, q]
            m[2, r, q, 1] = xw
            m[2, r, q, 2] = xw * xq + sums[12, q]
            m[2, r, q, 3] = xw * yr + sums[13, q]
            m[3, r, q, 0] = sums[5, q]
            m[3, r, q, 1] = sums[6, q]
            m[3, r, q, 2] = sums[2, q]
            m[3, r, q, 3] = sums[3, q]


@numba.njit(inline="always", error_model="numpy")
def _solve_sums(s0, sx, sy, sxx, sxy, syy, f0, fx, fy, c0, cx, cy, pp, hv, qq, n, xp, yp):
    # One window: its 16 window sums (_moment_images_kernel's images, in order) and centre
    # (xp, yp). Returns windowed_affine_fit's (tests/_fit_oracles.py) a, bx, by, m_inv_aa,
    # m_inv_xx, m_inv_xy, m_inv_yy, rss, n (same formulas, same order of operations). Selects,
    # no branches: the loops calling it vectorise.
    mx = sx - xp * s0
    my = sy - yp * s0
    mxx = sxx - 2.0 * xp * sx + xp * xp * s0
    mxy = sxy - xp * sy - yp * sx + xp * yp * s0
    myy = syy - 2.0 * yp * sy + yp * yp * s0
    rx = fx - xp * f0
    ry = fy - yp * f0
    kx = cx - xp * c0
    ky = cy - yp * c0
    use = pp > 1e-12 * max(s0, 1e-300)
    ip = 1.0 / pp
    ip = ip if use else 0.0
    a00 = s0 - c0 * c0 * ip
    a01 = mx - c0 * kx * ip
    a02 = my - c0 * ky * ip
    a11 = mxx - kx * kx * ip
    a12 = mxy - kx * ky * ip
    a22 = myy - ky * ky * ip
    b0 = f0 - c0 * hv * ip
    b1 = rx - kx * hv * ip
    b2 = ry - ky * hv * ip
    k00 = a11 * a22 - a12 * a12
    k01 = -(a01 * a22 - a12 * a02)
    k02 = a01 * a12 - a11 * a02
    k11 = a00 * a22 - a02 * a02
    k12 = -(a00 * a12 - a01 * a02)
    k22 = a00 * a11 - a01 * a01
    det = a00 * k00 + a01 * k01 + a02 * k02
    scale = a00 * a11 * a22
    ok = (n >= 4) & (scale > 0) & (det > 1e-9 * scale)
    inv_det = 1.0 / det
    inv_det = inv_det if ok else np.nan
    a = (k00 * b0 + k01 * b1 + k02 * b2) * inv_det
    bx = (k01 * b0 + k11 * b1 + k12 * b2) * inv_det
    by = (k02 * b0 + k12 * b1 + k22 * b2) * inv_det
    c = (hv - c0 * a - kx * bx - ky * by) * ip
    rss = qq - (a * f0 + bx * rx + by * ry + c * hv)
    rss = rss if (rss != rss) else max(rss, 0.0)  # NaN stays NaN
    return a, bx, by, k00 * inv_det, k11 * inv_det, k12 * inv_det, k22 * inv_det, rss, n


@numba.njit(inline="always", error_model="numpy")
def _nan_max(value, floor):
    # np.maximum: NaN propagates (Python's max would return the floor).
    return value if (value > floor) | (value != value) else floor


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _planar_kernel(window, planar):
    # window (G, H, W, 4), the box filters' 4-channel output -> planar (4 G, H, W): channel
    # 4 g + c, so that the solves read contiguous rows (they vectorise; interleaved they
    # did not).
    height, width = window.shape[1:3]
    for g in range(window.shape[0]):
        for r in range(height):
            src = window[g, r]  # (W, 4), in cache for its four channels
            for c in range(4):
                dst = planar[4 * g + c, r]
                for q in range(width):
                    dst[q] = src[q, c]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _directional_solve_kernel(w, x, y, c, s, correlation, sigma_t2, out):
    # w (16, H, W) planar window sums; out (5, H, W): D = c bx + s by, its stderr, a, its
    # stderr, n for the direction (c, s): s^2 = max(rss / max(n - 4, 1), sigma_t^2), var =
    # correlation s^2 (M^-1 entry), the detector's error model (divergence.detector docstring).
    height, width = out.shape[1:]
    cc = c * c
    cs2 = 2.0 * c * s
    ss = s * s
    for r in range(height):
        yp = y[r]
        w0, w1, w2, w3 = w[0, r], w[1, r], w[2, r], w[3, r]
        w4, w5, w6, w7 = w[4, r], w[5, r], w[6, r], w[7, r]
        w8, w9, w10, w11 = w[8, r], w[9, r], w[10, r], w[11, r]
        w12, w13, w14, w15 = w[12, r], w[13, r], w[14, r], w[15, r]
        o0, o1, o2, o3, o4 = out[0, r], out[1, r], out[2, r], out[3, r], out[4, r]
        for q in range(width):
            a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, n = _solve_sums(
                w0[q], w1[q], w2[q], w3[q], w4[q], w5[q], w6[q], w7[q],
                w8[q], w9[q], w10[q], w11[q], w12[q], w13[q], w14[q], w15[q],
                x[q], yp,
            )  # fmt: skip
            s2 = _nan_max(rss / max(n - 4.0, 1.0), sigma_t2)
            slope = cc * m_xx + cs2 * m_xy + ss * m_yy
            var_d = correlation * s2 * slope
            var_a = correlation * s2 * m_aa
            o0[q] = c * bx + s * by
            o1[q] = np.sqrt(_nan_max(var_d, 0.0))
            o2[q] = a
            o3[q] = np.sqrt(_nan_max(var_a, 0.0))
            o4[q] = n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _moment_images_affine_kernel(blocks, j, x, y, v, m):
    # As _moment_images_kernel for the affine across-flow: m (7, H, W, 4), the 26 images
    # (AFFINE_MOMENTS order) whose window sums the fit needs, and two zero channels.
    height = blocks.shape[0]
    width = blocks.shape[3]
    for r in range(height):
        yr = y[r]
        sums = blocks[r, j]
        for q in range(width):
            xq = x[q]
            w0, wx, wy, wxx, wxy, wyy = _exact_moments(
                sums[0, q], sums[7, q], sums[8, q], sums[9, q], xq, yr, v
            )
            c0, cx, cy, cxx, cxy, cyy = _exact_moments(
                sums[4, q], sums[12, q], sums[13, q], sums[14, q], xq, yr, v
            )
            p0, px, py, pxx, pxy, pyy = _exact_moments(
                sums[5, q], sums[15, q], sums[16, q], sums[17, q], xq, yr, v
            )
            fw = sums[1, q]
            pv = sums[6, q]
            m[0, r, q, 0] = w0
            m[0, r, q, 1] = wx
            m[0, r, q, 2] = wy
            m[0, r, q, 3] = wxx
            m[1, r, q, 0] = wxy
            m[1, r, q, 1] = wyy
            m[1, r, q, 2] = fw
            m[1, r, q, 3] = fw * xq + sums[10, q]
            m[2, r, q, 0] = fw * yr + sums[11, q]
            m[2, r, q, 1] = c0
            m[2, r, q, 2] = cx
            m[2, r, q, 3] = cy
            m[3, r, q, 0] = cxx
            m[3, r, q, 1] = cxy
            m[3, r, q, 2] = cyy
            m[3, r, q, 3] = p0
            m[4, r, q, 0] = px
            m[4, r, q, 1] = py
            m[4, r, q, 2] = pxx
            m[4, r, q, 3] = pxy
            m[5, r, q, 0] = pyy
            m[5, r, q, 1] = pv
            m[5, r, q, 2] = pv * xq + sums[18, q]
            m[5, r, q, 3] = pv * yr + sums[19, q]
            m[6, r, q, 0] = sums[2, q]
            m[6, r, q, 1] = sums[3, q]
            m[6, r, q, 2] = 0.0
            m[6, r, q, 3] = 0.0


@numba.njit(inline="always", error_model="numpy")
def _centred(s0, sx, sy, sxx, sxy, syy, xp, yp):
    # Window sums of A (x - xp)^i (y - yp)^j, i + j <= 2, from those of A x^i y^j.
    mx = sx - xp * s0
    my = sy - yp * s0
    mxx = sxx - 2.0 * xp * sx + xp * xp * s0
    mxy = sxy - xp * sy - yp * sx + xp * yp * s0
    myy = syy - 2.0 * yp * sy + yp * yp * s0
    return s0, mx, my, mxx, mxy, myy


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _affine_solve_kernel(w, x, y, c, s, correlation, sigma_t2, out):
    # w (7, H, W, 4) window sums, channel 4 g + c of AFFINE_MOMENTS; out (5, H, W) as
    # _directional_solve_kernel, for y = g_e (a + b . X) + g_p (c0 + c . X): the across-flow
    # block (c0, cx, cy) is eliminated by its Schur complement, leaving a 3 x 3 system in
    # (a, bx, by); s^2 = max(rss / max(n - 6, 1), sigma_t^2). Where the across block is
    # singular (no across gradient in the window) it falls back to a constant c, and to no c
    # where there is no across gradient at all.
    height, width = out.shape[1:]
    cc = c * c
    cs2 = 2.0 * c * s
    ss = s * s
    for r in range(height):
        yp = y[r]
        # The box filters' interleaved output, read in place (this loop does not vectorise,
        # so a planar copy would only cost time).
        v0, v1, v2, v3, v4, v5, v6 = w[0, r], w[1, r], w[2, r], w[3, r], w[4, r], w[5, r], w[6, r]
        orow = out[:, r, :]
        for q in range(width):
            xp = x[q]
            e00, e10, e01, e20, e11, e02 = _centred(
                v0[q, 0], v0[q, 1], v0[q, 2], v0[q, 3], v1[q, 0], v1[q, 1], xp, yp
            )
            f0 = v1[q, 2]
            f1 = v1[q, 3] - xp * f0
            f2 = v2[q, 0] - yp * f0
            k00, k10, k01, k20, k11, k02 = _centred(
                v2[q, 1], v2[q, 2], v2[q, 3], v3[q, 0], v3[q, 1], v3[q, 2], xp, yp
            )
            p00, p10, p01, p20, p11, p02 = _centred(
                v3[q, 3], v4[q, 0], v4[q, 1], v4[q, 2], v4[q, 3], v5[q, 0], xp, yp
            )
            h0 = v5[q, 1]
            h1 = v5[q, 2] - xp * h0
            h2 = v5[q, 3] - yp * h0
            qq = v6[q, 0]
            n = v6[q, 1]
            # Inverse of the across block P (symmetric 3 x 3) by cofactors.
            q00 = p20 * p02 - p11 * p11
            q01 = -(p10 * p02 - p11 * p01)
            q02 = p10 * p11 - p20 * p01
            q11 = p00 * p02 - p01 * p01
            q12 = -(p00 * p11 - p10 * p01)
            q22 = p00 * p20 - p10 * p10
            det_p = p00 * q00 + p10 * q01 + p01 * q02
            diag_p = p00 * p20 * p02
            some = p00 > 1e-12 * max(e00, 1e-300)
            full = some & (diag_p > 0) & (det_p > 1e-9 * diag_p)
            # Every value computed, then selected (a conditional division is a branch, and a
            # branch keeps the loop from vectorising).
            inv_p = 1.0 / det_p
            inv_p = inv_p if full else 0.0
            inv_p00 = 1.0 / p00
            inv_p00 = inv_p00 if some else 0.0
            i00 = q00 * inv_p
            i00 = i00 if full else inv_p00
            i01 = q01 * inv_p
            i02 = q02 * inv_p
            i11 = q11 * inv_p
            i12 = q12 * inv_p
            i22 = q22 * inv_p
            # T = K P^-1 (K: the along-across block, symmetric in the basis 1, X, Y).
            t00 = k00 * i00 + k10 * i01 + k01 * i02
            t01 = k00 * i01 + k10 * i11 + k01 * i12
            t02 = k00 * i02 + k10 * i12 + k01 * i22
            t10 = k10 * i00 + k20 * i01 + k11 * i02
            t11 = k10 * i01 + k20 * i11 + k11 * i12
            t12 = k10 * i02 + k20 * i12 + k11 * i22
            t20 = k01 * i00 + k11 * i01 + k02 * i02
            t21 = k01 * i01 + k11 * i11 + k02 * i12
            t22 = k01 * i02 + k11 * i12 + k02 * i22
            # Schur complement A = E - T K and r' = f - T h.
            a00 = e00 - (t00 * k00 + t01 * k10 + t02 * k01)
            a01 = e10 - (t00 * k10 + t01 * k20 + t02 * k11)
            a02 = e01 - (t00 * k01 + t01 * k11 + t02 * k02)
            a11 = e20 - (t10 * k10 + t11 * k20 + t12 * k11)
            a12 = e11 - (t10 * k01 + t11 * k11 + t12 * k02)
            a22 = e02 - (t20 * k01 + t21 * k11 + t22 * k02)
            b0 = f0 - (t00 * h0 + t01 * h1 + t02 * h2)
            b1 = f1 - (t10 * h0 + t11 * h1 + t12 * h2)
            b2 = f2 - (t20 * h0 + t21 * h1 + t22 * h2)
            m00 = a11 * a22 - a12 * a12
            m01 = -(a01 * a22 - a12 * a02)
            m02 = a01 * a12 - a11 * a02
            m11 = a00 * a22 - a02 * a02
            m12 = -(a00 * a12 - a01 * a02)
            m22 = a00 * a11 - a01 * a01
            det = a00 * m00 + a01 * m01 + a02 * m02
            scale = a00 * a11 * a22
            ok = (n >= 6) & (scale > 0) & (det > 1e-9 * scale)
            inv_det = 1.0 / det
            inv_det = inv_det if ok else np.nan
            a = (m00 * b0 + m01 * b1 + m02 * b2) * inv_det
            bx = (m01 * b0 + m11 * b1 + m12 * b2) * inv_det
            by = (m02 * b0 + m12 * b1 + m22 * b2) * inv_det
            # The across parameters: P^-1 (h - K theta).
            u0 = h0 - (k00 * a + k10 * bx + k01 * by)
            u1 = h1 - (k10 * a + k20 * bx + k11 * by)
            u2 = h2 - (k01 * a + k11 * bx + k02 * by)
            g0 = i00 * u0 + i01 * u1 + i02 * u2
            g1 = i01 * u0 + i11 * u1 + i12 * u2
            g2 = i02 * u0 + i12 * u1 + i22 * u2
            rss = qq - (a * f0 + bx * f1 + by * f2 + g0 * h0 + g1 * h1 + g2 * h2)
            rss = rss if (rss != rss) else max(rss, 0.0)
            s2 = _nan_max(rss / max(n - 6.0, 1.0), sigma_t2)
            slope = (cc * m11 + cs2 * m12 + ss * m22) * inv_det
            var_d = correlation * s2 * slope
            var_a = correlation * s2 * m00 * inv_det
            orow[0, q] = c * bx + s * by
            orow[1, q] = np.sqrt(_nan_max(var_d, 0.0))
            orow[2, q] = a
            orow[3, q] = np.sqrt(_nan_max(var_a, 0.0))
            orow[4, q] = n


def _window_sums(
    blocks: np.ndarray, j: int, x, y, window_px: int, moments, window, planar, v: float = 0.0
):
    """Window sums ``planar`` (4 G, H, W) of direction j's moment images (``moments``,
    ``window``: (G, H, W, 4) scratch arrays for the 4-channel box filters; G = 4: the 16 images
    of the constant across-flow fit, G = 7: the 26 of the affine one, :data:`AFFINE_MOMENTS`)."""
    groups = moments.shape[0]
    if groups == 4:
        _moment_images_kernel(blocks, j, x, y, v, moments)
    else:
        _moment_images_affine_kernel(blocks, j, x, y, v, moments)
    for g in range(groups):
        cv2.boxFilter(
            moments[g],
            cv2.CV_64F,
            (window_px, window_px),
            dst=window[g],
            normalize=False,
            borderType=cv2.BORDER_CONSTANT,
        )
    if groups == 4:
        _planar_kernel(window, planar)


# The 26 moment images of the affine across-flow fit (then two zero channels), in the order of
# _moment_images_affine_kernel: the per-block sums of BLOCK_SUMS times 1, x, y, x^2, x y, y^2.
AFFINE_MOMENTS = (
    *(f"w{m}" for m in ("", "x", "y", "xx", "xy", "yy")),
    *(f"value{m}" for m in ("", "x", "y")),
    *(f"cross{m}" for m in ("", "x", "y", "xx", "xy", "yy")),
    *(f"perp_weight{m}" for m in ("", "x", "y", "xx", "xy", "yy")),
    *(f"perp_value{m}" for m in ("", "x", "y")),
    "square",
    "n",
)


def _check_window(window_px: int) -> None:
    if window_px < 1 or window_px % 2 == 0:
        raise ValueError(f"window_px must be a positive odd integer, got {window_px!r}")


DIRECTIONAL_FIT = ("d", "d_se", "a", "a_se", "n")


def directional_fits(
    blocks: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    window_px: int,
    phis: np.ndarray,
    correlation: float,
    sigma_t: float,
    *,
    affine_across: bool = True,
    offset_variance: float = 0.0,
) -> np.ndarray:
    """Windowed fits of every direction from :func:`accumulate_blocks`' sums, with stderrs.

    ``blocks`` ``(H, n_phi, 7, W)``; ``x`` ``(W,)``, ``y`` ``(H,)`` the coordinates; ``phis``
    ``(n_phi,)``. Returns ``(5, n_phi, H, W)`` float64 in :data:`DIRECTIONAL_FIT` order:
    ``D_phi = cos phi bx + sin phi by``, its standard error ``sqrt(C s^2 e^T (M^-1)_slope e)``,
    the offset a, its standard error ``sqrt(C s^2 (M^-1)_aa)``, and the window's sample count,
    with ``s^2 = max(rss / max(n - p, 1), sigma_t^2)`` (C = ``correlation``; divergence.detector's
    error model). NaN where singular. ``affine_across``: the across-flow is affine over the
    window (p = 6 parameters; the oracle is ``windowed_fit_affine_across`` of
    tests/_fit_oracles.py), else constant (p = 4; ``windowed_affine_fit``). ``offset_variance``:
    ``sum dx^2`` per sample of the offsets from the block centres (:data:`POOL2_OFFSET_VARIANCE`
    for blocks of :func:`accumulate_blocks` with pool 2, 0 with pool 1): with the offset moments
    of :data:`BLOCK_SUMS` every sample then sits at its own position.
    """
    _check_window(window_px)
    blocks = np.ascontiguousarray(blocks, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    height, n_phi, _, width = blocks.shape
    groups = 7 if affine_across else 4
    moments = np.empty((groups, height, width, 4))
    window = np.empty_like(moments)
    planar = np.empty((16, height, width)) if not affine_across else None
    solve = _affine_solve_kernel if affine_across else _directional_solve_kernel
    out = np.empty((5, n_phi, height, width))
    one = np.empty((5, height, width))  # C-contiguous: the kernel's rows then vectorise
    for j, phi in enumerate(np.asarray(phis, dtype=np.float64)):
        _window_sums(blocks, j, x, y, window_px, moments, window, planar, float(offset_variance))
        solve(
            planar if not affine_across else window,
            x,
            y,
            float(np.cos(phi)),
            float(np.sin(phi)),
            float(correlation),
            float(sigma_t) ** 2,
            one,
        )
        out[:, j] = one
    return out


# ----------------------------------------------------------------------------- back to pixels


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


# ----------------------------------------------------------------------------- small passes
# Compiled versions of what were a dozen full-image numpy expressions each (same formulas, same
# order of operations): the detector's region, flow-from-offsets and finishing steps.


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
def _offset_terms_kernel(a, a_se, enough, cos_phi, sin_phi, terms):
    # terms (5, H, W): sum_j w c^2, w c s, w s^2, w a c, w a s with w = 1 / a_se^2 where the
    # direction has enough data (and a_se > 0), else 0; summed over j in order.
    n_phi, height, width = a.shape
    for r in range(height):
        for q in range(width):
            t0 = t1 = t2 = t3 = t4 = 0.0
            for j in range(n_phi):
                se = a_se[j, r, q]
                use = enough[j, r, q] and se > 0
                w = 1.0 / se**2 if use else 0.0
                v = a[j, r, q] if w > 0 else 0.0
                c = cos_phi[j]
                s = sin_phi[j]
                t0 += w * c * c
                t1 += w * c * s
                t2 += w * s * s
                t3 += w * v * c
                t4 += w * v * s
            terms[0, r, q] = t0
            terms[1, r, q] = t1
            terms[2, r, q] = t2
            terms[3, r, q] = t3
            terms[4, r, q] = t4


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _offset_solve_kernel(terms, todo, flow):
    # The 2 x 2 normal equations where still ``todo`` and well conditioned; clears todo there.
    height, width = todo.shape
    for r in range(height):
        for q in range(width):
            if not todo[r, q]:
                continue
            axx = terms[0, r, q]
            axy = terms[1, r, q]
            ayy = terms[2, r, q]
            bx = terms[3, r, q]
            by = terms[4, r, q]
            det = axx * ayy - axy * axy
            if det > 1e-9 * max(axx * ayy, 1e-300) and axx * ayy > 0:
                flow[0, r, q] = (ayy * bx - axy * by) / det
                flow[1, r, q] = (axx * by - axy * bx) / det
                todo[r, q] = False


def flow_from_offsets(
    a: np.ndarray, a_se: np.ndarray, enough: np.ndarray, phis: np.ndarray, spread_px: int
) -> np.ndarray:
    """Local mean flow ``(2, H, W)`` from per-direction offsets ``a_phi = e_phi . w``.

    ``a``, ``a_se``, ``enough`` ``(n_phi, H, W)``. Weighted least squares over the directions
    with enough data (weights ``1 / a_se^2``); where that is singular the normal equations are
    summed over a ``spread_px`` square first (normalised convolution), then over the image; zero
    flow where even that fails.
    """
    a = np.ascontiguousarray(a, dtype=np.float64)
    a_se = np.ascontiguousarray(a_se, dtype=np.float64)
    enough = np.ascontiguousarray(enough, dtype=bool)
    height, width = a.shape[1:]
    terms = np.empty((5, height, width))
    _offset_terms_kernel(a, a_se, enough, np.cos(phis), np.sin(phis), terms)
    flow = np.zeros((2, height, width))
    todo = np.ones((height, width), dtype=bool)
    _offset_solve_kernel(terms, todo, flow)
    if todo.any():
        spread = np.stack([box_sum(t, spread_px) for t in terms])
        _offset_solve_kernel(spread, todo, flow)
    if todo.any():
        whole = np.stack([np.full((height, width), t.sum()) for t in terms])
        _offset_solve_kernel(whole, todo, flow)
    return flow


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
