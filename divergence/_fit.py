"""Private: the detector's windowed weighted least squares, from block sums to D_phi and the flow.

:func:`directional_fits` turns the per-block sums of
:func:`divergence._accumulation.accumulate_blocks` into, for every direction, the moment images of
the window's fit (:data:`AFFINE_MOMENTS` for the affine across-flow), their window sums (4-channel
``cv2.boxFilter`` passes; :func:`box_sum` is the one-image form) and the closed-form solve of
every window: D_phi, the offset a, their standard errors and the sample count, in
:data:`DIRECTIONAL_FIT` order. :func:`flow_from_offsets` solves the per-direction offsets for the
local mean flow (weighted least squares over the directions). Everything is float64 (the windowed
sums of ``w x^2`` cancel badly in float32); the moment images and the solves are Numba kernels
(single-threaded, compiled on first use and cached on disk), which tests/test_detector_fast.py
checks against the plain numpy fits of tests/_fit_oracles.py."""

from __future__ import annotations

import cv2
import numba
import numpy as np


def box_sum(image: np.ndarray, window_px: int) -> np.ndarray:
    """Sum over a ``window_px`` square centred on each pixel; outside the image counts as 0."""
    return cv2.boxFilter(
        image,
        cv2.CV_64F,
        (window_px, window_px),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )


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
    """Windowed fits of every direction from the block sums, with stderrs.

    ``blocks`` ``(H, n_phi, N_BLOCK_SUMS, W)``, the sums of
    :func:`divergence._accumulation.accumulate_blocks` in
    :data:`divergence._accumulation.BLOCK_SUMS` order; ``x`` ``(W,)``, ``y`` ``(H,)`` the
    coordinates; ``phis`` ``(n_phi,)``. Returns ``(5, n_phi, H, W)`` float64 in
    :data:`DIRECTIONAL_FIT` order:
    ``D_phi = cos phi bx + sin phi by``, its standard error ``sqrt(C s^2 e^T (M^-1)_slope e)``,
    the offset a, its standard error ``sqrt(C s^2 (M^-1)_aa)``, and the window's sample count,
    with ``s^2 = max(rss / max(n - p, 1), sigma_t^2)`` (C = ``correlation``; divergence.detector's
    error model). NaN where singular. ``affine_across``: the across-flow is affine over the
    window (p = 6 parameters; the oracle is ``windowed_fit_affine_across`` of
    tests/_fit_oracles.py), else constant (p = 4; ``windowed_affine_fit``). ``offset_variance``:
    ``sum dx^2`` per sample of the offsets from the block centres
    (:func:`divergence._accumulation.offset_variance` of the pool the blocks were summed with):
    with the offset moments of the block sums every sample then sits at its own position.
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
