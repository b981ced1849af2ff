"""Private: the detector's accumulation, per-block sums of the brightness-constancy products.

:func:`accumulate_blocks` takes the smoothed frames, their gradients at the central frames, the
integer shift and the flow of the coarse-to-fine step and the sampling region, and sums, per
direction bin, over the frames and over ``pool x pool`` pixel blocks, the products named in
:data:`BLOCK_SUMS`: the seven sums the fit needs (``g_e^2, g_e y, y^2, n, g_e g_p, g_p^2, g_p y``)
and, with pool 2 or 4, the moments of the samples' offsets from their block's centre; given the
samples' times (``tau``), also the products weighted by the powers of tau that the changing and
the accelerating flow's terms need, tau to tau^4 (:data:`TIME_SUMS`; :func:`recentre_times` moves
their origin). The work is
one fused Numba pass (single-threaded, compiled on first use and cached on disk), float32 over one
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
# With the samples' times (``tau``, the changing flow's terms of divergence.detector, step 13):
# the sums weighted by the sample's frame time tau = k - k_ref, and by tau^2, that the fit's two
# time-slope nuisance parameters need, and the first offset moments of three of them; then
# (the accelerating flow's terms, step 15) those weighted by tau^2, tau^3 and tau^4 and the
# offset moments that the flow's time curvature and D's time slope need. Appended to
# BLOCK_SUMS, in this order. A name is its power of tau (that many t's), the product, and the
# offset moment.
TIME_SUMS = (
    "t_w",
    "t_value",
    "t_cross",
    "t_perp_weight",
    "t_perp_value",
    "tt_w",
    "tt_cross",
    "tt_perp_weight",
    "t_w_dx",
    "t_w_dy",
    "t_cross_dx",
    "t_cross_dy",
    "t_perp_weight_dx",
    "t_perp_weight_dy",
    "tt_value",
    "ttt_w",
    "tttt_w",
    "ttt_cross",
    "tt_w_dx",
    "tt_w_dy",
    "tt_cross_dx",
    "tt_cross_dy",
    "t_w_dxdy",
    "tt_w_dxdy",
    "t_value_dx",
    "t_value_dy",
    "t_cross_dxdy",
    "ttt_w_dx",
    "ttt_w_dy",
)
ALL_SUMS = BLOCK_SUMS + TIME_SUMS
N_TIME_BLOCK_SUMS = len(ALL_SUMS)
# The kernel's row buffers, by the sum each holds: the seven plain sums, then (with tau) sum
# tau p of g_e^2, g_e y, g_e g_p, g_p^2, g_p y and the count, sum tau^2 p of g_e^2, g_e g_p,
# g_p^2, then sum tau^2 p of g_e y, sum tau^3 p and tau^4 p of g_e^2, sum tau^3 p of g_e g_p and
# sum tau^2 of the count (None: the counts weighted by tau, kept for the errors-in-variables
# terms only).
_ROW_SUMS = (
    "w", "value", "square", "n", "cross", "perp_weight", "perp_value",
    "t_w", "t_value", "t_cross", "t_perp_weight", "t_perp_value", "t_n",
    "tt_w", "tt_cross", "tt_perp_weight", "tt_value", "ttt_w", "tttt_w", "ttt_cross", "tt_n",
)  # fmt: skip


def _index(name: str) -> int:
    return ALL_SUMS.index(name) if name in ALL_SUMS else -1


# Per row buffer: its index in ALL_SUMS (-1: none, the counts weighted by tau), and those of its
# offset moments dx, dy and dx dy (-1 where it has none).
_OUT_INDEX = np.array([_index(n) for n in _ROW_SUMS], dtype=np.int64)
_DX_INDEX = np.array([_index(n + "_dx") for n in _ROW_SUMS], dtype=np.int64)
_DY_INDEX = np.array([_index(n + "_dy") for n in _ROW_SUMS], dtype=np.int64)
_DXDY_INDEX = np.array([_index(n + "_dxdy") for n in _ROW_SUMS], dtype=np.int64)


def offset_variance(pool: int) -> float:
    """Mean dx^2 (and dy^2) per sample of the offsets from the centre of a full ``pool x pool``
    block, dx in ``-(pool - 1) / 2 .. (pool - 1) / 2`` px: ``(pool^2 - 1) / 12`` (0.25 for pool 2,
    1.25 for pool 4, 0 for pool 1)."""
    return (pool * pool - 1) / 12.0


@numba.njit(inline="always", error_model="numpy")
def _gathered_selection(flat_gx, flat_gy, sbase, nbase, both, prev_offset, next_offset):
    # One pixel's selecting gradient from clamped flat offsets (a pixel whose samples would
    # leave the frame): frame k - 1's at x - shift, with ``both`` averaged with frame k + 1's
    # at x + shift (the same float32 operations as the sliced loops).
    va = flat_gx[sbase + prev_offset]
    vb = flat_gy[sbase + prev_offset]
    if both:
        va = (va + flat_gx[nbase + next_offset]) * np.float32(0.5)
        vb = (vb + flat_gy[nbase + next_offset]) * np.float32(0.5)
    return va, vb


@numba.njit(inline="always", error_model="numpy")
def _gathered_stencil(flat, offsets, k, width, half, x, c8, c1):
    # One pixel's temporal derivative from clamped flat offsets, the 5-frame (half = 2) or
    # 3-frame stencil (the same float32 operations as the sliced loops).
    if half == 2:
        return (
            flat[(k + 1) * width + offsets[2, x]] - flat[(k - 1) * width + offsets[1, x]]
        ) * c8 - (
            flat[(k + 2) * width + offsets[3, x]] - flat[(k - 2) * width + offsets[0, x]]
        ) * c1
    return (flat[(k + 1) * width + offsets[2, x]] - flat[(k - 1) * width + offsets[1, x]]) * (
        np.float32(0.5)
    )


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
    tau,
    use_time,
    negate,
    fresh,
    out,
):
    # Written for the vectoriser: rows outer, frames inside, and every innermost loop runs over
    # the pixels of one row and writes one to three arrays that are separate allocations (LLVM
    # vectorises such loops; loops writing more arrays, or views of one array, or with
    # data-dependent branches, stay scalar). A sample enters bin j through a select instead of
    # a branch. Per pixel and bin the seven products of BLOCK_SUMS are formed from the sample
    # itself, ``y = alpha g_e + beta g_p - S_t`` with the pixel's shift terms alpha, beta (they
    # do not change between frames), and summed over the frames in seven float32 row buffers
    # ``acc[i]`` (n_phi, W): products of the quantities the fit uses, so no sum cancels, and the
    # buffers (36 KB at W = 320) stay in the first-level cache. Once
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
    f64 = np.float64
    acc = (
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
        np.zeros((n_phi, width), dtype=f32),
    )
    # With the samples' times: sum tau p (g_e^2, g_e y, g_e g_p, g_p^2, g_p y, count), sum
    # tau^2 p (g_e^2, g_e g_p, g_p^2), then sum tau^2 p (g_e y), tau^3 p and tau^4 p (g_e^2),
    # tau^3 p (g_e g_p) and tau^2 p (count), the row buffers 7 .. 20 (_ROW_SUMS).
    # They are not summed sample by sample (more loops per bin): after frame f the plain buffers
    # hold the sums S_f over frames 0 .. f, and by summation by parts sum_f w_f p_f = w_L S_L -
    # sum_{f < L} (w_{f+1} - w_f) S_f for the weights w = tau^m, one multiply-add per buffer and
    # frame.
    t_width = width if use_time else 1
    tacc = (
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
        np.zeros((n_phi, t_width), dtype=f32),
    )
    rows = acc + tacc
    n_rows = 21 if use_time else 7
    # The plain buffer each time buffer weights, and by which power of tau (_T_SOURCE, _T_POWER).
    t_source = _T_SOURCE
    t_power = _T_POWER
    alpha = np.empty((n_phi, width), dtype=f32)
    beta = np.empty((n_phi, width), dtype=f32)
    v = np.empty((n_phi, width), dtype=f32)
    best = np.empty(width, dtype=f32)
    keep = np.empty(width, dtype=f32)
    t = np.empty(width, dtype=f32)
    # The shifted samples. The integer shift is constant along runs of a row (segments: it is
    # a rounded smooth flow), and along a run the samples x + m shift of frame k + m are
    # contiguous: slices at a fixed offset, loaded as vectors (a per-pixel gather cost about a
    # quarter of the kernel). A segment's pixels whose samples would leave the frame lie outside
    # the sampling region (masked out); they are gathered with clamped flat offsets: those of
    # frame 0 (frame k + m adds (k + m) W), m = -2, -1, 1, 2, in ``offsets``.
    offsets = np.empty((4, width), dtype=np.uint32)  # unsigned: no wraparound test
    flat = smoothed.reshape(height * n_all * width)
    row_stride = n_all * width
    # The selecting gradient (floor and bin) of frame k - 1 at x - shift, when select_index[f]
    # >= 0: its flat offsets in gx, gy, and the gathered row.
    grad_offsets = np.empty(width, dtype=np.uint32)
    next_offsets = np.empty(width, dtype=np.uint32)
    # Segment sg: pixels seg_x0 .. seg_x1 - 1, of which seg_lo .. seg_hi - 1 have every sample
    # inside the frame; seg_d[i] the flat offset of sample m (as in ``offsets``) minus x,
    # seg_prev and seg_next those of the selecting gradients at x - shift and x + shift.
    seg_x0 = np.empty(width, dtype=np.int64)
    seg_x1 = np.empty(width, dtype=np.int64)
    seg_lo = np.empty(width, dtype=np.int64)
    seg_hi = np.empty(width, dtype=np.int64)
    seg_d = np.empty((4, width), dtype=np.int64)
    seg_prev = np.empty(width, dtype=np.int64)
    seg_next = np.empty(width, dtype=np.int64)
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
        if fresh and y % pool == 0:
            # New sums (``out`` allocated empty): each block row zeroed just before its first
            # image row is added, while it is in cache (zeroing the whole array first cost
            # about 1.5 ms more per 18 MB array).
            out[y // pool] = 0.0
        reg = region[y]
        # Rows without samples are skipped. (Visiting only the region's span of a row was
        # 7 times slower: an index that may be negative, to numba, blocks vectorisation.)
        if not reg.any():
            continue
        for i in range(n_rows):
            rows[i][:] = 0.0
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
        n_seg = 0
        x = 0
        while x < width:
            sx = shift[0, y, x]
            sy = shift[1, y, x]
            x1 = x + 1
            while x1 < width and shift[0, y, x1] == sx and shift[1, y, x1] == sy:
                x1 += 1
            reach = half * abs(sx)
            lo = max(x, reach)
            hi = max(min(x1, width - reach), lo)
            seg_x0[n_seg] = x
            seg_x1[n_seg] = x1
            seg_lo[n_seg] = min(lo, x1)
            seg_hi[n_seg] = min(hi, x1)
            for i in range(4):
                m = i - 2 if i < 2 else i - 1
                ys = min(max(y + m * sy, 0), height - 1)
                seg_d[i, n_seg] = ys * row_stride + m * sx
            seg_prev[n_seg] = min(max(y - sy, 0), height - 1) * grad_stride - sx
            seg_next[n_seg] = min(max(y + sy, 0), height - 1) * grad_stride + sx
            n_seg += 1
            x = x1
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
            if select_index[f] >= 0 and select_next[f] >= 0 and half == 2:
                # The usual case in one loop per segment: the selecting gradients at x -+ shift
                # and the 5-frame temporal derivative (the same samples' positions).
                sbase = select_index[f] * width
                nbase = select_next[f] * width
                for sg in range(n_seg):
                    lo = seg_lo[sg]
                    n = seg_hi[sg] - lo
                    pa = flat_gx[sbase + seg_prev[sg] + lo : sbase + seg_prev[sg] + lo + n]
                    pb = flat_gy[sbase + seg_prev[sg] + lo : sbase + seg_prev[sg] + lo + n]
                    na = flat_gx[nbase + seg_next[sg] + lo : nbase + seg_next[sg] + lo + n]
                    nb = flat_gy[nbase + seg_next[sg] + lo : nbase + seg_next[sg] + lo + n]
                    b0 = (k - 2) * width + seg_d[0, sg] + lo
                    b1 = (k - 1) * width + seg_d[1, sg] + lo
                    b2 = (k + 1) * width + seg_d[2, sg] + lo
                    b3 = (k + 2) * width + seg_d[3, sg] + lo
                    q_m2 = flat[b0 : b0 + n]
                    q_m1 = flat[b1 : b1 + n]
                    q_p1 = flat[b2 : b2 + n]
                    q_p2 = flat[b3 : b3 + n]
                    oa = sel_a[lo : lo + n]
                    ob = sel_b[lo : lo + n]
                    tt = t[lo : lo + n]
                    for i in range(n):
                        oa[i] = (pa[i] + na[i]) * f32(0.5)
                        ob[i] = (pb[i] + nb[i]) * f32(0.5)
                        tt[i] = (q_p1[i] - q_m1[i]) * c8 - (q_p2[i] - q_m2[i]) * c1
                    for part in range(2):
                        xa = seg_x0[sg] if part == 0 else seg_hi[sg]
                        xb = seg_lo[sg] if part == 0 else seg_x1[sg]
                        for x in range(xa, xb):
                            sel_a[x], sel_b[x] = _gathered_selection(
                                flat_gx, flat_gy, sbase, nbase, True, grad_offsets[x],
                                next_offsets[x],
                            )  # fmt: skip
                            t[x] = _gathered_stencil(flat, offsets, k, width, 2, x, c8, c1)
                sa = sel_a
                sb = sel_b
            else:
                if select_index[f] >= 0:
                    sbase = select_index[f] * width
                    nbase = select_next[f] * width
                    both = select_next[f] >= 0
                    for sg in range(n_seg):
                        lo = seg_lo[sg]
                        n = seg_hi[sg] - lo
                        pa = flat_gx[sbase + seg_prev[sg] + lo : sbase + seg_prev[sg] + lo + n]
                        pb = flat_gy[sbase + seg_prev[sg] + lo : sbase + seg_prev[sg] + lo + n]
                        oa = sel_a[lo : lo + n]
                        ob = sel_b[lo : lo + n]
                        if both:
                            na = flat_gx[nbase + seg_next[sg] + lo : nbase + seg_next[sg] + lo + n]
                            nb = flat_gy[nbase + seg_next[sg] + lo : nbase + seg_next[sg] + lo + n]
                            for i in range(n):
                                oa[i] = (pa[i] + na[i]) * f32(0.5)
                            for i in range(n):
                                ob[i] = (pb[i] + nb[i]) * f32(0.5)
                        else:
                            for i in range(n):
                                oa[i] = pa[i]
                            for i in range(n):
                                ob[i] = pb[i]
                        # The segment's pixels whose samples would leave the frame (outside the
                        # sampling region, masked out): gathered with clamped offsets.
                        for part in range(2):
                            xa = seg_x0[sg] if part == 0 else seg_hi[sg]
                            xb = seg_lo[sg] if part == 0 else seg_x1[sg]
                            for x in range(xa, xb):
                                sel_a[x], sel_b[x] = _gathered_selection(
                                    flat_gx, flat_gy, sbase, nbase, both, grad_offsets[x],
                                    next_offsets[x],
                                )  # fmt: skip
                    sa = sel_a
                    sb = sel_b
                # Temporal derivative, 5-frame (half = 2) or 3-frame stencil, of the shifted frames.
                for sg in range(n_seg):
                    lo = seg_lo[sg]
                    n = seg_hi[sg] - lo
                    tt = t[lo : lo + n]
                    if half == 2:
                        b0 = (k - 2) * width + seg_d[0, sg] + lo
                        b1 = (k - 1) * width + seg_d[1, sg] + lo
                        b2 = (k + 1) * width + seg_d[2, sg] + lo
                        b3 = (k + 2) * width + seg_d[3, sg] + lo
                        q_m2 = flat[b0 : b0 + n]
                        q_m1 = flat[b1 : b1 + n]
                        q_p1 = flat[b2 : b2 + n]
                        q_p2 = flat[b3 : b3 + n]
                        for i in range(n):
                            tt[i] = (q_p1[i] - q_m1[i]) * c8 - (q_p2[i] - q_m2[i]) * c1
                    else:
                        b1 = (k - 1) * width + seg_d[1, sg] + lo
                        b2 = (k + 1) * width + seg_d[2, sg] + lo
                        q_m1 = flat[b1 : b1 + n]
                        q_p1 = flat[b2 : b2 + n]
                        for i in range(n):
                            tt[i] = (q_p1[i] - q_m1[i]) * f32(0.5)
                    for part in range(2):
                        xa = seg_x0[sg] if part == 0 else seg_hi[sg]
                        xb = seg_lo[sg] if part == 0 else seg_x1[sg]
                        for x in range(xa, xb):
                            t[x] = _gathered_stencil(flat, offsets, k, width, half, x, c8, c1)
            rg = reg
            if use_clipped:
                # The sensor clipped: a sample whose stencil's samples (frames k - half .. k +
                # half at x + m shift) lie near a clipped pixel is not brightness-constancy data.
                # Along each segment the stencil's samples are slices, as in the temporal
                # derivative (gathered per pixel, this mask had cost 2.5 times as much); the
                # pixels whose samples would leave the frame are gathered.
                base = y * row_stride + k * width
                for x in range(width):
                    reg_f[x] = reg[x] if flat_clip[base + x] == 0 else np.uint8(0)
                zero8 = np.uint8(0)
                for sg in range(n_seg):
                    lo = seg_lo[sg]
                    n = seg_hi[sg] - lo
                    rf = reg_f[lo : lo + n]
                    b1 = (k - 1) * width + seg_d[1, sg] + lo
                    b2 = (k + 1) * width + seg_d[2, sg] + lo
                    c_m1 = flat_clip[b1 : b1 + n]
                    c_p1 = flat_clip[b2 : b2 + n]
                    if half == 2:
                        b0 = (k - 2) * width + seg_d[0, sg] + lo
                        b3 = (k + 2) * width + seg_d[3, sg] + lo
                        c_m2 = flat_clip[b0 : b0 + n]
                        c_p2 = flat_clip[b3 : b3 + n]
                        for i in range(n):
                            hit = (c_m2[i] | c_m1[i] | c_p1[i] | c_p2[i]) != 0
                            rf[i] = zero8 if hit else rf[i]
                    else:
                        for i in range(n):
                            hit = (c_m1[i] | c_p1[i]) != 0
                            rf[i] = zero8 if hit else rf[i]
                    for part in range(2):
                        xa = seg_x0[sg] if part == 0 else seg_hi[sg]
                        xb = seg_lo[sg] if part == 0 else seg_x1[sg]
                        for x in range(xa, xb):
                            for i in range(4):
                                m = i - 2 if i < 2 else i - 1
                                if half == 1 and (m == -2 or m == 2):
                                    continue
                                if flat_clip[(k + m) * width + offsets[i, x]] != 0:
                                    reg_f[x] = zero8
                rg = reg_f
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
                al = alpha[j]
                be = beta[j]
                # The sample's g_e, g_p and y in bin j, zero outside it (the sums then need no
                # mask), formed in each of the three loops (cheaper than storing them).
                r0 = acc[0][j]
                r1 = acc[1][j]
                r2 = acc[2][j]
                for x in range(width):
                    m = keep[x] == fj
                    gex = c * a[x] + s * b[x] if m else zero
                    gpx = c * b[x] - s * a[x] if m else zero
                    yx = al[x] * gex + be[x] * gpx - t[x] if m else zero
                    r0[x] += gex * gex
                    r1[x] += gex * yx
                    r2[x] += yx * yx
                r4 = acc[4][j]
                r5 = acc[5][j]
                r6 = acc[6][j]
                for x in range(width):
                    m = keep[x] == fj
                    gex = c * a[x] + s * b[x] if m else zero
                    gpx = c * b[x] - s * a[x] if m else zero
                    yx = al[x] * gex + be[x] * gpx - t[x] if m else zero
                    r4[x] += gex * gpx
                    r5[x] += gpx * gpx
                    r6[x] += gpx * yx
                r3 = acc[3][j]
                for x in range(width):
                    r3[x] += f32(1.0) if keep[x] == fj else zero
            if use_time and f + 1 < n_frames:
                # Summation by parts (above): the plain sums so far, weighted by the step of
                # tau and of tau^2 to the next frame.
                d1 = tau[f + 1] - tau[f]
                d2 = tau[f + 1] * tau[f + 1] - tau[f] * tau[f]
                # Three loops per bin, each writing three buffers (the vectoriser's limit).
                for j in range(n_phi):
                    for i in range(3):
                        src = acc[t_source[6 + i]][j]  # g_e^2, g_e g_p, g_p^2
                        more = acc[t_source[(1, 4, 5)[i]]][j]  # g_e y, g_p y, count
                        p1 = tacc[(0, 2, 3)[i]][j]
                        p2 = tacc[6 + i][j]
                        p3 = tacc[(1, 4, 5)[i]][j]
                        for x in range(width):
                            p1[x] += d1 * src[x]
                            p2[x] += d2 * src[x]
                            p3[x] += d1 * more[x]
                # The accelerating flow's: tau^2 g_e y, tau^2 count, tau^3 g_e g_p, then
                # tau^3 and tau^4 g_e^2.
                t0 = tau[f]
                t1 = tau[f + 1]
                d3 = t1 * t1 * t1 - t0 * t0 * t0
                d4 = (t1 * t1) * (t1 * t1) - (t0 * t0) * (t0 * t0)
                for j in range(n_phi):
                    s1 = acc[1][j]
                    s3 = acc[3][j]
                    s4 = acc[4][j]
                    p1 = tacc[9][j]
                    p2 = tacc[13][j]
                    p3 = tacc[12][j]
                    for x in range(width):
                        p1[x] += d2 * s1[x]
                        p2[x] += d2 * s3[x]
                        p3[x] += d3 * s4[x]
                    s0 = acc[0][j]
                    p1 = tacc[10][j]
                    p2 = tacc[11][j]
                    for x in range(width):
                        p1[x] += d3 * s0[x]
                        p2[x] += d4 * s0[x]
        if use_time:
            last = tau[n_frames - 1]
            last2 = last * last
            last3 = last2 * last
            last4 = last2 * last2
            for j in range(n_phi):
                for i in range(14):
                    src = acc[t_source[i]][j]
                    p1 = tacc[i][j]
                    power = t_power[i]
                    weight = last if power == 1 else last2
                    weight = last3 if power == 3 else (last4 if power == 4 else weight)
                    for x in range(width):
                        p1[x] = weight * src[x] - p1[x]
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
                cnt = acc[3][j]
                al = alpha[j]
                be = beta[j]
                r = acc[1][j]
                for x in range(width):
                    r[x] += eiv * cnt[x] * (c * flow[0, y, x] + s * flow[1, y, x] - al[x])
                r = acc[6][j]
                for x in range(width):
                    r[x] -= eiv * cnt[x] * be[x]
                if use_time:
                    # The same terms weighted by the samples' times: count -> sum tau, and
                    # sum tau^2 for sum tau^2 g_e y (the accelerating flow's).
                    for u in range(2):
                        tcnt = tacc[(5, 13)[u]][j]
                        r = tacc[(1, 9)[u]][j]
                        for x in range(width):
                            r[x] += eiv * tcnt[x] * (c * flow[0, y, x] + s * flow[1, y, x] - al[x])
                    tcnt = tacc[5][j]
                    r = tacc[4][j]
                    for x in range(width):
                        r[x] -= eiv * tcnt[x] * be[x]
        if negate:
            # Subtracted from ``out``: the row's sums negated (exactly) before they are added.
            for i in range(n_rows):
                for j in range(n_phi):
                    r = rows[i][j]
                    for x in range(width):
                        r[x] = -r[x]
        by = y // pool
        if pool == 1:
            for j in range(n_phi):
                for i in range(n_rows):
                    if _OUT_INDEX[i] < 0:
                        continue
                    r = rows[i][j]
                    o = out[by, j, _OUT_INDEX[i]]
                    for x in range(width):
                        o[x] += np.float64(r[x])
            continue
        if pool == 4:
            # Pool 4: as pool 2 below, the offsets dx, dy = -1.5, -0.5, 0.5, 1.5 px.
            dy = f64(y % 4) - 1.5
            quad_w = width // 4
            for j in range(n_phi):
                for i in range(n_rows):
                    if _OUT_INDEX[i] < 0:
                        continue
                    r = rows[i][j]
                    o = out[by, j, _OUT_INDEX[i]]
                    first = _DX_INDEX[i]
                    for q in range(quad_w):
                        o[q] += (
                            np.float64(r[4 * q])
                            + np.float64(r[4 * q + 1])
                            + np.float64(r[4 * q + 2])
                            + np.float64(r[4 * q + 3])
                        )
                    for x in range(4 * quad_w, width):
                        o[quad_w] += np.float64(r[x])
                    if first < 0:  # square, n: no offset moments
                        continue
                    ox = out[by, j, first]
                    oy = out[by, j, _DY_INDEX[i]]
                    for q in range(quad_w):
                        total = (
                            np.float64(r[4 * q])
                            + np.float64(r[4 * q + 1])
                            + np.float64(r[4 * q + 2])
                            + np.float64(r[4 * q + 3])
                        )
                        ox[q] += 0.5 * (
                            np.float64(r[4 * q + 2]) - np.float64(r[4 * q + 1])
                        ) + 1.5 * (np.float64(r[4 * q + 3]) - np.float64(r[4 * q]))
                        oy[q] += dy * total
                    for x in range(4 * quad_w, width):
                        ox[quad_w] += (f64(x - 4 * quad_w) - 1.5) * np.float64(r[x])
                        oy[quad_w] += dy * np.float64(r[x])
                    if _DXDY_INDEX[i] >= 0:
                        # sum A dx dy = dy sum A dx over the row: the row's part of ox, times dy.
                        oxy = out[by, j, _DXDY_INDEX[i]]
                        for q in range(quad_w):
                            oxy[q] += dy * (
                                0.5 * (np.float64(r[4 * q + 2]) - np.float64(r[4 * q + 1]))
                                + 1.5 * (np.float64(r[4 * q + 3]) - np.float64(r[4 * q]))
                            )
                        for x in range(4 * quad_w, width):
                            oxy[quad_w] += dy * (f64(x - 4 * quad_w) - 1.5) * np.float64(r[x])
            continue
        # Pool 2: the plain block sums and the moments of the samples' offsets (dx, dy = +-0.5
        # px) from their block's centre, sum A dx, sum A dy (and sum A dx dy for the weights),
        # in one pass per sum (BLOCK_SUMS order).
        dy = 0.5 if (y % 2) else -0.5
        half_w = width // 2
        for j in range(n_phi):
            for i in range(n_rows):
                if _OUT_INDEX[i] < 0:
                    continue
                r = rows[i][j]
                o = out[by, j, _OUT_INDEX[i]]
                first = _DX_INDEX[i]
                if first < 0:  # no offset moments
                    for q in range(half_w):
                        o[q] += np.float64(r[2 * q]) + np.float64(r[2 * q + 1])
                    if width % 2:
                        o[half_w] += np.float64(r[width - 1])
                    continue
                ox = out[by, j, first]
                oy = out[by, j, _DY_INDEX[i]]
                if _DXDY_INDEX[i] >= 0:
                    oxy = out[by, j, _DXDY_INDEX[i]]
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
    tau: np.ndarray | None = None,
    out: np.ndarray | None = None,
    subtract: bool = False,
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
    ``tau``: ``(F,)`` the time of each of ``frames`` (frames, from a reference frame: small,
    the sums are float32 per row), or None. With it the result has :data:`N_TIME_BLOCK_SUMS`
    sums, :data:`ALL_SUMS`: also the sums of the products weighted by tau, tau^2, tau^3 and
    tau^4 named in :data:`TIME_SUMS` (their errors-in-variables terms weighted by tau and tau^2
    too).
    ``out``: block sums of this shape (float64, C-contiguous) to add the sums to, in place, and
    return (running sums: :mod:`divergence.stream`), or None for new ones; ``subtract``: subtract
    them instead (each image row's float32 sums negated, exactly, then added).
    """
    if pool not in (1, 2, 4):
        raise ValueError(f"pool must be 1, 2 or 4, got {pool!r}")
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
    if tau is not None:
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (n_used,) or not np.isfinite(tau).all():
            raise ValueError(
                f"tau must hold one finite time per frame ({n_used}), got shape {tau.shape}"
            )
    n_sums = N_BLOCK_SUMS if tau is None else N_TIME_BLOCK_SUMS
    shape = (-(-height // pool), len(phis), n_sums, -(-width // pool))
    fresh = out is None
    if fresh:
        if subtract:
            raise ValueError("subtract needs the running sums to subtract from (out)")
        out = np.empty(shape)  # zeroed by the kernel, block row by block row
    elif (
        not isinstance(out, np.ndarray)
        or out.shape != shape
        or out.dtype != np.float64
        or not out.flags.c_contiguous
        or not out.flags.writeable
    ):
        raise ValueError(
            f"out must be writeable C-contiguous float64 block sums of shape {shape}, got "
            f"{getattr(out, 'dtype', type(out).__name__)} of shape {np.shape(out)}"
        )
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
        np.zeros(max(n_used, 1), dtype=f32) if tau is None else tau.astype(f32),
        tau is not None,
        bool(subtract),
        fresh,
        out,
    )
    return out


def recentre_times(blocks: np.ndarray, delta: float, *, in_place: bool = False) -> np.ndarray:
    """The block sums ``(..., N_TIME_BLOCK_SUMS, W)`` of :func:`accumulate_blocks` with the
    samples' times measured from ``delta`` frames later, ``tau' = tau - delta``: by the binomial
    theorem ``sum tau'^m p = sum_k C(m, k) (-delta)^(m - k) sum tau^k p`` (``sum tau' p = sum tau
    p - delta sum p``, ``sum tau'^2 p = sum tau^2 p - 2 delta sum tau p + delta^2 sum p``, and so
    on to tau^4; the plain sums are unchanged). A new array, or ``blocks`` itself (float64)
    changed in place."""
    if not in_place:
        blocks = np.array(blocks, dtype=np.float64)
    elif blocks.dtype != np.float64:
        raise ValueError(f"recentre_times in place needs float64 block sums, got {blocks.dtype}")
    if blocks.shape[-2] != N_TIME_BLOCK_SUMS:
        raise ValueError(
            f"recentre_times needs the block sums with the samples' times ({N_TIME_BLOCK_SUMS} "
            f"sums), got {blocks.shape[-2]}"
        )
    d = float(delta)
    if d != 0.0:
        flat = blocks.reshape(-1, N_TIME_BLOCK_SUMS, blocks.shape[-1])
        _recentre_kernel(flat, d, RECENTRE_CHAINS)
    return blocks


def time_power(name: str) -> tuple[int, str]:
    """The power m of tau that a sum's name carries and the plain sum it weights:
    ``"tt_w_dx"`` -> ``(2, "w_dx")``, ``"value"`` -> ``(0, "value")``."""
    head, _, rest = name.partition("_")
    if rest and head and set(head) == {"t"}:
        return len(head), rest
    return 0, name


# The kernel's time row buffers (7 ..): the plain row buffer each weights, and by which power of
# tau (from their names, _ROW_SUMS).
_T_SOURCE = tuple(_ROW_SUMS.index(time_power(n)[1]) for n in _ROW_SUMS[7:])
_T_POWER = tuple(time_power(n)[0] for n in _ROW_SUMS[7:])


def recentre_chains(names: tuple[str, ...]) -> np.ndarray:
    """For every time-weighted name in ``names``, highest power first: the power m and the
    indices of the same product weighted by tau^m, tau^(m - 1), .., tau^0 (``(n, 6)`` int64,
    padded with -1): what :func:`recentre_times` moves, and :mod:`divergence._fit` moves the
    same way for its moment images."""
    rows = []
    for name in names:
        m, base = time_power(name)
        if m == 0:
            continue
        chain = [names.index(("t" * k + "_" + base) if k else base) for k in range(m, -1, -1)]
        rows.append([m] + chain + [-1] * (5 - len(chain)))
    rows.sort(key=lambda r: -r[0])
    return np.array(rows, dtype=np.int64).reshape(-1, 6)


# recentre_times' chains over ALL_SUMS (recentre_chains).
RECENTRE_CHAINS = recentre_chains(ALL_SUMS)


@numba.njit(forceinline=True, error_model="numpy")
def binomial(m, k):
    # C(m, k) as a float (recentre_times' and divergence._fit's moves of the times).
    out = 1.0
    for i in range(k):
        out = out * (m - i) / (i + 1)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _recentre_kernel(blocks, d, chains):
    # blocks (R, N_TIME_BLOCK_SUMS, W) float64, in place. The chains come highest power first,
    # so each sum reads the lower powers before they move. tau^1 and tau^2 as before the higher
    # powers existed (the same operations, so the same rounding).
    for r in range(blocks.shape[0]):
        row = blocks[r]
        for i in range(chains.shape[0]):
            m = chains[i, 0]
            top = row[chains[i, 1]]
            if m == 1:
                p = row[chains[i, 2]]
                for q in range(row.shape[1]):
                    top[q] -= d * p[q]
            elif m == 2:
                t = row[chains[i, 2]]
                p = row[chains[i, 3]]
                for q in range(row.shape[1]):
                    top[q] += -2.0 * d * t[q] + d * d * p[q]
            else:
                for k in range(m):
                    # the term of tau^k: C(m, k) (-d)^(m - k)
                    coefficient = binomial(m, k) * (-d) ** (m - k)
                    low = row[chains[i, 1 + m - k]]
                    for q in range(row.shape[1]):
                        top[q] += coefficient * low[q]
