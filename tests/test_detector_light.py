"""Light that changes: the photometric normalisation measures known gains and keeps the error
model honest under a changing exposure, flicker and a drifting illumination ramp."""

from __future__ import annotations

import numpy as np
import pytest

from divergence import _synthetic, photometric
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
