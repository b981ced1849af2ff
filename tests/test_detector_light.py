"""Light that changes: the photometric normalisation measures known gains and keeps the error
model honest under a changing exposure, flicker and a drifting illumination ramp."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from divergence import _filters, _synthetic, photometric
from divergence import calibration as cal
from divergence.detector import DetectorParams, detect

PHIS = DetectorParams().phis


def _static(n=12, h=96, w=128, seed=4):
    # The texture at frame resolution (area-averaged from its supersampled grid), n times.
    tex = _synthetic.texture(seed, (h, w))
    s = _synthetic.SUPERSAMPLE
    grey = tex.reshape(h, s, w, s).mean(axis=(1, 3)).astype(np.float32)
    return np.ascontiguousarray(np.stack([grey] * n))


def test_gains_of_a_static_scene_are_the_applied_ones():
    # A static texture under known per-pair gains, affine across the image: flicker-like global
    # gains and a ramp. With zero flow the estimate is exact up to the noise-free rounding.
    frames = _static()
    n, h, w = frames.shape
    rng = np.random.default_rng(1)
    rates = np.zeros((n - 1, 3))
    rates[:, 0] = rng.uniform(-0.02, 0.02, n - 1)
    rates[:, 1] = rng.uniform(-0.01, 0.01, n - 1)
    fields = photometric.gain_fields(rates, h, w)
    assert fields[(n - 1) // 2].min() == fields[(n - 1) // 2].max() == 1.0
    changed = (frames * fields).astype(np.float32)
    got = photometric.estimate_gains(changed, np.zeros((2, h, w)), 1.0, 6)
    np.testing.assert_allclose(got[:, :2], rates[:, :2], atol=2e-4)
    np.testing.assert_allclose(got[:, 2], 0.0, atol=2e-4)
    out, _, worst = photometric.normalise(
        changed, changed[:, ::2, ::2].copy(), np.zeros((2, h, w), np.float32), 1.0, 6
    )
    assert worst >= 1.0
    np.testing.assert_allclose(out[:, 10:-10, 10:-10], frames[:, 10:-10, 10:-10], atol=0.2)


def test_constant_light_is_left_as_it_is():
    # A translating texture without any brightness change: the measured gains are of the order
    # of their errors and the frames change by far less than a grey level.
    settings = cal.CalibrationSettings()
    seq = cal.make_sequence("stone", cal.Motion("translation", 0.8), settings, PHIS)
    frames = cal.add_noise(seq.frames, 1.0, 3)
    det = detect(
        frames,
        seq.k_matrix,
        speed_m_per_frame=0.003,
        params=DetectorParams(noise_sigma_grey=1.04, photometric_normalisation=True),
    )
    assert det.thresholds["photometric_gain_rate_max"][0] < 5e-4


@pytest.mark.parametrize(
    ("texture", "kind"), [("stone", "gain"), ("portrait", "flicker"), ("brick", "gradient")]
)
def test_calibration_targets_hold_when_the_light_changes(texture, kind):
    # D = 0 (translation) under +1 %/frame gain, +-2 % flicker or a drifting ramp: the targets
    # of the study (coverage at 2 and 3 standard errors, danger and caution) hold with the
    # normalisation, and the measured gain rate is the applied one where it is global.
    settings = cal.CalibrationSettings()
    motion = cal.Motion("translation", 0.8)
    seq = cal.make_sequence(texture, motion, settings, PHIS)
    metrics, _ = cal.run_cell(seq, motion, 1.0, settings, photometric_kind=kind, noise_seed=11)
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    assert metrics["danger_fraction"] <= 0.005
    assert metrics["caution_fraction"] <= 0.02
    assert metrics["informative_fraction"] >= 0.5
    if kind == "gain":
        frames = cal.add_noise(cal.photometric(seq.frames, kind), 1.0, 0)
        det = detect(
            frames,
            seq.k_matrix,
            speed_m_per_frame=0.003,
            params=DetectorParams(photometric_normalisation=True),
        )
        assert abs(det.thresholds["photometric_gain_rate_max"][0] - 0.01) < 1e-3


def _gains_numpy(frames, flow, sigma, margin, commutator):
    # The regression of the module docstring stated directly: per frame pair, the samples of
    # every other pixel of every other row whose shifted sample stays inside, e with the
    # commutator sigma^2 A : H_m added (the Hessian by 5-point central differences of the
    # gradients), least squares on S_m [1, X, Y], then again without residuals beyond 3 robust
    # stds.
    n, h, w = frames.shape
    smoothed, gx, gy = _filters.smooth_and_gradients(frames, sigma, np.arange(n))
    smoothed, gx, gy = (a.astype(np.float64) for a in (smoothed, gx, gy))
    shift = np.rint(flow).astype(np.int64)
    ys, xs = np.mgrid[margin : h - margin : 2, margin : w - margin : 2]
    ys, xs = ys.ravel(), xs.ravel()
    out = np.zeros((n - 1, 3))

    def d5(a, k, y, x, dy, dx):
        # The 5-point central difference (8 (a_{+1} - a_{-1}) - (a_{+2} - a_{-2})) / 12.
        return (
            8 * (a[k, y + dy, x + dx] - a[k, y - dy, x - dx])
            - (a[k, y + 2 * dy, x + 2 * dx] - a[k, y - 2 * dy, x - 2 * dx])
        ) / 12

    def hess(k, y, x, c):
        # c: the coefficients at the sample's unshifted pixel (where the flow is read too).
        hxx = d5(gx, k, y, x, 0, 1)
        hyy = d5(gy, k, y, x, 1, 0)
        hxy = 0.5 * (d5(gx, k, y, x, 1, 0) + d5(gy, k, y, x, 0, 1))
        return c[0] * hxx + c[1] * hxy + c[2] * hyy

    for k in range(n - 1):
        xq, yq = xs + shift[0, ys, xs], ys + shift[1, ys, xs]
        ok = (xq >= margin) & (xq < w - margin) & (yq >= margin) & (yq < h - margin)
        y0, x0, y1, x1 = ys[ok], xs[ok], yq[ok], xq[ok]
        s0, s1 = smoothed[k, y0, x0], smoothed[k + 1, y1, x1]
        gmx = 0.5 * (gx[k, y0, x0] + gx[k + 1, y1, x1])
        gmy = 0.5 * (gy[k, y0, x0] + gy[k + 1, y1, x1])
        e = s1 - s0 + gmx * (flow[0, y0, x0] - (x1 - x0)) + gmy * (flow[1, y0, x0] - (y1 - y0))
        c = commutator[:, y0, x0]
        e = e + 0.5 * (hess(k, y0, x0, c) + hess(k + 1, y1, x1, c))
        sm = 0.5 * (s0 + s1)
        d = np.stack([sm, sm * (x0 - (w - 1) / 2) / w, sm * (y0 - (h - 1) / 2) / w], axis=1)
        coef = np.linalg.lstsq(d, e, rcond=None)[0]
        resid = e - d @ coef
        keep = np.abs(resid) <= 3.0 * 1.4826 * np.median(np.abs(resid))
        out[k] = np.linalg.lstsq(d[keep], e[keep], rcond=None)[0]
    return out


def test_gain_kernel_with_the_commutator_is_the_stated_regression():
    # A texture moving by a smooth non-integer flow, a random smooth commutator field: the
    # compiled regression equals its numpy statement.
    rng = np.random.default_rng(8)
    frames = _static(n=6, h=80, w=100, seed=2)
    frames = (frames * (1.0 + 0.01 * rng.standard_normal((6, 1, 1)))).astype(np.float32)
    yy, xx = np.mgrid[0:80, 0:100].astype(np.float64)
    flow = np.stack([0.7 + 0.004 * (xx - 50), -0.4 + 0.003 * (yy - 40)])
    commutator = np.stack([0.02 * np.sin(xx / 17.0), 0.01 * np.cos(yy / 11.0), 0.015 + 0 * xx])
    got = photometric.estimate_gains(frames, flow, 1.0, 5, commutator)
    want = _gains_numpy(frames, flow, 1.0, 5, commutator)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12)
    # A zero field is no commutator at all.
    np.testing.assert_array_equal(
        photometric.estimate_gains(frames, flow, 1.0, 5, np.zeros_like(commutator)),
        photometric.estimate_gains(frames, flow, 1.0, 5),
    )
    with pytest.raises(ValueError, match="commutator must have shape"):
        photometric.estimate_gains(frames, flow, 1.0, 5, commutator[:, :10])
    with pytest.raises(ValueError, match="margin must be at least 1"):
        photometric.estimate_gains(frames, flow, 1.0, 0)


def test_gain_of_a_zooming_texture_without_a_light_change_is_zero_with_the_commutator():
    # A zoom under constant light, noise-free, along its exact flow at half resolution: the
    # smoothing's commutator (sigma^2 a Laplacian S for a zoom a) reads as a gain unless it is
    # taken out of the regression; with it the measured gain is at the rounding level.
    settings = cal.CalibrationSettings()
    rate = 0.015
    seq = cal.make_sequence("bark", cal.Motion("zoom", rate), settings, PHIS)
    half = np.stack([cv2.pyrDown(f) for f in seq.frames])
    _, h, w = half.shape
    cx, cy = (seq.k_matrix[0, 2] - 0.5) / 2.0, (seq.k_matrix[1, 2] - 0.5) / 2.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    flow = rate * np.stack([xx - cx, yy - cy])
    plain = photometric.estimate_gains(half, flow, 1.0, 6)
    # sigma^2 (A_xx, A_xy + A_yx, A_yy) with A = rate I and sigma^2 the Gaussian's (1) plus
    # pyrDown's (1 / 4, divergence.photometric.normalise).
    s2 = 1.0 + photometric.PYRDOWN_VARIANCE_HALF_PX2
    commutator = s2 * np.stack([np.full((h, w), rate), np.zeros((h, w)), np.full((h, w), rate)])
    taken_out = photometric.estimate_gains(half, flow, 1.0, 6, commutator)
    assert np.abs(plain[:, 0]).mean() > 2e-4
    assert np.abs(taken_out[:, 0]).mean() < 0.1 * np.abs(plain[:, 0]).mean()


def test_pixel_blur_lowers_the_error_of_a_noise_free_zoom():
    # Area-sampled frames of a texture zooming at 0.015 / frame, no noise: D = 0.015 exactly.
    # The commutator with the smoothing and the pixel's own blur (1 / 12 px^2, a 1 px box)
    # leaves a smaller error than with the smoothing alone.
    settings = cal.CalibrationSettings()
    seq = cal.make_sequence("brick", cal.Motion("zoom", 0.015), settings, PHIS)
    rms = {}
    for blur in (0.0, 1.0 / 12.0):
        det = detect(
            seq.frames,
            seq.k_matrix,
            speed_m_per_frame=0.003,
            params=DetectorParams(noise_sigma_grey=0.3, pixel_blur_px2=blur),
        )
        inf = det.informative & seq.scored[None]
        assert inf.mean() > 0.5
        rms[blur] = float(np.sqrt(np.mean((det.divergence[inf] - seq.d_true[inf]) ** 2)))
    assert rms[1.0 / 12.0] < 0.9 * rms[0.0]


def test_pyramid_blur_adds_the_binomial_kernel_and_halves_lengths():
    # A well-sampled Gaussian blob of variance v (px^2 per axis) after cv2.pyrDown has, in the
    # half-resolution pixels, the variance _pyramid_blur_px2 says: pyrDown's binomial kernel adds
    # its own (1 px^2) and the lengths halve.
    from divergence.detector import _pyramid_blur_px2

    v = 6.0
    y, x = np.mgrid[0:128, 0:128].astype(np.float64)
    blob = np.exp(-((x - 64.5) ** 2 + (y - 64.5) ** 2) / (2 * v)).astype(np.float32)
    for levels in (1, 2):
        small = blob
        for _ in range(levels):
            small = cv2.pyrDown(small)
        xx = np.mgrid[0 : small.shape[0], 0 : small.shape[1]][1].astype(np.float64)
        w = small.astype(np.float64) / small.sum()
        mean = (w * xx).sum()
        measured = (w * (xx - mean) ** 2).sum()
        assert measured == pytest.approx(_pyramid_blur_px2(v, levels), rel=1e-3)
    assert _pyramid_blur_px2(0.3, 0) == 0.3
    with pytest.raises(ValueError, match="pixel_blur_px2"):
        DetectorParams(pixel_blur_px2=-0.1)
    with pytest.raises(ValueError, match="pixel_blur_px2"):
        DetectorParams(pixel_blur_px2=float("nan"))
