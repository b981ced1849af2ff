"""The detector's compiled kernels against straightforward numpy computations of the same sums.

The accumulation (module docstring of divergence.detector, steps 1 and 3-4) is rewritten here
pixel by pixel from its definition: exact ``arctan2`` orientation bins, fancy-indexed shifted
samples, ``np.add.at`` into the pool x pool blocks. The fused fit is checked against the numpy
windowed least squares it replaces.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _fit_oracles import (
    block_sum_term,
    windowed_affine_fit,
    windowed_fit_affine_across,
    windowed_fit_changing_flow,
)

from divergence import _accumulation, _fit, _masks, _resample

PHIS = np.arange(4) * (np.pi / 4)


def _d5(q, axis):
    """The 5-point central difference ``(8 (q_{+1} - q_{-1}) - (q_{+2} - q_{-2})) / 12`` of the
    2-D array q along ``axis``, zero within 2 of its ends."""
    n = q.shape[axis]
    out = np.zeros_like(q)

    def at(m):
        sl = [slice(None)] * 2
        sl[axis] = slice(2 + m, n - 2 + m)
        return q[tuple(sl)]

    inner = [slice(None)] * 2
    inner[axis] = slice(2, n - 2)
    out[tuple(inner)] = (8 * (at(1) - at(-1)) - (at(2) - at(-2))) / 12
    return out


def _reference_blocks(
    smoothed,
    gx,
    gy,
    frames,
    half,
    shift,
    flow,
    region,
    tol_rad,
    floor,
    pool,
    phis=PHIS,
    eiv=0.0,
    own=None,
    select=None,
    after=None,
    commutator=None,
    clipped=None,
    tau=None,
):
    """Block sums (grid_h, n_phi, N_BLOCK_SUMS, grid_w) by the definition, in float64; ``eiv``:
    sigma_g^2 of the errors-in-variables terms ``sigma_g^2 r_e`` and ``sigma_g^2 r_p`` added per
    sample to the sums of g_e y and g_p y (r = flow - shift). With pool 2 or 4 the offset
    moments: each product times dx, dy (and dx dy) of the sample from its block's centre (+-0.5
    px with pool 2, -1.5 .. 1.5 px with pool 4).
    ``own[f]``: the index in gx, gy of frame f's gradient (default f); ``select[f]``: that of the
    gradient which, taken at ``x - shift``, decides the floor and the bin (default: the own);
    ``after[f]``: with it, the mean of that and the gradient ``after[f]`` at ``x + shift``.
    ``commutator``: ``(3, H, W)`` terms ``(c_xx, c_xy, c_yy)`` added to the temporal derivative
    times the Hessian of the smoothed frame by 5-point central differences of its gradients,
    ``c_xx d(g_x)/dx + c_xy (d(g_x)/dy + d(g_y)/dx) / 2 + c_yy d(g_y)/dy``. ``clipped``:
    ``(N, H, W)``, a sample of frame k at x dropped where frame k + m is set at x + m shift for
    any m of the stencil, 0 included. ``tau``: ``(F,)`` the samples' times: then also the
    products times the powers of tau of TIME_SUMS (N_TIME_BLOCK_SUMS sums in all)."""
    n_phi = len(phis)
    height, width = region.shape
    grid_h, grid_w = -(-height // pool), -(-width // pool)
    names = _accumulation.BLOCK_SUMS if tau is None else _accumulation.ALL_SUMS
    out = np.zeros((grid_h, n_phi, len(names), grid_w))
    yy, xx = np.mgrid[0:height, 0:width]
    # Offsets from the block's nominal centre (a partial block at the edge keeps it).
    dx = xx % pool - (pool - 1) / 2
    dy = yy % pool - (pool - 1) / 2
    stencil = {2: {-2: 1 / 12, -1: -8 / 12, 1: 8 / 12, 2: -1 / 12}, 1: {-1: -0.5, 1: 0.5}}[half]
    for f, k in enumerate(frames):
        a = gx[f if own is None else own[f]].astype(np.float64)
        b = gy[f if own is None else own[f]].astype(np.float64)
        sa, sb = a, b
        if select is not None:
            ys = np.clip(yy - shift[1], 0, height - 1)
            xs = np.clip(xx - shift[0], 0, width - 1)
            sa = gx[select[f]][ys, xs].astype(np.float64)
            sb = gy[select[f]][ys, xs].astype(np.float64)
        if after is not None:
            ys = np.clip(yy + shift[1], 0, height - 1)
            xs = np.clip(xx + shift[0], 0, width - 1)
            sa = 0.5 * (sa + gx[after[f]][ys, xs])
            sb = 0.5 * (sb + gy[after[f]][ys, xs])
        st = np.zeros((height, width))
        for m, weight in stencil.items():
            ys = np.clip(yy + m * shift[1], 0, height - 1)
            xs = np.clip(xx + m * shift[0], 0, width - 1)
            st += weight * smoothed[k + m][ys, xs].astype(np.float64)
        if commutator is not None:
            # 5-point central differences, none within 2 px of the border.
            inside = np.zeros((height, width), dtype=bool)
            inside[2:-2, 2:-2] = True
            hxx = _d5(a, 1)
            hyy = _d5(b, 0)
            hxy = (_d5(a, 0) + _d5(b, 1)) / 2
            term = commutator[0] * hxx + commutator[1] * hxy + commutator[2] * hyy
            st += np.where(inside, term, 0.0)
        theta = np.mod(np.arctan2(sb, sa), np.pi)  # orientation mod pi
        step = np.pi / n_phi
        nearest = np.rint(theta / step)
        off = np.abs(theta - nearest * step)
        j_of = nearest.astype(int) % n_phi
        keep = (region > 0) & (sa * sa + sb * sb >= floor**2) & (off <= tol_rad + 1e-12)
        if clipped is not None:
            for m in range(-half, half + 1):
                ys = np.clip(yy + m * shift[1], 0, height - 1)
                xs = np.clip(xx + m * shift[0], 0, width - 1)
                keep &= clipped[k + m][ys, xs] == 0
        for j, phi in enumerate(phis):
            c, s = np.cos(phi), np.sin(phi)
            sel = keep & (j_of == j)
            ge = c * a + s * b
            gp = -s * a + c * b
            alpha = c * shift[0] + s * shift[1]
            beta = -s * (shift[0] - flow[0]) + c * (shift[1] - flow[1])
            y = alpha * ge + beta * gp - st
            r_e = c * (flow[0] - shift[0]) + s * (flow[1] - shift[1])
            r_p = -s * (flow[0] - shift[0]) + c * (flow[1] - shift[1])
            products = (
                ge * ge,
                ge * y + eiv * r_e,
                y * y,
                np.ones_like(y),
                ge * gp,
                gp * gp,
                gp * y + eiv * r_p,
            )
            by_name = dict(zip(names[:7], products, strict=True))
            for i, name in enumerate(names):
                p = block_sum_term(name, by_name, dx, dy, tau[f] if tau is not None else 0.0)
                np.add.at(out[:, j, i, :], (yy[sel] // pool, xx[sel] // pool), p[sel])
    return out


def _scene(seed, height, width, n_frames, max_shift, runs=False):
    """Random frames, gradients and shifts; ``runs``: the shift constant along runs of 1-12
    pixels of each row (as a rounded smooth flow is; the kernel loads such runs as slices),
    else drawn pixel by pixel."""
    rng = np.random.default_rng(seed)
    smoothed = rng.normal(128.0, 30.0, (n_frames, height, width)).astype(np.float32)
    gx = rng.normal(0.0, 4.0, (n_frames, height, width)).astype(np.float32)
    gy = rng.normal(0.0, 4.0, (n_frames, height, width)).astype(np.float32)
    shift = rng.integers(-max_shift, max_shift + 1, (2, height, width)).astype(np.int32)
    if runs:
        for row in range(height):
            start = 0
            while start < width:
                end = start + int(rng.integers(1, 13))
                shift[:, row, start:end] = shift[:, row, start : start + 1]
                start = end
    flow = (shift + rng.uniform(-0.5, 0.5, (2, height, width))).astype(np.float32)
    region = np.zeros((height, width), np.uint8)
    region[3 : height - 3, 4 : width - 4] = 1  # the kernel must also read clamped outside it
    return smoothed, gx, gy, shift, flow, region


@pytest.mark.parametrize(
    ("half", "pool", "tol_deg", "max_shift", "n_phi", "sigma_g", "runs"),
    [
        (2, 2, 22.5, 1, 4, 0.0, False),
        (2, 2, 22.5, 1, 4, 1.7, False),
        (1, 2, 22.5, 0, 4, 0.0, False),
        (2, 1, 15.0, 2, 4, 0.9, False),
        (1, 1, 10.0, 1, 4, 0.0, False),
        (2, 4, 22.5, 1, 4, 1.3, False),
        # Shifts constant along runs of a row (long slices; samples near the border clamped).
        (2, 2, 22.5, 2, 4, 0.8, True),
        (1, 4, 22.5, 1, 4, 0.0, True),
        (2, 1, 22.5, 2, 4, 0.0, True),
        # Other direction counts take the kernel's general binning loops (4: one fused pass).
        (2, 2, 15.0, 1, 6, 0.0, False),
        (1, 1, 20.0, 1, 3, 1.1, False),
        (2, 2, 8.0, 1, 5, 0.0, False),
    ],
)
def test_fused_accumulation_equals_the_definition(
    half, pool, tol_deg, max_shift, n_phi, sigma_g, runs
):
    phis = np.arange(n_phi) * (np.pi / n_phi)
    height, width, n_frames = 23, 31, 2 * half + 3  # odd sizes: partial blocks at the edges
    smoothed, gx, gy, shift, flow, region = _scene(
        7 + half + pool, height, width, n_frames, max_shift, runs
    )
    frames = np.arange(half, n_frames - half)
    # The kernel's gradients are per central frame; pass the same ones to the reference.
    floor = 3.0
    tol = np.deg2rad(tol_deg)
    got = _accumulation.accumulate_blocks(
        smoothed,
        gx[: len(frames)],
        gy[: len(frames)],
        frames,
        half,
        shift,
        flow,
        region,
        phis,
        floor,
        tol,
        pool,
        noise_gradient_sigma=sigma_g,
    )
    want = _reference_blocks(
        smoothed,
        gx[: len(frames)],
        gy[: len(frames)],
        frames,
        half,
        shift,
        flow,
        region,
        tol,
        floor,
        pool,
        phis,
        eiv=sigma_g**2,
    )
    assert got.shape == want.shape
    assert got.shape == (-(-height // pool), n_phi, _accumulation.N_BLOCK_SUMS, -(-width // pool))
    # Same samples in the same bins: the counts are exact.
    np.testing.assert_array_equal(got[:, :, 3], want[:, :, 3])
    tiling = tol_deg >= 90.0 / n_phi  # the bins cover every orientation
    assert want[:, :, 3].sum() > 0.5 * len(frames) * region.sum() * (1 if tiling else 0.2)
    # The products agree to float32 rounding (the kernel sums them in float32 per block row).
    for i in range(_accumulation.N_BLOCK_SUMS):
        scale = np.abs(want[:, :, i]).max()
        if pool == 1 and i >= 7:
            np.testing.assert_array_equal(got[:, :, i], 0.0)
            continue
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=2e-6 * scale)


@pytest.mark.parametrize(
    ("half", "pool", "n_phi", "pair"),
    [(2, 2, 4, False), (2, 2, 4, True), (1, 1, 4, True), (2, 2, 5, True), (1, 2, 3, False)],
)
def test_fused_accumulation_selects_by_the_neighbouring_frames_gradients(half, pool, n_phi, pair):
    # The floor and the bin from frame k - 1's gradient at x - shift (pair: its mean with frame
    # k + 1's at x + shift), the products from frame k's own (gradients of frames half - 1 ..
    # N - half, as detector.selection_frames).
    phis = np.arange(n_phi) * (np.pi / n_phi)
    height, width, n_frames = 23, 31, 2 * half + 4
    smoothed, gx, gy, shift, flow, region = _scene(3 + half, height, width, n_frames, 1)
    frames = np.arange(half, n_frames - half)
    own = frames - (half - 1)
    select = own - 1
    after = own + 1 if pair else None
    grads = slice(0, len(frames) + 2)
    tol = np.deg2rad(22.5 if n_phi == 4 else 15.0)
    args = (smoothed, gx[grads], gy[grads], frames, half, shift, flow, region)
    got = _accumulation.accumulate_blocks(
        *args,
        phis,
        3.0,
        tol,
        pool,
        noise_gradient_sigma=1.3,
        gradient_index=own,
        select_index=select,
        select_next=after,
    )
    want = _reference_blocks(
        *args, tol, 3.0, pool, phis, eiv=1.3**2, own=own, select=select, after=after
    )
    np.testing.assert_array_equal(got[:, :, 3], want[:, :, 3])
    assert want[:, :, 3].sum() > 0.2 * len(frames) * region.sum()
    # Not the same samples as selecting by the own gradient.
    same = _reference_blocks(*args[:1], gx[1:], gy[1:], *args[3:], tol, 3.0, pool, phis)
    assert not np.array_equal(same[:, :, 3], want[:, :, 3])
    for i in range(_accumulation.N_BLOCK_SUMS if pool == 2 else 7):
        scale = np.abs(want[:, :, i]).max()
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=2e-6 * scale)


@pytest.mark.parametrize(("half", "pool"), [(2, 2), (1, 1)])
def test_fused_accumulation_adds_the_commutator_to_the_temporal_derivative(half, pool):
    height, width, n_frames = 23, 31, 2 * half + 3
    smoothed, gx, gy, shift, flow, region = _scene(11 + half, height, width, n_frames, 1)
    frames = np.arange(half, n_frames - half)
    terms = np.random.default_rng(4).normal(0.0, 0.3, (3, height, width)).astype(np.float32)
    args = (smoothed, gx[: len(frames)], gy[: len(frames)], frames, half, shift, flow, region)
    tol = np.deg2rad(22.5)
    got = _accumulation.accumulate_blocks(*args, PHIS, 3.0, tol, pool, commutator=terms)
    want = _reference_blocks(*args, tol, 3.0, pool, commutator=terms)
    plain = _reference_blocks(*args, tol, 3.0, pool)
    np.testing.assert_array_equal(got[:, :, 3], want[:, :, 3])
    assert not np.allclose(want[:, :, 1], plain[:, :, 1])  # the terms do change y
    for i in range(_accumulation.N_BLOCK_SUMS if pool == 2 else 7):
        scale = np.abs(want[:, :, i]).max()
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=2e-6 * scale)


@pytest.mark.parametrize(("half", "pool"), [(2, 2), (1, 1)])
def test_fused_accumulation_drops_the_clipped_samples(half, pool):
    height, width, n_frames = 23, 31, 2 * half + 3
    smoothed, gx, gy, shift, flow, region = _scene(21 + half, height, width, n_frames, 1)
    frames = np.arange(half, n_frames - half)
    rng = np.random.default_rng(5)
    clipped = (rng.uniform(size=(n_frames, height, width)) < 0.03).astype(np.uint8)
    args = (smoothed, gx[: len(frames)], gy[: len(frames)], frames, half, shift, flow, region)
    tol = np.deg2rad(22.5)
    got = _accumulation.accumulate_blocks(*args, PHIS, 3.0, tol, pool, clipped=clipped)
    want = _reference_blocks(*args, tol, 3.0, pool, clipped=clipped)
    plain = _reference_blocks(*args, tol, 3.0, pool)
    np.testing.assert_array_equal(got[:, :, 3], want[:, :, 3])
    assert 0.05 < 1 - want[:, :, 3].sum() / plain[:, :, 3].sum() < 0.5  # some, not all, dropped
    for i in range(_accumulation.N_BLOCK_SUMS if pool == 2 else 7):
        scale = np.abs(want[:, :, i]).max()
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=2e-6 * scale)


def test_commutator_terms_of_an_affine_flow_are_its_gradient_everywhere():
    # u = A x + b: the central (one-sided at the border) differences are exact, and their mean
    # over any window is the same constant: sigma^2 (A_xx, A_xy + A_yx, A_yy) at every pixel.
    from divergence.detector import _commutator_terms

    a_mat = np.array([[0.013, -0.004], [0.007, 0.021]])
    y, x = np.mgrid[0:40, 0:50].astype(np.float64)
    flow = np.stack(
        [a_mat[0, 0] * x + a_mat[0, 1] * y + 0.3, a_mat[1, 0] * x + a_mat[1, 1] * y - 0.2]
    ).astype(np.float32)
    want = 1.5**2 * np.array([a_mat[0, 0], a_mat[0, 1] + a_mat[1, 0], a_mat[1, 1]])
    for window in (1, 21):
        got = _commutator_terms(flow, 1.5, window)
        assert got.shape == (3, 40, 50) and got.dtype == np.float32
        np.testing.assert_allclose(got, want[:, None, None] * np.ones((3, 40, 50)), atol=2e-6)
    # A flow whose gradient changes: the window mean smooths it (a sine along x).
    wavy = np.stack([np.sin(x / 3.0), np.zeros_like(x)]).astype(np.float32)
    raw = _commutator_terms(wavy, 1.0, 1)[0]
    smooth = _commutator_terms(wavy, 1.0, 21)[0]
    assert smooth[:, 15:35].std() < 0.2 * raw[:, 15:35].std()


def test_fused_accumulation_is_zero_outside_the_region_and_for_flat_frames():
    smoothed, gx, gy, shift, flow, region = _scene(3, 20, 24, 7, 1)
    region[:] = 0
    frames = np.arange(2, 5)
    got = _accumulation.accumulate_blocks(
        smoothed, gx[:3], gy[:3], frames, 2, shift, flow, region, PHIS, 0.0, 0.4, 2
    )
    assert np.all(got == 0.0)
    region[2:-2, 2:-2] = 1
    zeros = np.zeros_like(gx[:3])
    got = _accumulation.accumulate_blocks(
        smoothed, zeros, zeros, frames, 2, shift, flow, region, PHIS, 1e-3, 0.4, 2
    )
    assert np.all(got == 0.0)  # no gradient above the floor: no sample


@pytest.mark.parametrize("pool", [1, 2, 4])
def test_new_sums_are_zeroed_block_row_by_block_row(monkeypatch, pool):
    # New sums are allocated empty and each block row zeroed by the kernel before its first
    # image row, rows without samples included: with the empty array full of NaN they are the
    # sums accumulated into zeros, bit for bit (23 rows: a last block row of fewer than pool).
    smoothed, gx, gy, shift, flow, region = _scene(8, 23, 31, 9, 1)
    region[:5] = 0
    region[-6:] = 0
    frames = np.arange(2, 7)
    args = (smoothed, gx[:5], gy[:5], frames, 2, shift, flow, region, PHIS, 3.0, 0.4, pool)
    into = _accumulation.accumulate_blocks(*args, out=np.zeros(
        (-(-23 // pool), len(PHIS), _accumulation.N_BLOCK_SUMS, -(-31 // pool))
    ))  # fmt: skip
    assert np.abs(into).max() > 0
    monkeypatch.setattr(np, "empty", lambda shape, *a, **k: np.full(shape, np.nan))
    np.testing.assert_array_equal(_accumulation.accumulate_blocks(*args), into)


def test_fused_accumulation_rejects_frames_without_stencil_neighbours():
    smoothed, gx, gy, shift, flow, region = _scene(4, 20, 24, 5, 1)
    with pytest.raises(ValueError, match="frames must lie 2 frames inside"):
        _accumulation.accumulate_blocks(
            smoothed,
            gx[:2],
            gy[:2],
            np.array([1, 2]),
            2,
            shift,
            flow,
            region,
            PHIS,
            1.0,
            0.4,
            2,
        )


def _pad_offsets(blocks):
    # (H, n_phi, 7, W) plain sums -> the layout of BLOCK_SUMS with zero offset moments.
    out = np.zeros((*blocks.shape[:2], _accumulation.N_BLOCK_SUMS, blocks.shape[3]))
    out[:, :, :7] = blocks
    return out


def _random_sums(rng, height, width):
    sums = rng.random((7, height, width)) * 100.0
    sums[3] = rng.integers(0, 40, (height, width))  # counts
    sums[[1, 4, 6]] -= 50.0  # signed sums
    sums[:, :12] = 0.0  # empty rows: singular windows
    return sums


@pytest.mark.parametrize("window", [5, 7, 11])
def test_directional_fits_follow_the_error_model_from_the_numpy_fit(window):
    # D = c bx + s by and the standard errors of the detector's error model, recomputed in numpy
    # from the oracle fit: sqrt(C s^2 e^T M^-1 e), s^2 = max(rss / max(n - 4, 1), sigma_t^2).
    rng = np.random.default_rng(12)
    height, width = 31, 44
    blocks = np.stack([_random_sums(rng, height, width) for _ in PHIS], axis=1)  # (7, n_phi, ..)
    blocks = np.ascontiguousarray(blocks.transpose(2, 1, 0, 3))  # (H, n_phi, 7, W)
    plain = blocks
    blocks = _pad_offsets(blocks)
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    correlation, sigma_t = 4.2, 0.3
    got = _fit.directional_fits(
        blocks, x, y, window, PHIS, correlation, sigma_t, affine_across=False
    )
    assert got.shape == (5, len(PHIS), height, width)
    for j, phi in enumerate(PHIS):
        fit = windowed_affine_fit(plain[:, j].transpose(1, 0, 2), xx, yy, window)
        c, s = np.cos(phi), np.sin(phi)
        s2 = np.maximum(fit["rss"] / np.maximum(fit["n"] - 4.0, 1.0), sigma_t**2)
        slope = c * c * fit["m_inv_xx"] + 2 * c * s * fit["m_inv_xy"] + s * s * fit["m_inv_yy"]
        want = {
            "d": c * fit["bx"] + s * fit["by"],
            "d_se": np.sqrt(np.maximum(correlation * s2 * slope, 0.0)),
            "a": fit["a"],
            "a_se": np.sqrt(np.maximum(correlation * s2 * fit["m_inv_aa"], 0.0)),
            "n": fit["n"],
        }
        assert np.isnan(want["d"]).any() and np.isfinite(want["d"]).any()
        for i, key in enumerate(_fit.DIRECTIONAL_FIT):
            np.testing.assert_array_equal(np.isnan(got[i, j]), np.isnan(want[key]), err_msg=key)
            # The kernel's window sums run in another order than cv2.boxFilter's (the oracle's):
            # float64 rounding, amplified by the centring of the moments (|x| up to 20 windows'
            # half sides here) and the 3 x 3 solve, reaches 1e-11 of D.
            np.testing.assert_allclose(got[i, j], want[key], rtol=1e-10, atol=0, err_msg=key)


def _sample_sums(rng, height, width, n_samples=6):
    # Block sums of actual samples (g_e, g_p, y): the normal matrices are positive definite, as
    # the detector's are, and the 6 x 6 oracle solves them directly.
    sums = np.zeros((7, height, width))
    for _ in range(n_samples):
        keep = rng.random((height, width)) < 0.7
        ge = rng.normal(size=(height, width)) * 10.0 * keep
        gp = rng.normal(size=(height, width)) * 4.0 * keep
        yv = (ge * 0.3 + gp * 0.1 + rng.normal(size=(height, width))) * keep
        for i, v in enumerate((ge * ge, ge * yv, yv * yv, keep, ge * gp, gp * gp, gp * yv)):
            sums[i] += v
    sums[:, :8] = 0.0  # empty rows: singular windows
    return sums


@pytest.mark.parametrize("window", [5, 7, 11])
def test_affine_across_fit_equals_the_six_parameter_least_squares(window):
    # The compiled fit with an affine across-flow (Schur complement of the across block, 3 x 3
    # cofactors) against the 6 x 6 normal equations solved by numpy, pixel by pixel:
    # D = c bx + s by, stderr sqrt(C s^2 e^T M^-1 e) with s^2 = max(rss / max(n - 6, 1), sigma_t^2).
    rng = np.random.default_rng(3)
    height, width = 23, 30
    blocks = np.stack([_sample_sums(rng, height, width) for _ in PHIS], axis=1)
    plain = np.ascontiguousarray(blocks.transpose(2, 1, 0, 3))
    blocks = _pad_offsets(plain)
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    correlation, sigma_t = 4.2, 0.3
    got = _fit.directional_fits(blocks, x, y, window, PHIS, correlation, sigma_t)
    for j, phi in enumerate(PHIS):
        fit = windowed_fit_affine_across(plain[:, j].transpose(1, 0, 2), xx, yy, window)
        c, s = np.cos(phi), np.sin(phi)
        s2 = np.maximum(fit["rss"] / np.maximum(fit["n"] - 6.0, 1.0), sigma_t**2)
        slope = c * c * fit["m_inv_xx"] + 2 * c * s * fit["m_inv_xy"] + s * s * fit["m_inv_yy"]
        want = {
            "d": c * fit["bx"] + s * fit["by"],
            "d_se": np.sqrt(correlation * s2 * slope),
            "a": fit["a"],
            "a_se": np.sqrt(correlation * s2 * fit["m_inv_aa"]),
        }
        assert np.isnan(want["d"]).any() and np.isfinite(want["d"]).any()
        for i, key in enumerate(("d", "d_se", "a", "a_se")):
            np.testing.assert_array_equal(np.isnan(got[i, j]), np.isnan(want[key]), err_msg=key)
            ok = np.isfinite(want[key])
            scale = np.abs(want[key][ok]).max()
            np.testing.assert_allclose(got[i, j][ok], want[key][ok], rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_array_equal(got[4, j], fit["n"])


@pytest.mark.parametrize("window", [5, 11])
def test_across_flow_test_picks_the_fit_by_akaike_s_rule(window):
    # Window by window, the affine across-flow fit where its two terms lower the residual sum of
    # squares by more than 2 x 2 C s^2 (s^2 its own), else the constant across-flow fit, both
    # solved by numpy (the oracles); the sums' across-flow part is varied so that both occur.
    rng = np.random.default_rng(5)
    height, width = 23, 30
    blocks = np.stack([_sample_sums(rng, height, width) for _ in PHIS], axis=1)
    plain = np.ascontiguousarray(blocks.transpose(2, 1, 0, 3))
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    # An across-flow that changes linearly over the right half: the affine terms pay there.
    ramp = np.where(xx > 0, 0.02 * xx, 0.0)
    plain[:, :, 6] += plain[:, :, 5] * ramp[:, None]  # sum g_p y += sum g_p^2 c(x)
    plain[:, :, 2] += plain[:, :, 5] * ramp[:, None] ** 2  # y^2 (no cross term: a bias only)
    blocks = _pad_offsets(plain)
    correlation, sigma_t = 4.2, 0.3
    got = _fit.directional_fits(
        blocks, x, y, window, PHIS, correlation, sigma_t, across_test=True, solve_for=("d",)
    )
    picked = {"affine": 0, "constant": 0}
    for j, phi in enumerate(PHIS):
        sums = plain[:, j].transpose(1, 0, 2)
        six = windowed_fit_affine_across(sums, xx, yy, window)
        four = windowed_affine_fit(sums, xx, yy, window)
        c, s = np.cos(phi), np.sin(phi)
        s2_6 = np.maximum(six["rss"] / np.maximum(six["n"] - 6.0, 1.0), sigma_t**2)
        s2_4 = np.maximum(four["rss"] / np.maximum(four["n"] - 4.0, 1.0), sigma_t**2)
        margin = four["rss"] - six["rss"] - 4.0 * correlation * s2_6
        constant = (margin <= 0) & np.isfinite(four["rss"])
        clear = np.abs(margin) > 1e-6 * np.abs(four["rss"])  # away from the decision's edge
        fit = {
            k: np.where(constant, four[k], six[k])
            for k in ("bx", "by", "m_inv_xx", "m_inv_xy", "m_inv_yy")
        }
        s2 = np.where(constant, s2_4, s2_6)
        slope = c * c * fit["m_inv_xx"] + 2 * c * s * fit["m_inv_xy"] + s * s * fit["m_inv_yy"]
        want_d = c * fit["bx"] + s * fit["by"]
        want_se = np.sqrt(correlation * s2 * slope)
        ok = np.isfinite(want_d) & clear
        picked["constant"] += int((constant & ok).sum())
        picked["affine"] += int((~constant & ok).sum())
        scale = np.abs(want_d[ok]).max()
        np.testing.assert_allclose(got[0, j][ok], want_d[ok], rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_allclose(got[1, j][ok], want_se[ok], rtol=1e-9)
        assert np.isnan(got[2, j]).all()  # the offset was not asked for
    assert picked["constant"] > 50 and picked["affine"] > 50


@pytest.mark.parametrize("affine", [True, False])
def test_pooled_fit_puts_every_sample_at_its_own_position(affine):
    # Per-pixel sums pooled into 2 x 2 blocks with their offset moments: the fit on the block
    # grid (window of 7 blocks) equals least squares over the 14 x 14 pixels of those blocks
    # with every pixel at its own coordinates, solved here by numpy (6 or 4 parameters).
    rng = np.random.default_rng(8)
    height, width = 30, 36  # pixels; 15 x 18 blocks
    pixel = _sample_sums(rng, height, width)  # (7, H, W)
    pixel[:, :6] = 0.0
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    dx, dy = np.where(xx % 2, 0.5, -0.5), np.where(yy % 2, 0.5, -0.5)
    gh, gw = height // 2, width // 2
    blocks = np.zeros((gh, 1, _accumulation.N_BLOCK_SUMS, gw))
    for i, name in enumerate(_accumulation.BLOCK_SUMS):
        base, _, kind = name.rpartition("_")
        if kind in ("dx", "dy", "dxdy"):
            src = (
                pixel[_accumulation.BLOCK_SUMS.index(base)]
                * {"dx": dx, "dy": dy, "dxdy": dx * dy}[kind]
            )
        else:
            src = pixel[i]
        blocks[:, 0, i] = src.reshape(gh, 2, gw, 2).sum(axis=(1, 3))
    xc = np.arange(gw) * 2.0 + 0.5
    yc = np.arange(gh) * 2.0 + 0.5
    phi = np.array([np.pi / 4])
    got = _fit.directional_fits(
        blocks, xc, yc, 7, phi, 1.0, 1e-6, affine_across=affine, offset_variance=0.25
    )
    c, s = np.cos(phi[0]), np.sin(phi[0])
    n_par = 6 if affine else 4
    for r in range(3, gh - 3):
        for q in range(3, gw - 3):
            rows = slice(2 * (r - 3), 2 * (r + 4))
            cols = slice(2 * (q - 3), 2 * (q + 4))
            w, fv, sq, n, cr, pp, pv = (a[rows, cols].ravel() for a in pixel)
            if n.sum() < 10:
                assert np.isnan(got[0, 0, r, q]) or n.sum() >= n_par
                continue
            X = xx[rows, cols].ravel() - xc[q]
            Y = yy[rows, cols].ravel() - yc[r]
            phi_e = np.stack([np.ones_like(X), X, Y])
            phi_p = phi_e if affine else phi_e[:1]
            m = np.block(
                [
                    [(phi_e * w) @ phi_e.T, (phi_e * cr) @ phi_p.T],
                    [(phi_p * cr) @ phi_e.T, (phi_p * pp) @ phi_p.T],
                ]
            )
            b = np.concatenate([phi_e @ fv, phi_p @ pv])
            theta = np.linalg.solve(m, b)
            inv = np.linalg.inv(m)
            rss = max(sq.sum() - theta @ b, 0.0)
            s2 = max(rss / max(n.sum() - n_par, 1.0), 1e-12)
            var_d = s2 * (c * c * inv[1, 1] + 2 * c * s * inv[1, 2] + s * s * inv[2, 2])
            np.testing.assert_allclose(got[0, 0, r, q], c * theta[1] + s * theta[2], rtol=1e-8)
            np.testing.assert_allclose(got[1, 0, r, q], np.sqrt(var_d), rtol=1e-8)
            np.testing.assert_allclose(got[2, 0, r, q], theta[0], rtol=1e-8)


@pytest.mark.parametrize(("h", "w", "height", "width"), [(6, 7, 12, 14), (12, 16, 23, 31)])
def test_upsample2_is_bilinear_at_the_block_centres(h, w, height, width):
    # Block j's centre sits at pixel 2 j + 1/2; pixel p takes the two nearest centres with weights
    # 3/4 and 1/4 in each axis, the border blocks replicated; masked blocks count as zero. The
    # same as cv2.resize INTER_LINEAR (to its rounding: it combines in another order).
    rng = np.random.default_rng(13)
    values = rng.normal(size=(3, h, w))
    keep = rng.random((3, h, w)) > 0.3
    got = _resample.upsample2(values, keep, height, width)

    def axis_weights(n_blocks, n_pixels):
        centres = 2.0 * np.arange(n_blocks) + 0.5
        p = np.arange(n_pixels, dtype=float)
        weights = np.clip(1.0 - np.abs(p[:, None] - centres[None, :]) / 2.0, 0.0, None)
        weights[p < centres[0], 0] = 1.0
        weights[p > centres[-1], -1] = 1.0
        return weights  # (n_pixels, n_blocks), each row sums to 1

    wy, wx = axis_weights(h, height), axis_weights(w, width)
    zeroed = np.where(keep, values, 0.0)
    want = np.einsum("pi,kij,qj->kpq", wy, zeroed, wx)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    opencv = np.stack(
        [
            cv2.resize(z, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)[:height, :width]
            for z in zeroed
        ]
    )
    np.testing.assert_allclose(got, opencv, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="at most"):
        _resample.upsample2(values, keep, 2 * h + 1, width)


def test_sampling_region_is_the_definition():
    rng = np.random.default_rng(14)
    height, width, margin, half = 19, 26, 3, 2
    shift = rng.integers(-2, 3, (2, height, width))
    got = _masks.sampling_region(shift, margin, half)
    yy, xx = np.mgrid[0:height, 0:width]
    want = np.ones((height, width), bool)
    for m in range(-half, half + 1):
        xs, ys = xx + m * shift[0], yy + m * shift[1]
        want &= (xs >= margin) & (xs < width - margin) & (ys >= margin) & (ys < height - margin)
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got.astype(bool), want)
    assert 0 < want.sum() < want.size
    still = _masks.sampling_region(np.zeros_like(shift), margin, half)
    assert still.sum() == (height - 2 * margin) * (width - 2 * margin)


def test_flow_from_offsets_recovers_a_flow_and_fills_the_gaps():
    # Offsets a_phi = e_phi . w of a known flow w: the weighted least squares returns w exactly
    # where two or more directions have data; where none has, the flow comes from the
    # neighbourhood (a uniform flow: the same w); with no data at all, zero.
    rng = np.random.default_rng(15)
    n_phi, height, width = len(PHIS), 20, 30
    w = np.array([0.7, -1.3])
    a = np.cos(PHIS)[:, None, None] * w[0] + np.sin(PHIS)[:, None, None] * w[1]
    a = np.broadcast_to(a, (n_phi, height, width)).copy()
    a_se = rng.uniform(0.5, 2.0, a.shape)
    enough = rng.random(a.shape) > 0.2
    enough[:, :5, :5] = False  # a hole: filled from the neighbourhood
    got = _fit.flow_from_offsets(a, a_se, enough, PHIS, 15)
    np.testing.assert_allclose(got, np.broadcast_to(w[:, None, None], got.shape), atol=1e-12)
    none = _fit.flow_from_offsets(a, a_se, np.zeros_like(enough), PHIS, 15)
    assert np.all(none == 0.0)


def test_finish_is_the_information_test():
    rng = np.random.default_rng(16)
    d = rng.normal(0.0, 0.01, (4, 9, 11))
    se = rng.uniform(0.0, 0.01, d.shape)
    d[0, 0, 0] = np.nan
    enough = rng.random(d.shape) > 0.2
    too_fast = rng.random(d.shape[1:]) > 0.8
    z, d_caution = 3.0, 0.004
    got_d, got_se, informative = _masks.finish(d, se, enough, too_fast, z, d_caution)
    with np.errstate(invalid="ignore"):
        decided = (np.abs(d) >= z * se) | (np.abs(d) + z * se < d_caution)
    np.testing.assert_array_equal(informative, enough & decided & ~too_fast[None])
    np.testing.assert_array_equal(got_d, np.where(enough, d, np.nan))
    np.testing.assert_array_equal(got_se, np.where(enough, se, np.nan))
    assert informative.any() and not informative.all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_all_finite(dtype):
    a = np.random.default_rng(17).normal(0.0, 1e30, (3, 4, 5)).astype(dtype)
    a[0, 0, 0] = np.finfo(dtype).max  # the largest finite value is finite
    assert _masks.all_finite(a)
    for bad in (np.nan, np.inf, -np.inf):
        b = a.copy()
        b[2, 3, 4] = bad
        assert not _masks.all_finite(b)


def test_nearest2_takes_the_block_of_each_pixel():
    mask = np.random.default_rng(18).random((2, 5, 7)) > 0.5
    for height, width in ((10, 14), (9, 13)):
        got = _resample.nearest2(mask, height, width)
        rows, cols = np.arange(height) // 2, np.arange(width) // 2
        np.testing.assert_array_equal(got, mask[:, rows][:, :, cols])
    with pytest.raises(ValueError, match="at most 10 x 14"):
        _resample.nearest2(mask, 11, 14)


def test_block_counts_sum_each_block_of_the_region():
    region = (np.random.default_rng(19).random((9, 13)) > 0.4).astype(np.uint8)
    for pool in (1, 2, 3):
        got = _masks.block_counts(region, pool)
        gh, gw = -(-9 // pool), -(-13 // pool)
        padded = np.zeros((gh * pool, gw * pool))
        padded[:9, :13] = region
        np.testing.assert_array_equal(got, padded.reshape(gh, pool, gw, pool).sum(axis=(1, 3)))


def test_rounded_shift_and_faster_than_are_rint_and_hypot():
    flow = np.random.default_rng(20).uniform(-3.0, 3.0, (2, 11, 13)).astype(np.float32)
    flow[0, 0, :4] = [0.5, -0.5, 1.5, -2.5]  # halves round to even, as np.rint
    shift = _resample.rounded_shift(flow)
    assert shift.dtype == np.int32
    np.testing.assert_array_equal(shift, np.rint(flow).astype(np.int32))
    np.testing.assert_array_equal(
        _masks.faster_than(flow, 2.0), np.hypot(*flow.astype(np.float64)) > 2.0
    )
    flow[1, 3, 3] = np.nan
    with pytest.raises(ValueError, match="flow must be finite"):
        _resample.rounded_shift(flow)


def test_directional_fits_reject_an_even_window():
    blocks = np.ones((9, len(PHIS), _accumulation.N_BLOCK_SUMS, 9))
    with pytest.raises(ValueError, match="window_px must be a positive odd integer"):
        _fit.directional_fits(blocks, np.arange(9.0), np.arange(9.0), 4, PHIS, 4.2, 0.3)


def test_accumulation_pools_one_two_or_four_pixels():
    smoothed, gx, gy, shift, flow, region = _scene(5, 20, 24, 7, 1)
    with pytest.raises(ValueError, match="pool must be 1, 2 or 4, got 3"):
        _accumulation.accumulate_blocks(
            smoothed, gx[:3], gy[:3], np.arange(2, 5), 2, shift, flow, region, PHIS, 1.0, 0.4, 3
        )


@pytest.mark.parametrize(
    ("half", "pool", "n_phi", "sigma_g", "step"),
    [(2, 2, 4, 1.3, 1), (2, 4, 4, 0.0, 2), (1, 1, 4, 0.7, 1), (2, 2, 5, 0.9, 1), (2, 1, 3, 0.0, 2)],
)
def test_fused_accumulation_weights_by_the_samples_times(half, pool, n_phi, sigma_g, step):
    # The changing flow's sums: every product also times the sample's time tau and tau^2 (the
    # kernel forms them by summation by parts over its running per-frame sums), against the
    # definition with tau per frame; the plain sums are those without tau, bit for bit.
    phis = np.arange(n_phi) * (np.pi / n_phi)
    height, width, n_frames = 23, 31, 2 * half + 9
    smoothed, gx, gy, shift, flow, region = _scene(11 + pool, height, width, n_frames, 1, True)
    frames = np.arange(half, n_frames - half)[::step]
    tau = frames - 0.5 * (frames[0] + frames[-1]) + 0.25  # off-centre: any origin
    common = (
        smoothed, gx[: len(frames)], gy[: len(frames)], frames, half, shift, flow, region,
        phis, 3.0, np.deg2rad(22.5), pool,
    )  # fmt: skip
    got = _accumulation.accumulate_blocks(*common, noise_gradient_sigma=sigma_g, tau=tau)
    plain = _accumulation.accumulate_blocks(*common, noise_gradient_sigma=sigma_g)
    want = _reference_blocks(*common[:8], np.deg2rad(22.5), 3.0, pool, phis, sigma_g**2, tau=tau)
    assert got.shape == (*plain.shape[:2], _accumulation.N_TIME_BLOCK_SUMS, plain.shape[3])
    np.testing.assert_array_equal(got[:, :, : _accumulation.N_BLOCK_SUMS], plain)
    for i, name in enumerate(_accumulation.ALL_SUMS):
        scale = np.abs(want[:, :, i]).max()
        if pool == 1 and name.endswith(("_dx", "_dy", "_dxdy")):
            np.testing.assert_array_equal(got[:, :, i], 0.0)
            continue
        assert scale > 0, name
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=4e-6 * scale)


def test_recentred_times_equal_the_sums_from_another_origin():
    # Moving the times' origin by delta in float64 (the stream's running sums) against
    # accumulating with tau - delta directly.
    smoothed, gx, gy, shift, flow, region = _scene(4, 23, 31, 13, 1, True)
    frames = np.arange(2, 11)
    common = (
        smoothed, gx[:9], gy[:9], frames, 2, shift, flow, region, PHIS, 3.0, np.deg2rad(22.5), 2,
    )  # fmt: skip
    tau = frames - 6.0
    for delta in (-3.5, 2.0):
        moved = _accumulation.recentre_times(
            _accumulation.accumulate_blocks(*common, noise_gradient_sigma=1.1, tau=tau), delta
        )
        direct = _accumulation.accumulate_blocks(*common, noise_gradient_sigma=1.1, tau=tau - delta)
        for i in range(_accumulation.N_TIME_BLOCK_SUMS):
            scale = np.abs(direct[:, :, i]).max()
            np.testing.assert_allclose(moved[:, :, i], direct[:, :, i], atol=4e-6 * scale)
    with pytest.raises(ValueError, match="samples' times"):
        _accumulation.recentre_times(np.zeros((2, 4, _accumulation.N_BLOCK_SUMS, 3)), 1.0)


@pytest.mark.parametrize(("pool", "timed"), [(2, True), (4, False), (1, True)])
def test_accumulation_adds_into_and_subtracts_from_running_sums(pool, timed):
    # The stream's running sums: accumulated into zeros they are the new sums bit for bit,
    # subtracted from zeros exactly their negation (each row's float32 sums negated, then added:
    # -(a + b) = (-a) + (-b) in IEEE arithmetic), and into running sums they add up to the sums
    # of both runs of frames at once (to float64 rounding).
    smoothed, gx, gy, shift, flow, region = _scene(7, 23, 31, 13, 1, True)
    frames = np.arange(2, 11)
    tau = frames - 6.0 if timed else None

    def sums(f, **kwargs):
        index = f - 2  # gx, gy hold the central frames 2 .. 10
        return _accumulation.accumulate_blocks(
            smoothed, gx[index], gy[index], f, 2, shift, flow, region, PHIS, 3.0,
            np.deg2rad(22.5), pool, noise_gradient_sigma=1.1,
            tau=None if tau is None else tau[index], **kwargs,
        )  # fmt: skip

    fresh = sums(frames)
    assert np.abs(fresh).max() > 0
    into = np.zeros_like(fresh)
    assert sums(frames, out=into) is into
    np.testing.assert_array_equal(into, fresh)
    np.testing.assert_array_equal(sums(frames, out=np.zeros_like(fresh), subtract=True), -fresh)
    running = sums(frames[:4])
    sums(frames[4:], out=running)
    scale = np.abs(fresh).max(axis=(0, 1, 3), keepdims=True)
    assert np.all(np.abs(running - fresh) <= 1e-5 * np.maximum(scale, 1e-300))
    sums(frames[4:], out=running, subtract=True)
    np.testing.assert_allclose(running, sums(frames[:4]), rtol=0, atol=1e-9 * np.abs(fresh).max())
    with pytest.raises(ValueError, match="subtract needs the running sums"):
        sums(frames, subtract=True)
    with pytest.raises(ValueError, match=r"out must be writeable C-contiguous float64 block sums"):
        sums(frames, out=np.zeros(fresh.shape, np.float32))
    with pytest.raises(ValueError, match=r"of shape \("):
        sums(frames, out=np.zeros((*fresh.shape[:-1], fresh.shape[-1] + 1)))
    with pytest.raises(ValueError, match="C-contiguous"):
        sums(frames, out=np.zeros(fresh.shape[::-1]).T)


@pytest.mark.parametrize(
    ("affine", "test", "timed", "solve_for"),
    [
        (True, True, True, ("d",)),
        (True, False, True, ("d", "a")),
        (False, False, True, ("a",)),
        (True, True, False, ("d", "a")),
        (False, False, False, ("d",)),
    ],
)
def test_fits_of_the_halves_are_each_half_s_fit_and_the_fit_of_both_as_one(
    affine, test, timed, solve_for
):
    # The whole window and its two halves in one pass: each half's fit is directional_fits of
    # its sums bit for bit, the whole window's the fit of the sums combined at the block level
    # (combine_runs; here formed from the halves' window sums instead) to rounding.
    smoothed, gx, gy, shift, flow, region = _scene(9, 29, 37, 15, 1, True)
    frames = np.arange(2, 13)
    runs = (frames[:5], frames[5:])
    middle = 0.5 * (frames[0] + frames[-1])
    moves = tuple(middle - 0.5 * (run[0] + run[-1]) for run in runs)

    def sums(run):
        index = run - 2
        return _accumulation.accumulate_blocks(
            smoothed, gx[index], gy[index], run, 2, shift, flow, region, PHIS, 3.0,
            np.deg2rad(22.5), 2, noise_gradient_sigma=0.8,
            tau=run - 0.5 * (run[0] + run[-1]) if timed else None,
        )  # fmt: skip

    first, second = (sums(run) for run in runs)
    height, _, _, width = first.shape
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    common = (x, y, 5, PHIS, 4.2, 0.05)
    options = {
        "affine_across": affine, "across_test": test, "offset_variance": 0.5,
        "solve_for": solve_for, "changing_flow": timed,
    }  # fmt: skip
    whole, got_first, got_second = _fit.directional_fits(
        first, *common, halves=(second, moves), **options
    )
    np.testing.assert_array_equal(got_first, _fit.directional_fits(first, *common, **options))
    np.testing.assert_array_equal(got_second, _fit.directional_fits(second, *common, **options))
    want = _fit.directional_fits(_fit.combine_runs(first, second, *moves), *common, **options)
    np.testing.assert_array_equal(np.isnan(whole), np.isnan(want))
    np.testing.assert_array_equal(whole[4], want[4])  # the counts
    for i in [i for i, name in ((0, "d"), (2, "a")) if name in solve_for]:  # D, a and stderrs
        finite = np.isfinite(want[i + 1]) & (want[i + 1] > 0)
        assert finite.mean() > 0.3
        for k in (i, i + 1):
            np.testing.assert_array_less(
                np.abs(whole[k] - want[k])[finite], 1e-8 * want[i + 1][finite]
            )
    with pytest.raises(ValueError, match="the halves' block sums must have one shape"):
        _fit.directional_fits(first, *common, halves=(second[:-1], moves), **options)
    with pytest.raises(ValueError, match="moves must be two finite numbers"):
        _fit.directional_fits(first, *common, halves=(second, (np.nan, 1.0)), **options)


def _timed_sample_sums(rng, height, width, n_samples=9):
    # Per-pixel sums of samples whose flow and across-flow change over the frames on the lower
    # half of the rows (not on the upper), with their time-weighted sums (the first eight of
    # TIME_SUMS).
    sums = np.zeros((7, height, width))
    time_sums = np.zeros((8, height, width))
    change = np.where(np.arange(height)[:, None] >= height // 2, 1.0, 0.0)
    for f in range(n_samples):
        tau = f - (n_samples - 1) / 2
        keep = rng.random((height, width)) < 0.7
        ge = rng.normal(size=(height, width)) * 10.0 * keep
        gp = rng.normal(size=(height, width)) * 4.0 * keep
        flow = 0.3 + 0.02 * tau * change
        across = 0.1 - 0.01 * tau * change
        yv = (ge * flow + gp * across + rng.normal(size=ge.shape)) * keep
        for i, v in enumerate((ge * ge, ge * yv, yv * yv, keep, ge * gp, gp * gp, gp * yv)):
            sums[i] += v
        products = (ge * ge, ge * yv, ge * gp, gp * gp, gp * yv)
        for i, v in enumerate(products):
            time_sums[i] += tau * v
        for i, v in enumerate((ge * ge, ge * gp, gp * gp)):
            time_sums[5 + i] += tau**2 * v
    sums[:, :8] = 0.0  # empty rows: singular windows
    time_sums[:, :8] = 0.0
    return sums, time_sums


def _timed_blocks(per_direction):
    height, width = per_direction[0][0].shape[1:]
    blocks = np.zeros((height, len(per_direction), _accumulation.N_TIME_BLOCK_SUMS, width))
    first_time = _accumulation.N_BLOCK_SUMS
    for j, (sums, time_sums) in enumerate(per_direction):
        blocks[:, j, :7] = sums.transpose(1, 0, 2)
        blocks[:, j, first_time : first_time + 8] = time_sums.transpose(1, 0, 2)
    return blocks


def _candidates(sums, time_sums, xx, yy, window, test, affine=True):
    # The candidate fits of the changing flow's per-window choice, in the kernel's order, each
    # with its parameter count: the time slopes with the affine (constant) across-flow, then
    # without; with the across-flow test also the constant across-flow with and without them.
    fits = []
    if affine:
        fits.append((windowed_fit_changing_flow(sums, time_sums, xx, yy, window), 8))
        fits.append((windowed_fit_affine_across(sums, xx, yy, window), 6))
    if test or not affine:
        fits.append(
            (windowed_fit_changing_flow(sums, time_sums, xx, yy, window, constant_across=True), 6)
        )
        fits.append((windowed_affine_fit(sums, xx, yy, window), 4))
    return fits


def _chosen(fits, correlation, sigma_t):
    # Akaike's choice, window by window: the least rss / (C s^2) + 2 p, s^2 the first (largest)
    # candidate's, ties to the later (smaller) one; the chosen fit's own s^2; and where no
    # choice lies within 1e-6 of a decision's edge.
    first, p0 = fits[0]
    s2_0 = np.maximum(first["rss"] / np.maximum(first["n"] - p0, 1.0), sigma_t**2)
    unit = 1.0 / (correlation * s2_0)
    best = first["rss"] * unit + 2.0 * p0
    chosen = np.zeros(best.shape, int)
    clear = np.ones(best.shape, bool)
    for i, (fit, p) in enumerate(fits[1:], start=1):
        score = fit["rss"] * unit + 2.0 * p
        clear &= ~(np.abs(score - best) <= 1e-6 * np.abs(best))
        take = (score <= best) & np.isfinite(fit["rss"])
        best = np.where(take, score, best)
        chosen = np.where(take, i, chosen)
    keys = ("a", "bx", "by", "rss", "m_inv_aa", "m_inv_xx", "m_inv_xy", "m_inv_yy")
    out = {k: np.choose(chosen, [f[k] for f, _ in fits]) for k in keys}
    out["n"] = first["n"]
    p = np.choose(chosen, [float(p) for _, p in fits])
    own = np.maximum(out["rss"] / np.maximum(out["n"] - p, 1.0), sigma_t**2)
    out["s2"] = np.where(chosen == 0, s2_0, own)
    return out, chosen, clear


@pytest.mark.parametrize(
    ("window", "test", "affine"),
    [(5, False, True), (7, False, True), (11, True, True), (7, True, True), (7, False, False)],
)
def test_changing_flow_fit_chooses_among_the_least_squares_fits_by_akaike_s_rule(
    window, test, affine
):
    # The compiled fit with the samples' times (Schur complements of the across block, then of
    # the 2 x 2 time block) against the normal equations solved by numpy, pixel by pixel: the 8-
    # (6-) parameter fit with the time slopes and the 6- (4-) parameter fit without, with the
    # affine (constant) across-flow; with the across-flow test, the four of both. Window by
    # window the least Akaike score is the answer; the sums change over the frames on half of
    # the rows only, so that fits with and without the time slopes are both chosen.
    rng = np.random.default_rng(21)
    height, width = 23, 30
    per_direction = [_timed_sample_sums(rng, height, width) for _ in PHIS]
    if test:  # an across-flow that changes over the right half: the affine terms pay there
        for sums, _ in per_direction:
            ramp = np.where(np.arange(width) > width / 2, 0.04 * np.arange(width), 0.0)
            sums[6] += sums[5] * ramp
            sums[2] += sums[5] * ramp**2
    blocks = _timed_blocks(per_direction)
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    correlation, sigma_t = 4.2, 0.3
    got = _fit.directional_fits(
        blocks, x, y, window, PHIS, correlation, sigma_t, affine_across=affine,
        across_test=test, changing_flow=True,
    )  # fmt: skip
    picked = np.zeros(4 if test else 2, int)
    for j, phi in enumerate(PHIS):
        fits = _candidates(*per_direction[j], xx, yy, window, test, affine)
        fit, chosen, clear = _chosen(fits, correlation, sigma_t)
        c, s = np.cos(phi), np.sin(phi)
        slope = c * c * fit["m_inv_xx"] + 2 * c * s * fit["m_inv_xy"] + s * s * fit["m_inv_yy"]
        want = {
            "d": c * fit["bx"] + s * fit["by"],
            "d_se": np.sqrt(correlation * fit["s2"] * slope),
            "a": fit["a"],
            "a_se": np.sqrt(correlation * fit["s2"] * fit["m_inv_aa"]),
        }
        assert np.isnan(want["d"]).any() and np.isfinite(want["d"]).any()
        for i, key in enumerate(("d", "d_se", "a", "a_se")):
            np.testing.assert_array_equal(np.isnan(got[i, j]), np.isnan(want[key]), err_msg=key)
            ok = np.isfinite(want[key]) & clear
            scale = np.abs(want[key][ok]).max()
            np.testing.assert_allclose(got[i, j][ok], want[key][ok], rtol=1e-9, atol=1e-9 * scale)
        np.testing.assert_array_equal(got[4, j], fits[0][0]["n"])
        decided = np.isfinite(want["d"]) & clear
        picked += np.bincount(chosen[decided], minlength=len(picked))
    assert picked[0] > 30 and picked[1] > 30, picked
    if test:
        assert picked[2] + picked[3] > 30, picked


def test_changing_flow_fit_needs_the_timed_sums():
    blocks = np.zeros((9, len(PHIS), _accumulation.N_BLOCK_SUMS, 9))
    x = np.arange(9.0)
    with pytest.raises(ValueError, match="samples' times"):
        _fit.directional_fits(blocks, x, x, 5, PHIS, 4.2, 0.3, changing_flow=True)
    with pytest.raises(ValueError, match="tau must hold one finite time per frame"):
        smoothed, gx, gy, shift, flow, region = _scene(5, 20, 24, 7, 1)
        _accumulation.accumulate_blocks(
            smoothed, gx[:3], gy[:3], np.arange(2, 5), 2, shift, flow, region, PHIS, 1.0, 0.4, 2,
            tau=np.array([0.0, np.nan, 1.0]),
        )  # fmt: skip
