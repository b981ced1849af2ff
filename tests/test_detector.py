"""The directional-divergence detector on exact synthetic sequences (no simulator).

Planar scenes under known homographies (divergence/_synthetic.py) give the exact answer: approach
to a fronto-parallel plane has D_phi = v / Z in every direction, image translation and roll have
D_phi = 0, perspective pan and tilt have a residual below 2 |omega| r / f (docs/design.md §3).
"""

from __future__ import annotations

import numpy as np
import pytest

from divergence import _filters
from divergence import _synthetic as syn
from divergence.detector import (
    Detection,
    DetectorParams,
    _credible_offsets,
    central_frames,
    derived_thresholds,
    detect,
    error_model,
    residual_motion_px,
    selection_frames,
)
from divergence.hazard import Hazard, HazardLevels

WIDTH, HEIGHT = 320, 210
K = syn.camera_matrix(WIDTH, HEIGHT)
SPEED = 0.003  # [m / frame] D_danger = 0.006, D_caution = 0.003 / frame with the default levels
N_FRAMES = 24
OFFSET = (100.0, 100.0)
# Pixels a window (21 px) or more from the border: there every window has data on all sides.
INTERIOR = (slice(21, HEIGHT - 21), slice(21, WIDTH - 21))


@pytest.fixture(scope="module")
def tex():
    return syn.texture(0, (HEIGHT + 200, WIDTH + 200))


@pytest.fixture(scope="module")
def octaves():
    return syn.octave_texture(7, (HEIGHT + 200, WIDTH + 200))


def _fractions(labels: np.ndarray) -> dict[Hazard, float]:
    return {h: float((labels == h).mean()) for h in Hazard}


def test_zero_motion_gives_exactly_zero_and_no_danger(tex):
    frames = syn.render([np.eye(3)] * 8, tex, WIDTH, HEIGHT, OFFSET)
    det = detect(frames, K, speed_m_per_frame=SPEED)
    finite = np.isfinite(det.divergence)
    assert finite[:, INTERIOR[0], INTERIOR[1]].mean() > 0.95
    assert np.all(det.divergence[finite] == 0.0)
    assert not np.any(det.labels == Hazard.DANGER)
    assert not np.any(det.labels == Hazard.CAUTION)
    assert (det.labels == Hazard.SAFE).mean() > 0.9


@pytest.mark.parametrize("family", ["gaussian", "octaves"])
@pytest.mark.parametrize("depth_m", [0.35, 0.45])
def test_approach_gives_v_over_z(tex, octaves, family, depth_m):
    texture = tex if family == "gaussian" else octaves
    frames = syn.render(
        syn.approach_homographies(K, N_FRAMES, SPEED, depth_m), texture, WIDTH, HEIGHT, OFFSET
    )
    det = detect(frames, K, speed_m_per_frame=SPEED)
    # The ground truth accumulated over the frames the detector measures at.
    d_true = np.mean([SPEED / (depth_m - k * SPEED) for k in central_frames(N_FRAMES)])
    for j in range(len(det.phis)):
        ok = det.informative[j]
        assert ok[INTERIOR].mean() > 0.95
        rel = np.abs(det.divergence[j][ok] - d_true) / d_true
        assert np.median(rel) < 0.15, (j, np.median(rel))
    # v / Z is above D_danger = v / 0.5 m: the plane is danger almost everywhere.
    assert _fractions(det.labels[INTERIOR])[Hazard.DANGER] > 0.95


@pytest.mark.parametrize(
    ("name", "axis", "rate"),
    [
        ("pan", (0.0, 1.0, 0.0), 1.5 / K[0, 0]),  # 1.5 px / frame at the centre
        ("tilt", (1.0, 0.0, 0.0), 1.5 / K[0, 0]),
        ("roll", (0.0, 0.0, 1.0), np.deg2rad(0.4)),  # 1.3 px / frame at the corners
    ],
)
@pytest.mark.parametrize("family", ["gaussian", "octaves"])
def test_rotation_gives_no_hazard(tex, octaves, name, axis, rate, family):
    texture = tex if family == "gaussian" else octaves
    # Perspective pan and tilt leave a true D below 2 omega r / f (1.6e-3 at the corners here),
    # under D_caution = 3e-3; roll leaves exactly 0.
    if name != "roll":
        assert 2 * rate * np.hypot(WIDTH, HEIGHT) / 2 / K[0, 0] < SPEED / 1.0
    frames = syn.render(
        syn.rotation_homographies(K, N_FRAMES, axis, rate), texture, WIDTH, HEIGHT, OFFSET
    )
    det = detect(frames, K, speed_m_per_frame=SPEED)
    fractions = _fractions(det.labels)
    assert fractions[Hazard.DANGER] < 0.01, (name, fractions)
    assert fractions[Hazard.CAUTION] < 0.03, (name, fractions)


@pytest.mark.parametrize("motion", [(0.3, 0.0), (1.0, 0.5), (0.0, 1.8)])
def test_parallel_translation_gives_zero_divergence(tex, motion):
    frames = syn.render(syn.translation_homographies(N_FRAMES, motion), tex, WIDTH, HEIGHT, OFFSET)
    det = detect(frames, K, speed_m_per_frame=SPEED)
    finite = np.isfinite(det.divergence)
    rms = float(np.sqrt(np.mean(det.divergence[finite] ** 2)))
    assert rms < 0.1 * SPEED / HazardLevels().caution_distance_m, rms
    fractions = _fractions(det.labels)
    assert fractions[Hazard.DANGER] < 0.001
    assert fractions[Hazard.CAUTION] < 0.01


@pytest.mark.parametrize("noise", [0.0, 0.5])
def test_texture_free_frames_give_no_information(noise):
    rng = np.random.default_rng(3)
    frames = np.full((10, HEIGHT, WIDTH), 128.0, dtype=np.float32)
    frames += rng.normal(0.0, noise, frames.shape).astype(np.float32)
    det = detect(frames, K, speed_m_per_frame=SPEED, params=DetectorParams(noise_sigma_grey=1.0))
    assert np.all(det.labels == Hazard.NO_INFORMATION)
    assert not det.informative.any()


def test_detection_layout_and_determinism(tex):
    frames = syn.render(syn.approach_homographies(K, 9, SPEED, 0.4), tex, WIDTH, HEIGHT, OFFSET)
    a = detect(frames.astype(np.uint8), K, speed_m_per_frame=SPEED)
    b = detect(frames.astype(np.uint8), K, speed_m_per_frame=SPEED)
    assert isinstance(a, Detection)
    assert a.divergence.shape == a.stderr.shape == a.informative.shape == (4, HEIGHT, WIDTH)
    assert a.informative.dtype == bool and a.labels.dtype == np.uint8
    assert a.labels.shape == (HEIGHT, WIDTH)
    np.testing.assert_allclose(a.phis, np.arange(4) * np.pi / 4)
    assert a.frames_used == len(central_frames(9)) == 5
    for name in ("divergence", "stderr", "informative", "labels"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=name != "labels")
    for value, unit in a.thresholds.values():
        assert np.isfinite(value) and isinstance(unit, str)


# ----------------------------------------------------------------------------- error model


def test_noise_gains_match_simulated_noise():
    # The a-priori gradient and temporal-derivative noise (kernel norms) against pure noise frames.
    params = DetectorParams(noise_sigma_grey=2.0)
    rng = np.random.default_rng(11)
    frames = rng.normal(0.0, 2.0, (5, 400, 400)).astype(np.float32)
    model = error_model(params, n_frames=5)
    gx, gy = _filters.gradients(frames[2], params.smoothing_sigma_px)
    inner = (slice(10, -10), slice(10, -10))
    assert np.std(gx[inner]) == pytest.approx(model.sigma_grad, rel=0.03)
    assert np.std(gy[inner]) == pytest.approx(model.sigma_grad, rel=0.03)
    s = [_filters.smooth(f, params.smoothing_sigma_px) for f in frames]
    st = (8 * (s[3] - s[1]) - (s[4] - s[0])) / 12
    assert np.std(st[inner]) == pytest.approx(model.sigma_t, rel=0.03)
    # Gradient floor = k * sigma_g, and pure-noise magnitudes exceed it with Rayleigh probability.
    assert model.gradient_floor == pytest.approx(params.gradient_floor_k * model.sigma_grad)
    exceed = np.mean(np.hypot(gx, gy)[inner] > model.gradient_floor)
    assert exceed == pytest.approx(np.exp(-(params.gradient_floor_k**2) / 2), rel=0.15)


def test_correlation_factor_matches_simulation():
    # C = var(sum_window g_e eps) / (E[g_e^2] E[eps^2] L^2) for the gradient g of a white texture
    # and smoothed noise eps, both through the detector's filters.
    params = DetectorParams()
    model = error_model(params, n_frames=24)
    rng = np.random.default_rng(5)
    side, window = 600, 15
    sums = []
    for _ in range(6):
        tex = rng.standard_normal((side, side)).astype(np.float32)
        noise = rng.standard_normal((side, side)).astype(np.float32)
        g, _ = _filters.gradients(tex, params.smoothing_sigma_px)
        eps = _filters.smooth(noise, params.smoothing_sigma_px)
        inner = (slice(20, -20), slice(20, -20))
        prod = (g * eps)[inner]
        blocks = prod[: (prod.shape[0] // window) * window, : (prod.shape[1] // window) * window]
        blocks = blocks.reshape(prod.shape[0] // window, window, -1, window).sum(axis=(1, 3))
        sums.append(blocks.ravel() / np.sqrt(np.mean(g[inner] ** 2) * np.mean(eps[inner] ** 2)))
    measured = np.var(np.concatenate(sums)) / window**2
    assert measured == pytest.approx(model.correlation, rel=0.1)


def test_thresholds_follow_the_derivation():
    params = DetectorParams()
    levels = HazardLevels(danger_distance_m=0.4, caution_distance_m=0.9)
    th = derived_thresholds(params, speed_m_per_frame=0.004, levels=levels, n_frames=20)
    model = error_model(params, 20)
    assert th["divergence_danger"][0] == pytest.approx(0.004 / 0.4)
    assert th["divergence_caution"][0] == pytest.approx(0.004 / 0.9)
    assert th["tau_danger"][0] == pytest.approx(100.0)
    assert th["min_samples_per_window"][0] == pytest.approx(30.0 * model.correlation)
    # D_min = z sqrt(C sigma_t^2 / (g_min^2 p n_c L^2 (L^2 - 1) / 12)), p = 1/4, n_c = 16.
    info = model.gradient_floor**2 * 0.25 * 16 * 21**2 * (21**2 - 1) / 12
    assert th["min_detectable_divergence"][0] == pytest.approx(
        3.0 * np.sqrt(model.correlation * model.sigma_t**2 / info)
    )
    assert th["bin_bias_flow"][0] == pytest.approx(
        th["residual_motion"][0] * np.tan(np.deg2rad(22.5))
    )


@pytest.mark.parametrize("shift_px", [1, 2])
def test_stderr_bounds_the_noise_spread(shift_px):
    # Seeded noise realisations on an exactly translating texture (integer shifts, no
    # interpolation): the model treats the overlapping stencils as independent, so its standard
    # error is an upper bound on the observed spread, tight within a factor 2.5 (docstring).
    size, n_frames, sigma_n = 128, 12, 3.0
    k_small = syn.camera_matrix(size, size)
    rng = np.random.default_rng(21)
    base = np.asarray(
        __import__("cv2").GaussianBlur(
            rng.standard_normal((size + 60, size + 60)).astype(np.float32), (0, 0), 1.5
        )
    )
    base = base / base.std() * 40.0 + 128.0
    clean = np.stack(
        [
            base[20 : 20 + size, 20 + shift_px * k : 20 + shift_px * k + size]
            for k in range(n_frames)
        ]
    )
    params = DetectorParams(noise_sigma_grey=sigma_n)
    estimates, stderrs = [], []
    for r in range(30):
        noise = np.random.default_rng(100 + r).normal(0.0, sigma_n, clean.shape)
        det = detect(
            (clean + noise).astype(np.float32), k_small, speed_m_per_frame=SPEED, params=params
        )
        estimates.append(det.divergence)
        stderrs.append(det.stderr)
    inner = (slice(None), slice(20, -20), slice(20, -20))
    estimates, stderrs = (
        np.asarray(estimates)[(slice(None), *inner)],
        np.asarray(stderrs)[(slice(None), *inner)],
    )
    fitted = np.isfinite(estimates).all(axis=0)  # estimated in every realisation
    assert fitted.mean() > 0.9
    spread = np.std(estimates, axis=0)[fitted]
    predicted = np.sqrt(np.mean(np.square(stderrs), axis=0))[fitted]
    ratio = np.median(spread / predicted)
    assert 0.4 < ratio < 1.0, ratio


# ----------------------------------------------------------------------------- bad input


def _frames(n=6):
    return np.full((n, HEIGHT, WIDTH), 100.0, dtype=np.float32)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (_frames(2), "at least 3 frames"),
        ([_frames(1)[0], _frames(1)[0][:, :-1], _frames(1)[0]], "same shape"),
        ([_frames(1)[0], _frames(1)[0].astype(np.float64), _frames(1)[0]], "same dtype"),
        (np.zeros((5, HEIGHT, WIDTH, 3), np.uint8), "shape"),
        (np.zeros((5, HEIGHT, WIDTH), np.int32), "dtype"),
    ],
)
def test_bad_frames_are_rejected(frames, match):
    with pytest.raises(ValueError, match=match):
        detect(frames, K, speed_m_per_frame=SPEED)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e39])
def test_non_finite_pixels_are_rejected(bad):
    frames = _frames().astype(np.float64)  # 1e39: finite in float64, infinite in float32
    frames[2, 10, 10] = bad
    with pytest.raises(ValueError, match="finite"):
        detect(frames, K, speed_m_per_frame=SPEED)


def test_intrinsics_must_match_the_frames():
    with pytest.raises(ValueError, match="principal point"):
        detect(_frames(), syn.camera_matrix(640, 480), speed_m_per_frame=SPEED)

    class Intrinsics:
        width, height, K = WIDTH + 2, HEIGHT, syn.camera_matrix(WIDTH + 2, HEIGHT)

    with pytest.raises(ValueError, match="width"):
        detect(_frames(), Intrinsics(), speed_m_per_frame=SPEED)
    with pytest.raises(ValueError, match="3 x 3"):
        detect(_frames(), np.eye(4), speed_m_per_frame=SPEED)


def test_bad_speed_and_params_are_rejected():
    with pytest.raises(ValueError, match="speed_m_per_frame"):
        detect(_frames(), K, speed_m_per_frame=0.0)
    with pytest.raises(ValueError, match="window_px"):
        DetectorParams(window_px=20)
    with pytest.raises(ValueError, match="n_directions"):
        DetectorParams(n_directions=1)
    with pytest.raises(ValueError, match="bin_tolerance_deg"):
        DetectorParams(bin_tolerance_deg=50.0)
    with pytest.raises(ValueError, match="noise_sigma_grey"):
        DetectorParams(noise_sigma_grey=float("nan"))
    with pytest.raises(ValueError, match="across_flow_test must be True or False, got 'yes'"):
        DetectorParams(across_flow_test="yes")
    with pytest.raises(ValueError, match="changing_flow must be True or False, got 1"):
        DetectorParams(changing_flow=1)


def test_too_fast_motion_is_refused(tex):
    frames = syn.render(syn.translation_homographies(8, (5.0, 0.0)), tex, WIDTH, HEIGHT, OFFSET)
    with pytest.raises(ValueError, match="too fast"):
        detect(frames, K, speed_m_per_frame=SPEED)


def test_benchmark_writes_the_promised_json(tmp_path):
    from divergence import benchmark

    out = tmp_path / "bench.json"
    result = benchmark.main(["--out", str(out), "--repeats", "1", "--n-frames", "8"])
    written = __import__("json").loads(out.read_text())
    for key in (
        "detector_ms_per_frame",
        "baseline_ms_per_frame",
        "ratio_detector_to_baseline",
        "size",
        "frames",
        "threads",
        "accuracy",
    ):
        assert key in written
    assert written["size"] == [320, 210] and written["frames"] == 8 and written["threads"] == 1
    assert written["ratio_detector_to_baseline"] == pytest.approx(
        result["detector_ms_per_frame"] / result["baseline_ms_per_frame"]
    )
    q25, q50, q75 = written["ratio_per_round_quartiles"]
    assert 0 < q25 <= q50 <= q75
    for name in ("detector", "baseline"):
        low, high = written[f"{name}_ms_per_frame_range"]
        assert 0 < low <= written[f"{name}_ms_per_frame"] <= high
    for method in ("detector", "dis_baseline"):
        assert set(written["accuracy"][method]) == {"forward", "pan", "tilt", "roll"}
    # The synthetic Fig. 2: the detector flags the obstacle and not the wall.
    forward = written["accuracy"]["detector"]["forward"]
    assert forward["obstacle_danger_fraction"] > 0.8
    assert forward["background_danger_fraction"] < 0.05


def test_fast_approach_refuses_only_the_pixels_beyond_the_motion_limit(tex):
    # 5 mm / frame to a plane 0.35 m away: the image moves 1 px / frame at r = 70 px at the start
    # and more than 2 px / frame beyond r = 90 px by the end. The sequence's typical motion is
    # within the limit, so the detector answers; where the coarse flow exceeds 2 px / frame it
    # says NO_INFORMATION, and what it does report is right. The refusal is soft: the coarse flow
    # underestimates near the limit (measured: 22 % of pixels with 2-2.5 px / frame still answer).
    speed, depth = 0.005, 0.35
    frames = syn.render(
        syn.approach_homographies(K, N_FRAMES, speed, depth), tex, WIDTH, HEIGHT, OFFSET
    )
    det = detect(frames, K, speed_m_per_frame=speed)
    d_true = np.mean([speed / (depth - k * speed) for k in central_frames(N_FRAMES)])
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH]
    radius = np.hypot(x - K[0, 2], y - K[1, 2])
    flow = radius * d_true  # mean image motion over the central frames, px / frame
    ok = det.informative
    assert ok[:, flow > 2.5].mean() < 0.15
    assert ok[:, flow < 1.0].mean() > 0.95
    assert np.median(np.abs(det.divergence[ok] - d_true)) / d_true < 0.15


@pytest.mark.parametrize("motion", [(3.5, 0.0), (2.5, 1.5)])
def test_two_coarse_levels_handle_up_to_4_px_per_frame(tex, motion):
    frames = syn.render(syn.translation_homographies(N_FRAMES, motion), tex, WIDTH, HEIGHT, OFFSET)
    with pytest.raises(ValueError, match="too fast"):
        detect(frames, K, speed_m_per_frame=SPEED)  # the default handles 2 px / frame
    params = DetectorParams(coarse_levels=2, max_image_motion_px=4.0)
    det = detect(frames, K, speed_m_per_frame=SPEED, params=params)
    finite = np.isfinite(det.divergence)
    assert finite[:, INTERIOR[0], INTERIOR[1]].mean() > 0.95
    rms = float(np.sqrt(np.mean(det.divergence[finite] ** 2)))
    assert rms < 0.1 * SPEED / HazardLevels().caution_distance_m, rms
    assert _fractions(det.labels)[Hazard.DANGER] < 0.001


def test_motion_limit_must_fit_the_coarse_levels():
    with pytest.raises(ValueError, match="2\\^coarse_levels"):
        DetectorParams(max_image_motion_px=3.0)
    with pytest.raises(ValueError, match="coarse_levels"):
        DetectorParams(coarse_levels=0)


def test_pyramid_level_one_keeps_the_layout_and_the_accuracy(tex):
    # The half-resolution option: same output layout at the input's size, v / Z still measured.
    frames = syn.render(
        syn.approach_homographies(K, N_FRAMES, SPEED, 0.35), tex, WIDTH, HEIGHT, OFFSET
    )
    det = detect(frames, K, speed_m_per_frame=SPEED, params=DetectorParams(pyramid_level=1))
    assert det.divergence.shape == (4, HEIGHT, WIDTH) and det.labels.shape == (HEIGHT, WIDTH)
    assert det.thresholds["working_scale"][0] == 2.0
    d_true = np.mean([SPEED / (0.35 - k * SPEED) for k in central_frames(N_FRAMES)])
    ok = det.informative
    assert ok[:, INTERIOR[0], INTERIOR[1]].mean() > 0.9
    assert np.median(np.abs(det.divergence[ok] - d_true)) / d_true < 0.15
    assert _fractions(det.labels[INTERIOR])[Hazard.DANGER] > 0.95


def test_selection_frames_index_each_central_frame_and_its_neighbours():
    # The selection by the neighbouring frames' gradient: the gradients of frames k - 1, k and
    # k + 1 for every central frame k.
    for n_frames, step in ((24, 1), (24, 2), (4, 1)):
        frames = np.array(central_frames(n_frames)[::step])
        grads, own, select, after = selection_frames(frames)
        np.testing.assert_array_equal(grads, np.arange(frames[0] - 1, frames[-1] + 2))
        np.testing.assert_array_equal(grads[own], frames)
        np.testing.assert_array_equal(grads[select], frames - 1)
        np.testing.assert_array_equal(grads[after], frames + 1)
        assert grads.min() >= 0 and grads.max() < n_frames


def test_commutator_hessian_is_exact_on_quartic_brightness():
    # The accumulation adds c : Hess S to the temporal derivative, the Hessian from differences
    # of the gradient images. For a brightness quartic in x and y the gradients are cubic and
    # the 5-point central difference is exact (a 3-point one is off by d^3 g / dx^3 / 6), so
    # with a static scene (S_t = 0), no shift and no flow, y = -(c : Hess S) and the per-pixel
    # sum of g_e y over the frames is -sum g_e (c : Hess S), known in closed form.
    from divergence import _accumulation

    height, width, n_frames = 20, 24, 5
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    x, y = (x - 11.3) / 6.0, (y - 9.7) / 6.0  # px / 6: values of order one
    # S = x^4 / 4 + x^2 y^2 / 2 + y^4 / 8 + 20 x (grey; the linear term keeps g_x in bin 0)
    gx = (x**3 + x * y**2 + 20.0) / 6.0  # dS / dx in grey / px
    gy = (x**2 * y + y**3 / 2.0) / 6.0
    hxx = (3 * x**2 + y**2) / 36.0
    hxy = (2 * x * y) / 36.0
    hyy = (x**2 + 1.5 * y**2) / 36.0
    c = np.stack([np.full_like(x, 0.7), np.full_like(x, -0.4), np.full_like(x, 0.3)])
    smoothed = np.full((n_frames, height, width), 128.0, dtype=np.float32)
    frames = np.arange(2, n_frames - 2)
    g = lambda a: np.repeat(a[None].astype(np.float32), len(frames), axis=0)  # noqa: E731
    region = np.zeros((height, width), np.uint8)
    region[2:-2, 2:-2] = 1
    zeros = np.zeros((2, height, width))
    blocks = _accumulation.accumulate_blocks(
        smoothed,
        g(gx),
        g(gy),
        frames,
        2,
        zeros.astype(np.int32),
        zeros.astype(np.float32),
        region,
        np.array([0.0, np.pi / 2]),
        0.0,
        np.deg2rad(45.0),
        1,
        commutator=c.astype(np.float32),
    )
    assert np.all(np.abs(gx) > np.abs(gy))  # every sample in bin 0 (g_e = g_x)
    value = blocks[:, 0, _accumulation.BLOCK_SUMS.index("value")]
    term = c[0] * hxx + c[1] * hxy + c[2] * hyy
    want = np.where(region > 0, -len(frames) * gx * term, 0.0)
    np.testing.assert_allclose(value, want, rtol=0, atol=1e-5 * np.abs(want).max())
    # The 3-point differences (the Hessian before) miss it by far more than that.
    three = np.zeros_like(hxx)
    three[:, 1:-1] = (gx[:, 2:] - gx[:, :-2]) / 2
    assert np.abs(np.where(region > 0, three - hxx, 0)).max() > 1e-3 * np.abs(hxx).max()


def test_clipped_samples_are_those_whose_stencil_touches_the_mask():
    # A mask constant over the frames: a sample of frame k at x is dropped when the mask is set
    # at x + m shift for a stencil offset m (m = -2 .. 2), which is the same as a sampling region
    # without those pixels. Known in closed form; with a mask that is all zero nothing changes.
    from divergence import _accumulation

    rng = np.random.default_rng(3)
    n_frames, height, width = 7, 23, 31
    smoothed = rng.normal(128.0, 30.0, (n_frames, height, width)).astype(np.float32)
    frames = np.arange(2, n_frames - 2)
    gx = rng.normal(0.0, 4.0, (len(frames), height, width)).astype(np.float32)
    gy = rng.normal(0.0, 4.0, (len(frames), height, width)).astype(np.float32)
    shift = rng.integers(-1, 2, (2, height, width)).astype(np.int32)
    flow = (shift + rng.uniform(-0.5, 0.5, (2, height, width))).astype(np.float32)
    region = np.zeros((height, width), np.uint8)
    region[4:-4, 4:-4] = 1
    mask = (rng.uniform(size=(height, width)) < 0.05).astype(np.uint8)
    args = (smoothed, gx, gy, frames, 2, shift, flow, region, np.arange(4) * np.pi / 4, 3.0)
    tol = np.deg2rad(22.5)
    got = _accumulation.accumulate_blocks(
        *args, tol, 2, clipped=np.repeat(mask[None], n_frames, axis=0)
    )
    yy, xx = np.mgrid[0:height, 0:width]
    touched = np.zeros((height, width), bool)
    for m in range(-2, 3):
        touched |= mask[
            np.clip(yy + m * shift[1], 0, height - 1), np.clip(xx + m * shift[0], 0, width - 1)
        ].astype(bool)
    assert 0.1 < (touched & (region > 0)).sum() / region.sum() < 0.6
    fewer = np.where(touched, 0, region).astype(np.uint8)
    want = _accumulation.accumulate_blocks(*args[:7], fewer, *args[8:], tol, 2)
    np.testing.assert_array_equal(got, want)
    none = _accumulation.accumulate_blocks(
        *args, tol, 2, clipped=np.zeros((n_frames, height, width), np.uint8)
    )
    np.testing.assert_array_equal(none, _accumulation.accumulate_blocks(*args, tol, 2))
    with pytest.raises(ValueError, match="clipped must have"):
        _accumulation.accumulate_blocks(*args, tol, 2, clipped=mask[None])


def test_clipped_mask_marks_the_filters_reach_of_clipped_pixels():
    from divergence.detector import clipped_mask

    frames = np.full((3, 20, 30), 100, np.uint8)
    assert clipped_mask(frames, 1.0) is None  # nothing clipped
    assert clipped_mask(frames.astype(np.float32), 1.0) is None  # float: no known range
    frames[1, 10, 12] = 255
    frames[2, 0, 0] = 0
    mask = clipped_mask(frames, 1.0)
    assert mask.shape == (20, 3, 30) and mask.dtype == np.uint8  # rows-first
    want = np.zeros((3, 20, 30), np.uint8)
    want[1, 7:14, 9:16] = 1  # radius ceil(3 sigma) = 3 about (10, 12)
    want[2, 0:4, 0:4] = 1
    np.testing.assert_array_equal(mask.transpose(1, 0, 2), want)
    with pytest.raises(ValueError, match="drop_clipped"):
        DetectorParams(drop_clipped=1)


def test_clipped_samples_are_dropped_at_full_resolution_only():
    # 8-bit frames with 4 % of their pixels clipped: at pyramid level 0 fewer samples (fewer
    # informative directions, another D); at level 1 every sample is kept (the same result as
    # with drop_clipped off); float frames have no known range (nothing dropped).
    data = syn.two_plane_approach(n_frames=10, speed_m_per_frame=0.003)
    frames = np.clip(1.6 * (data["frames"] - 128.0) + 128.0 + 0.5, 0, 255).astype(np.uint8)
    assert 0.02 < ((frames == 0) | (frames == 255)).mean() < 0.1
    k = data["K"]

    def run(f, **kw):
        return detect(f, k, speed_m_per_frame=0.003, params=DetectorParams(**kw))

    kept, dropped = run(frames, drop_clipped=False), run(frames)
    assert dropped.informative.sum() < kept.informative.sum()
    assert dropped.informative.sum() > 0.8 * kept.informative.sum()
    for a, b in (
        (run(frames, pyramid_level=1), run(frames, pyramid_level=1, drop_clipped=False)),
        (run(frames.astype(np.float32)), kept),
    ):
        np.testing.assert_array_equal(a.divergence, b.divergence)
        np.testing.assert_array_equal(a.informative, b.informative)


@pytest.mark.parametrize("depth_m", [0.35, 0.45])
def test_changing_flow_terms_keep_an_approach_s_standard_errors_honest(tex, depth_m):
    # An approach at a constant speed: the flow at a pixel grows by D^2 (x - x_c) per frame
    # while the texture moves across the window, and a fit with one flow per window for all
    # frames reads the growth in time as a slope in space. With the time slopes (the changing
    # flow's terms, step 13) the errors are within their standard errors as the targets ask;
    # without them they are not (step 14, the halves' test, and step 15, the accelerating
    # flow's terms, off: either alone would take the coverage back to about 0.99). Truth: the
    # plain mean of D over the central frames.
    frames = syn.render(
        syn.approach_homographies(K, N_FRAMES, SPEED, depth_m), tex, WIDTH, HEIGHT, OFFSET
    )
    noisy = frames + np.random.default_rng(1).normal(0.0, 1.0, frames.shape)
    noisy = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    truth = np.mean([SPEED / (depth_m - k * SPEED) for k in central_frames(N_FRAMES)])
    coverage = {}
    configurations = {
        False: {"changing_flow": False, "halves_test": False},
        True: {"halves_test": False, "accelerating_flow": False},
        "accelerating": {"halves_test": False},
        "default": {},
    }
    for changing, options in configurations.items():
        params = DetectorParams(noise_sigma_grey=float(np.sqrt(1.0 + 1.0 / 12.0)), **options)
        det = detect(noisy, K, speed_m_per_frame=SPEED, params=params)
        inside = det.informative[:, INTERIOR[0], INTERIOR[1]]
        assert inside.mean() > 0.95
        z = (det.divergence[:, INTERIOR[0], INTERIOR[1]][inside] - truth) / det.stderr[
            :, INTERIOR[0], INTERIOR[1]
        ][inside]
        coverage[changing] = {q: float(np.mean(np.abs(z) <= q)) for q in (2, 3)}
        rel = np.median(np.abs(det.divergence[:, INTERIOR[0], INTERIOR[1]][inside] - truth))
        if changing:  # True and "default"
            assert rel / truth < 0.015
    assert coverage[False][3] < 0.9
    assert coverage[True][3] >= 0.99
    if depth_m == 0.45:
        assert coverage[True][2] >= 0.95
    else:
        # Nearer, D changes by a fifth over the frames: the whole window's D leans to the frames
        # where the texture has most information (step 14), within 2 stderr too rarely.
        assert coverage[True][2] < 0.95
    # D's time slope and the flow's bend in time (the accelerating flow's terms, step 15) take
    # the change of D itself into the fit: both targets at both depths without the halves' test,
    # and with it (the defaults).
    for name in ("accelerating", "default"):
        assert coverage[name][3] >= 0.99
        assert coverage[name][2] >= 0.95


def test_first_fine_offsets_further_from_the_shift_than_the_residual_motion_are_dropped():
    # A first fine offset a_j claims the projected flow e_j . u; the coarse-to-fine step leaves
    # at most the residual motion about the shift, so |a_j - e_j . s| may exceed it by at most
    # `significance` standard errors. Shift 1 px / frame along x on the left 4 x 4 blocks and
    # 2 along x, -1 along y on the right ones (8 x 8 pixels, pool 4: a 2 x 2 block grid).
    params = DetectorParams()
    shift = np.zeros((2, 8, 8), dtype=np.int32)
    shift[0, :, :4] = 1
    shift[0, :, 4:] = 2
    shift[1, :, 4:] = -1
    c, s = np.cos(params.phis), np.sin(params.phis)
    along = np.empty((4, 2, 2))
    along[:, :, 0] = c[:, None] * 1.0
    along[:, :, 1] = (c * 2.0 - s)[:, None]
    se = np.full((4, 2, 2), 0.1)
    room = residual_motion_px(params) + params.significance * se
    a = along + 0.5 * room
    a[2, 0, 0] = along[2, 0, 0] + room[2, 0, 0] * 1.01  # just beyond: dropped
    a[1, 1, 1] = along[1, 1, 1] - room[1, 1, 1] * 0.99  # just within: kept
    a[3, 1, 0] = along[3, 1, 0] - room[3, 1, 0] * 1.5  # beyond, below: dropped
    enough = np.ones((4, 2, 2), dtype=bool)
    enough[0, 0, 1] = False  # not enough data: stays out
    got = _credible_offsets({"a": a, "a_se": se, "enough": enough}, shift, params, 4)
    want = enough.copy()
    want[2, 0, 0] = want[3, 1, 0] = False
    np.testing.assert_array_equal(got, want)
