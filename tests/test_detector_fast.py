"""The detector's compiled kernels against straightforward numpy computations of the same sums.

The accumulation (module docstring of divergence.detector, steps 1 and 3-4) is rewritten here
pixel by pixel from its definition: exact ``arctan2`` orientation bins, fancy-indexed shifted
samples, ``np.add.at`` into the pool x pool blocks. The fused fit is checked against the numpy
windowed least squares it replaces.
"""

from __future__ import annotations

import numpy as np
import pytest

from divergence import _moments

PHIS = np.arange(4) * (np.pi / 4)


def _reference_blocks(smoothed, gx, gy, frames, half, shift, flow, region, tol_rad, floor, pool):
    """Block sums (grid_h, n_phi, 7, grid_w) by the definition, in float64."""
    n_phi = len(PHIS)
    height, width = region.shape
    grid_h, grid_w = -(-height // pool), -(-width // pool)
    out = np.zeros((grid_h, n_phi, 7, grid_w))
    yy, xx = np.mgrid[0:height, 0:width]
    stencil = {2: {-2: 1 / 12, -1: -8 / 12, 1: 8 / 12, 2: -1 / 12}, 1: {-1: -0.5, 1: 0.5}}[half]
    for f, k in enumerate(frames):
        a = gx[f].astype(np.float64)
        b = gy[f].astype(np.float64)
        st = np.zeros((height, width))
        for m, weight in stencil.items():
            ys = np.clip(yy + m * shift[1], 0, height - 1)
            xs = np.clip(xx + m * shift[0], 0, width - 1)
            st += weight * smoothed[k + m][ys, xs].astype(np.float64)
        theta = np.mod(np.arctan2(b, a), np.pi)  # orientation mod pi
        step = np.pi / n_phi
        nearest = np.rint(theta / step)
        off = np.abs(theta - nearest * step)
        j_of = nearest.astype(int) % n_phi
        keep = (region > 0) & (a * a + b * b >= floor**2) & (off <= tol_rad + 1e-12)
        for j, phi in enumerate(PHIS):
            c, s = np.cos(phi), np.sin(phi)
            sel = keep & (j_of == j)
            ge = c * a + s * b
            gp = -s * a + c * b
            alpha = c * shift[0] + s * shift[1]
            beta = -s * (shift[0] - flow[0]) + c * (shift[1] - flow[1])
            y = alpha * ge + beta * gp - st
            products = (ge * ge, ge * y, y * y, np.ones_like(y), ge * gp, gp * gp, gp * y)
            for i, p in enumerate(products):
                np.add.at(out[:, j, i, :], (yy[sel] // pool, xx[sel] // pool), p[sel])
    return out


def _scene(seed, height, width, n_frames, max_shift):
    rng = np.random.default_rng(seed)
    smoothed = rng.normal(128.0, 30.0, (n_frames, height, width)).astype(np.float32)
    gx = rng.normal(0.0, 4.0, (n_frames, height, width)).astype(np.float32)
    gy = rng.normal(0.0, 4.0, (n_frames, height, width)).astype(np.float32)
    shift = rng.integers(-max_shift, max_shift + 1, (2, height, width)).astype(np.int32)
    flow = (shift + rng.uniform(-0.5, 0.5, (2, height, width))).astype(np.float32)
    region = np.zeros((height, width), np.uint8)
    region[3 : height - 3, 4 : width - 4] = 1  # the kernel must also read clamped outside it
    return smoothed, gx, gy, shift, flow, region


@pytest.mark.parametrize(
    ("half", "pool", "tol_deg", "max_shift"),
    [(2, 2, 22.5, 1), (1, 2, 22.5, 0), (2, 1, 15.0, 2), (1, 1, 10.0, 1)],
)
def test_fused_accumulation_equals_the_definition(half, pool, tol_deg, max_shift):
    height, width, n_frames = 23, 31, 2 * half + 3  # odd sizes: partial blocks at the edges
    smoothed, gx, gy, shift, flow, region = _scene(
        7 + half + pool, height, width, n_frames, max_shift
    )
    frames = np.arange(half, n_frames - half)
    # The kernel's gradients are per central frame; pass the same ones to the reference.
    floor = 3.0
    tol = np.deg2rad(tol_deg)
    got = _moments.accumulate_blocks(
        smoothed,
        gx[: len(frames)],
        gy[: len(frames)],
        frames,
        half,
        shift,
        flow,
        region,
        PHIS,
        floor,
        tol,
        pool,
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
    )
    assert got.shape == want.shape == (-(-height // pool), 4, 7, -(-width // pool))
    # Same samples in the same bins: the counts are exact.
    np.testing.assert_array_equal(got[:, :, 3], want[:, :, 3])
    assert want[:, :, 3].sum() > 0.5 * len(frames) * region.sum() * (1 if tol_deg == 22.5 else 0.2)
    # The products agree to float32 rounding (the kernel sums them in float32 per block row).
    for i in range(7):
        scale = np.abs(want[:, :, i]).max()
        np.testing.assert_allclose(got[:, :, i], want[:, :, i], rtol=0, atol=2e-6 * scale)


def test_fused_accumulation_is_zero_outside_the_region_and_for_flat_frames():
    smoothed, gx, gy, shift, flow, region = _scene(3, 20, 24, 7, 1)
    region[:] = 0
    frames = np.arange(2, 5)
    got = _moments.accumulate_blocks(
        smoothed, gx[:3], gy[:3], frames, 2, shift, flow, region, PHIS, 0.0, 0.4, 2
    )
    assert np.all(got == 0.0)
    region[2:-2, 2:-2] = 1
    zeros = np.zeros_like(gx[:3])
    got = _moments.accumulate_blocks(
        smoothed, zeros, zeros, frames, 2, shift, flow, region, PHIS, 1e-3, 0.4, 2
    )
    assert np.all(got == 0.0)  # no gradient above the floor: no sample


def test_fused_accumulation_rejects_frames_without_stencil_neighbours():
    smoothed, gx, gy, shift, flow, region = _scene(4, 20, 24, 5, 1)
    with pytest.raises(ValueError, match="frames must lie 2 frames inside"):
        _moments.accumulate_blocks(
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


@pytest.mark.parametrize("window_px", [5, 11])
def test_fused_fit_equals_the_numpy_windowed_least_squares(window_px):
    rng = np.random.default_rng(11)
    height, width = 37, 52
    sums = rng.random((7, height, width)) * 100.0
    sums[3] = rng.integers(0, 40, (height, width))  # counts
    sums[[1, 4, 6]] -= 50.0  # signed sums
    sums[:, :12] = 0.0  # empty rows (more than a window): singular windows are NaN in both
    x = np.arange(width) * 2.0 + 0.5 - (2 * width - 1) / 2.0
    y = np.arange(height) * 2.0 + 0.5 - (2 * height - 1) / 2.0
    xx, yy = np.meshgrid(x, y)
    want = _moments.windowed_affine_fit(*sums, xx, yy, window_px)
    got = _moments.windowed_affine_fit_sums(sums, x, y, window_px)
    assert set(got) == set(want)
    assert np.isnan(want["bx"]).any() and np.isfinite(want["bx"]).any()
    for key in want:
        np.testing.assert_array_equal(np.isnan(got[key]), np.isnan(want[key]), err_msg=key)
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=0, err_msg=key)


def test_fused_fit_rejects_an_even_window():
    with pytest.raises(ValueError, match="window_px must be a positive odd integer"):
        _moments.windowed_affine_fit_sums(np.ones((7, 9, 9)), np.arange(9.0), np.arange(9.0), 4)
