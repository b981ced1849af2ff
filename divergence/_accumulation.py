"""Private: the detector's accumulation, per-block sums of the brightness-constancy products.

:func:`accumulate_blocks` takes the smoothed frames, their gradients at the central frames, the
integer shift and the flow of the coarse-to-fine step and the sampling region, and sums, per
direction bin, over the frames and over ``pool x pool`` pixel blocks, the products named in
:data:`BLOCK_SUMS`: the seven sums the fit needs (``g_e^2, g_e y, y^2, n, g_e g_p, g_p^2, g_p y``)
and, with pool 2, the moments of the samples' offsets from their block's centre. The work is one
fused Numba pass (single-threaded, compiled on first use and cached on disk), float32 over one
pixel's frames and float64 over the block; tests/test_detector_fast.py checks it against the same
sums computed pixel by pixel in numpy. The fit of these sums is :mod:`divergence._fit`."""

from __future__ import annotations

import numba
import numpy as np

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
    clipped,
    use_clipped,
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
    # The clipped mask's row for the current frame: the region less the samples whose stencil
    # touches a pixel near a clipped one (use_clipped), else the region itself.
    reg_f = np.empty(width, dtype=np.uint8)
    flat_clip = clipped.reshape(clipped.size)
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
            rg = reg
            if use_clipped:
                # The sensor clipped: a sample whose stencil's samples (frames k - half .. k +
                # half at x + m shift) lie near a clipped pixel is not brightness-constancy data.
                base = y * row_stride + k * width
                for x in range(width):
                    reg_f[x] = reg[x] if flat_clip[base + x] == 0 else np.uint8(0)
                for i in range(4):
                    m = i - 2 if i < 2 else i - 1
                    if half == 1 and (m == -2 or m == 2):
                        continue
                    cm = flat_clip[(k + m) * width :]
                    o = offsets[i]
                    for x in range(width):
                        reg_f[x] = reg_f[x] if cm[o[x]] == 0 else np.uint8(0)
                rg = reg_f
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
            if use_commutator and 2 <= y < height - 2:
                # Smoothing and a non-translational motion do not commute: for an affine flow
                # with gradient A, d/dk (h * I) = -u . grad S - sigma^2 A : Hess S. The
                # stencil's S_t gets sigma^2 A : Hess S back (A from the flow given, the
                # Hessian by 5-point central differences of the smoothed gradients: a 3-point
                # difference has the response sin(k) / k of the derivative's, 5-point
                # sin(k) (4 - cos k) / (3 k), about 1 - k^4 / 30).
                own = own_index[f]
                a_up = gx[y + 1, own]
                a_dn = gx[y - 1, own]
                a_up2 = gx[y + 2, own]
                a_dn2 = gx[y - 2, own]
                b_up = gy[y + 1, own]
                b_dn = gy[y - 1, own]
                b_up2 = gy[y + 2, own]
                b_dn2 = gy[y - 2, own]
                cxx = commutator[0, y]
                cxy = commutator[1, y]
                cyy = commutator[2, y]
                half32 = f32(0.5)
                for x in range(2, width - 2):
                    hxx = (a[x + 1] - a[x - 1]) * c8 - (a[x + 2] - a[x - 2]) * c1
                    hyy = (b_up[x] - b_dn[x]) * c8 - (b_up2[x] - b_dn2[x]) * c1
                    hxy = (
                        ((a_up[x] - a_dn[x]) + (b[x + 1] - b[x - 1])) * c8
                        - ((a_up2[x] - a_dn2[x]) + (b[x + 2] - b[x - 2])) * c1
                    ) * half32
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
                    ok = (rg[x] != 0) & (mag2 >= floor2_32) & (bst >= cos2_32 * mag2)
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
                    ok = (rg[x] != 0) & (mag2 >= floor2_32) & (best[x] >= cos2_32 * mag2)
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
        # (the errors-in-variables correction of divergence.detector); added here, count times
        # r, per pixel.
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
    clipped: np.ndarray | None = None,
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
    ``(ceil(H / pool), n_phi, N_BLOCK_SUMS, ceil(W / pool))`` float64: the sums of
    :data:`BLOCK_SUMS`, ``g_e^2, g_e y, y^2, 1, g_e g_p, g_p^2, g_p y`` and, with pool 2, their
    offset moments (zero with pool 1); float32 over one pixel's frames, then float64 over the
    block. ``rows_first``: ``smoothed`` is ``(H, N, W)`` and ``gx``, ``gy`` are
    ``(H, F, W)`` (:func:`divergence._filters.smooth_and_gradients` with ``rows_first``: the
    kernel's layout, no copy); otherwise they are transposed into it here.
    ``noise_gradient_sigma``: sigma_g, the noise std of one gradient component; the sums
    ``g_e y`` and ``g_p y`` then get ``sigma_g^2 r_e`` and ``sigma_g^2 r_p`` per sample, with
    ``r = flow - shift`` (the errors-in-variables correction; 0: none).
    ``commutator``: ``(3, H, W)`` float32 ``sigma^2 (A_xx, A_xy + A_yx, A_yy)`` (A the flow
    gradient, sigma the smoothing): ``S_t`` then gets ``+ sigma^2 A : Hess S`` per sample, the
    Hessian by 5-point central differences of the gradients in x and y,
    ``(8 (a_{+1} - a_{-1}) - (a_{+2} - a_{-2})) / 12`` (rows and columns +- 2 must exist wherever
    ``region`` is set: none is added within 2 px of the border); None: no correction.
    ``clipped``: ``(N, H, W)`` uint8 (``(H, N, W)`` with ``rows_first``), 1 at the pixels near a
    clipped one in each frame: a sample of frame k at x is dropped when frame ``k + m`` is 1 at
    ``x + m shift`` for any m of the stencil (m = 0 included); None: none is dropped.
    """
    if pool not in (1, 2):
        raise ValueError(f"pool must be 1 or 2, got {pool!r}")
    f32 = np.float32
    if not rows_first:
        smoothed, gx, gy = (
            np.ascontiguousarray(np.asarray(a, dtype=f32).transpose(1, 0, 2))
            for a in (smoothed, gx, gy)
        )
        if clipped is not None:
            clipped = np.asarray(clipped).transpose(1, 0, 2)
    if clipped is not None and np.shape(clipped) != smoothed.shape:
        raise ValueError(
            f"clipped must have the smoothed frames' shape {smoothed.shape}, got "
            f"{np.shape(clipped)}"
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
        np.zeros((1, 1, 1), dtype=np.uint8)
        if clipped is None
        else np.ascontiguousarray(clipped, dtype=np.uint8),
        clipped is not None,
        out,
    )
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def superblock_sums(blocks, first_offset, has_dxdy, out):
    """Pool-2 block sums ``(h, n_phi, C, w)`` (BLOCK_SUMS order) into 4 x 4-pixel superblocks
    ``out`` ``(ceil(h / 2), n_phi, C, ceil(w / 2))`` (zeroed by the caller): plain sums added,
    offset moments about the superblock's centre, the blocks' centres at ``delta = +-1`` px from
    it (``sum A dx' = sum (A dx + delta_x A)``, ``sum A dx' dy' = sum (A dx dy + delta_y A dx +
    delta_x A dy + delta_x delta_y A)``)."""
    h, n_phi, channels, w = blocks.shape
    n_plain = first_offset.shape[0]
    half_w = w // 2
    for r in range(h):
        dyv = -1.0 if r % 2 == 0 else 1.0
        orow = out[r // 2]
        for j in range(n_phi):
            src = blocks[r, j]
            dst = orow[j]
            for c in range(channels):
                s_c = src[c]
                d_c = dst[c]
                for q in range(half_w):
                    d_c[q] += s_c[2 * q] + s_c[2 * q + 1]
                if w % 2:
                    d_c[half_w] += s_c[w - 1]
            for i in range(n_plain):
                first = first_offset[i]
                if first < 0:
                    continue
                plain = src[i]
                mx = src[first]
                my = src[first + 1]
                ox = dst[first]
                oy = dst[first + 1]
                for q in range(half_w):
                    ox[q] += plain[2 * q + 1] - plain[2 * q]
                for q in range(half_w):
                    oy[q] += dyv * (plain[2 * q] + plain[2 * q + 1])
                if w % 2:
                    ox[half_w] -= plain[w - 1]
                    oy[half_w] += dyv * plain[w - 1]
                if has_dxdy[i]:
                    oxy = dst[first + 2]
                    for q in range(half_w):
                        oxy[q] += (
                            dyv * (mx[2 * q] + mx[2 * q + 1])
                            + (my[2 * q + 1] - my[2 * q])
                            + dyv * (plain[2 * q + 1] - plain[2 * q])
                        )
                    if w % 2:
                        oxy[half_w] += dyv * mx[w - 1] - my[w - 1] - dyv * plain[w - 1]
