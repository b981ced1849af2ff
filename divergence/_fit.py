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

from divergence import _accumulation


def box_sum(image: np.ndarray, window_px: int) -> np.ndarray:
    """Sum over a ``window_px`` square centred on each pixel; outside the image counts as 0."""
    return cv2.boxFilter(
        image,
        cv2.CV_64F,
        (window_px, window_px),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )


@numba.njit(forceinline=True, error_model="numpy")
def _copy_row(src, dst, channel, off):
    width = src.shape[0]
    d = dst[channel, off : off + width]
    for q in range(width):
        d[q] = src[q]


@numba.njit(forceinline=True, error_model="numpy")
def _first_rows(a0, adx, ady, x, yr, dst, first, off):
    # Over a block row, channel by channel: sum A x and sum A y of the samples of A (block sums
    # a0) at their own positions x = X + dx (a0 X + sum A dx, a0 Y + sum A dy), into
    # dst[first + i, off + q] for block q (one output row per loop: the loops vectorise).
    width = x.shape[0]
    d = dst[first, off : off + width]
    for q in range(width):
        d[q] = a0[q] * x[q] + adx[q]
    d = dst[first + 1, off : off + width]
    for q in range(width):
        d[q] = a0[q] * yr + ady[q]


@numba.njit(forceinline=True, error_model="numpy")
def _second_rows(a0, adx, ady, adxdy, x, yr, v, dst, first, off):
    # The second moments sum A x^2, sum A x y, sum A y^2 (from sum A dx dy and sum A dx^2 =
    # sum A dy^2 = v a0), into dst[first .. first + 2].
    width = x.shape[0]
    d = dst[first, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (x[q] * x[q] + v) + 2.0 * x[q] * adx[q]
    d = dst[first + 1, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (x[q] * yr) + x[q] * ady[q] + yr * adx[q] + adxdy[q]
    d = dst[first + 2, off : off + width]
    for q in range(width):
        d[q] = a0[q] * (yr * yr + v) + 2.0 * yr * ady[q]


@numba.njit(forceinline=True, error_model="numpy")
def _linear_rows(a0, adx, ady, x, yr, dst, first, off):
    # The block sums a0 of A, then sum A x and sum A y (_first_rows), into dst[first .. first + 2].
    _copy_row(a0, dst, first, off)
    _first_rows(a0, adx, ady, x, yr, dst, first + 1, off)


@numba.njit(forceinline=True, error_model="numpy")
def _exact_rows(a0, adx, ady, adxdy, x, yr, v, dst, first, off):
    # _linear_rows and the second moments (_second_rows), into dst[first .. first + 5].
    _linear_rows(a0, adx, ady, x, yr, dst, first, off)
    _second_rows(a0, adx, ady, adxdy, x, yr, v, dst, first + 3, off)


@numba.njit(nogil=True, error_model="numpy")
def _combined_row(a, b, d_a, d_b, time, chains, out):
    # The window sums of two runs of frames (rows a, b (n_sums, W) of moment images) as one:
    # their sum, with the samples' times moved by d_a and d_b (tau' = tau - d: sum tau'^m p =
    # sum_k C(m, k) (-d)^(m - k) sum tau^k p; sum tau' p = sum tau p - d sum p, sum tau'^2 p =
    # sum tau^2 p - 2 d sum tau p + d^2 sum p, as divergence._accumulation's recentre_times does
    # to block sums), into out. ``chains`` (_MOMENT_CHAINS): per moment image that moves, the
    # power m and the indices of the same image weighted by tau^m .. tau^0; those beyond the
    # row's n_sums images are not in this fit.
    n_sums, width = a.shape
    for m in range(n_sums):
        am = a[m]
        bm = b[m]
        om = out[m]
        for q in range(width):
            om[q] = am[q] + bm[q]
    if not time:
        return
    for i in range(chains.shape[0]):
        m = chains[i, 0]
        if chains[i, 1] >= n_sums:
            continue
        om = out[chains[i, 1]]
        if m == 1:
            ap, bp = a[chains[i, 2]], b[chains[i, 2]]
            for q in range(width):
                om[q] -= d_a * ap[q] + d_b * bp[q]
        elif m == 2:
            at, ap, bt, bp = a[chains[i, 2]], a[chains[i, 3]], b[chains[i, 2]], b[chains[i, 3]]
            for q in range(width):
                om[q] += (d_a * d_a * ap[q] - 2.0 * d_a * at[q]) + (
                    d_b * d_b * bp[q] - 2.0 * d_b * bt[q]
                )
        else:
            for k in range(m):
                # the term of tau^k: C(m, k) (-d)^(m - k)
                binomial = _accumulation.binomial(m, k)
                ca = binomial * (-d_a) ** (m - k)
                cb = binomial * (-d_b) ** (m - k)
                ak, bk = a[chains[i, 1 + m - k]], b[chains[i, 1 + m - k]]
                for q in range(width):
                    om[q] += ca * ak[q] + cb * bk[q]


def combine_runs(a: np.ndarray, b: np.ndarray, d_a: float, d_b: float) -> np.ndarray:
    """The block sums ``(H, n_phi, n_sums, W)`` of two runs of frames as those of one: summed,
    with the samples' times (:data:`divergence._accumulation.ALL_SUMS`) first moved by ``d_a``
    and ``d_b`` frames (``tau' = tau - d``, :func:`divergence._accumulation.recentre_times`).
    :func:`directional_fits` with ``halves`` does the same to the moment images' window sums
    (:func:`_combined_row`)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"the runs' block sums must have one shape, got {a.shape} and {b.shape}")
    if a.shape[2] != _accumulation.N_TIME_BLOCK_SUMS:
        return a + b
    return _accumulation.recentre_times(a, d_a) + _accumulation.recentre_times(b, d_b)


@numba.njit(forceinline=True, error_model="numpy")
def _time_moment_rows(sums, x, yr, dst, off):
    # The 14 moment images of the time-slope terms (TIME_MOMENTS, after the affine fit's 26):
    # sum tau g_e^2, tau g_e g_p, tau g_p^2 times 1, x, y, then sum tau^2 g_e^2, tau^2 g_e g_p,
    # tau^2 g_p^2, tau g_e y, tau g_p y (``sums`` in divergence._accumulation.ALL_SUMS order).
    _linear_rows(sums[20], sums[28], sums[29], x, yr, dst, 26, off)
    _linear_rows(sums[22], sums[30], sums[31], x, yr, dst, 29, off)
    _linear_rows(sums[23], sums[32], sums[33], x, yr, dst, 32, off)
    _copy_row(sums[25], dst, 35, off)
    _copy_row(sums[26], dst, 36, off)
    _copy_row(sums[27], dst, 37, off)
    _copy_row(sums[21], dst, 38, off)
    _copy_row(sums[24], dst, 39, off)


_SUM = {name: i for i, name in enumerate(_accumulation.ALL_SUMS)}
_T_W, _T_W_DX, _T_W_DY, _T_W_DXDY = (_SUM[n] for n in ("t_w", "t_w_dx", "t_w_dy", "t_w_dxdy"))
_TT_W, _TT_W_DX, _TT_W_DY, _TT_W_DXDY = (
    _SUM[n] for n in ("tt_w", "tt_w_dx", "tt_w_dy", "tt_w_dxdy")
)
_TTT_W, _TTT_W_DX, _TTT_W_DY, _TTTT_W = (
    _SUM[n] for n in ("ttt_w", "ttt_w_dx", "ttt_w_dy", "tttt_w")
)
_T_CROSS, _T_CROSS_DX, _T_CROSS_DY, _T_CROSS_DXDY = (
    _SUM[n] for n in ("t_cross", "t_cross_dx", "t_cross_dy", "t_cross_dxdy")
)
_TT_CROSS, _TT_CROSS_DX, _TT_CROSS_DY, _TTT_CROSS = (
    _SUM[n] for n in ("tt_cross", "tt_cross_dx", "tt_cross_dy", "ttt_cross")
)
_T_VALUE, _T_VALUE_DX, _T_VALUE_DY, _TT_VALUE = (
    _SUM[n] for n in ("t_value", "t_value_dx", "t_value_dy", "tt_value")
)


@numba.njit(forceinline=True, error_model="numpy")
def _accel_moment_rows(sums, x, yr, v, dst, off):
    # The 21 moment images of the accelerating flow's terms (ACCEL_MOMENTS, after the 40 of
    # AFFINE_MOMENTS and TIME_MOMENTS), every sample at its own position.
    _second_rows(sums[_T_W], sums[_T_W_DX], sums[_T_W_DY], sums[_T_W_DXDY], x, yr, v, dst, 40, off)
    _first_rows(sums[_TT_W], sums[_TT_W_DX], sums[_TT_W_DY], x, yr, dst, 43, off)
    _second_rows(
        sums[_TT_W], sums[_TT_W_DX], sums[_TT_W_DY], sums[_TT_W_DXDY], x, yr, v, dst, 45, off
    )
    _linear_rows(sums[_TTT_W], sums[_TTT_W_DX], sums[_TTT_W_DY], x, yr, dst, 48, off)
    _copy_row(sums[_TTTT_W], dst, 51, off)
    _second_rows(
        sums[_T_CROSS], sums[_T_CROSS_DX], sums[_T_CROSS_DY], sums[_T_CROSS_DXDY], x, yr, v, dst,
        52, off,
    )  # fmt: skip
    _first_rows(sums[_TT_CROSS], sums[_TT_CROSS_DX], sums[_TT_CROSS_DY], x, yr, dst, 55, off)
    _copy_row(sums[_TTT_CROSS], dst, 57, off)
    _first_rows(sums[_T_VALUE], sums[_T_VALUE_DX], sums[_T_VALUE_DY], x, yr, dst, 58, off)
    _copy_row(sums[_TT_VALUE], dst, 60, off)


@numba.njit(forceinline=True, error_model="numpy")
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


@numba.njit(forceinline=True, error_model="numpy")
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


@numba.njit(forceinline=True, error_model="numpy")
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


@numba.njit(forceinline=True, error_model="numpy")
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


@numba.njit(forceinline=True, error_model="numpy")
def _nan_max(value, floor):
    # np.maximum: NaN propagates (Python's max would return the floor).
    return value if (value > floor) | (value != value) else floor


@numba.njit(forceinline=True, error_model="numpy")
def _centred(s0, sx, sy, sxx, sxy, syy, xp, yp):
    # Window sums of A (x - xp)^i (y - yp)^j, i + j <= 2, from those of A x^i y^j.
    mx = sx - xp * s0
    my = sy - yp * s0
    mxx = sxx - 2.0 * xp * sx + xp * xp * s0
    mxy = sxy - xp * sy - yp * sx + xp * yp * s0
    myy = syy - 2.0 * yp * sy + yp * yp * s0
    return s0, mx, my, mxx, mxy, myy


@numba.njit(forceinline=True, error_model="numpy")
def _across_eliminated(w, q, xp, yp):
    # One window of the affine across-flow fit, y = g_e (a + b . X) + g_p (c0 + c . X), up to the
    # 3 x 3 system in (a, bx, by): w the window sums of a row (AFFINE_MOMENTS order first), q the
    # window, (xp, yp) its centre. The across-flow block (c0, cx, cy) P is eliminated by its
    # Schur complement. Where P is singular (no across gradient in the window) it falls back to
    # a constant c, and to no c where there is no across gradient at all. Returns the Schur
    # complement A and right-hand side b, the along-across block K, P^-1, T = K P^-1, the
    # centred right-hand sides f and h, the sum of y^2 and the count: what _affine_solve_sums
    # solves and _affine_pair extends with the time slopes.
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
    return (
        e00 - (t00 * k00 + t01 * k10 + t02 * k01),
        e10 - (t00 * k10 + t01 * k20 + t02 * k11),
        e01 - (t00 * k01 + t01 * k11 + t02 * k02),
        e20 - (t10 * k10 + t11 * k20 + t12 * k11),
        e11 - (t10 * k01 + t11 * k11 + t12 * k02),
        e02 - (t20 * k01 + t21 * k11 + t22 * k02),
        f0 - (t00 * h0 + t01 * h1 + t02 * h2),
        f1 - (t10 * h0 + t11 * h1 + t12 * h2),
        f2 - (t20 * h0 + t21 * h1 + t22 * h2),
        (k00, k10, k01, k20, k11, k02),
        (i00, i01, i02, i11, i12, i22),
        (t00, t01, t02, t10, t11, t12, t20, t21, t22),
        (f0, f1, f2, h0, h1, h2),
        w[24, q],
        w[25, q],
    )


@numba.njit(forceinline=True, error_model="numpy")
def _across_parameters(k, i, h0, h1, h2, a, bx, by, e0, e1, e2):
    # The across parameters P^-1 (h - K theta - e) of _across_eliminated's K and P^-1 (``k``,
    # ``i``), for theta = (a, bx, by), the right-hand side h and the other terms e (zero without
    # the time slopes).
    k00, k10, k01, k20, k11, k02 = k
    i00, i01, i02, i11, i12, i22 = i
    u0 = h0 - (k00 * a + k10 * bx + k01 * by) - e0
    u1 = h1 - (k10 * a + k20 * bx + k11 * by) - e1
    u2 = h2 - (k01 * a + k11 * bx + k02 * by) - e2
    return (
        i00 * u0 + i01 * u1 + i02 * u2,
        i01 * u0 + i11 * u1 + i12 * u2,
        i02 * u0 + i12 * u1 + i22 * u2,
    )


@numba.njit(forceinline=True, error_model="numpy")
def _affine_solve_sums(w, q, xp, yp):
    # One window of the affine across-flow fit, y = g_e (a + b . X) + g_p (c0 + c . X): w (26, W)
    # the window sums of a row (AFFINE_MOMENTS order), q the window, (xp, yp) its centre
    # (_across_eliminated, then the 3 x 3 solve). Returns a, bx, by, m_inv_aa, m_inv_xx,
    # m_inv_xy, m_inv_yy, rss, n (the oracle: windowed_fit_affine_across of
    # tests/_fit_oracles.py).
    a00, a01, a02, a11, a12, a22, b0, b1, b2, k, i, _, fh, qq, n = _across_eliminated(w, q, xp, yp)
    f0, f1, f2, h0, h1, h2 = fh
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, n >= 6)
    g0, g1, g2 = _across_parameters(k, i, h0, h1, h2, a, bx, by, 0.0, 0.0, 0.0)
    rss = qq - (a * f0 + bx * f1 + by * f2 + g0 * h0 + g1 * h1 + g2 * h2)
    rss = rss if (rss != rss) else max(rss, 0.0)
    return a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, n


@numba.njit(forceinline=True, error_model="numpy")
def _time_columns(w, q, xp, yp):
    # The time-slope terms' window sums about the centre (TIME_MOMENTS): U's and V's columns
    # (tau g_e^2, tau g_e g_p and tau g_p^2 times 1, X, Y), the time block and its right-hand
    # side.
    uw0 = w[26, q]
    uc0 = w[29, q]
    up0 = w[32, q]
    return (
        uw0, w[27, q] - xp * uw0, w[28, q] - yp * uw0,
        uc0, w[30, q] - xp * uc0, w[31, q] - yp * uc0,
        up0, w[33, q] - xp * up0, w[34, q] - yp * up0,
        w[35, q], w[36, q], w[37, q], w[38, q], w[39, q],
    )  # fmt: skip


@numba.njit(forceinline=True, error_model="numpy")
def _time_slopes_out(
    a00, a01, a02, a11, a12, a22, b0, b1, b2,
    v00, v10, v20, v01, v11, v21, c00, c01, c11, r0, r1, tww, enough_n,
):  # fmt: skip
    # The 2 x 2 time block eliminated from the system [[A, B], [B', C]] (theta, phi) = (b, r)
    # that is left once the across block is out: A' = A - B C^-1 B', b' = b - B C^-1 r, the
    # 3 x 3 solve for theta = (a, bx, by) (its inverse is the (a, bx, by) block of the whole
    # inverse), and the time slopes phi = C^-1 (r - B' theta). Where C is singular (no spread
    # of tau) the time slopes are dropped; where only the across-flow's is (no across gradient),
    # that one. Returns a, bx, by, m_aa, m_xx, m_xy, m_yy, a_t, c_t.
    det_c = c00 * c11 - c01 * c01
    prod_c = c00 * c11
    both = (prod_c > 0) & (det_c > 1e-9 * prod_c)
    one = (c00 > 1e-12 * max(tww, 1e-300)) & (not both)
    inv_c = 1.0 / det_c
    inv_c = inv_c if both else 0.0
    ci00 = c11 * inv_c
    ci01 = -c01 * inv_c
    ci11 = c00 * inv_c
    only = 1.0 / c00
    ci00 = only if one else ci00
    z00 = v00 * ci00 + v01 * ci01
    z01 = v00 * ci01 + v01 * ci11
    z10 = v10 * ci00 + v11 * ci01
    z11 = v10 * ci01 + v11 * ci11
    z20 = v20 * ci00 + v21 * ci01
    z21 = v20 * ci01 + v21 * ci11
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(
        a00 - (z00 * v00 + z01 * v01),
        a01 - (z00 * v10 + z01 * v11),
        a02 - (z00 * v20 + z01 * v21),
        a11 - (z10 * v10 + z11 * v11),
        a12 - (z10 * v20 + z11 * v21),
        a22 - (z20 * v20 + z21 * v21),
        b0 - (z00 * r0 + z01 * r1),
        b1 - (z10 * r0 + z11 * r1),
        b2 - (z20 * r0 + z21 * r1),
        enough_n,
    )
    s0 = r0 - (v00 * a + v10 * bx + v20 * by)
    s1 = r1 - (v01 * a + v11 * bx + v21 * by)
    return a, bx, by, m_aa, m_xx, m_xy, m_yy, ci00 * s0 + ci01 * s1, ci01 * s0 + ci11 * s1


@numba.njit(forceinline=True, error_model="numpy")
def _affine_pair(w, q, xp, yp):
    # One window of the affine across-flow fit (40 window sums w: AFFINE_MOMENTS, then
    # TIME_MOMENTS) without and with the time slopes (divergence.detector, step 13):
    # y = g_e (a + b . X [+ a_t tau]) + g_p (c0 + c . X [+ c_t tau]). The across block is
    # eliminated by its Schur complement once (as in _affine_solve_sums), then the time block
    # (_time_slopes_out). Returns (a, bx, by, m_aa, m_xx, m_xy, m_yy, rss) without, the same
    # with the time slopes, and n (the oracle: windowed_fit_changing_flow of
    # tests/_fit_oracles.py; without them, windowed_fit_affine_across).
    a00, a01, a02, a11, a12, a22, b0, b1, b2, k, i, t, fh, qq, n = _across_eliminated(w, q, xp, yp)
    i00, i01, i02, i11, i12, i22 = i
    t00, t01, t02, t10, t11, t12, t20, t21, t22 = t
    f0, f1, f2, h0, h1, h2 = fh
    uw0, uw1, uw2, uc0, uc1, uc2, up0, up1, up2, tww, twc, tcc, tv, tpv = _time_columns(
        w, q, xp, yp
    )
    # Without the time slopes (as _affine_solve_sums).
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, n >= 6)
    g0, g1, g2 = _across_parameters(k, i, h0, h1, h2, a, bx, by, 0.0, 0.0, 0.0)
    rss = qq - (a * f0 + bx * f1 + by * f2 + g0 * h0 + g1 * h1 + g2 * h2)
    rss = rss if (rss != rss) else max(rss, 0.0)
    # With them: B = U - T V, P^-1 V, C = T_t - V' P^-1 V and r = (tv, tpv) - V' P^-1 h.
    v00 = uw0 - (t00 * uc0 + t01 * uc1 + t02 * uc2)
    v10 = uw1 - (t10 * uc0 + t11 * uc1 + t12 * uc2)
    v20 = uw2 - (t20 * uc0 + t21 * uc1 + t22 * uc2)
    v01 = uc0 - (t00 * up0 + t01 * up1 + t02 * up2)
    v11 = uc1 - (t10 * up0 + t11 * up1 + t12 * up2)
    v21 = uc2 - (t20 * up0 + t21 * up1 + t22 * up2)
    l00 = i00 * uc0 + i01 * uc1 + i02 * uc2
    l10 = i01 * uc0 + i11 * uc1 + i12 * uc2
    l20 = i02 * uc0 + i12 * uc1 + i22 * uc2
    l01 = i00 * up0 + i01 * up1 + i02 * up2
    l11 = i01 * up0 + i11 * up1 + i12 * up2
    l21 = i02 * up0 + i12 * up1 + i22 * up2
    ta, tbx, tby, t_aa, t_xx, t_xy, t_yy, at, ct = _time_slopes_out(
        a00, a01, a02, a11, a12, a22, b0, b1, b2, v00, v10, v20, v01, v11, v21,
        tww - (uc0 * l00 + uc1 * l10 + uc2 * l20),
        twc - (uc0 * l01 + uc1 * l11 + uc2 * l21),
        tcc - (up0 * l01 + up1 * l11 + up2 * l21),
        tv - (l00 * h0 + l10 * h1 + l20 * h2),
        tpv - (l01 * h0 + l11 * h1 + l21 * h2),
        tww, n >= 8,
    )  # fmt: skip
    # The across parameters P^-1 (h - K' theta - V phi), for the residual.
    g0, g1, g2 = _across_parameters(
        k, i, h0, h1, h2, ta, tbx, tby,
        uc0 * at + up0 * ct, uc1 * at + up1 * ct, uc2 * at + up2 * ct,
    )  # fmt: skip
    t_rss = qq - (ta * f0 + tbx * f1 + tby * f2 + g0 * h0 + g1 * h1 + g2 * h2 + at * tv + ct * tpv)
    t_rss = t_rss if (t_rss != t_rss) else max(t_rss, 0.0)
    return (
        a, bx, by, m_aa, m_xx, m_xy, m_yy, rss,
        ta, tbx, tby, t_aa, t_xx, t_xy, t_yy, t_rss, n,
    )  # fmt: skip


@numba.njit(forceinline=True, error_model="numpy")
def _constant_pair(w, q, xp, yp):
    # _affine_pair with the constant across-flow, c0 [+ c_t tau] (its P is the scalar
    # sum g_p^2): (a, bx, by, m_aa, m_xx, m_xy, m_yy, rss) without and with the time slopes, n.
    e00, e10, e01, e20, e11, e02 = _centred(
        w[0, q], w[1, q], w[2, q], w[3, q], w[4, q], w[5, q], xp, yp
    )
    f0 = w[6, q]
    f1 = w[7, q] - xp * f0
    f2 = w[8, q] - yp * f0
    k0 = w[9, q]
    k1 = w[10, q] - xp * k0
    k2 = w[11, q] - yp * k0
    pp = w[15, q]
    h0 = w[21, q]
    qq = w[24, q]
    n = w[25, q]
    uw0, uw1, uw2, uc0, uc1, uc2, up0, _, _, tww, twc, tcc, tv, tpv = _time_columns(w, q, xp, yp)
    use = pp > 1e-12 * max(e00, 1e-300)
    ip = 1.0 / pp
    ip = ip if use else 0.0
    t0 = k0 * ip
    t1 = k1 * ip
    t2 = k2 * ip
    a00 = e00 - t0 * k0
    a01 = e10 - t0 * k1
    a02 = e01 - t0 * k2
    a11 = e20 - t1 * k1
    a12 = e11 - t1 * k2
    a22 = e02 - t2 * k2
    b0 = f0 - t0 * h0
    b1 = f1 - t1 * h0
    b2 = f2 - t2 * h0
    a, bx, by, m_aa, m_xx, m_xy, m_yy = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2, n >= 4)
    c = (h0 - k0 * a - k1 * bx - k2 * by) * ip
    rss = qq - (a * f0 + bx * f1 + by * f2 + c * h0)
    rss = rss if (rss != rss) else max(rss, 0.0)
    ta, tbx, tby, t_aa, t_xx, t_xy, t_yy, at, ct = _time_slopes_out(
        a00, a01, a02, a11, a12, a22, b0, b1, b2,
        uw0 - t0 * uc0, uw1 - t1 * uc0, uw2 - t2 * uc0,
        uc0 - t0 * up0, uc1 - t1 * up0, uc2 - t2 * up0,
        tww - uc0 * uc0 * ip, twc - uc0 * up0 * ip, tcc - up0 * up0 * ip,
        tv - uc0 * ip * h0, tpv - up0 * ip * h0,
        tww, n >= 6,
    )  # fmt: skip
    c = (h0 - k0 * ta - k1 * tbx - k2 * tby - uc0 * at - up0 * ct) * ip
    t_rss = qq - (ta * f0 + tbx * f1 + tby * f2 + c * h0 + at * tv + ct * tpv)
    t_rss = t_rss if (t_rss != t_rss) else max(t_rss, 0.0)
    return (
        a, bx, by, m_aa, m_xx, m_xy, m_yy, rss,
        ta, tbx, tby, t_aa, t_xx, t_xy, t_yy, t_rss, n,
    )  # fmt: skip


# Akaike's penalty per parameter: the window-affine across-flow's two terms are kept where they
# lower the residual sum of squares by more than 2 x 2 C s^2 (divergence.detector, step 5).
ACROSS_TEST_PENALTY = 2.0


@numba.njit(forceinline=True, error_model="numpy")
def _across_test(
    w, q, xp, yp, correlation, sigma_t2, a, bx, by, m_aa, m_xx, m_xy, m_yy, rss, s2, n, pen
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
    constant = (c_rss - rss <= 2.0 * pen * correlation * s2) & (c_rss == c_rss)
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


@numba.njit(forceinline=True, error_model="numpy")
def _challenge(best, unit, current, candidate, pen):
    # Akaike's choice, one candidate against the current fit: both are (a, bx, by, m_inv_aa,
    # m_inv_xx, m_inv_xy, m_inv_yy, rss, p); the candidate wins where its score rss / (C s^2) +
    # pen p (``unit`` = 1 / (C s^2)) is at most ``best`` (ties: the candidate,
    # the smaller model). Returns the new best score and fit.
    score = candidate[7] * unit + pen * candidate[8]
    take = (score <= best) & (candidate[7] == candidate[7])
    return (
        score if take else best,
        (
            candidate[0] if take else current[0],
            candidate[1] if take else current[1],
            candidate[2] if take else current[2],
            candidate[3] if take else current[3],
            candidate[4] if take else current[4],
            candidate[5] if take else current[5],
            candidate[6] if take else current[6],
            candidate[7] if take else current[7],
            candidate[8] if take else current[8],
        ),
    )


@numba.njit(forceinline=True, error_model="numpy")
def _first_choice(first, n, correlation, sigma_t2, pen):
    # The largest candidate (a, bx, by, m_inv_aa, .., rss, p): its s^2, 1 / (C s^2) and score.
    s2 = _nan_max(first[7] / max(n - first[8], 1.0), sigma_t2)
    unit = 1.0 / (correlation * s2)
    return s2, unit, first[7] * unit + pen * first[8]


@numba.njit(forceinline=True, error_model="numpy")
def _chosen_fit(fit, s2, p0, n, sigma_t2):
    # The chosen fit's a, bx, by, m_inv_aa, m_inv_xx, m_inv_xy, m_inv_yy, its own s^2 (the
    # largest candidate's where it is that one) and n.
    own = s2 if fit[8] == p0 else _nan_max(fit[7] / max(n - fit[8], 1.0), sigma_t2)
    return fit[0], fit[1], fit[2], fit[3], fit[4], fit[5], fit[6], own, n


@numba.njit(forceinline=True, error_model="numpy")
def _constant_sums(w, q, xp, yp):
    # The constant across-flow fit without the time slopes from the window sums w (its 16 are
    # among the 40): a, bx, by, m_inv_aa, m_inv_xx, m_inv_xy, m_inv_yy, rss.
    a, bx, by, aa, xx, xy, yy, rss, _ = _solve_sums(
        w[0, q], w[1, q], w[2, q], w[3, q], w[4, q], w[5, q], w[6, q], w[7, q],
        w[8, q], w[9, q], w[10, q], w[11, q], w[15, q], w[21, q], w[24, q], w[25, q],
        xp, yp,
    )  # fmt: skip
    return a, bx, by, aa, xx, xy, yy, rss


# The per-window choice of the fit with the samples' times (divergence.detector, steps 5 and 13),
# one function per candidate set, each compiled once and called (not inlined: inlined at every
# call site the fit kernel took 90 s to compile; the default path, the affine across-flow, has
# its own two vectorised loops in the kernel): the
# fit of least Akaike score ``rss / (C s^2) + ACROSS_TEST_PENALTY p`` (s^2 the largest
# candidate's) among the flow changing over the frames (time slopes) or not, with the affine
# across-flow (_time_choice_affine), with it and the constant one (_time_choice_tested: the
# across-flow test), or with the constant one (_time_choice_constant). Each returns a, bx, by,
# m_inv_aa, m_inv_xx, m_inv_xy, m_inv_yy, s^2 (the chosen fit's own, with its p parameters) and n.


@numba.njit(nogil=True, error_model="numpy")
def _time_choice_affine(w, q, xp, yp, correlation, sigma_t2, pen):
    a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, a, bx, by, aa, xx, xy, yy, rss, n = _affine_pair(
        w, q, xp, yp
    )
    fit = (a, bx, by, aa, xx, xy, yy, rss, 8.0)
    s2, unit, best = _first_choice(fit, n, correlation, sigma_t2, pen)
    best, fit = _challenge(best, unit, fit, (a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, 6.0), pen)
    return _chosen_fit(fit, s2, 8.0, n, sigma_t2)


@numba.njit(nogil=True, error_model="numpy")
def _time_choice_tested(w, q, xp, yp, correlation, sigma_t2, pen):
    a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, a, bx, by, aa, xx, xy, yy, rss, n = _affine_pair(
        w, q, xp, yp
    )
    a3, bx3, by3, aa3, xx3, xy3, yy3, rss3, a2, bx2, by2, aa2, xx2, xy2, yy2, rss2, _ = (
        _constant_pair(w, q, xp, yp)
    )
    fit = (a, bx, by, aa, xx, xy, yy, rss, 8.0)
    s2, unit, best = _first_choice(fit, n, correlation, sigma_t2, pen)
    best, fit = _challenge(best, unit, fit, (a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, 6.0), pen)
    best, fit = _challenge(best, unit, fit, (a2, bx2, by2, aa2, xx2, xy2, yy2, rss2, 6.0), pen)
    best, fit = _challenge(best, unit, fit, (a3, bx3, by3, aa3, xx3, xy3, yy3, rss3, 4.0), pen)
    return _chosen_fit(fit, s2, 8.0, n, sigma_t2)


@numba.njit(nogil=True, error_model="numpy")
def _time_choice_constant(w, q, xp, yp, correlation, sigma_t2, pen):
    a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, a, bx, by, aa, xx, xy, yy, rss, n = _constant_pair(
        w, q, xp, yp
    )
    fit = (a, bx, by, aa, xx, xy, yy, rss, 6.0)
    s2, unit, best = _first_choice(fit, n, correlation, sigma_t2, pen)
    best, fit = _challenge(best, unit, fit, (a1, bx1, by1, aa1, xx1, xy1, yy1, rss1, 4.0), pen)
    return _chosen_fit(fit, s2, 6.0, n, sigma_t2)


# The accelerating flow's fit (divergence.detector, step 15): y = g_e (a + b . X + a_t tau +
# (b_t . X) tau + a_tt tau^2) + g_p (c0 + c . X + c_t tau), 11 parameters in the order of its
# normal matrix, the slope (bx, by) last: a, a_t, a_tt, b_tx, b_ty, c0, cx, cy, c_t, bx, by.
# _ACCEL_PACKED[i, l] (i <= l) is the row of entry (i, l) in the packed upper triangle.
_N_ACCEL = 11


def _packed_rows(n: int) -> np.ndarray:
    out = np.full((n, n), -1, dtype=np.int64)
    for i in range(n):
        for k in range(i, n):
            out[i, k] = i * n - i * (i - 1) // 2 + (k - i)
    return out


_ACCEL_PACKED = _packed_rows(_N_ACCEL)
_N_PACKED = _N_ACCEL * (_N_ACCEL + 1) // 2


@numba.njit(forceinline=True, error_model="numpy")
def _accel_build(window, x, yp, build):
    # build (_N_PACKED + _N_ACCEL, W): the normal matrix's packed upper triangle and the
    # right-hand side of every window of the row, one loop per entry (the loops vectorise).
    width = x.shape[0]
    for r in range(_ACCEL_BUILD.shape[0]):
        kind = _ACCEL_BUILD[r, 0]
        d = build[r]
        s0 = window[_ACCEL_BUILD[r, 1]]
        if kind == 0:
            for q in range(width):
                d[q] = s0[q]
        elif kind == 1:
            s1 = window[_ACCEL_BUILD[r, 2]]
            for q in range(width):
                d[q] = s1[q] - x[q] * s0[q]
        elif kind == 2:
            s1 = window[_ACCEL_BUILD[r, 2]]
            for q in range(width):
                d[q] = s1[q] - yp * s0[q]
        elif kind == 3:
            sx = window[_ACCEL_BUILD[r, 2]]
            sxx = window[_ACCEL_BUILD[r, 3]]
            for q in range(width):
                d[q] = sxx[q] - 2.0 * x[q] * sx[q] + x[q] * x[q] * s0[q]
        elif kind == 4:
            sx = window[_ACCEL_BUILD[r, 2]]
            sy = window[_ACCEL_BUILD[r, 3]]
            sxy = window[_ACCEL_BUILD[r, 4]]
            for q in range(width):
                d[q] = sxy[q] - x[q] * sy[q] - yp * sx[q] + x[q] * yp * s0[q]
        else:
            sy = window[_ACCEL_BUILD[r, 2]]
            syy = window[_ACCEL_BUILD[r, 3]]
            for q in range(width):
                d[q] = syy[q] - 2.0 * yp * sy[q] + yp * yp * s0[q]


@numba.njit(nogil=True, error_model="numpy")
def _accelerating_row(window, x, yp, c, s, correlation, sigma_t2, pen, build, diag, d_row,
                      var_row, thr_row):  # fmt: skip
    # Every window of one block row: the accelerating flow's fit from its 61 window sums (the
    # moment images of AFFINE_MOMENTS, TIME_MOMENTS, ACCEL_MOMENTS), by a Cholesky factor
    # M = U^T U of its 11 x 11 normal matrix, vectorised over the row's windows (each loop
    # writes one row of the scratch ``build`` (77, W): the packed upper triangle of M, 66 rows,
    # then the right-hand side r, 11; and ``diag`` (11, W)). With
    # z = U^-T r: rss = sum y^2 - |z|^2, and as (bx, by) come last, their block of M^-1 is
    # (U_22^T U_22)^-1 and their values U_22^-1 (z_9, z_10) (U_22 the trailing 2 x 2 of U).
    # Writes D = c bx + s by, its variance C s^2 e^T (M^-1)_bb e (s^2 = max(rss / max(n - 11,
    # 1), sigma_t^2)) and the residual sum of squares that the changing flow's fit (8
    # parameters) must exceed for this fit to win by Akaike's rule, rss + 3 pen C s^2 (NaN:
    # singular, or fewer than 11 samples).
    width = x.shape[0]
    _accel_build(window, x, yp, build)
    mat = build[:_N_PACKED]
    vec = build[_N_PACKED:]
    for i in range(_N_ACCEL):
        src = mat[_ACCEL_PACKED[i, i]]
        dst = diag[i]
        for q in range(width):
            dst[q] = src[q]
    # U row by row: U_kl = (M_kl - sum_{j < k} U_jk U_jl) / U_kk, U_kk = sqrt(pivot); a
    # pivot at most 1e-9 of M_kk (the regressor nearly a combination of those before it)
    # makes the window NaN.
    for k in range(_N_ACCEL):
        for j in range(k):
            ujk = mat[_ACCEL_PACKED[j, k]]
            for l in range(k, _N_ACCEL):
                ujl = mat[_ACCEL_PACKED[j, l]]
                dst = mat[_ACCEL_PACKED[k, l]]
                for q in range(width):
                    dst[q] -= ujk[q] * ujl[q]
        # diag[k] then holds 1 / U_kk (multiplied by, not divided by, below).
        pivot = mat[_ACCEL_PACKED[k, k]]
        dk = diag[k]
        for q in range(width):
            ok = (pivot[q] > 1e-9 * dk[q]) & (dk[q] > 0.0)
            root = np.sqrt(pivot[q])
            pivot[q] = root if ok else np.nan
            dk[q] = 1.0 / root if ok else np.nan
        for l in range(k + 1, _N_ACCEL):
            dst = mat[_ACCEL_PACKED[k, l]]
            for q in range(width):
                dst[q] = dst[q] * dk[q]
    # z = U^-T r, in place in vec.
    for k in range(_N_ACCEL):
        zk = vec[k]
        for j in range(k):
            ujk = mat[_ACCEL_PACKED[j, k]]
            zj = vec[j]
            for q in range(width):
                zk[q] -= ujk[q] * zj[q]
        dk = diag[k]
        for q in range(width):
            zk[q] = zk[q] * dk[q]
    cc = c * c
    cs2 = 2.0 * c * s
    ss = s * s
    i99 = diag[9]
    u9t = mat[_ACCEL_PACKED[9, 10]]
    itt = diag[10]
    z9 = vec[9]
    z10 = vec[10]
    for q in range(width):
        by = z10[q] * itt[q]
        bx = (z9[q] - u9t[q] * by) * i99[q]
        m_yy = itt[q] * itt[q]
        cross = u9t[q] * i99[q] * itt[q]
        m_xy = -cross * itt[q]
        m_xx = i99[q] * i99[q] + cross * cross
        d_row[q] = c * bx + s * by
        var_row[q] = cc * m_xx + cs2 * m_xy + ss * m_yy
    for q in range(width):
        total = 0.0
        for k in range(_N_ACCEL):
            total += vec[k, q] * vec[k, q]
        rss = window[24, q] - total
        rss = rss if (rss != rss) else max(rss, 0.0)
        n = window[25, q]
        rss = rss if n >= 11.0 else np.nan
        s2 = _nan_max(rss / max(n - 11.0, 1.0), sigma_t2)
        var_row[q] = correlation * s2 * var_row[q]
        thr_row[q] = rss + 3.0 * pen * correlation * s2


@numba.njit(forceinline=True, error_model="numpy")
def _solve_row(
    window, x, yp, c, s, correlation, sigma_t2, affine, test, time, accel, pen, want_d, want_a,
    n_par, d_row, var_row, limit_row, scratch, o0, o1, o2, o3, o4,
):  # fmt: skip
    # Every window of one block row solved from its window sums ``window`` (n_m, W): D and its
    # stderr into o0, o1 and / or the offset a and its stderr into o2, o3, the count into o4
    # (_fits_kernel's fits; d_row, var_row, limit_row scratch rows of W; ``scratch`` the
    # accelerating flow's: (_N_PACKED + 2 _N_ACCEL + 3, W)).
    cc = c * c
    cs2 = 2.0 * c * s
    ss = s * s
    width = x.shape[0]
    # The accelerating flow's fit (accel, with the affine across-flow and the time slopes):
    # where its Akaike score is below the changing flow's fit's (8 parameters; its s^2 the
    # reference), it is the answer, whatever the choice among the smaller fits below would be.
    thr_row = scratch[_N_PACKED + 2 * _N_ACCEL + 2]
    d11_row = scratch[_N_PACKED + 2 * _N_ACCEL]
    var11_row = scratch[_N_PACKED + 2 * _N_ACCEL + 1]
    if time and want_d and affine and accel:
        _accelerating_row(
            window, x, yp, c, s, correlation, sigma_t2, pen, scratch[: _N_PACKED + _N_ACCEL],
            scratch[_N_PACKED + _N_ACCEL : _N_PACKED + 2 * _N_ACCEL], d11_row, var11_row, thr_row,
        )  # fmt: skip
    elif time and want_d and affine:
        for q in range(width):
            thr_row[q] = np.nan  # never taken
    if time:
        # One loop per candidate set, with no branch inside (the loops vectorise).
        if want_d and affine:
            # In two loops (one with every candidate did not vectorise; a loop writing
            # more than three arrays does not): first the affine across-flow with and
            # without the time slopes and (with the across-flow test) the constant
            # across-flow without them, then the constant one with them (its own s^2
            # the only thing it needs but the threshold its residual must meet). The
            # least score wins, ties to the smaller model: in the order 8, 6 (affine),
            # 6 (constant), 4 parameters, a later candidate takes a tie.
            for q in range(width):
                r = _affine_pair(window, q, x[q], yp)
                fit = (r[8], r[9], r[10], r[11], r[12], r[13], r[14], r[15], 8.0)
                s2, unit, best = _first_choice(fit, r[16], correlation, sigma_t2, pen)
                best, fit = _challenge(
                    best,
                    unit,
                    fit,
                    (r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], 6.0),
                    pen,
                )
                before = best  # the best of the candidates before the constant one's
                ca, cbx, cby, caa, cxx, cxy, cyy, crss = _constant_sums(window, q, x[q], yp)
                crss = crss if test else np.nan  # no constant candidates without the test
                best, fit = _challenge(
                    best, unit, fit, (ca, cbx, cby, caa, cxx, cxy, cyy, crss, 4.0), pen
                )
                _, bx, by, _, m_xx, m_xy, m_yy, s2, n = _chosen_fit(fit, s2, 8.0, r[16], sigma_t2)
                d = c * bx + s * by
                var_d = correlation * s2 * (cc * m_xx + cs2 * m_xy + ss * m_yy)
                # The constant across-flow with the time slopes (6 parameters) wins
                # where rss * unit + 6 pen <= the best before it, and < the 4's score
                # where that won (strictly: the score less a relative 2^-52;
                # np.nextafter does not vectorise): rss <= (bound - 6 pen) / unit.
                below = best - abs(best) * 2.220446049250313e-16
                bound = before if fit[8] != 4.0 else below
                limit = (bound - pen * 6.0) / unit
                # The accelerating flow's fit wins where the 8's rss exceeds its threshold
                # (NaN: never); then no other candidate may (the limit -inf).
                take = r[15] > thr_row[q]
                d_row[q] = d11_row[q] if take else d
                var_row[q] = var11_row[q] if take else var_d
                limit_row[q] = -np.inf if take else limit
            for q in range(width):
                r = _constant_pair(window, q, x[q], yp)
                n = r[16]
                take = (r[15] <= limit_row[q]) & (r[15] == r[15]) & test
                var6 = _nan_max(r[15] / max(n - 6.0, 1.0), sigma_t2) * (
                    cc * r[12] + cs2 * r[13] + ss * r[14]
                )
                d = c * r[9] + s * r[10] if take else d_row[q]
                var_d = correlation * var6 if take else var_row[q]
                o0[q] = d
                o1[q] = np.sqrt(_nan_max(var_d, 0.0))
                o4[q] = n
        elif want_d:
            for q in range(width):
                _, bx, by, _, m_xx, m_xy, m_yy, s2, n = _time_choice_constant(
                    window, q, x[q], yp, correlation, sigma_t2, pen
                )
                var_d = correlation * s2 * (cc * m_xx + cs2 * m_xy + ss * m_yy)
                o0[q] = c * bx + s * by
                o1[q] = np.sqrt(_nan_max(var_d, 0.0))
                o4[q] = n
        if want_a:
            for q in range(width):
                if affine and test:
                    a, _, _, m_aa, _, _, _, s2, n = _time_choice_tested(
                        window, q, x[q], yp, correlation, sigma_t2, pen
                    )
                elif affine:
                    a, _, _, m_aa, _, _, _, s2, n = _time_choice_affine(
                        window, q, x[q], yp, correlation, sigma_t2, pen
                    )
                else:
                    a, _, _, m_aa, _, _, _, s2, n = _time_choice_constant(
                        window, q, x[q], yp, correlation, sigma_t2, pen
                    )
                o2[q] = a
                o3[q] = np.sqrt(_nan_max(correlation * s2 * m_aa, 0.0))
                o4[q] = n
    elif affine:
        if want_d:
            for q in range(width):
                _, bx, by, _, m_xx, m_xy, m_yy, rss, n = _affine_solve_sums(window, q, x[q], yp)
                s2 = _nan_max(rss / max(n - n_par, 1.0), sigma_t2)
                if test:
                    _, bx, by, _, m_xx, m_xy, m_yy, s2 = _across_test(
                        window, q, x[q], yp, correlation, sigma_t2,
                        0.0, bx, by, 0.0, m_xx, m_xy, m_yy, rss, s2, n, pen,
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
                        a, 0.0, 0.0, m_aa, 0.0, 0.0, 0.0, rss, s2, n, pen,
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
    time,
    accel,
    pen,
    want_d,
    want_a,
    other,
    d_self,
    d_other,
    halves,
    chains,
    out,
):
    # blocks (H, n_phi, N_BLOCK_SUMS, W) float64 in BLOCK_SUMS order; x (W,), y (H,) the block
    # centres; half: the window's half side in blocks; v the per-sample offset variance; out
    # (n_out, 5, n_phi, H, W) in DIRECTIONAL_FIT order, n_out = 1: the fits of blocks. Per
    # direction, one pass down the block rows: each row's moment images are computed once and
    # summed along the row over the window (zero outside the image, as cv2.boxFilter with
    # BORDER_CONSTANT), kept in a ring of the window's rows, and added to the running window
    # sums as the window moves down (the row leaving it subtracted), so everything stays in
    # cache; then every window of the row is solved (_solve_row). s^2 = max(rss / max(n - p, 1),
    # sigma_t^2), p = 6 (affine) or 4 parameters, var = correlation s^2 (M^-1 entry), the
    # detector's error model (divergence.detector docstring).
    # halves: blocks and other are two runs of frames (the halves of the window), n_out = 3:
    # the fits of both together (the whole window), of blocks, of other. Their window sums are
    # kept apart and the whole window's are formed from them, window by window (_combined_row
    # on the moment images, the samples' times moved by d_self and d_other: ``chains``,
    # _MOMENT_CHAINS), so the whole window costs its solve only.
    # want_d / want_a: D and its stderr / the offset a and its stderr are written (n always);
    # each pair is its own loop over the row's windows: a loop writing more than three output
    # rows does not vectorise (measured: 47 ns a window against 14 for the affine solve).
    # test (affine only): per window the affine across-flow's two terms are kept only where
    # they lower the residual by more than ACROSS_TEST_PENALTY C s^2; elsewhere the constant
    # across-flow fit of the same window sums (a subset of the affine fit's) is the answer.
    # time: the time-slope terms too (40 moment images, _time_choice; p = 8 with the affine
    # across-flow, 6 with the constant one, the test's alternative). accel (with time and the
    # affine across-flow, D only): the accelerating flow's fit too (61 moment images,
    # _accelerating_row; p = 11), chosen against the 8 by Akaike's rule.
    height, n_phi, _, width = blocks.shape
    n_m = (61 if accel else 40) if time else (26 if affine else 16)
    span = 2 * half + 1
    n_par = (8.0 if affine else 6.0) if time else (6.0 if affine else 4.0)
    n_runs = 2 if halves else 1
    n_out = 3 if halves else 1
    padded = np.zeros((n_m, width + 2 * half))
    rings = np.zeros((n_runs, span, n_m, width))
    # The across-flow test's two loops with the samples' times: the first one's winner and the
    # residual the second one's candidate must meet.
    d_row = np.empty(width)
    var_row = np.empty(width)
    limit_row = np.empty(width)
    windows = np.zeros((3 if halves else 1, n_m, width))
    scratch = np.empty((_N_PACKED + 2 * _N_ACCEL + 3, width))
    for j in range(n_phi):
        c = cos_phi[j]
        s = sin_phi[j]
        rings[:] = 0.0
        windows[:] = 0.0
        for r_in in range(height + half):
            for k in range(n_runs):
                window = windows[k]
                slot = rings[k, r_in % span]  # the row r_in - span, leaving the window
                for m in range(n_m):
                    wm = window[m]
                    om = slot[m]
                    for q in range(width):
                        wm[q] -= om[q]
                if r_in >= height:
                    continue
                sums = blocks[r_in, j] if k == 0 else other[r_in, j]
                _moment_rows(sums, x, y[r_in], v, affine or time, padded, half)
                if time:
                    _time_moment_rows(sums, x, y[r_in], padded, half)
                    if accel:
                        _accel_moment_rows(sums, x, y[r_in], v, padded, half)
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
            if halves:
                _combined_row(windows[0], windows[1], d_self, d_other, time, chains, windows[2])
            yp = y[r]
            for k in range(n_out):
                window = windows[(2, 0, 1)[k] if halves else 0]
                _solve_row(
                    window, x, yp, c, s, correlation, sigma_t2, affine, test, time, accel, pen,
                    want_d, want_a, n_par, d_row, var_row, limit_row, scratch, out[k, 0, j, r],
                    out[k, 1, j, r], out[k, 2, j, r], out[k, 3, j, r], out[k, 4, j, r],
                )  # fmt: skip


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
# The 14 moment images of the time-slope terms, after AFFINE_MOMENTS (_time_moment_rows).
TIME_MOMENTS = (
    *(f"t_w{m}" for m in ("", "x", "y")),
    *(f"t_cross{m}" for m in ("", "x", "y")),
    *(f"t_perp_weight{m}" for m in ("", "x", "y")),
    "tt_w",
    "tt_cross",
    "tt_perp_weight",
    "t_value",
    "t_perp_value",
)
# The 21 moment images of the accelerating flow's terms, after TIME_MOMENTS
# (_accel_moment_rows): the time-weighted sums the fit's 11 parameters need beyond the 8 of the
# changing flow (divergence.detector, step 15).
ACCEL_MOMENTS = (
    *(f"t_w{m}" for m in ("xx", "xy", "yy")),
    *(f"tt_w{m}" for m in ("x", "y", "xx", "xy", "yy")),
    *(f"ttt_w{m}" for m in ("", "x", "y")),
    "tttt_w",
    *(f"t_cross{m}" for m in ("xx", "xy", "yy")),
    *(f"tt_cross{m}" for m in ("x", "y")),
    "ttt_cross",
    *(f"t_value{m}" for m in ("x", "y")),
    "tt_value",
)
# The moment images that a move of the samples' times changes, as chains into AFFINE_MOMENTS +
# TIME_MOMENTS + ACCEL_MOMENTS (the power m of tau, then the indices of the same image weighted
# by tau^m .. tau^0), as divergence._accumulation's RECENTRE_CHAINS are for the block sums (the
# halves' fit, _fits_kernel).
_MOMENTS = AFFINE_MOMENTS + TIME_MOMENTS + ACCEL_MOMENTS
_MOMENT_CHAINS = _accumulation.recentre_chains(_MOMENTS)

# The accelerating fit's normal matrix and right-hand side from its 61 window sums (_MOMENTS):
# every entry is a window sum centred on the window, sum A (x - x_p)^i (y - y_p)^j (i + j <= 2),
# of one product A. Named here by the product's moment image and the moment: "t_w" + "xy" is
# sum tau g_e^2 (x - x_p) (y - y_p). Rows of the packed upper triangle, parameters in the order
# a, a_t, a_tt, b_tx, b_ty, c0, cx, cy, c_t, bx, by (_accelerating_row), then the right-hand side.
_ACCEL_ROWS = (
    ("w", "t_w", "tt_w", "t_wx", "t_wy", "cross", "crossx", "crossy", "t_cross", "wx", "wy"),
    ("tt_w", "ttt_w", "tt_wx", "tt_wy", "t_cross", "t_crossx", "t_crossy", "tt_cross", "t_wx",
     "t_wy"),
    ("tttt_w", "ttt_wx", "ttt_wy", "tt_cross", "tt_crossx", "tt_crossy", "ttt_cross", "tt_wx",
     "tt_wy"),
    ("tt_wxx", "tt_wxy", "t_crossx", "t_crossxx", "t_crossxy", "tt_crossx", "t_wxx", "t_wxy"),
    ("tt_wyy", "t_crossy", "t_crossxy", "t_crossyy", "tt_crossy", "t_wxy", "t_wyy"),
    ("perp_weight", "perp_weightx", "perp_weighty", "t_perp_weight", "crossx", "crossy"),
    ("perp_weightxx", "perp_weightxy", "t_perp_weightx", "crossxx", "crossxy"),
    ("perp_weightyy", "t_perp_weighty", "crossxy", "crossyy"),
    ("tt_perp_weight", "t_crossx", "t_crossy"),
    ("wxx", "wxy"),
    ("wyy",),
)  # fmt: skip
_ACCEL_RHS = (
    "value", "t_value", "tt_value", "t_valuex", "t_valuey", "perp_value", "perp_valuex",
    "perp_valuey", "t_perp_value", "valuex", "valuey",
)  # fmt: skip
_MOMENT_KINDS = {"": 0, "x": 1, "y": 2, "xx": 3, "xy": 4, "yy": 5}


def _centred_entry(name: str) -> tuple[int, int, int, int, int]:
    # The kind (0 the sum itself, 1 and 2 the first moments in x and y, 3, 4, 5 the second:
    # xx, xy, yy) and the moment images it reads (-1: none), for _accel_build.
    for moment in ("xx", "xy", "yy", "x", "y", ""):
        base = name[: len(name) - len(moment)]
        if name.endswith(moment) and base in _MOMENTS:
            break
    reads = {"": (), "x": ("x",), "y": ("y",), "xx": ("x", "xx"), "xy": ("x", "y", "xy"),
             "yy": ("y", "yy")}[moment]  # fmt: skip
    images = [_MOMENTS.index(base)] + [_MOMENTS.index(base + r) for r in reads]
    return (_MOMENT_KINDS[moment], *images, *([-1] * (4 - len(images))))


# Per row of the scratch (the packed upper triangle, then the right-hand side): its kind and
# images.
_ACCEL_BUILD = np.array(
    [_centred_entry(n) for row in _ACCEL_ROWS for n in row]
    + [_centred_entry(n) for n in _ACCEL_RHS],
    dtype=np.int64,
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
    changing_flow: bool = False,
    accelerating: bool = False,
    penalty: float = ACROSS_TEST_PENALTY,
    halves: tuple[np.ndarray, tuple[float, float]] | None = None,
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
    they lower the residual sum of squares by more than ``2 penalty C s^2`` (Akaike's penalty,
    ``penalty`` per parameter, 2 by default, s^2 the affine fit's); elsewhere the results are the
    constant across-flow fit's (its s^2 with p = 4). ``offset_variance``:
    ``sum dx^2`` per sample of the offsets from the block centres
    (:func:`divergence._accumulation.offset_variance` of the pool the blocks were summed with):
    with the offset moments of the block sums every sample then sits at its own position.
    ``solve_for``: ``"d"`` (D and its stderr) and / or ``"a"`` (the offset and its stderr); what
    is not asked for is NaN (the count n is always there).
    ``changing_flow`` (``blocks`` then hold the :data:`divergence._accumulation.ALL_SUMS`, the
    samples' times included): the projected flow and the across-flow may each have a time slope,
    ``a_t tau`` and ``c_t tau``, two more nuisance parameters (p = 8 with the affine across-flow,
    6 with the constant one; the oracle is ``windowed_fit_changing_flow`` of
    tests/_fit_oracles.py). Per window the fit of least Akaike score ``rss / (C s^2) + penalty
    p`` is the answer (s^2 the largest candidate's, ties to the smaller model), among the fits
    with and without the time slopes, with the affine across-flow (``affine_across``), and with
    the constant one too where ``across_test`` (only the constant one without
    ``affine_across``); the chosen fit's own s^2 then gives its standard error. (With
    ``penalty`` = -1e300 the largest candidate always wins: each fit alone, for tests.)
    ``accelerating`` (with ``changing_flow`` and ``affine_across``; D only): the accelerating
    flow's fit too, ``y = g_e (a + b . X + a_t tau + (b_t . X) tau + a_tt tau^2) + g_p (c0 + c .
    X + c_t tau)`` (11 parameters; ``blocks`` hold every sum of ALL_SUMS, the powers of tau to 4;
    the oracle is ``windowed_fit_accelerating`` of tests/_fit_oracles.py), the answer where its
    score is below the 8-parameter fit's with its own s^2 (``rss_8 - rss_11 > 3 penalty C s^2``);
    elsewhere the choice above. (With ``penalty`` = 1e300 it never wins: the fits without it.)
    ``halves`` = ``(second, moves)``: ``blocks`` and ``second`` are the block sums of two runs of
    frames (the halves of a window, each with its samples' times from its own middle), ``moves``
    = (d_blocks, d_second) how far each run's times move to be measured from the middle of both
    (``tau' = tau - d``); the result is then ``(3, 5, n_phi, H, W)``: the fits of the whole
    window (the two runs as one, the fit of :func:`combine_runs`), of ``blocks`` and of
    ``second``, in one pass. The halves' are their own fits bit for bit; the whole window's
    window sums are formed from the halves' (the same move of the times, on the window sums of
    the moment images instead of the block sums: equal to rounding), so it costs its solve only.
    """
    other, moves = (None, (0.0, 0.0)) if halves is None else halves
    _check_window(window_px)
    blocks = np.ascontiguousarray(blocks, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    height, n_phi, _, width = blocks.shape
    phis = np.asarray(phis, dtype=np.float64)
    unknown = set(solve_for) - {"d", "a"}
    if unknown or not solve_for:
        raise ValueError(f"solve_for must name 'd' and / or 'a', got {solve_for!r}")
    if changing_flow and blocks.shape[2] != _accumulation.N_TIME_BLOCK_SUMS:
        raise ValueError(
            f"changing_flow needs the block sums with the samples' times "
            f"({_accumulation.N_TIME_BLOCK_SUMS} sums), got {blocks.shape[2]}"
        )
    if accelerating and not (changing_flow and affine_across):
        raise ValueError(
            "accelerating needs changing_flow and affine_across (its fit extends theirs), got "
            f"changing_flow={changing_flow!r}, affine_across={affine_across!r}"
        )
    if other is not None:
        other = np.ascontiguousarray(other, dtype=np.float64)
        if other.shape != blocks.shape:
            raise ValueError(
                f"the halves' block sums must have one shape, got {blocks.shape} and {other.shape}"
            )
        moves = tuple(float(m) for m in moves)
        if len(moves) != 2 or not all(np.isfinite(moves)):
            raise ValueError(f"moves must be two finite numbers of frames, got {moves!r}")
    out = np.empty((1 if other is None else 3, 5, n_phi, height, width))
    if "d" not in solve_for:
        out[:, 0:2] = np.nan
    if "a" not in solve_for:
        out[:, 2:4] = np.nan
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
        bool(changing_flow),
        bool(accelerating),
        float(penalty),
        "d" in solve_for,
        "a" in solve_for,
        np.zeros((1, 1, 1, 1)) if other is None else other,
        float(moves[0]),
        float(moves[1]),
        other is not None,
        _MOMENT_CHAINS,
        out,
    )
    return out[0] if other is None else out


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
