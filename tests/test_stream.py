"""The streaming detector equals the batch detector, the command's TTC is right, bad input refused.

Equality (the synthetic two-plane approach, exact homographies; and, slow, a rendered approach
with added noise): at the windows where the stream estimates its coarse flow the output is the
batch detector's on the same N frames bit for bit; at every window it is the batch detector's
with the held coarse flow (the batch's accumulation, fit and labels on the window's frames, given
that flow) to float rounding: D and stderr within 1e-7 / frame (the batch sums each pixel's
products over frames in float32, the stream per frame in float64), informative masks and labels
identical. Rendered clips (slow): a forward approach and a roll, written with cv2.VideoWriter and
run through ``python -m divergence.stream``; the centre section's time to contact against the
analytic ground truth, and the roll's danger fraction.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from divergence import _accumulation, _fit, _masks, _resample, _synthetic
from divergence import detector as det_mod
from divergence.detector import DetectorParams, detect
from divergence.hazard import (
    Hazard,
    HazardLevels,
    TimeToContactLevels,
    grid_hazard_indices,
    label_hazard,
    region_time_to_contact_s,
    time_to_contact_s,
)
from divergence.stream import StreamingDetector, main

FPS = 30.0
LEVELS = TimeToContactLevels(danger_ttc_s=2.0, caution_ttc_s=4.0)
D_TOL = 1e-7  # [1 / frame] stream vs batch with the same coarse flow (float32 sums in the batch)


@pytest.fixture(scope="module")
def approach():
    return _synthetic.two_plane_approach(n_frames=30, speed_m_per_frame=0.003)


def _held_flow_reference(frames, stream, levels, speed):
    """The batch detector's fine pass (detector._measure's calls) on ``frames`` with the
    stream's held coarse flow, noise and commutator terms (those of the window where the flow
    was estimated: with step 16 they come from that window's D, not from the flow alone)."""
    params = stream._params
    n = frames.shape[0]
    model = det_mod.error_model(params, n)
    stack = det_mod.check_frames(frames)
    runs = det_mod.fine_runs(n, params)
    parts, region = det_mod._accumulate(
        stack,
        params,
        model.gradient_floor,
        stream._shift,
        stream._flow,
        det_mod._border_margin(params),
        noise_gradient_sigma=model.sigma_grad,
        commutator=stream._commutator if stream._commutator is not None else False,
        clipped=det_mod.clipped_mask(np.asarray(frames), params.smoothing_sigma_px)
        if params.drop_clipped
        else None,
        times=params.changing_flow,
        runs=runs,
    )
    fit = det_mod.fine_estimate(parts, runs, region, params, model, 2)
    d_caution = levels.thresholds_per_frame(speed)[1]
    d, se, informative = _masks.finish(
        fit["d"], fit["d_se"], fit["enough"], stream._too_fast, params.significance, d_caution
    )
    labels = label_hazard(d, speed_m_per_frame=speed, levels=levels, informative=informative)
    # The per-window choices (the across-flow test, the changing flow's time slopes) pick one of
    # up to four fits: where the stream's sums (frames added and removed) and the batch's differ
    # by rounding at a window whose choice is that close, it picks another. What that can change
    # at a pixel: the interpolated block-wise spread of the candidate fits (with the halves,
    # of the blends of every choice in the whole window and in each half).
    if len(parts) == 2:  # the whole window (the halves as one) and each half
        sums = [_fit.combine_runs(*parts, *det_mod.time_moves(runs)), *parts]
    else:
        sums = parts
    options = [_candidate_fits(blocks, region, params, model) for blocks in sums]
    if len(parts) == 2:
        options = [[det_mod.blend_halves(w, a, b) for w, a, b in itertools.product(*options)]]
    height, width = region.shape
    enough = np.logical_and.reduce([fit["enough"] for fit in options[0]])
    flip = {}
    for key in ("d", "d_se"):
        values = np.stack([np.nan_to_num(fit[key]) for fit in options[0]])
        flip[key] = _resample.upsample2(
            values.max(axis=0) - values.min(axis=0), enough, height, width
        )
    return d, se, informative, labels, flip


def _candidate_fits(blocks, region, params, model):
    """Each fit the per-window choices of the fine fit choose from, alone, on the block grid."""
    plain = np.ascontiguousarray(blocks[:, :, : _accumulation.N_BLOCK_SUMS])
    candidates = [(plain, {}), (plain, {"affine_across": False})]
    if params.changing_flow:  # each fit with the time slopes alone (the largest candidate wins)
        candidates += [
            (blocks, {"penalty": -1e300}),
            (blocks, {"affine_across": False, "penalty": -1e300}),
        ]
    return [
        det_mod._fit_directions(
            sums,
            region,
            replace(params, across_flow_test=False),
            model,
            params.window_px,
            pool=2,
            outputs=("d", "d_se"),
            upsample=False,
            **kwargs,
        )
        for sums, kwargs in candidates
    ]


def _assert_same_decisions(got, d, se, informative, labels, levels, speed):
    z = got.thresholds["significance"][0]
    d_danger, d_caution = levels.thresholds_per_frame(speed)
    tol = 4 * D_TOL
    with np.errstate(invalid="ignore"):
        mag = np.abs(d)
        tie = (np.abs(mag - z * se) <= tol) | (np.abs(mag + z * se - d_caution) <= tol)
        tie_d = (np.abs(mag - d_danger) <= tol) | (np.abs(mag - d_caution) <= tol)
        # Where the across-flow test's choice flipped (_assert_close bounds D there), any
        # decision.
        moved = np.abs(got.divergence - d) > D_TOL
        tie |= moved
        tie_d |= moved
    assert not np.any((got.informative != informative) & ~tie)
    tie_px = (tie | tie_d).any(axis=0)
    assert not np.any((got.labels != labels) & ~tie_px)
    assert (got.informative != informative).sum() <= 1e-4 * informative.size


def _assert_close(a, b, tol, flip=None):
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = np.isfinite(a)
    if flip is None:
        assert np.max(np.abs(a[ok] - b[ok]), initial=0.0) <= tol
        return
    # Beyond the float tolerance only where the across-flow test's choice can flip: by at most
    # the two fits' difference there, and at few pixel-directions.
    off = np.abs(a[ok] - b[ok])
    assert np.all(off <= tol + flip[ok] * (1 + 1e-6))
    assert (off > tol).sum() <= 1e-3 * off.size


@pytest.mark.parametrize(
    ("window", "stride", "flow_every"),
    [(12, 1, 5), (12, 3, 6), (12, 5, 50), (24, 1, 4)],  # (12, 5, 50): sums rebuilt, held flow
)
def test_stream_equals_batch(approach, window, stride, flow_every):
    _check_stream_equals_batch(approach["frames"], approach["K"], window, stride, flow_every)


def test_stream_equals_batch_with_the_noise_estimated_from_the_frames(approach):
    # noise_sigma_grey=None: the batch estimates the noise per window; the stream with its flow.
    noisy = approach["frames"] + np.random.default_rng(1).normal(0, 1.5, approach["frames"].shape)
    params = DetectorParams(noise_sigma_grey=None)
    _check_stream_equals_batch(noisy.astype(np.float32), approach["K"], 12, 1, 5, params)


def test_stream_equals_batch_with_clipped_pixels(approach):
    # 8-bit frames whose brightest parts the sensor clipped (0 and 255): both drop the samples
    # near them, the batch from its window's frames, the stream from each frame as it came.
    frames = np.clip(1.6 * (approach["frames"] - 128.0) + 128.0 + 0.5, 0, 255).astype(np.uint8)
    clipped = (frames == 0) | (frames == 255)
    assert 0.005 < clipped.mean() < 0.2
    _check_stream_equals_batch(frames, approach["K"], 12, 3, 6)


@pytest.mark.slow
def test_stream_equals_batch_on_a_rendered_approach(rendered_forward):
    frames = rendered_forward.grey + np.random.default_rng(0).normal(
        0.0, 1.0, rendered_forward.grey.shape
    )
    _check_stream_equals_batch(frames.astype(np.float32), rendered_forward.intrinsics.K, 24, 1, 4)


def _check_stream_equals_batch(frames, k_matrix, window, stride, flow_every, params=None):
    params = DetectorParams() if params is None else params
    levels, speed = LEVELS.as_distance_levels(FPS)
    stream = StreamingDetector(
        k_matrix,
        fps=FPS,
        window=window,
        stride=stride,
        levels=LEVELS,
        flow_every=flow_every,
        params=params,
    )
    windows = 0
    anchors = 0
    for i, frame in enumerate(frames):
        out = stream.push(frame)
        if out is None:
            continue
        windows += 1
        first = out.first_frame
        assert (first, out.last_frame) == (i - window + 1, i)
        assert first % stride == 0
        seq = frames[first : first + window]
        got = out.detection
        if out.flow_first_frame == first:  # the flow was estimated on this window
            anchors += 1
            ref = detect(seq, k_matrix, speed_m_per_frame=speed, levels=levels, params=params)
            np.testing.assert_array_equal(got.divergence, ref.divergence)
            np.testing.assert_array_equal(got.stderr, ref.stderr)
            np.testing.assert_array_equal(got.labels, ref.labels)
            assert got.thresholds == ref.thresholds | {"flow_age_frames": (0.0, "frames")}
        d, se, informative, labels, flip = _held_flow_reference(seq, stream, levels, speed)
        _assert_close(got.divergence, d, D_TOL, flip["d"])
        _assert_close(got.stderr, se, D_TOL, flip["d_se"])
        # The information test and the labels agree except where the batch's value lies within
        # the float tolerance of a decision boundary (|D| = z se, |D| + z se = D_caution).
        _assert_same_decisions(got, d, se, informative, labels, levels, speed)
    assert windows == len(range(0, frames.shape[0] - window + 1, stride))
    assert anchors >= 1 and (flow_every >= frames.shape[0] - window + 1 or anchors >= 2)


def test_too_fast_windows_carry_no_information_where_the_batch_refuses():
    k_matrix = _synthetic.camera_matrix(320, 210)
    tex = _synthetic.texture(7, (410, 520))
    homs = _synthetic.translation_homographies(14, (3.5, 0.0))  # beyond 2 px / frame
    frames = _synthetic.render(homs, tex, 320, 210, (100.0, 100.0))
    levels, speed = LEVELS.as_distance_levels(FPS)
    with pytest.raises(ValueError, match="too fast"):
        detect(frames[:12], k_matrix, speed_m_per_frame=speed, levels=levels)
    stream = StreamingDetector(k_matrix, fps=FPS, window=12, levels=LEVELS)
    results = [r for r in (stream.push(f) for f in frames) if r is not None]
    assert len(results) == 3
    for r in results:
        assert r.too_fast
        assert (r.detection.labels == Hazard.NO_INFORMATION).all()
        assert not r.detection.informative.any() and np.isnan(r.region_ttc_s).all()


def test_time_to_contact_and_regions_from_their_definitions():
    d = np.full((2, 6, 9), np.nan)
    informative = np.zeros(d.shape, bool)
    d[0, 0, 0], informative[0, 0, 0] = 0.01, True  # 1 / (30 * 0.01) = 3.333 s
    d[1, 0, 0], informative[1, 0, 0] = 0.02, True  # the soonest contact wins: 1.667 s
    d[0, 0, 1], informative[0, 0, 1] = -0.05, True  # receding: no time to contact
    d[0, 0, 2], informative[0, 0, 2] = 0.5, False  # not informative
    ttc = time_to_contact_s(d, informative, 30.0)
    assert ttc[0, 0] == pytest.approx(1.0 / 0.6)
    assert np.isnan(ttc[0, 1]) and np.isnan(ttc[0, 2]) and np.isnan(ttc[3, 3])
    labels = np.full((6, 9), Hazard.SAFE, np.uint8)
    labels[0, 0] = Hazard.DANGER
    labels[2:4, 3:6] = Hazard.NO_INFORMATION
    ttc = np.full((6, 9), 10.0)
    ttc[0, 0] = 1.5
    region = region_time_to_contact_s(ttc, labels)
    assert region[0, 0] == 1.5  # the danger pixel, not the section's safe ones
    assert np.isnan(region[1, 1]) and region[2, 2] == 10.0  # no information; safe part
    labels[4, 8] = Hazard.CAUTION
    expected = np.zeros((3, 3))
    expected[0, 0], expected[2, 2] = 1.0, 0.1
    np.testing.assert_array_equal(grid_hazard_indices(labels), expected)


def test_ttc_levels_are_the_distance_rule_at_one_metre_per_second():
    levels, speed = TimeToContactLevels(danger_ttc_s=1.5, caution_ttc_s=3.0).as_distance_levels(25)
    assert speed == 1.0 / 25 and levels == HazardLevels(1.5, 3.0)
    assert TimeToContactLevels(1.5, 3.0).thresholds_per_frame(25) == pytest.approx(
        (1 / 37.5, 1 / 75.0)
    )
    for bad in (
        {"danger_ttc_s": 0.0},
        {"caution_ttc_s": -1.0},
        {"danger_ttc_s": 3, "caution_ttc_s": 2},
    ):
        with pytest.raises(ValueError, match="ttc_s"):
            TimeToContactLevels(**bad)


def test_stream_refuses_bad_frames_and_settings(approach):
    k_matrix = approach["K"]
    with pytest.raises(ValueError, match="window"):
        StreamingDetector(k_matrix, fps=FPS, window=4)
    with pytest.raises(ValueError, match="stride"):
        StreamingDetector(k_matrix, fps=FPS, stride=0)
    with pytest.raises(ValueError, match="fps"):
        StreamingDetector(k_matrix, fps=0.0)
    stream = StreamingDetector(k_matrix, fps=FPS, window=6)
    stream.push(approach["frames"][0])
    with pytest.raises(ValueError, match="size"):
        stream.push(approach["frames"][1][:, :-2])
    with pytest.raises(ValueError, match="grey"):
        stream.push(np.zeros((210, 320, 3), np.uint8))
    bad = approach["frames"][1].copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        stream.push(bad)


# ----------------------------------------------------------------------------- the command


def _texture_frames(n: int, width: int = 96, height: int = 72, seed: int = 3) -> np.ndarray:
    tex = _synthetic.texture(seed, (height + 60, width + 60))
    homs = _synthetic.translation_homographies(n, (0.5, 0.25))
    frames = _synthetic.render(homs, tex, width, height, (30.0, 30.0))
    return np.clip(frames + 0.5, 0, 255).astype(np.uint8)


def _write_folder(path: Path, frames: np.ndarray) -> None:
    path.mkdir()
    for i, frame in enumerate(frames):
        cv2.imwrite(str(path / f"frame_{i:04d}.png"), frame)


def _run(tmp_path: Path, *args: str) -> tuple[int, str, str]:
    proc = subprocess.run(
        [sys.executable, "-m", "divergence.stream", *args],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        check=False,
    )
    return proc.returncode, proc.stdout, proc.stderr


def test_command_on_a_folder_and_a_glob(tmp_path):
    frames = _texture_frames(10)
    _write_folder(tmp_path / "in", frames)
    for source in (str(tmp_path / "in"), str(tmp_path / "in" / "frame_*.png")):
        out = tmp_path / ("out_glob" if "*" in source else "out_dir")
        code = main([source, "--out", str(out), "--fps", "10", "--window", "6", "--stride", "2"])
        assert code == 0
        assert sorted(p.name for p in out.iterdir()) == [
            "overlay.mp4",
            "summary.png",
            "windows.jsonl",
        ]
        lines = [json.loads(s) for s in (out / "windows.jsonl").read_text().splitlines()]
        assert [(r["first_frame"], r["last_frame"]) for r in lines] == [(0, 5), (2, 7), (4, 9)]
        assert lines[0]["time_s"] == pytest.approx(0.5)
        assert len(lines[0]["region_ttc_s"]) == 3 and len(lines[0]["region_ttc_s"][0]) == 3
        capture = cv2.VideoCapture(str(out / "overlay.mp4"))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
        capture.release()


def _bad_inputs(tmp_path: Path) -> dict[str, tuple[list[str], str]]:
    frames = _texture_frames(8)
    _write_folder(tmp_path / "ok", frames)
    (tmp_path / "empty").mkdir()
    (tmp_path / "text.mp4").write_text("not a video\n")
    sizes = tmp_path / "sizes"
    _write_folder(sizes, frames)
    cv2.imwrite(str(sizes / "frame_0005.png"), cv2.resize(frames[5], (90, 72)))
    ok = str(tmp_path / "ok")
    short = tmp_path / "short.avi"
    writer = cv2.VideoWriter(str(short), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (96, 72))
    for frame in frames[:5]:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    return {
        "short video": ([str(short), "--window", "6"], "fewer than the window"),
        "missing": ([str(tmp_path / "nowhere.mp4")], "does not exist"),
        "not a video": ([str(tmp_path / "text.mp4")], "cannot open"),
        "empty folder": ([str(tmp_path / "empty"), "--fps", "10"], "no image files"),
        "too few frames": ([ok, "--fps", "10", "--window", "9"], "fewer than the window"),
        "changing size": ([str(sizes), "--fps", "10", "--window", "6"], "must not change size"),
        "zero fps": ([ok, "--fps", "0", "--window", "6"], "--fps must be positive"),
        "no fps": ([ok, "--window", "6"], "--fps is required"),
        "small window": ([ok, "--fps", "10", "--window", "4"], "--window must be at least 5"),
        "zero stride": ([ok, "--fps", "10", "--window", "6", "--stride", "0"], "--stride"),
    }


def test_command_bad_inputs_one_line_exit_2_nothing_written(tmp_path):
    for name, (args, expected) in _bad_inputs(tmp_path).items():
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        code, _stdout, stderr = _run(tmp_path, *args, "--out", str(out))
        assert code == 2, name
        lines = [
            s for s in stderr.splitlines() if s.strip() and "frame/s" not in s and "%|" not in s
        ]
        assert len(lines) == 1 and expected in lines[0], (name, stderr)
        assert "Traceback" not in stderr
        assert not out.exists() or not any(out.iterdir()), name


# ----------------------------------------------------------------------------- rendered clips


def _render(motion: str, n_frames: int):
    from control import trajectories
    from robots.capture import Rig
    from robots.scene import fig2_scene

    start = trajectories.default_start_pose()
    scene = fig2_scene(camera_start_world_T_camera=start, obstacle_distance_m=0.35)
    if motion == "forward":
        traj = trajectories.forward(start, n_frames=n_frames, speed_m_per_frame=0.003)
    else:
        traj = trajectories.roll(start, n_frames=n_frames, speed_rad_per_frame=np.deg2rad(0.3))
    with Rig(scene) as rig:
        return rig.capture(traj)


def _write_video(path: Path, grey: np.ndarray, fps: float) -> None:
    height, width = grey.shape[1:]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened()
    for frame in np.clip(grey + 0.5, 0, 255).astype(np.uint8):
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()


@pytest.fixture(scope="module")
def rendered_forward():
    return _render("forward", 36)


@pytest.mark.slow
def test_rendered_forward_ttc_within_ten_percent(tmp_path, rendered_forward):
    from divergence import ground_truth as gt

    n_frames, window = 36, 24
    cap = rendered_forward
    _write_video(tmp_path / "forward.avi", cap.grey, FPS)
    # Levels from the geometry: the obstacle (0.35 m at 3 mm / frame, about 3.5 s at 30 fps) is
    # inside caution, the wall (1.5 m, about 16 s) outside it.
    code = main(
        [str(tmp_path / "forward.avi"), "--out", str(tmp_path / "out"), "--hfov-deg", "30",
         "--danger-ttc-s", "1", "--caution-ttc-s", "8"]
    )  # fmt: skip
    assert code == 0
    records = [json.loads(s) for s in (tmp_path / "out" / "windows.jsonl").read_text().splitlines()]
    assert len(records) == n_frames - window + 1
    k = cap.intrinsics.K
    h, w = cap.grey.shape[1:]
    rows, cols = slice(round(h / 3), round(2 * h / 3)), slice(round(w / 3), round(2 * w / 3))
    informative = 0
    for rec in records:
        first = rec["first_frame"]
        idx = [first + c for c in det_mod.central_frames(window)]
        truth = gt.accumulated_divergence(
            cap.depth_m, k, cap.twists, DetectorParams().phis, frames=idx
        )
        on = (cap.segmentation[idx] == 1).all(axis=0)[rows, cols]
        assert on.mean() > 0.9  # the centre section is the obstacle
        true_d = truth.max(axis=0)[rows, cols][on]  # NaN at depth discontinuities
        true_ttc = 1.0 / (FPS * true_d[np.isfinite(true_d)])
        ttc = rec["region_ttc_s"][1][1]
        if ttc is None:
            continue
        informative += 1
        print(f"window {first}: TTC {ttc:.3f} s, truth {np.median(true_ttc):.3f} s")
        assert ttc == pytest.approx(float(np.median(true_ttc)), rel=0.10), rec
    assert informative >= len(records) // 2


@pytest.mark.slow
def test_rendered_roll_danger_at_most_one_percent(tmp_path):
    cap = _render("roll", 30)
    _write_video(tmp_path / "roll.avi", cap.grey, FPS)
    # The experiments' levels (0.5 m and 1 m at 3 mm / frame: 167 and 333 frames) at 30 fps.
    code = main(
        [str(tmp_path / "roll.avi"), "--out", str(tmp_path / "out"), "--hfov-deg", "30",
         "--danger-ttc-s", f"{167 / FPS}", "--caution-ttc-s", f"{333 / FPS}"]
    )  # fmt: skip
    assert code == 0
    records = [json.loads(s) for s in (tmp_path / "out" / "windows.jsonl").read_text().splitlines()]
    assert len(records) == 30 - 24 + 1
    print("roll danger fractions", [r["danger_fraction"] for r in records])
    assert max(r["danger_fraction"] for r in records) <= 0.01
