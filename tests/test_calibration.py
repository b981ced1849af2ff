"""The calibration study: exact divergence of its sequences, its targets on a fixed subset of
cells, the noise estimate against known added noise, and the files it writes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from divergence import calibration as cal
from divergence import noise
from divergence.detector import DetectorParams, detect

SETTINGS = cal.CalibrationSettings()
PHIS = DetectorParams().phis


def _velocity(g, x, y):
    w3 = g[2, 0] * x + g[2, 1] * y + g[2, 2]
    return g[0, 0] * x + g[0, 1] * y + g[0, 2] - x * w3, g[1, 0] * x + g[1, 1] * y + g[
        1, 2
    ] - y * w3


@pytest.mark.parametrize(
    "motion",
    [
        cal.Motion("pan", 0.3),
        cal.Motion("tilt", 0.2),
        cal.Motion("roll", 0.5),
        cal.Motion("zoom", 0.01),
    ],
)
def test_true_divergence_is_the_derivative_of_the_projected_velocity(motion):
    # D_phi = d(e . v) / d(e . x) by central differences of the velocity field of the generator.
    k = cal._synthetic.camera_matrix(64, 48)
    g = cal.generator(motion, k)
    d = cal.true_divergence(g, PHIS, 48, 64)
    y, x = np.mgrid[0:48, 0:64].astype(np.float64)
    h = 1e-3
    for j, phi in enumerate(PHIS):
        e = np.array([np.cos(phi), np.sin(phi)])
        up = _velocity(g, x + h * e[0], y + h * e[1])
        dn = _velocity(g, x - h * e[0], y - h * e[1])
        want = ((up[0] - dn[0]) * e[0] + (up[1] - dn[1]) * e[1]) / (2 * h)
        np.testing.assert_allclose(d[j], want, rtol=1e-6, atol=1e-12)
    if motion.name == "roll":
        np.testing.assert_allclose(d, 0.0, atol=1e-15)
    if motion.name == "zoom":
        np.testing.assert_allclose(d, motion.rate, rtol=1e-12)


def test_translation_sequence_moves_the_texture_by_the_rate():
    # One px / frame along x: frame k+1 is frame k moved one pixel right (area sampling of the
    # same texture at the same sub-pixel phase), up to the bilinear warp of the fine grid.
    seq = cal.make_sequence("stone", cal.Motion("translation", 1.0, 0.0), SETTINGS, PHIS)
    a, b = seq.frames[10], seq.frames[11]
    assert np.abs(b[:, 1:] - a[:, :-1]).max() < 0.05
    assert np.abs(b - a).mean() > 1.0  # it does move
    np.testing.assert_array_equal(seq.d_true, 0.0)


def test_approach_truth_is_the_pinhole_divergence_of_a_plane_moving_closer():
    # A fronto-parallel plane at depth Z_k = Z_mid - (k - k_mid) v, seen by a pinhole camera:
    # its image scale about the principal point is Z_mid / Z_k, and D (every direction) is the
    # derivative of the image velocity along the image, here by central differences in k and x.
    n, rate, z_mid, f, cx = 24, 0.01, 0.4, 300.0, 31.5
    mid = (n - 1) / 2.0
    v = rate * z_mid

    def image_x(big_x, k):
        return f * big_x / (z_mid - (k - mid) * v) + cx

    np.testing.assert_allclose(
        cal.approach_scales(rate, n),
        [z_mid / (z_mid - (k - mid) * v) for k in range(n)],
        rtol=1e-12,
    )
    h, dx = 1e-4, 1e-3
    per_frame = []
    for k in cal.central_frames(n):
        vel = [(image_x(big_x, k + h) - image_x(big_x, k - h)) / (2 * h) for big_x in (0.0, dx)]
        per_frame.append((vel[1] - vel[0]) / (image_x(dx, k) - image_x(0.0, k)))
    assert cal.approach_divergence(rate, n) == pytest.approx(np.mean(per_frame), rel=1e-6)
    seq = cal.make_sequence("stone", cal.Motion("approach", rate), SETTINGS, PHIS)
    np.testing.assert_array_equal(seq.d_true, cal.approach_divergence(rate, SETTINGS.n_frames))


def test_approach_sequence_scales_the_texture_about_the_principal_point():
    # Frame k + 1 is frame k magnified by s_{k+1} / s_k about the principal point (up to the
    # resampling); the inverse scale does not match it.
    motion = cal.Motion("approach", 0.01)
    seq = cal.make_sequence("stone", motion, SETTINGS, PHIS)
    scales = cal.approach_scales(motion.rate, SETTINGS.n_frames)
    k = 12
    cx, cy = seq.k_matrix[0, 2], seq.k_matrix[1, 2]
    inner = (slice(40, -40), slice(40, -40))

    def mismatch(ratio):
        m = np.array([[ratio, 0.0, cx * (1 - ratio)], [0.0, ratio, cy * (1 - ratio)]])
        warped = cv2.warpAffine(seq.frames[k], m, seq.frames[k].shape[::-1], flags=cv2.INTER_CUBIC)
        return np.abs(warped[inner] - seq.frames[k + 1][inner]).mean()

    ratio = scales[k + 1] / scales[k]
    assert mismatch(ratio) < 0.25 * mismatch(1.0 / ratio)
    assert mismatch(ratio) < 0.25 * np.abs(seq.frames[k][inner] - seq.frames[k + 1][inner]).mean()


SUBSET = [
    ("bark", cal.Motion("translation", 0.8), 1.0, "given"),
    ("stone", cal.Motion("roll", 0.3), 2.0, "estimated"),
    ("portrait", cal.Motion("roll", 0.3), 1.0, "given"),
    ("portrait", cal.Motion("translation", 0.8), 0.5, "estimated"),
    ("brick", cal.Motion("pan", 0.1), 1.0, "given"),
    # The approach: its flow and its D grow over the frames (the changing flow's terms).
    ("wall", cal.Motion("approach", 0.005), 1.0, "given"),
    ("portrait", cal.Motion("approach", 0.005), 1.0, "estimated"),
]


@pytest.mark.parametrize(("texture", "motion", "noise_grey", "model"), SUBSET)
def test_calibration_targets_hold_on_a_fixed_subset(texture, motion, noise_grey, model):
    # An honest standard error: |z| <= 3 for at least 99 % and |z| <= 2 for 95 % of the
    # informative pixel-directions; where D = 0 at most 0.5 % danger and 2 % caution; and still
    # informative (a mute model would pass the first two).
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    metrics, z = cal.run_cell(seq, motion, noise_grey, SETTINGS, noise_model=model, noise_seed=7)
    assert metrics["n"] == z.size > 50_000
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    if motion.name in cal.ZERO_D_MOTIONS:
        assert metrics["danger_fraction"] <= 0.005
        assert metrics["caution_fraction"] <= 0.02
    assert metrics["informative_fraction"] >= 0.5


# The man-made wall (flat faces, mortar joints: a small informative fraction) where the error
# model used to fail: translating at 4 grey levels (false danger from samples selected by their
# own gradient noise: 6 % before the selection by the neighbouring frames' gradients), and
# rolling at 0.5 deg / frame (the commutator's flow gradient, texture-tied before it was
# averaged over the window).
WALL_SUBSET = [
    ("wall", cal.Motion("translation", 0.8), 4.0, "given"),
    ("wall", cal.Motion("translation", 1.5), 2.0, "estimated"),
    ("wall", cal.Motion("roll", 0.5), 1.0, "given"),
]


@pytest.mark.parametrize(("texture", "motion", "noise_grey", "model"), WALL_SUBSET)
def test_calibration_targets_hold_on_the_wall(texture, motion, noise_grey, model):
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    metrics, z = cal.run_cell(seq, motion, noise_grey, SETTINGS, noise_model=model, noise_seed=7)
    assert metrics["n"] == z.size > 15_000
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    assert metrics["danger_fraction"] <= 0.005
    assert metrics["caution_fraction"] <= 0.02
    assert metrics["informative_fraction"] >= 0.1


# Where the coarse flow's own error broke the error model (the fine pass's flow from a first
# fine pass, in divergence.detector): the stone rolling at 0.5 deg / frame at low noise
# (the across-flow term), and under a changing light the gain read from that error (brick
# zooming under a 1 %/frame gain, the wall translating under it).
FINE_FLOW_SUBSET = [
    ("stone", cal.Motion("roll", 0.5), 0.5, "none"),
    ("brick", cal.Motion("zoom", 0.005), 0.5, "gain"),
    ("wall", cal.Motion("translation", 0.8), 0.5, "gain"),
]


@pytest.mark.parametrize(("texture", "motion", "noise_grey", "light"), FINE_FLOW_SUBSET)
def test_calibration_targets_hold_where_the_coarse_flow_erred(texture, motion, noise_grey, light):
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    metrics, z = cal.run_cell(
        seq, motion, noise_grey, SETTINGS, photometric_kind=light, noise_seed=7
    )
    assert metrics["n"] == z.size > 50_000
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    if motion.name in cal.ZERO_D_MOTIONS:
        assert metrics["danger_fraction"] <= 0.005
        assert metrics["caution_fraction"] <= 0.02
    assert metrics["informative_fraction"] >= 0.4


def test_pixel_blur_in_the_commutator_takes_out_a_fast_zoom_s_bias():
    # Brick zooming at 0.015 / frame, noise-free: the frames are area-sampled (a camera pixel),
    # whose blur (1 / 12 px^2) adds to the smoothing's in the commutator (the smoothing /
    # motion commutator of divergence.detector). Without it (pixel_blur_px2=0) the commutator
    # falls short and D is biased low; with it the bias is a fifth of that and the rms error
    # smaller. (Measured: bias -1.1e-5 -> +1.9e-6 / frame, rms 1.10e-4 -> 0.94e-4.)
    motion = cal.Motion("zoom", 0.015)
    seq = cal.make_sequence("brick", motion, SETTINGS, PHIS)
    clean = np.clip(seq.frames, 0.0, 255.0).astype(np.float32)
    bias, rms = {}, {}
    for blur in (0.0, 1.0 / 12.0):
        det = detect(
            clean,
            seq.k_matrix,
            speed_m_per_frame=0.003,
            params=DetectorParams(noise_sigma_grey=0.3, pixel_blur_px2=blur),
        )
        inf = det.informative & seq.scored[None]
        assert inf.mean() > 0.8 * seq.scored.mean()
        err = det.divergence[inf] - seq.d_true[inf]
        bias[blur], rms[blur] = err.mean(), np.sqrt(np.mean(err**2))
    assert bias[0.0] < -5e-6  # the commutator without the pixel's blur falls short
    assert abs(bias[1.0 / 12.0]) < 0.3 * abs(bias[0.0])
    assert rms[1.0 / 12.0] < 0.9 * rms[0.0]


# Where the commutator's Hessian fell short (3-point differences of the gradients: the
# response sin(k) / k): the portrait zooming at 0.015 / frame and the wall zooming at 0.005 /
# frame under the flicker (the gain regression's commutator too), both at 0.5 grey levels;
# coverage within 3 standard errors 0.990 and 0.987 with the 3-point Hessian. The changing
# flow's terms off, as before that refinement: the cause alone. (With them the wall's cell falls
# to 0.988 here, one of the four cells they make miss: docs/detector.md.)
HESSIAN_SUBSET = [
    ("portrait", cal.Motion("zoom", 0.015), "none"),
    ("wall", cal.Motion("zoom", 0.005), "flicker"),
]


@pytest.mark.parametrize(("texture", "motion", "light"), HESSIAN_SUBSET)
def test_calibration_targets_hold_with_the_5_point_hessian(texture, motion, light):
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    params = DetectorParams(changing_flow=False)
    metrics, z = cal.run_cell(
        seq, motion, 0.5, SETTINGS, photometric_kind=light, params=params, noise_seed=7
    )
    assert metrics["n"] == z.size > 150_000
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    assert metrics["informative_fraction"] >= 0.8


def test_coarse_pass_again_with_the_estimated_noise(monkeypatch):
    # With the noise unknown the coarse pass runs on an upper bound of it (a gradient floor
    # too high); on the portrait zooming at 0.015 / frame at 0.5 grey levels its flow then let
    # pixels beyond the motion limit (2 px / frame) through, and the cell missed the coverage
    # target. Run again with the estimate, the shift and the motion limit are those of the
    # noise given. (The clipped samples kept, the across-flow test, the accelerating flow's
    # terms and the commutator's A from D off, as before those refinements: the cause alone.
    # With the clipped samples kept, the across-flow test alone takes this cell from 0.993 to
    # 0.987: docs/detector.md; the accelerating flow's terms take the cell without the coarse
    # pass again to 0.990, the commutator's A from D to 0.993.)
    from divergence import detector

    motion = cal.Motion("zoom", 0.015)
    seq = cal.make_sequence("portrait", motion, SETTINGS, PHIS)
    keep = DetectorParams(
        drop_clipped=False,
        across_flow_test=False,
        accelerating_flow=False,
        commutator_from_divergence=False,
    )
    given, _ = cal.run_cell(seq, motion, 0.5, SETTINGS, params=keep, noise_seed=7)
    out = {}
    for again in (False, True):
        monkeypatch.setattr(detector, "_COARSE_AGAIN", again)
        out[again], _ = cal.run_cell(
            seq, motion, 0.5, SETTINGS, noise_model="estimated", params=keep, noise_seed=7
        )
    assert out[False]["coverage_3"] < 0.99 <= out[True]["coverage_3"]
    assert out[True]["coverage_2"] >= 0.95
    # The informative pixels are (nearly) those of the noise given; before, 5 points more.
    assert abs(out[True]["informative_fraction"] - given["informative_fraction"]) < 0.01
    assert out[False]["informative_fraction"] > given["informative_fraction"] + 0.03


def test_clipped_samples_dropped_hold_the_portrait_under_a_gain():
    # The portrait zooming at 0.005 / frame under a 1 %/frame gain, 0.5 grey levels: the gain
    # takes its highlights past 255 (3 % of the pixels clipped in some frame), where brightness
    # constancy does not hold. Kept, those samples break the coverage target; dropped
    # (DetectorParams.drop_clipped, the default for 8-bit frames), the cell meets it, with as
    # many informative pixels.
    motion = cal.Motion("zoom", 0.005)
    seq = cal.make_sequence("portrait", motion, SETTINGS, PHIS)
    out = {}
    for drop in (False, True):
        out[drop], _ = cal.run_cell(
            seq,
            motion,
            0.5,
            SETTINGS,
            photometric_kind="gain",
            params=DetectorParams(drop_clipped=drop),
            noise_seed=7,
        )
    assert out[False]["coverage_3"] < 0.99 <= out[True]["coverage_3"]
    assert out[True]["coverage_2"] >= 0.95
    assert out[True]["informative_fraction"] >= out[False]["informative_fraction"] - 0.01


@pytest.mark.parametrize(
    ("texture", "motion", "noise_grey"),
    [
        # At 4 grey levels the two affine across terms cost informative pixels where the
        # across-flow is constant; with the test they return, the coverage held.
        ("bark", cal.Motion("tilt", 0.1), 4.0),
        ("stone", cal.Motion("translation", 0.8), 4.0),
        # A motion boundary: the across-flow changes across it, and the test keeps the terms.
        ("stone", cal.Motion("layers", 0.01), 0.5),
    ],
)
def test_across_flow_test_keeps_the_affine_terms_where_they_pay(texture, motion, noise_grey):
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    out = {}
    for test in (False, True):
        out[test], _ = cal.run_cell(
            seq,
            motion,
            noise_grey,
            SETTINGS,
            params=DetectorParams(across_flow_test=test),
            noise_seed=7,
        )
    assert out[True]["coverage_3"] >= 0.99
    assert out[True]["coverage_2"] >= 0.95
    if noise_grey >= 4.0:
        assert out[True]["informative_fraction"] >= out[False]["informative_fraction"] + 0.04


def test_across_flow_constant_everywhere_misses_at_a_motion_boundary(monkeypatch):
    # The counterpart of the test above: without the affine across terms in any window, the
    # two layers' boundary (where the across-flow changes) breaks the coverage target that the
    # per-window test holds.
    from divergence import detector

    motion = cal.Motion("layers", 0.01)
    seq = cal.make_sequence("stone", motion, SETTINGS, PHIS)
    fit = detector._fit_directions

    def constant(*args, **kwargs):
        kwargs["affine_across"] = False
        return fit(*args, **kwargs)

    monkeypatch.setattr(detector, "_fit_directions", constant)
    const, _ = cal.run_cell(seq, motion, 0.5, SETTINGS, noise_seed=7)
    assert const["coverage_3"] < 0.99


@pytest.mark.parametrize("texture", ["bark", "brick", "stone", "portrait"])
def test_estimated_noise_is_within_15_percent_of_the_added_noise(texture):
    # Known added noise (Gaussian, then 8-bit rounding: total variance sigma^2 + 1 / 12), from 0.5
    # to 8 grey levels, estimated by the detector itself (noise_sigma_grey=None).
    motion = cal.Motion("translation", 1.2)
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    params = DetectorParams(noise_sigma_grey=None)
    for i, sigma in enumerate((0.5, 1.0, 2.0, 4.0, 8.0)):
        frames = cal.add_noise(seq.frames, sigma, 100 + i)
        det = detect(frames, seq.k_matrix, speed_m_per_frame=0.003, params=params)
        total = np.sqrt(sigma**2 + 1.0 / 12.0)
        estimate, unit = det.thresholds["noise_sigma_grey"]
        assert unit == "grey level"
        assert det.thresholds["noise_sigma_estimated"][0] == 1.0
        assert abs(estimate / total - 1.0) <= 0.15, (texture, sigma, estimate, total)


def test_noise_estimate_of_pure_noise_and_its_errors():
    rng = np.random.default_rng(5)
    frames = (rng.standard_normal((9, 40, 50)) * 3.0).astype(np.float32)
    assert abs(noise.estimate_noise_sigma(frames) / 3.0 - 1.0) < 0.03
    with pytest.raises(ValueError, match="N >= 5"):
        noise.estimate_noise_sigma(frames[:4])
    with pytest.raises(ValueError, match="flow must be finite"):
        noise.estimate_noise_sigma(frames, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="needs at least 5 frames"):
        k = cal._synthetic.camera_matrix(64, 64)
        detect(
            np.zeros((4, 64, 64), np.uint8),
            k,
            speed_m_per_frame=0.003,
            params=DetectorParams(noise_sigma_grey=None, window_px=5),
        )


def test_study_writes_the_promised_json_and_figure(tmp_path):
    out = tmp_path / "cal"
    assert cal.main(["--out", str(out), "--texture", "stone", "--motion", "roll"]) == 0
    doc = json.loads((out / "calibration.json").read_text())
    keys = {
        "texture",
        "motion",
        "noise_grey",
        "n",
        "coverage_1",
        "coverage_2",
        "coverage_3",
        "z_scale",
        "danger_fraction",
        "caution_fraction",
        "median_rel_error",
        "informative_fraction",
        "z_above_3",
        "z_below_3",
        "coverage_3_by_direction",
    }
    assert doc["cells"] and all(keys <= set(c) for c in doc["cells"])
    assert all(len(c["coverage_3_by_direction"]) == 4 for c in doc["cells"])
    assert {c["texture"] for c in doc["cells"]} == {"stone"}
    assert doc["settings"]["width_px"] == 320
    assert (out / "calibration.png").stat().st_size > 10_000


def test_a_degenerate_first_fine_window_does_not_reach_the_fine_pass():
    # Brick rolling at 0.5 deg / frame at 4 grey levels with this cell's own noise: one window
    # of the first fine pass gave an offset of -64 +- 3.8 px / frame where the flow was -0.41,
    # and that flow (and its gradient, in the commutator) reached the fine pass: coverage_3
    # 0.966 and 2.1 % false danger before such offsets were dropped (_credible_offsets).
    cell = cal.Cell("brick", cal.Motion("roll", 0.5), 4.0)
    seq = cal.make_sequence(cell.texture, cell.motion, SETTINGS, PHIS)
    metrics, _ = cal.run_cell(
        seq, cell.motion, cell.noise_grey, SETTINGS, noise_seed=cal.cell_noise_seed(cell, SETTINGS)
    )
    assert metrics["coverage_3"] >= 0.99
    assert metrics["coverage_2"] >= 0.95
    assert metrics["danger_fraction"] <= 0.005
    assert metrics["caution_fraction"] <= 0.02


def test_a_cells_noise_does_not_depend_on_its_place_in_the_grid():
    # The same cell run alone and after another one: the same record (its noise is seeded by
    # the cell itself, not by its index); and no two cells of the full grid share a seed.
    small = cal.CalibrationSettings(width_px=160, height_px=112, n_frames=12, margin_px=32)
    first = cal.Cell("stone", cal.Motion("roll", 0.3), 1.0)
    second = cal.Cell("stone", cal.Motion("translation", 0.8), 1.0)
    alone, _ = cal.run_study([second], small)
    after, _ = cal.run_study([first, second], small)
    assert alone[0] == after[1]
    grid = cal.default_grid(["bark", "stone", "wall", "portrait"], full=True)
    seeds = {cal.cell_noise_seed(c, SETTINGS) for c in grid}
    assert len(seeds) == len(grid)
    assert cal.cell_noise_seed(second, SETTINGS) != cal.cell_noise_seed(
        second, cal.CalibrationSettings(seed=1)
    )


def test_bad_image_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="not a file"):
        cal.texture_image(str(tmp_path / "missing.png"), (64, 64), seed=0)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="could not be read"):
        cal.texture_image(str(bad), (64, 64), seed=0)


def test_z_metrics_tell_a_bias_from_a_spread_and_the_directions_apart():
    # Known errors, in standard errors: direction 0 holds 1000 informative pixels, 10 at +4,
    # 5 at -3.5, one at exactly +3 (within 3: |z| <= 3) and the rest at 0.5; direction 1 has no
    # informative pixel; direction 2 holds 100 pixels, all at -2.5 with a stderr of 2 (z -1.25).
    d_true = np.full((3, 40, 50), 0.01)
    stderr = np.ones((3, 40, 50))
    d_hat = d_true.copy()
    informative = np.zeros((3, 40, 50), dtype=bool)
    flat = d_hat[0].reshape(-1)
    values = np.r_[np.full(10, 4.0), np.full(5, -3.5), 3.0, np.full(984, 0.5)]
    flat[:1000] += values
    informative[0].reshape(-1)[:1000] = True
    informative[2, :10, :10] = True
    d_hat[2, :10, :10] -= 2.5
    stderr[2, :10, :10] = 2.0
    d_hat[1] = np.nan  # not informative: never read
    out = cal.z_metrics(d_hat, stderr, d_true, informative)
    assert out["n"] == 1100
    assert out["z_above_3"] == pytest.approx(10 / 1100, abs=1e-15)
    assert out["z_below_3"] == pytest.approx(5 / 1100, abs=1e-15)
    assert out["coverage_3"] == pytest.approx(1085 / 1100, abs=1e-15)
    assert out["coverage_1"] == pytest.approx(984 / 1100, abs=1e-15)  # direction 2: 1.25
    assert out["coverage_3_by_direction"][0] == pytest.approx(985 / 1000, abs=1e-15)
    assert out["coverage_3_by_direction"][1] is None
    assert out["coverage_3_by_direction"][2] == 1.0
    empty = cal.z_metrics(d_hat, stderr, d_true, np.zeros_like(informative))
    assert empty["n"] == 0 and empty["z_above_3"] is None
    assert empty["coverage_3_by_direction"] == [None, None, None]
