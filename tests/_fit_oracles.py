"""The plain numpy least-squares fits that :func:`divergence._fit.directional_fits` replaces.

Test oracles of the compiled fit (tests/test_detector_fast.py): each states the fit directly, a
normal-equation solve per pixel from window sums, in float64, with no shortcut the kernel takes.
"""

from __future__ import annotations

import math

import numpy as np

from divergence import _fit


def windowed_affine_fit(
    sums: np.ndarray, x: np.ndarray, y: np.ndarray, window_px: int
) -> dict[str, np.ndarray]:
    """Per-pixel least squares of ``y_i = g_e,i (a + bx (x - x_p) + by (y - y_p)) + g_p,i c``.

    ``sums`` ``(7, H, W)``: the sums over frames per pixel, the first seven of
    :data:`divergence._accumulation.BLOCK_SUMS`: ``weight = sum g_e^2``,
    ``weighted_value = sum g_e y``, ``weighted_square = sum y^2``, ``count``,
    ``cross = sum g_e g_p``, ``perp_weight = sum g_p^2``, ``perp_value = sum g_p y``; ``x``, ``y``
    are the pixel coordinates ``(H, W)``.
    (g_e, g_p: the gradient along and across e_phi; y: the brightness change to explain; the
    along-flow is affine over the window, the across-flow c constant.) Because coordinates do not
    change from frame to frame, ``sum_window sum_frames w x^i y^j`` is the window sum of
    ``x^i y^j sum_frames w``: the frames are accumulated first and the window filtered once.

    The nuisance c is eliminated by its Schur complement, leaving a 3 x 3 system solved by
    cofactors. Returns float64 ``(H, W)`` images: ``a``, ``bx``, ``by`` (NaN where singular),
    ``m_inv_aa``, ``m_inv_xx``, ``m_inv_xy``, ``m_inv_yy`` (entries of the inverse normal matrix
    for (a, bx, by)), ``rss`` (residual sum of squares) and ``n`` (samples in the window).
    """
    weight, weighted_value, weighted_square, count, cross, perp_weight, perp_value = sums
    w = weight.astype(np.float64)
    fw = weighted_value.astype(np.float64)
    xw = cross.astype(np.float64)
    s0 = _fit.box_sum(w, window_px)
    sx = _fit.box_sum(w * x, window_px)
    sy = _fit.box_sum(w * y, window_px)
    sxx = _fit.box_sum(w * (x * x), window_px)
    sxy = _fit.box_sum(w * (x * y), window_px)
    syy = _fit.box_sum(w * (y * y), window_px)
    f0 = _fit.box_sum(fw, window_px)
    fx = _fit.box_sum(fw * x, window_px)
    fy = _fit.box_sum(fw * y, window_px)
    c0 = _fit.box_sum(xw, window_px)
    cx = _fit.box_sum(xw * x, window_px)
    cy = _fit.box_sum(xw * y, window_px)
    pp = _fit.box_sum(perp_weight.astype(np.float64), window_px)
    hv = _fit.box_sum(perp_value.astype(np.float64), window_px)
    q = _fit.box_sum(weighted_square.astype(np.float64), window_px)
    n = _fit.box_sum(count.astype(np.float64), window_px)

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


def windowed_fit_affine_across(
    sums: np.ndarray, x: np.ndarray, y: np.ndarray, window_px: int
) -> dict[str, np.ndarray]:
    """As ``windowed_affine_fit`` with the across-flow affine too: per-pixel least squares of
    ``y_i = g_e,i (a + bx X_i + by Y_i) + g_p,i (c0 + cx X_i + cy Y_i)``, ``X = x - x_p``,
    ``Y = y - y_p``, over the window. Plain numpy: the 6 x 6 normal equations built from window
    sums and solved by ``np.linalg.solve`` pixel by pixel (the test oracle of the compiled fit).
    Returns ``a, bx, by`` (NaN where singular), ``m_inv_aa, m_inv_xx, m_inv_xy, m_inv_yy`` (the
    (a, bx, by) block of the inverse of the 6 x 6 normal matrix), ``rss`` and ``n``. ``sums``,
    ``x``, ``y`` and ``window_px`` as for ``windowed_affine_fit``.
    """
    weight, weighted_value, weighted_square, count, cross, perp_weight, perp_value = sums
    height, width = weight.shape
    basis = [np.ones_like(x, dtype=np.float64), x.astype(np.float64), y.astype(np.float64)]
    sums = {}
    for name, image in (("w", weight), ("k", cross), ("p", perp_weight)):
        for i in range(3):
            for j in range(i, 3):
                sums[name, i, j] = _fit.box_sum(
                    image.astype(np.float64) * basis[i] * basis[j], window_px
                )
    for name, image in (("f", weighted_value), ("h", perp_value)):
        for i in range(3):
            sums[name, i] = _fit.box_sum(image.astype(np.float64) * basis[i], window_px)
    q = _fit.box_sum(weighted_square.astype(np.float64), window_px)
    n = _fit.box_sum(count.astype(np.float64), window_px)
    out = {k: np.full((height, width), np.nan) for k in ("a", "bx", "by", "m_inv_aa")}
    out.update({k: np.full((height, width), np.nan) for k in ("m_inv_xx", "m_inv_xy", "m_inv_yy")})
    out["rss"] = np.full((height, width), np.nan)
    for r in range(height):
        for c in range(width):
            xp, yp = x[r, c], y[r, c]
            # The basis about the centre: 1, X = x - xp, Y = y - yp, from the raw sums.
            t = np.array([[1.0, 0.0, 0.0], [-xp, 1.0, 0.0], [-yp, 0.0, 1.0]])
            blocks = {}
            for name in ("w", "k", "p"):
                raw = np.empty((3, 3))
                for i in range(3):
                    for j in range(3):
                        raw[i, j] = sums[name, min(i, j), max(i, j)][r, c]
                blocks[name] = t @ raw @ t.T
            rhs = {name: t @ np.array([sums[name, i][r, c] for i in range(3)]) for name in "fh"}
            m = np.block([[blocks["w"], blocks["k"]], [blocks["k"], blocks["p"]]])
            b = np.concatenate([rhs["f"], rhs["h"]])
            if n[r, c] < 6 or not np.isfinite(m).all():
                continue
            if np.linalg.cond(m) > 1e12:
                continue
            inv = np.linalg.inv(m)
            theta = np.linalg.solve(m, b)
            out["a"][r, c], out["bx"][r, c], out["by"][r, c] = theta[:3]
            out["m_inv_aa"][r, c] = inv[0, 0]
            out["m_inv_xx"][r, c] = inv[1, 1]
            out["m_inv_xy"][r, c] = inv[1, 2]
            out["m_inv_yy"][r, c] = inv[2, 2]
            out["rss"][r, c] = max(q[r, c] - theta @ b, 0.0)
    out["n"] = n
    return out


def windowed_fit_changing_flow(
    sums: np.ndarray,
    time_sums: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    window_px: int,
    constant_across: bool = False,
) -> dict[str, np.ndarray]:
    """As ``windowed_fit_affine_across`` with the flow changing over the frames: per-pixel least
    squares of ``y_i = g_e,i (a + bx X_i + by Y_i + a_t tau_i) + g_p,i (c0 + cx X_i + cy Y_i +
    c_t tau_i)`` over the window (``constant_across``: cx = cy = 0), the 8 x 8 (6 x 6) normal
    equations built from window sums and solved by ``np.linalg.solve`` pixel by pixel.
    ``time_sums`` ``(8, H, W)``: per-pixel sums of ``tau g_e^2, tau g_e y, tau g_e g_p,
    tau g_p^2, tau g_p y, tau^2 g_e^2, tau^2 g_e g_p, tau^2 g_p^2`` (the first eight of
    :data:`divergence._accumulation.TIME_SUMS`). Returns what ``windowed_fit_affine_across``
    returns (the (a, bx, by) block of the whole inverse)."""
    weight, weighted_value, weighted_square, count, cross, perp_weight, perp_value = sums
    t_w, t_value, t_cross, t_perp, t_perp_value, tt_w, tt_cross, tt_perp = time_sums
    height, width = weight.shape
    basis = [np.ones_like(x, dtype=np.float64), x.astype(np.float64), y.astype(np.float64)]
    n_across = 1 if constant_across else 3

    def box(image):
        return _fit.box_sum(np.asarray(image, dtype=np.float64), window_px)

    pair = {}
    for name, image in (("w", weight), ("k", cross), ("p", perp_weight)):
        for i in range(3):
            for j in range(3):
                pair[name, i, j] = box(image * basis[i] * basis[j])
    single = {}
    for name, image in (
        ("f", weighted_value),
        ("h", perp_value),
        ("tw", t_w),
        ("tk", t_cross),
        ("tp", t_perp),
    ):
        for i in range(3):
            single[name, i] = box(image * basis[i])
    plain = {
        name: box(image)
        for name, image in (
            ("ttw", tt_w),
            ("ttk", tt_cross),
            ("ttp", tt_perp),
            ("tv", t_value),
            ("tpv", t_perp_value),
        )
    }
    q = box(weighted_square)
    n = box(count)
    keys = ("a", "bx", "by", "m_inv_aa", "m_inv_xx", "m_inv_xy", "m_inv_yy", "rss")
    out = {k: np.full((height, width), np.nan) for k in keys}
    n_par = 3 + n_across + 2
    for r in range(height):
        for c in range(width):
            xp, yp = x[r, c], y[r, c]
            t = np.array([[1.0, 0.0, 0.0], [-xp, 1.0, 0.0], [-yp, 0.0, 1.0]])

            def block(name, rc=(r, c), t=t):
                raw = np.array([[pair[name, i, j][rc] for j in range(3)] for i in range(3)])
                return t @ raw @ t.T

            def column(name, rc=(r, c), t=t):
                return t @ np.array([single[name, i][rc] for i in range(3)])

            e, k, p = block("w"), block("k")[:, :n_across], block("p")[:n_across, :n_across]
            tw, tk, tp = column("tw"), column("tk"), column("tp")
            time_along = np.stack([tw, tk], axis=1)  # (3, 2): g_e basis x (g_e tau, g_p tau)
            time_across = np.stack([tk, tp], axis=1)[:n_across]
            tt = np.array(
                [[plain["ttw"][r, c], plain["ttk"][r, c]], [plain["ttk"][r, c], plain["ttp"][r, c]]]
            )
            m = np.block(
                [
                    [e, k, time_along],
                    [k.T, p, time_across],
                    [time_along.T, time_across.T, tt],
                ]
            )
            b = np.concatenate(
                [
                    column("f"),
                    column("h")[:n_across],
                    [plain["tv"][r, c], plain["tpv"][r, c]],
                ]
            )
            if n[r, c] < n_par or not np.isfinite(m).all() or np.linalg.cond(m) > 1e12:
                continue
            inv = np.linalg.inv(m)
            theta = np.linalg.solve(m, b)
            out["a"][r, c], out["bx"][r, c], out["by"][r, c] = theta[:3]
            out["m_inv_aa"][r, c] = inv[0, 0]
            out["m_inv_xx"][r, c] = inv[1, 1]
            out["m_inv_xy"][r, c] = inv[1, 2]
            out["m_inv_yy"][r, c] = inv[2, 2]
            out["rss"][r, c] = max(q[r, c] - theta @ b, 0.0)
    out["n"] = n
    return out


def block_sum_term(name: str, products: dict, dx, dy, tau: float):
    """Each sample's term of the block sum ``name`` (:data:`divergence._accumulation.ALL_SUMS`),
    by its name: the power of tau as that many t's (``"tt_w"``: tau^2 g_e^2), the product
    (``products["w"]``), and an offset moment from the block's centre (``"_dx"``, ``"_dy"``,
    ``"_dxdy"``: times dx, dy, dx dy)."""
    head, _, rest = name.partition("_")
    power, plain = (len(head), rest) if set(head) == {"t"} else (0, name)
    base, _, moment = plain.rpartition("_")
    factor = {"dx": dx, "dy": dy, "dxdy": dx * dy}.get(moment)
    if factor is None:
        base, factor = plain, 1.0
    return products[base] * factor * (float(tau) ** power if power else 1.0)


# The accelerating flow's fit (divergence.detector, step 15): each regressor as (the gradient it
# multiplies, its power of tau, its position factors).
ACCELERATING_REGRESSORS = (
    ("e", 0, ""), ("e", 0, "x"), ("e", 0, "y"), ("e", 1, ""), ("e", 1, "x"), ("e", 1, "y"),
    ("e", 2, ""), ("p", 0, ""), ("p", 0, "x"), ("p", 0, "y"), ("p", 1, ""),
)  # fmt: skip
_PRODUCT = {("e", "e"): "w", ("e", "p"): "cross", ("p", "p"): "perp_weight"}
_RIGHT = {"e": "value", "p": "perp_value"}


def windowed_fit_accelerating(
    blocks: np.ndarray, x: np.ndarray, y: np.ndarray, window: int, offset_variance: float
) -> dict[str, np.ndarray]:
    """Per-window least squares of ``y_i = g_e,i (a + b . X_i + a_t tau_i + (b_t . X_i) tau_i +
    a_tt tau_i^2) + g_p,i (c0 + c . X_i + c_t tau_i)`` (X_i = the sample's position - the
    window's centre) from one direction's block sums ``blocks`` ``(H, N_TIME_BLOCK_SUMS, W)``
    (:data:`divergence._accumulation.ALL_SUMS`, with the offset moments of the samples from
    their block's centre, ``sum dx^2`` = ``offset_variance`` per sample), ``x`` ``(W,)``, ``y``
    ``(H,)`` the block centres, a window of ``window`` blocks. Each entry of the 11 x 11 normal
    matrix is the window sum of the product its two regressors name, the position factors
    expanded about the window's centre; solved by ``np.linalg.solve`` window by window.
    Returns ``bx``, ``by``, ``m_inv_xx``, ``m_inv_xy``, ``m_inv_yy``, ``rss``, ``n``."""
    from divergence import _accumulation

    index = {name: i for i, name in enumerate(_accumulation.ALL_SUMS)}
    height, _, width = blocks.shape
    bx_, by_ = np.meshgrid(x, y)

    def block(name):
        return blocks[:, index[name], :].astype(np.float64)

    def raw(name, ax, ay):
        # sum over a block's samples of A x^ax y^ay at the samples' own positions
        s = block(name)
        if (ax, ay) == (0, 0):
            return s
        if (ax, ay) == (1, 0):
            return s * bx_ + block(name + "_dx")
        if (ax, ay) == (0, 1):
            return s * by_ + block(name + "_dy")
        if (ax, ay) == (2, 0):
            return s * (bx_ * bx_ + offset_variance) + 2.0 * bx_ * block(name + "_dx")
        if (ax, ay) == (0, 2):
            return s * (by_ * by_ + offset_variance) + 2.0 * by_ * block(name + "_dy")
        return (
            s * bx_ * by_ + bx_ * block(name + "_dy") + by_ * block(name + "_dx")
            + block(name + "_dxdy")
        )  # fmt: skip

    def centred(name, factors):
        # window sums of A (x - x_p)^ax (y - y_p)^ay
        ax, ay = factors.count("x"), factors.count("y")
        sums = {
            (i, j): _fit.box_sum(raw(name, i, j), window)
            for i in range(ax + 1)
            for j in range(ay + 1)
        }
        total = np.zeros((height, width))
        for (i, j), value in sums.items():
            coefficient = math.comb(ax, i) * math.comb(ay, j)
            total += coefficient * (-bx_) ** (ax - i) * (-by_) ** (ay - j) * value
        return total

    def named(m, base):
        return ("t" * m + "_" + base) if m else base

    p = len(ACCELERATING_REGRESSORS)
    mat = np.empty((height, width, p, p))
    rhs = np.empty((height, width, p))
    for i, (gi, mi, fi) in enumerate(ACCELERATING_REGRESSORS):
        rhs[..., i] = centred(named(mi, _RIGHT[gi]), fi)
        for k, (gk, mk, fk) in enumerate(ACCELERATING_REGRESSORS):
            product = _PRODUCT[tuple(sorted((gi, gk)))]
            mat[..., i, k] = centred(named(mi + mk, product), fi + fk)
    q = _fit.box_sum(block("square"), window)
    n = _fit.box_sum(block("n"), window)
    out = {k: np.full((height, width), np.nan) for k in ("bx", "by", "m_inv_xx", "m_inv_xy",
                                                         "m_inv_yy", "rss")}  # fmt: skip
    for r in range(height):
        for c in range(width):
            m = mat[r, c]
            if n[r, c] < p or not np.isfinite(m).all() or np.linalg.cond(m) > 1e12:
                continue
            theta = np.linalg.solve(m, rhs[r, c])
            inv = np.linalg.inv(m)
            out["bx"][r, c], out["by"][r, c] = theta[1], theta[2]
            out["m_inv_xx"][r, c] = inv[1, 1]
            out["m_inv_xy"][r, c] = inv[1, 2]
            out["m_inv_yy"][r, c] = inv[2, 2]
            out["rss"][r, c] = max(q[r, c] - theta @ rhs[r, c], 0.0)
    out["n"] = n
    return out
