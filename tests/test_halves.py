"""The halves' test of the fine pass (divergence.detector, step 14).

The window's central frames in two halves, the whole window's block sums from the halves' (a
round trip against the sums accumulated at once), the blend of the whole window's D with the
halves' mean (hand-computed cases), Hausman's premise where D is constant (the difference of the
whole window's D and the halves' mean within its stderr as often as a Gaussian's), and the
approach whose D grows over the frames, where the blend makes the stderr honest.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from divergence import _accumulation, _fit
from divergence import _synthetic as syn
from divergence import calibration as cal
from divergence import detector as det_mod
from divergence.detector import DetectorParams, central_frames, detect, window_halves

WIDTH, HEIGHT = 320, 210
K = syn.camera_matrix(WIDTH, HEIGHT)
SPEED = 0.003  # [m / frame]
N_FRAMES = 24
SETTINGS = cal.CalibrationSettings()
PHIS = DetectorParams().phis


def test_window_halves_split_the_central_frames_in_two_consecutive_runs():
    assert window_halves(24) == (range(2, 12), range(12, 22))
    assert window_halves(13) == (range(2, 6), range(6, 11))  # 9 central frames: 4 and 5
    assert window_halves(10) == (range(2, 5), range(5, 8))  # 3 each, the fewest
    assert window_halves(9) is None  # 5 central frames: a half of 2
    for n in range(10, 40):
        first, second = window_halves(n)
        assert first.start == central_frames(n).start and second.stop == central_frames(n).stop
        assert first.stop == second.start and 0 <= len(second) - len(first) <= 1
    assert det_mod.fine_runs(24, DetectorParams(halves_test=False)) == (central_frames(24),)
    assert det_mod.fine_runs(8, DetectorParams()) == (central_frames(8),)


def test_the_whole_window_s_sums_are_the_halves_sums_with_their_times_moved():
    # Summing the halves apart and then together (their samples' times moved from each half's
    # middle to the window's) gives the sums accumulated over all the central frames at once,
    # to the float32 rounding of the kernel's per-row sums.
    rng = np.random.default_rng(3)
    tex = syn.texture(5, (HEIGHT + 200, WIDTH + 200))
    frames = syn.render(syn.approach_homographies(K, N_FRAMES, SPEED, 0.4), tex, WIDTH, HEIGHT,
                        (100.0, 100.0))  # fmt: skip
    frames = (frames + rng.normal(0.0, 1.0, frames.shape)).astype(np.float32)
    params = DetectorParams()
    model = det_mod.error_model(params, N_FRAMES)
    margin = det_mod._border_margin(params)
    flow = np.stack(np.meshgrid(np.linspace(-1.2, 1.2, WIDTH), np.linspace(-0.8, 0.8, HEIGHT)))
    flow = flow.astype(np.float32)
    shift = np.rint(flow).astype(np.int32)
    filtered = det_mod._filter_all(frames, params)
    runs = window_halves(N_FRAMES)

    def sums(runs, filtered):
        parts, _ = det_mod._accumulate(
            frames, params, model.gradient_floor, shift, flow, margin,
            noise_gradient_sigma=model.sigma_grad, commutator=True, filtered=filtered,
            times=True, runs=runs,
        )  # fmt: skip
        return parts

    (at_once,) = sums(None, filtered)
    parts = [sums((run,), filtered)[0] for run in runs]
    whole = _fit.combine_runs(*parts, *det_mod.time_moves(runs))
    # Each sum to 1e-5 of its largest value over the blocks and directions.
    scale = np.abs(at_once).max(axis=(0, 1, 3), keepdims=True)
    assert (scale > 0).all()
    assert np.all(np.abs(whole - at_once) <= 1e-5 * scale)
    # A half filtered on its own (no filtered frames given) is the same half, and so are both
    # halves accumulated in one call (the frames filtered once for both).
    np.testing.assert_array_equal(sums((runs[1],), None)[0], parts[1])
    for got, want in zip(sums(runs, None), parts, strict=True):
        np.testing.assert_array_equal(got, want)
    central = central_frames(N_FRAMES)
    for bad in (
        range(central.start - 1, 10),
        range(2, central.stop + 1),
        range(4, 4),
        range(2, 12, 2),
    ):
        with pytest.raises(ValueError, match="runs must be consecutive central frames"):
            sums((runs[0], bad), filtered)
    # The plain sums are the halves' sums, whatever their times.
    n_plain = _accumulation.N_BLOCK_SUMS
    np.testing.assert_array_equal(whole[:, :, :n_plain], (parts[0] + parts[1])[:, :, :n_plain])
    # The fit of the whole window and the halves in one pass (the whole window's window sums
    # formed from the halves': the same move of the times on the moment images' window sums):
    # each half's is its own fit bit for bit, the whole window's the fit of the combined sums
    # to rounding (the same sums added in another order).
    region = np.ones((HEIGHT, WIDTH), np.uint8)

    def fit(blocks, **kwargs):
        return det_mod._fit_directions(blocks, region, params, model, params.window_px,
                                       outputs=("d", "d_se"), upsample=False, **kwargs)  # fmt: skip

    both = fit(parts[0], other=parts[1], moves=det_mod.time_moves(runs))
    one, first, second = fit(whole), fit(parts[0]), fit(parts[1])
    for got, want in zip(both, (one, first, second), strict=True):
        assert np.isfinite(want["d"]).mean() > 0.5
        for key in ("n", "enough"):
            np.testing.assert_array_equal(got[key], want[key])
    for got, want in ((both[1], first), (both[2], second)):
        for key in ("d", "d_se"):
            np.testing.assert_array_equal(got[key], want[key])
    enough = one["enough"]
    for key in ("d", "d_se"):
        # Within 1e-8 of the stderr (here at most 3e-10: the window sums' rounding, through
        # the solve of up to 8 parameters).
        np.testing.assert_array_less(
            np.abs(both[0][key] - one[key])[enough], 1e-8 * one["d_se"][enough]
        )


def _fits(d, se, enough=True):
    shape = np.shape(d)
    return {
        "d": np.asarray(d, float),
        "d_se": np.asarray(se, float),
        "enough": np.broadcast_to(np.asarray(enough), shape).copy(),
    }


def test_blend_halves_by_hand():
    # W = 1, se_W^2 = 0.01; halves 0 and 0 with se^2 0.04 each: A = 0, se_A^2 = 0.02, g^2 =
    # 0.01, B^2 = 1 - 0.01 = 0.99, lam = 0.01 / 1.00 = 0.01: D = 0.01, variance 0.01 + 0.99^2
    # 0.01 + 0.01^2 0.99 = 0.0199.
    out = det_mod.blend_halves(_fits([1.0], [0.1]), _fits([0.0], [0.2]), _fits([0.0], [0.2]))
    np.testing.assert_allclose(out["d"], [0.01], rtol=1e-12)
    np.testing.assert_allclose(out["d_se"], [np.sqrt(0.0199)], rtol=1e-12)
    # Agreement within the difference's stderr: lam = 1, the whole window's answer exactly.
    # W = 0.5, A = (0.45 + 0.65) / 2 = 0.55, g^2 = 0.02 - 0.01 = 0.01 > (W - A)^2 = 0.0025.
    out = det_mod.blend_halves(_fits([0.5], [0.1]), _fits([0.45], [0.2]), _fits([0.65], [0.2]))
    np.testing.assert_array_equal(out["d"], [0.5])
    np.testing.assert_array_equal(out["d_se"], [0.1])
    # Halves no more precise than the whole (g^2 = 0) and W != A: lam = 0, the halves' mean and
    # its stderr (which then equals W's).
    out = det_mod.blend_halves(_fits([0.3], [0.1]), _fits([0.0], [0.1 * np.sqrt(2)]),
                               _fits([0.2], [0.1 * np.sqrt(2)]))  # fmt: skip
    np.testing.assert_allclose(out["d"], [0.1], rtol=1e-12)
    np.testing.assert_allclose(out["d_se"], [0.1], rtol=1e-12)
    # A half without enough data: the whole window's fit; the whole's enough is kept.
    out = det_mod.blend_halves(
        _fits([1.0, 1.0], [0.1, 0.1], [True, False]),
        _fits([0.0, 0.0], [0.2, 0.2], [False, True]),
        _fits([0.0, 0.0], [0.2, 0.2]),
    )
    np.testing.assert_array_equal(out["d"], [1.0, 1.0])
    np.testing.assert_array_equal(out["d_se"], [0.1, 0.1])
    np.testing.assert_array_equal(out["enough"], [True, False])


@pytest.mark.parametrize(("texture", "motion", "noise_grey"), [
    ("stone", cal.Motion("translation", 1.5), 1.0),
    ("bark", cal.Motion("zoom", 0.005), 4.0),
])  # fmt: skip
def test_where_d_is_constant_the_whole_window_and_the_halves_mean_differ_by_noise(
    monkeypatch, texture, motion, noise_grey
):
    # Hausman: where the model holds the whole window's D is the efficient estimate, so its
    # difference from the halves' mean has variance se_A^2 - se_W^2: |W - A| / g within 2 and
    # 3 as often as a Gaussian's (0.954, 0.997), or more where the fit is conservative.
    seen = []

    def keep(whole, first, second):
        seen.append((whole, first, second))
        return blend(whole, first, second)

    blend = det_mod.blend_halves
    monkeypatch.setattr(det_mod, "blend_halves", keep)
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    metrics, _ = cal.run_cell(seq, motion, noise_grey, SETTINGS, noise_seed=11)
    ((whole, first, second),) = seen
    both = whole["enough"] & first["enough"] & second["enough"]
    mean = 0.5 * (first["d"] + second["d"])
    g2 = 0.25 * (first["d_se"] ** 2 + second["d_se"] ** 2) - whole["d_se"] ** 2
    # Rarely the halves claim more precision than the whole window (their fits chose smaller
    # models, or their residual variance is smaller): g^2 <= 0, and the blend keeps W's stderr.
    # (Since the accelerating flow's fit (step 15) the whole window has a larger candidate, that
    # Akaike's rule takes by chance in about a tenth of the windows where nothing accelerates,
    # P(chi^2_3 > 6) = 0.11, and the halves choose apart: 1.6-2.8 % of the pixels here, against
    # under 1 % before.)
    assert both.sum() > 5_000 and np.mean(g2[both] > 0) > 0.95
    use = both & (g2 > 0)
    h = np.abs(whole["d"] - mean)[use] / np.sqrt(g2[use])
    print(f"share of |W - A| / g within 2: {np.mean(h <= 2):.4f}, within 3: {np.mean(h <= 3):.4f}")
    assert np.mean(h <= 3) >= 0.99
    assert np.mean(h <= 2) >= 0.95
    assert metrics["coverage_3"] >= 0.99 and metrics["coverage_2"] >= 0.95


@pytest.mark.parametrize(("texture", "noise_grey", "model"), [
    ("stone", 0.5, "given"),
    ("bark", 1.0, "estimated"),
])  # fmt: skip
def test_an_approach_whose_d_grows_by_a_tenth_over_the_frames_gets_honest_stderrs(
    texture, noise_grey, model
):
    # Approached at 0.01 / frame, D grows by a tenth over the 20 central frames. The whole
    # window's D with one D for all frames misses the targets (within 3 stderr 0.91 and 0.99 in
    # the full grid's cells); blended with the halves' mean it meets them, and so does the
    # accelerating flow's fit (step 15: D's time slope in the fit), alone or with the blend (the
    # defaults). Seeded, as the calibration subsets.
    motion = cal.Motion("approach", 0.01)
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    results = {}
    for halves, accelerating in ((False, False), (True, False), (False, True), (True, True)):
        params = replace(DetectorParams(), halves_test=halves, accelerating_flow=accelerating)
        results[halves, accelerating], _ = cal.run_cell(
            seq, motion, noise_grey, SETTINGS, noise_model=model, params=params, noise_seed=7
        )
    alone = results[False, False]
    assert alone["coverage_3"] < 0.99
    for key in ((True, False), (False, True), (True, True)):
        assert results[key]["coverage_3"] >= 0.99
        assert results[key]["coverage_2"] >= 0.95
        assert results[key]["informative_fraction"] >= alone["informative_fraction"] - 0.02
        assert results[key]["median_rel_error"] <= 0.05


def test_detect_reports_whether_the_halves_test_ran():
    tex = syn.texture(2, (HEIGHT + 200, WIDTH + 200))
    frames = syn.render(syn.approach_homographies(K, 12, SPEED, 0.45), tex, WIDTH, HEIGHT,
                        (100.0, 100.0))  # fmt: skip
    assert detect(frames, K, speed_m_per_frame=SPEED).thresholds["halves_test"][0] == 1.0
    assert detect(frames[:9], K, speed_m_per_frame=SPEED).thresholds["halves_test"][0] == 0.0
    off = DetectorParams(halves_test=False)
    assert detect(frames, K, speed_m_per_frame=SPEED, params=off).thresholds["halves_test"][0] == 0
    with pytest.raises(ValueError, match="halves_test must be True or False"):
        DetectorParams(halves_test=1)
