"""Private: the detector's windowed weighted least squares, from block sums to D_phi and the flow.

:func:`directional_fits` turns the per-block sums of
:func:`divergence._accumulation.accumulate_blocks` into, for every direction, the moment images of
the window's fit (:data:`AFFINE_MOMENTS` for the affine across-flow), their window sums and the
closed-form solve of every window: D_phi, the offset a, their standard errors and the sample count,
in :data:`DIRECTIONAL_FIT` order. It is one Numba kernel (single-threaded, compiled on first use and
cached on disk) that moves down the block rows: each row's moment images are made once and summed
along the row, and the window sums are kept as running sums over the window's rows, so that the
moment images never exist as whole images. :func:`box_sum` is a plain window sum (cv2.boxFilter),
for the data-sufficiency test and the oracles. :func:`flow_from_offsets` solves the per-direction
offsets for the local mean flow (weighted least squares over the directions). Everything is float64
(the windowed sums of ``w x^2`` cancel badly in float32); tests/test_detector_fast.py checks the
kernels against the plain numpy fits of tests/_fit_oracles.py."""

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
def _linear_rows(a0, adx, ady, x, yr, dst, first, off):
    # Over a block row, channel by channel: the block sums a0 of A, sum A x and sum A y of its
    # samples at their own positions x = X + dx (a0 X + sum A dx, a0 Y + sum A dy), into
    # dst[first + i, off + q] for block q (one output row per loop: the loops vectorise).
    width = x.shape[0]
    d = dst[first, off : off + width]
    for q in range(width):
        d[q] = a0[q]
    d = dst[first + 1, off : off + width]
    for q in range(width):
        d[q] = a0[q] * x[q] + adx[q]
    d = dst[first + 2, off : off + width]
    for q in range(width):
        d[q] = a0[q] * yr + ady[q]


@numba.njit(inline="always", error_model="numpy")
def _exact_rows(a0, adx, ady, adxdy, x, yr, v, dst, first, off):
    # _linear_rows and the second moments sum A x^2, sum A x y, sum A y^2 (from sum A dx dy and
    # sum A dx^2 = sum A dy^2 = v a0), into dst[first .. first + 5].
    _linear_rows(a0, adx, ady, x, yr, dst, first, off)
    width = x.shape[0]
    d = dst[first + 3, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (x[q] * x[q] + v) + 2.0 * x[q] * adx[q]
    d = dst[first + 4, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (x[q] * yr) + x[q] * ady[q] + yr * adx[q] + adxdy[q]
    d = dst[first + 5, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (yr * yr + v) + 2.0 * yr * ady[q]


@numba.njit(inline="always", error_model="numpy")
def _copy_row(src, dst, channel, off):
    width = src.shape[0]
    d = dst[channel, off : off + width]
    for q in range(width):
        d[q] = src[q]


@numba.njit(inline="always", error_model="numpy")
def _moment_rows(sums, x, yr, v, affine, dst, off):
    # The moment images of one block row, ``sums`` (N_BLOCK_SUMS, W) in BLOCK_SUMS order, into
    # dst[:, off : off + W]: every sample at its own position (the offset moments). The 16 of
    # the constant across-flow fit, in the order _solve_sums takes them, or the 26 of the
    # affine one (AFFINE_MOMENTS).
    _exact_rows(sums[0], sums[7], sums[8], sums[9], x, yr, v, dst, 0, off)
    _linear_rows(sums[1], sums[10], sums[11], x, yr, dst, 6, off)
    if affine:
        _exact_rows(sums[4], sums[12], sums[13], sums[14], x, yr, v, dst, 9, off)
        _exact_rows(sums[5], sums[15], sums[16], sums[17], x, yr, v, dst, 15, off)
        _linear_rows(sums[6], sums[18], sums[19], x, yr, dst, 21, off)
        _copy_row(sums[2], dst, 24, off)
        _copy_row(sums[3], dst, 25, off)
    else:
        _linear_rows(sums[4], sums[12], sums[13], x, yr, dst, 9, off)
        _copy_row(sums[5], dst, 12, off)
        _copy_row(sums[6], dst, 13, off)
        _copy_row(sums[2], dst, 14, off)
        _copy_row(sums[3], dst, 15, off)


@numba.njit(inline="always", error_model="numpy")
def _cofactors3(a00, a01, a02, a11, a12, a22):
    # The cofactors (m00, m01, m02, m11, m12, m22) and the determinant of the symmetric 3 x 3
    # matrix [[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]].
    m00 = a11 * a22 - a12 * a12
    m01 = -(a01 * a22 - a12 * a02)
    m02 = a01 * a12 - a11 * a02
    m11 = a00 * a22 - a02 * a02
    m12 = -(a00 * a12 - a01 * a02)
    m22 = a00 * a11 - a01 * a01
    return m00, m01, m02, m11, m12, m22, a00 * m00 + a01 * m01 + a02 * m02


@numba.njit(inline="always", error_model="numpy")
def _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, enough_n):
    # The symmetric 3 x 3 system A (a, bx, by) = b by cofactors: (a, bx, by) and the diagonal
    # and (x, y) entries of A^-1 (aa, xx, xy, yy); NaN where A is singular (det <= 1e-9 of the
    # diagonal's product) or the window's count is short (not enough_n).
    m00, m01, m02, m11, m12, m22, det = _cofactors3(a00, a01, a02, a11, a12, a22)
    scale = a00 * a11 * a22
    ok = enough_n & (scale > 0) & (det > 1e-9 * scale)
    inv_det = 1.0 / det
    inv_det = inv_det if ok else np.nan
    a = (m00 * b0 + m01 * b1 + m02 * b2) * inv_det
    bx = (m01 * b0 + m11 * b1 + m12 * b2) * inv_det
    by = (m02 * b0 + m12 * b1 + m22 * b2) * inv_det
    return a, bx, by, m00 * inv_det, m11 * inv_det, m12 * inv_det, m22 * inv_det


@numba.njit(inline="always", error_model="numpy")
def _solve_sums(s0, sx, sy, sxx, sxy, syy, f0, fx, fy, c0, cx, cy, pp, hv, qq, n, xp, yp):
    # One window: its 16 window sums (_moment_rows' constant across-flow images, in order) and
    # centre (xp, yp). Returns windowed_affine_fit's (tests/_fit_oracles.py) a, bx, by, m_inv_aa,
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
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, n >= 4)
    c = (hv - c0 * a - kx * bx - ky * by) * ip
    rss = qq - (a * f0 + bx * rx + by * ry + c * hv)
    rss = rss if (rss != rss) else max(rss, 0.0)  # NaN stays NaN
    return a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, n


@numba.njit(inline="always", error_model="numpy")
def _nan_max(value, floor):
    # np.maximum: NaN propagates (Python's max would return the floor).
    return value if (value > floor) | (value != value) else floor


@numba.njit(inline="always", error_model="numpy")
def _centred(s0, sx, sy, sxx, sxy, syy, xp, yp):
    # Window sums of A (x - xp)^i (y - yp)^j, i + j <= 2, from those of A x^i y^j.
    mx = sx - xp * s0
    my = sy - yp * s0
    mxx = sxx - 2.0 * xp * sx + xp * xp * s0
    mxy = sxy - xp * sy - yp * sx + xp * yp * s0
    myy = syy - 2.0 * yp * sy + yp * yp * s0
    return s0, mx, my, mxx, mxy, myy


@numba.njit(inline="always", error_model="numpy")
def _affine_solve_sums(w, q, xp, yp):
    # One window of the affine across-flow fit, y = g_e (a + b . X) + g_p (c0 + c . X): w (26, W)
    # the window sums of a row (AFFINE_MOMENTS order), q the window, (xp, yp) its centre. The
    # across-flow block (c0, cx, cy) is eliminated by its Schur complement, leaving a 3 x 3
    # system in (a, bx, by). Where the across block is singular (no across gradient in the
    # window) it falls back to a constant c, and to no c where there is no across gradient at
    # all. Returns a, bx, by, m_inv_aa, m_inv_xx, m_inv_xy, m_inv_yy, rss, n (the oracle:
    # windowed_fit_affine_across of tests/_fit_oracles.py).
    e00, e10, e01, e20, e11, e02 = _centred(
        w[0, q], w[1, q], w[2, q], w[3, q], w[4, q], w[5, q], xp, yp
    )
    f0 = w[6, q]
    f1 = w[7, q] - xp * f0
    f2 = w[8, q] - yp * f0
    k00, k10, k01, k20, k11, k02 = _centred(
        w[9, q], w[10, q], w[11, q], w[12, q], w[13, q], w[14, q], xp, yp
    )
    p00, p10, p01, p20, p11, p02 = _centred(
        w[15, q], w[16, q], w[17, q], w[18, q], w[19, q], w[20, q], xp, yp
    )
    h0 = w[21, q]
    h1 = w[22, q] - xp * h0
    h2 = w[23, q] - yp * h0
    qq = w[24, q]
    n = w[25, q]
    # Inverse of the across block P (symmetric 3 x 3) by cofactors.
    q00, q01, q02, q11, q12, q22, det_p = _cofactors3(p00, p10, p01, p20, p11, p02)
    diag_p = p00 * p20 * p02
    some = p00 > 1e-12 * max(e00, 1e-300)
    full = some & (diag_p > 0) & (det_p > 1e-9 * diag_p)
    # Every value computed, then selected (a conditional division is a branch).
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
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, n >= 6)
    # The across parameters: P^-1 (h - K theta).
    u0 = h0 - (k00 * a + k10 * bx + k01 * by)
    u1 = h1 - (k10 * a + k20 * bx + k11 * by)
    u2 = h2 - (k01 * a + k11 * bx + k02 * by)
    g0 = i00 * u0 + i01 * u1 + i02 * u2
    g1 = i01 * u0 + i11 * u1 + i12 * u2
    g2 = i02 * u0 + i12 * u1 + i22 * u2
    rss = qq - (a * f0 + bx * f1 + by * f2 + g0 * h0 + g1 * h1 + g2 * h2)
    rss = rss if (rss != rss) else max(rss, 0.0)
    return a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, n


# Akaike's penalty per parameter: the window-affine across-flow's two terms are kept where they
# lower the residual sum of squares by more than 2 x 2 C s^2 (divergence.detector, step 5).
ACROSS_TEST_PENALTY = 2.0


@numba.njit(inline="always", error_model="numpy")
def _across_test(
    w, q, xp, yp, correlation, sigma_t2, a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, s2, n
):
    # One window of the affine fit (its a, bx, by, M^-1 entries, rss and s^2, from the window
    # sums w (26, W)): where the two affine across terms lower the residual by at most
    # 2 ACROSS_TEST_PENALTY C s^2 (and the constant fit exists), the constant across-flow fit of
    # the same window sums (its 16 are among the affine fit's 26) and its s^2, else the affine.
    ca, cbx, cby, c_aa, c_xx, c_xy, c_yy, c_rss, _ = _solve_sums(
        w[0, q], w[1, q], w[2, q], w[3, q], w[4, q], w[5, q], w[6, q], w[7, q],
        w[8, q], w[9, q], w[10, q], w[11, q], w[15, q], w[21, q], w[24, q], w[25, q],
        xp, yp,
    )  # fmt: skip
    constant = (c_rss - rss <= 2.0 * ACROSS_TEST_PENALTY * correlation * s2) & (c_rss == c_rss)
    c_s2 = _nan_max(c_rss / max(n - 4.0, 1.0), sigma_t2)
    return (
        ca if constant else a,
        cbx if constant else bx,
        cby if constant else by,
        c_aa if constant else m_aa,
        c_xx if constant else m_xx,
        c_xy if constant else m_xy,
        c_yy if constant else m_yy,
        c_s2 if constant else s2,
    )


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _fits_kernel(
    blocks,
    x,
    y,
    half,
    cos_phi,
    sin_phi,
    v,
    correlation,
    sigma_t2,
    affine,
    test,
    want_d,
    want_a,
    out,
):
    # blocks (H, n_phi, N_BLOCK_SUMS, W) float64 in BLOCK_SUMS order; x (W,), y (H,) the block
    # centres; half: the window's half side in blocks; v the per-sample offset variance; out
    # (5, n_phi, H, W) in DIRECTIONAL_FIT order. Per direction, one pass down the block rows:
    # each row's moment images are computed once and summed along the row over the window
    # (zero outside the image, as cv2.boxFilter with BORDER_CONSTANT), kept in a ring of the
    # window's rows, and added to the running window sums as the window moves down (the row
    # leaving it subtracted), so everything stays in cache; then every window of the row is
    # solved. s^2 = max(rss / max(n - p, 1), sigma_t^2), p = 6 (affine) or 4 parameters, var =
    # correlation s^2 (M^-1 entry), the detector's error model (divergence.detector docstring).
    # want_d / want_a: D and its stderr / the offset a and its stderr are written (n always);
    # each pair is its own loop over the row's windows: a loop writing more than three output
    # rows does not vectorise (measured: 47 ns a window against 14 for the affine solve).
    # test (affine only): per window the affine across-flow's two terms are kept only where
    # they lower the residual by more than ACROSS_TEST_PENALTY C s^2; elsewhere the constant
    # across-flow fit of the same window sums (a subset of the affine fit's) is the answer.
    height, n_phi, _, width = blocks.shape
    n_m = 26 if affine else 16
    span = 2 * half + 1
    n_par = 6.0 if affine else 4.0
    padded = np.zeros((n_m, width + 2 * half))
    ring = np.zeros((span, n_m, width))
    window = np.zeros((n_m, width))
    for j in range(n_phi):
        c = cos_phi[j]
        s = sin_phi[j]
        cc = c * c
        cs2 = 2.0 * c * s
        ss = s * s
        ring[:] = 0.0
        window[:] = 0.0
        for r_in in range(height + half):
            slot = ring[r_in % span]  # the row r_in - span, leaving the window
            for m in range(n_m):
                wm = window[m]
                om = slot[m]
                for q in range(width):
                    wm[q] -= om[q]
            if r_in < height:
                _moment_rows(blocks[r_in, j], x, y[r_in], v, affine, padded, half)
                for m in range(n_m):
                    src = padded[m]
                    dst = slot[m]
                    for q in range(width):
                        dst[q] = src[q]
                    for u in range(1, span):
                        for q in range(width):
                            dst[q] += src[q + u]
                    wm = window[m]
                    for q in range(width):
                        wm[q] += dst[q]
            r = r_in - half
            if r < 0:
                continue
            yp = y[r]
            o0, o1, o2, o3, o4 = (
                out[0, j, r],
                out[1, j, r],
                out[2, j, r],
                out[3, j, r],
                out[4, j, r],
            )
            if affine:
                if want_d:
                    for q in range(width):
                        _, bx, by, _, m_xx, m_xy, m_yy, rss, n = _affine_solve_sums(
                            window, q, x[q], yp
                        )
                        s2 = _nan_max(rss / max(n - n_par, 1.0), sigma_t2)
                        if test:
                            _, bx, by, _, m_xx, m_xy, m_yy, s2 = _across_test(
                                window, q, x[q], yp, correlation, sigma_t2,
                                0.0, bx, by, 0.0, m_xx, m_xy, m_yy, rss, s2, n,
                            )  # fmt: skip
                        var_d = correlation * s2 * (cc * m_xx + cs2 * m_xy + ss * m_yy)
                        o0[q] = c * bx + s * by
                        o1[q] = np.sqrt(_nan_max(var_d, 0.0))
                        o4[q] = n
                if want_a:
                    for q in range(width):
                        a, _, _, m_aa, _, _, _, rss, n = _affine_solve_sums(window, q, x[q], yp)
                        s2 = _nan_max(rss / max(n - n_par, 1.0), sigma_t2)
                        if test:
                            a, _, _, m_aa, _, _, _, s2 = _across_test(
                                window, q, x[q], yp, correlation, sigma_t2,
                                a, 0.0, 0.0, m_aa, 0.0, 0.0, 0.0, rss, s2, n,
                            )  # fmt: skip
                        o2[q] = a
                        o3[q] = np.sqrt(_nan_max(correlation * s2 * m_aa, 0.0))
                        o4[q] = n
            else:
                w0, w1, w2, w3 = window[0], window[1], window[2], window[3]
                w4, w5, w6, w7 = window[4], window[5], window[6], window[7]
                w8, w9, w10, w11 = window[8], window[9], window[10], window[11]
                w12, w13, w14, w15 = window[12], window[13], window[14], window[15]
                if want_d:
                    for q in range(width):
                        _, bx, by, _, m_xx, m_xy, m_yy, rss, n = _solve_sums(
                            w0[q], w1[q], w2[q], w3[q], w4[q], w5[q], w6[q], w7[q],
                            w8[q], w9[q], w10[q], w11[q], w12[q], w13[q], w14[q], w15[q],
                            x[q], yp,
                        )  # fmt: skip
                        s2 = _nan_max(rss / max(n - n_par, 1.0), sigma_t2)
                        var_d = correlation * s2 * (cc * m_xx + cs2 * m_xy + ss * m_yy)
                        o0[q] = c * bx + s * by
                        o1[q] = np.sqrt(_nan_max(var_d, 0.0))
                        o4[q] = n
                if want_a:
                    for q in range(width):
                        a, _, _, m_aa, _, _, _, rss, n = _solve_sums(
                            w0[q], w1[q], w2[q], w3[q], w4[q], w5[q], w6[q], w7[q],
                            w8[q], w9[q], w10[q], w11[q], w12[q], w13[q], w14[q], w15[q],
                            x[q], yp,
                        )  # fmt: skip
                        s2 = _nan_max(rss / max(n - n_par, 1.0), sigma_t2)
                        o2[q] = a
                        o3[q] = np.sqrt(_nan_max(correlation * s2 * m_aa, 0.0))
                        o4[q] = n


# The 26 moment images of the affine across-flow fit, in the order of _moment_rows: the per-block
# sums of BLOCK_SUMS times 1, x, y, x^2, x y, y^2.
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
    across_test: bool = False,
    offset_variance: float = 0.0,
    solve_for: tuple[str, ...] = ("d", "a"),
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
    tests/_fit_oracles.py), else constant (p = 4; ``windowed_affine_fit``). ``across_test``
    (with ``affine_across``): per window the affine across-flow's two terms are kept only where
    they lower the residual sum of squares by more than ``2 ACROSS_TEST_PENALTY C s^2`` (Akaike's
    penalty of 2 per parameter, s^2 the affine fit's); elsewhere the results are the constant
    across-flow fit's (its s^2 with p = 4). ``offset_variance``:
    ``sum dx^2`` per sample of the offsets from the block centres
    (:func:`divergence._accumulation.offset_variance` of the pool the blocks were summed with):
    with the offset moments of the block sums every sample then sits at its own position.
    ``solve_for``: ``"d"`` (D and its stderr) and / or ``"a"`` (the offset and its stderr); what
    is not asked for is NaN (the count n is always there).
    """
    _check_window(window_px)
    blocks = np.ascontiguousarray(blocks, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    height, n_phi, _, width = blocks.shape
    phis = np.asarray(phis, dtype=np.float64)
    unknown = set(solve_for) - {"d", "a"}
    if unknown or not solve_for:
        raise ValueError(f"solve_for must name 'd' and / or 'a', got {solve_for!r}")
    out = np.empty((5, n_phi, height, width))
    if "d" not in solve_for:
        out[0:2] = np.nan
    if "a" not in solve_for:
        out[2:4] = np.nan
    _fits_kernel(
        blocks,
        x,
        y,
        window_px // 2,
        np.cos(phis),
        np.sin(phis),
        float(offset_variance),
        float(correlation),
        float(sigma_t) ** 2,
        bool(affine_across),
        bool(across_test) and bool(affine_across),
        "d" in solve_for,
        "a" in solve_for,
        out,
    )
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
