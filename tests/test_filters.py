"""The fused smoothing + gradient filter (divergence/_filters.py) against independent answers.

Oracles: OpenCV's ``sepFilter2D`` (the detector's current path, ``_filters.smooth`` and
``_filters.gradients``); a float64 2-D correlation of the same float32 kernels over a frame
padded by ``np.pad(mode="reflect")`` (numpy's "reflect" is OpenCV's BORDER_REFLECT_101), written
here from the definition; and exact answers: a constant frame has zero gradient, a ramp
``p x + q y`` has gradient ``(p, q)`` away from the border, and reflect-101 makes the x
derivative vanish on the first and last columns (and the y derivative on the first and last
rows) of any frame.

The bound. Every output is two folded 1-D passes of float32 sums with at most ``m = K + 2``
rounded operations per term (``K = 2 r + 1`` taps, pair sums, products, and the chain of
additions; zero-padded taps add exact zeros). By the standard bound for a rounded sum of
products, ``|fl(sum c_j a_j) - sum c_j a_j| <= gamma_m sum |c_j| |a_j|`` with
``gamma_m = m u / (1 - m u)``, ``u = 2^-24``, so after the second pass the result is within
``2 gamma_m (1 + gamma_m) |k_x|_1 |k_y|_1 max|I|`` of the exact real filter of the float32
kernels. OpenCV's float32 path obeys the same bound (its sums, folded or not, round a term at
most K + 2 times too), so the two differ by at most twice it. Against the float64 oracle (exact
to ~1e-16) once suffices.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from divergence import _filters

U32 = 2.0**-24  # unit roundoff of float32


def _kernels(sigma):
    g, d = _filters._float32_kernels(float(sigma))
    return g.astype(np.float64), d.astype(np.float64)


def _one_impl_bound(sigma, max_abs, derivative):
    """Distance of a float32 result from the exact filter, per the module docstring."""
    g, d = _kernels(sigma)
    m = g.shape[0] + 2
    gamma = m * U32 / (1.0 - m * U32)
    l1 = np.abs(g).sum() * (np.abs(d).sum() if derivative else np.abs(g).sum())
    return 2.0 * gamma * (1.0 + gamma) * l1 * max_abs


def _opencv(frames, sigma, idx):
    cv2.setNumThreads(1)
    smoothed = np.stack([_filters.smooth(f, sigma) for f in frames])
    grads = [_filters.gradients(frames[k], sigma) for k in idx]
    h, w = frames.shape[1:]
    gx = np.stack([a for a, _ in grads]) if grads else np.empty((0, h, w), np.float32)
    gy = np.stack([b for _, b in grads]) if grads else np.empty((0, h, w), np.float32)
    return smoothed, gx, gy


def _exact(frame, sigma):
    """(smoothed, gx, gy) in float64: the 2-D correlation of the float32 kernels, reflect-101."""
    g, d = _kernels(sigma)
    r = g.shape[0] // 2
    h, w = frame.shape
    padded = np.pad(frame.astype(np.float64), r, mode="reflect")
    out = {name: np.zeros((h, w)) for name in ("s", "gx", "gy")}
    for i in range(2 * r + 1):  # row offset i - r
        for j in range(2 * r + 1):  # column offset j - r
            window = padded[i : i + h, j : j + w]
            out["s"] += g[i] * g[j] * window
            out["gx"] += g[i] * d[j] * window
            out["gy"] += d[i] * g[j] * window
    return out["s"], out["gx"], out["gy"]


def _frames(rng, n, h, w):
    return rng.uniform(0.0, 255.0, (n, h, w)).astype(np.float32)


@pytest.mark.parametrize("sigma", [0.3, 0.5, 0.7, 1.0, 1.5])  # radius 1, 2, 3, 3, 5
@pytest.mark.parametrize(
    ("n", "h", "w", "idx"),
    [
        (3, 15, 17, [0, 1, 2]),  # tiny (at sigma 1.5 the kernel is 11 taps)
        (5, 16, 16, [1, 3]),  # every other frame
        (4, 21, 40, []),  # smoothing only
        (6, 32, 23, [2, 3]),  # central frames
        (2, 11, 12, [1]),  # 2 r + 1 rows at sigma 1.5
    ],
)
def test_matches_opencv(sigma, n, h, w, idx):
    rng = np.random.default_rng(h * 1000 + w)
    frames = _frames(rng, n, h, w)
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, sigma, np.array(idx, dtype=np.int64))
    ref_s, ref_gx, ref_gy = _opencv(frames, sigma, idx)
    assert smoothed.shape == (n, h, w) and gx.shape == gy.shape == (len(idx), h, w)
    assert smoothed.dtype == gx.dtype == gy.dtype == np.float32
    big = float(np.abs(frames).max())
    np.testing.assert_allclose(smoothed, ref_s, rtol=0, atol=2 * _one_impl_bound(sigma, big, False))
    tol_d = 2 * _one_impl_bound(sigma, big, True)
    np.testing.assert_allclose(gx, ref_gx, rtol=0, atol=tol_d)
    np.testing.assert_allclose(gy, ref_gy, rtol=0, atol=tol_d)


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_borders_match_the_float64_reflect_101_filter(sigma):
    # The border rows and columns (where the reflected samples enter) checked on their own,
    # against a filter written independently of both OpenCV and the module.
    rng = np.random.default_rng(7)
    r = int(np.ceil(3 * sigma))
    h, w = 2 * r + 3, 2 * r + 6
    frames = _frames(rng, 2, h, w)
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, sigma, np.array([0, 1]))
    big = float(np.abs(frames).max())
    tol_s = _one_impl_bound(sigma, big, False)
    tol_d = _one_impl_bound(sigma, big, True)
    border = np.zeros((h, w), dtype=bool)
    border[: r + 1] = border[-r - 1 :] = True
    border[:, : r + 1] = border[:, -r - 1 :] = True
    for k in range(2):
        s, ex, ey = _exact(frames[k], sigma)
        assert np.abs(smoothed[k] - s)[border].max() <= tol_s
        assert np.abs(gx[k] - ex)[border].max() <= tol_d
        assert np.abs(gy[k] - ey)[border].max() <= tol_d
        # and the interior too
        assert np.abs(smoothed[k] - s).max() <= tol_s
        assert np.abs(gx[k] - ex).max() <= tol_d
        assert np.abs(gy[k] - ey).max() <= tol_d


def test_reflect_101_zeroes_the_normal_derivative_on_the_edges():
    # I(-j) = I(j) about the edge pixel: the antisymmetric kernel's pairs cancel exactly.
    rng = np.random.default_rng(3)
    frames = _frames(rng, 1, 19, 24)
    _, gx, gy = _filters.smooth_and_gradients(frames, 1.0, np.array([0]))
    assert np.all(gx[0, :, 0] == 0.0) and np.all(gx[0, :, -1] == 0.0)
    assert np.all(gy[0, 0, :] == 0.0) and np.all(gy[0, -1, :] == 0.0)
    assert np.abs(gx[0, :, 1:-1]).max() > 1.0 and np.abs(gy[0, 1:-1]).max() > 1.0


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_constant_frame(sigma):
    value = np.float32(97.3)
    frames = np.full((3, 20, 25), value, dtype=np.float32)
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, sigma, np.array([0, 2]))
    # Exact: every difference a_j - a_-j of the folded derivative is 0.
    assert np.all(gx == 0.0) and np.all(gy == 0.0)
    # The smoothed value is the same arithmetic at every pixel, so exactly uniform; it is the
    # constant only up to the float32 kernel's sum (|sum g32 - 1| <= u) and the rounding bound:
    # float32 Gaussian weights do not sum to exactly 1, so exact equality cannot hold in general.
    assert np.all(smoothed == smoothed[0, 0, 0])
    tol = _one_impl_bound(sigma, float(value), False) + U32 * float(value)
    assert abs(float(smoothed[0, 0, 0]) - float(value)) <= tol
    zero = _filters.smooth_and_gradients(np.zeros((2, 15, 17), np.float32), sigma, np.array([1]))
    assert all(np.all(a == 0.0) for a in zero)


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_linear_ramp_gives_its_slopes_in_the_interior(sigma):
    p, q = 0.75, -1.25  # [grey / px]
    h, w = 30, 41
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    frames = (p * xx + q * yy + 60.0).astype(np.float32)[None]
    _, gx, gy = _filters.smooth_and_gradients(frames, sigma, np.array([0]))
    r = int(np.ceil(3 * sigma))
    inner = (slice(r, h - r), slice(r, w - r))
    # The float32 kernels keep sum d_j j and sum g_j equal to 1 within u each; the input ramp
    # is rounded to float32 (u max|I| per sample) and the filter adds the rounding bound.
    big = float(np.abs(frames).max())
    g, d = _kernels(sigma)
    tol = (
        _one_impl_bound(sigma, big, True)
        + U32 * big * np.abs(g).sum() * np.abs(d).sum()
        + 3 * U32 * max(abs(p), abs(q))
    )
    assert np.abs(gx[0][inner] - p).max() <= tol
    assert np.abs(gy[0][inner] - q).max() <= tol


def test_smallest_frame_and_too_small_frames():
    rng = np.random.default_rng(11)
    frames = _frames(rng, 2, 7, 7)  # 2 r + 1 at sigma 1
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, 1.0, np.array([0, 1]))
    ref_s, ref_gx, ref_gy = _opencv(frames, 1.0, [0, 1])
    big = float(np.abs(frames).max())
    assert np.abs(smoothed - ref_s).max() <= 2 * _one_impl_bound(1.0, big, False)
    assert np.abs(gx - ref_gx).max() <= 2 * _one_impl_bound(1.0, big, True)
    assert np.abs(gy - ref_gy).max() <= 2 * _one_impl_bound(1.0, big, True)
    for shape in [(2, 6, 7), (2, 7, 6)]:
        with pytest.raises(ValueError, match=r"at least 7 x 7 px .* got \d+ x \d+"):
            _filters.smooth_and_gradients(np.zeros(shape, np.float32), 1.0, np.array([0]))


def test_outputs_written_in_place_and_deterministic():
    rng = np.random.default_rng(5)
    frames = _frames(rng, 4, 18, 22)
    idx = np.array([1, 2])
    s = np.full((4, 18, 22), np.nan, np.float32)
    gx = np.full((2, 18, 22), np.nan, np.float32)
    gy = np.full((2, 18, 22), np.nan, np.float32)
    out = _filters.smooth_and_gradients(frames, 1.0, idx, s, gx, gy)
    assert out[0] is s and out[1] is gx and out[2] is gy
    again = _filters.smooth_and_gradients(frames, 1.0, idx)
    for a, b in zip(out, again, strict=True):
        assert np.array_equal(a, b)


def _good():
    return np.zeros((3, 16, 16), np.float32)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frames": np.zeros((16, 16), np.float32)}, r"3-D \(N, H, W\).*got ndim 2"),
        ({"frames": np.zeros((3, 16, 16))}, "frames must be float32, got float64"),
        ({"frames": np.zeros((3, 16, 32), np.float32)[:, :, ::2]}, "C-contiguous"),
        ({"sigma_px": 0.0}, "positive finite number of pixels, got 0.0"),
        ({"sigma_px": float("nan")}, "positive finite"),
        ({"sigma_px": "one"}, "positive finite number of pixels, got 'one'"),
        ({"frames": [[[0.0] * 16] * 16] * 3}, "numpy array, got list"),
        ({"gradient_frames": np.array([0, 3])}, r"in \[0, 3\), got values from 0 to 3"),
        ({"gradient_frames": np.array([-1])}, r"in \[0, 3\), got values from -1"),
        ({"gradient_frames": np.array([2, 1])}, r"strictly increasing, got \[2, 1\]"),
        ({"gradient_frames": np.array([1, 1])}, "strictly increasing"),
        ({"gradient_frames": np.array([0.0, 1.0])}, "1-D integer array, got ndim 1, dtype float64"),
        ({"gradient_frames": np.zeros((1, 1), np.int64)}, "1-D integer array, got ndim 2"),
        (
            {"out_smoothed": np.zeros((3, 16, 15), np.float32)},
            r"out_smoothed must be float32 of shape \(3, 16, 16\), got float32 of shape",
        ),
        ({"out_gx": np.zeros((1, 16, 16), np.float64)}, "out_gx must be float32 .* got float64"),
        ({"out_gy": np.zeros((2, 16, 16), np.float32)}, r"out_gy must be .*\(1, 16, 16\)"),
        ({"out_gx": np.zeros((1, 16, 32), np.float32)[:, :, ::2]}, "writeable C-contiguous"),
    ],
)
def test_bad_inputs_raise(kwargs, message):
    args = {"frames": _good(), "sigma_px": 1.0, "gradient_frames": np.array([1])}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        _filters.smooth_and_gradients(**args)


def test_outputs_overlapping_inputs_raise():
    frames = _good()
    with pytest.raises(ValueError, match="out_smoothed must not overlap frames"):
        _filters.smooth_and_gradients(frames, 1.0, np.array([1]), out_smoothed=frames)
    both = np.zeros((2, 16, 16), np.float32)
    with pytest.raises(ValueError, match="out_gx and out_gy must not overlap"):
        _filters.smooth_and_gradients(frames, 1.0, np.array([1]), None, both[:1], both[:1])


def test_rows_first_layout_holds_the_same_values():
    frames = np.random.default_rng(21).normal(128.0, 30.0, (6, 19, 23)).astype(np.float32)
    idx = np.array([1, 2, 4])
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, 1.0, idx)
    s_rows, gx_rows, gy_rows = _filters.smooth_and_gradients(frames, 1.0, idx, rows_first=True)
    assert s_rows.shape == (19, 6, 23) and gx_rows.shape == (19, 3, 23)
    np.testing.assert_array_equal(s_rows, smoothed.transpose(1, 0, 2))
    np.testing.assert_array_equal(gx_rows, gx.transpose(1, 0, 2))
    np.testing.assert_array_equal(gy_rows, gy.transpose(1, 0, 2))
    with pytest.raises(ValueError, match=r"out_gx must be float32 of shape \(19, 3, 23\)"):
        _filters.smooth_and_gradients(frames, 1.0, idx, out_gx=np.empty_like(gx), rows_first=True)
