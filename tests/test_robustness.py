"""Robustness curves (experiments.robustness): speed conversion, intervals, summary, a tiny grid."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from experiments import _harness, robustness
from experiments.robustness import mean_interval, robustness_jobs, speed_for_image_motion
from robots.camera import Intrinsics

K = Intrinsics.from_fov(_harness.Settings().width, _harness.Settings().height, _harness.HFOV_DEG).K
F = K[0, 0]


def _project(p: np.ndarray) -> np.ndarray:
    return F * p[:2] / p[2]


def test_speed_moves_the_obstacle_by_the_asked_image_motion():
    z, u = 0.35, 1.0
    w, h = _harness.OBSTACLE_SIZE_M[:2]
    corner = np.array([w / 2, h / 2, z])
    # Parallel: every obstacle point moves f v / Z.
    v = speed_for_image_motion("parallel", u, z)
    shift = np.linalg.norm(_project(corner + np.array([v, 0.0, 0.0])) - _project(corner))
    assert shift == pytest.approx(u, rel=1e-9)
    # Forward: the corner, the obstacle's fastest point, moves u to first order in v / Z.
    v = speed_for_image_motion("forward", u, z)
    shift = np.linalg.norm(_project(corner - np.array([0.0, 0.0, v])) - _project(corner))
    assert shift == pytest.approx(u, rel=2 * v / z)
    # Roll about the optical axis: the corner moves omega r (chord of the arc).
    omega = math.radians(speed_for_image_motion("roll", u, z))
    c, s = math.cos(omega), math.sin(omega)
    turned = np.array([c * corner[0] - s * corner[1], s * corner[0] + c * corner[1], z])
    assert np.linalg.norm(_project(turned) - _project(corner)) == pytest.approx(u, rel=1e-4)
    # Pan: the image centre moves f tan(omega).
    omega = math.radians(speed_for_image_motion("pan", u, z))
    assert F * math.tan(omega) == pytest.approx(u, rel=1e-5)
    with pytest.raises(ValueError, match="unknown motion"):
        speed_for_image_motion("spin", u, z)


def test_speed_axis_gives_the_asked_largest_image_motion_over_the_run():
    base = _harness.Settings()
    # Parallel: every point at depth Z moves f v / Z, the obstacle's face is the nearest: the
    # pinhole answer exactly.
    v = robustness.speed_for_max_image_motion("parallel", 1.5, base)
    assert v == pytest.approx(speed_for_image_motion("parallel", 1.5, 0.35), rel=1e-6)
    # Forward: the image moves faster as the camera closes in, so the speed is below the start's
    # pinhole answer, and it is the largest whose run stays within 2 px/frame.
    from dataclasses import replace

    from control.trajectories import default_start_pose
    from robots.scene import fig2_scene

    v = robustness.speed_for_max_image_motion("forward", 2.0, base)
    assert v < speed_for_image_motion("forward", 2.0, 0.35)
    start = default_start_pose()
    scene = fig2_scene(
        camera_start_world_T_camera=start,
        obstacle_distance_m=base.obstacle_distance_m,
        obstacle_size_m=_harness.OBSTACLE_SIZE_M,
    )
    experiment = robustness._experiment("forward")
    k = Intrinsics.from_fov(base.width, base.height, _harness.HFOV_DEG)

    def motion(speed):
        poses = _harness.make_trajectory(experiment, replace(base, speed=speed), start)
        return _harness.predicted_max_image_motion_px(scene, poses.world_T_camera, k)

    assert motion(v) <= 2.0 < motion(v * (1 + 1e-6))
    assert robustness.settings_at("forward", "speed", 2.0, 3).speed == pytest.approx(v)
    with pytest.raises(ValueError, match="must be positive"):
        robustness.speed_for_max_image_motion("forward", 0.0, base)


def test_mean_interval_is_the_student_t_interval():
    # Two values 1 and 3: mean 2, s = sqrt(2), t(0.975, 1) = 12.7062 (tables): half 12.7062.
    r = mean_interval([1.0, 3.0])
    assert r["mean"] == 2.0 and r["n"] == 2
    assert r["high"] - 2.0 == pytest.approx(12.7062, abs=1e-4)
    assert r["low"] == pytest.approx(2.0 - 12.7062, abs=1e-4)
    assert mean_interval([None, float("nan")])["n"] == 0
    assert mean_interval([4.0])["low"] is None


def test_jobs_cover_the_grid_with_the_same_seeds_at_every_point():
    jobs = robustness_jobs(("forward", "roll"), ("noise", "frames"), 3, "tiny")
    assert len(jobs) == 2 * 2 * 2 * 3
    assert {j.seed for j in jobs} == {0, 1, 2}
    s = robustness.settings_at("forward", "frames", 12, 1)
    assert (s.frames, s.seed, s.noise_sigma_grey) == (12, 1, _harness.Settings().noise_sigma_grey)
    assert robustness.settings_at("pan", "noise", 4.0, 0).speed == 0.1  # the pan default
    with pytest.raises(ValueError, match="--seeds"):
        robustness_jobs(("forward",), ("noise",), 0)


def _record(motion, axis, value, seed, recall, outcome="passed"):
    figures = {m: None for m in robustness.METRICS}
    figures.update(obstacle_danger_recall=recall, background_danger_rate=0.0)
    return {
        "key": f"{motion}/{axis}/{value}/{seed}",
        "seed": seed,
        "settings": {"motion": motion, "axis": axis, "value": value},
        "outcome": outcome,
        "error": "ValueError: too fast" if outcome == "error" else None,
        "metrics": {} if outcome == "error" else {s: figures for s in robustness.SOURCES},
    }


def test_summary_means_and_breakdown():
    records = [_record("forward", "noise", 0.0, k, r) for k, r in enumerate((1.0, 0.9))]
    records += [_record("forward", "noise", 8.0, k, r) for k, r in enumerate((0.5, 0.7))]
    records += [_record("forward", "noise", 9.0, k, None, "error") for k in range(2)]
    records += [_record("forward", "texture", t, 0, 1.0) for t in ("stone", "bark")]
    textures = robustness.summarise(records)["forward"]["axes"]["texture"]["points"]
    assert [p["value"] for p in textures] == ["stone", "bark"]  # categories as they come
    s = robustness.summarise(records)["forward"]["axes"]["noise"]
    by = {p["value"]: p for p in s["points"]}
    assert by[0.0]["detector"]["obstacle_danger_recall"]["mean"] == pytest.approx(0.95)
    assert by[8.0]["detector"]["obstacle_danger_recall"]["mean"] == pytest.approx(0.6)
    assert by[9.0]["errors"] == 2 and by[9.0]["error_messages"] == ["ValueError: too fast"]
    # The forward pattern: recall >= 0.8 and background danger <= 0.05.
    assert s["breakdown"] == {
        "detector_meets_pattern_at": ["0.0"],
        "detector_fails_pattern_at": ["8.0", "9.0"],
        "detector_undetermined_at": [],
        "refused_at": [9.0],
        "ground_truth_meets_pattern_at": ["0.0"],
        "ground_truth_fails_pattern_at": ["8.0"],
    }


def test_results_readme_says_where_the_detector_stops_meeting_its_pattern(tmp_path):
    from experiments._report import _robustness_section

    records = [_record("forward", "noise", v, k, r) for v, r in ((8.0, 0.5), (0.0, 1.0), (2.0, 0.9))
               for k in range(2)]  # fmt: skip
    summary = {
        "motions": robustness.summarise(records),
        "settings": {"seeds": 2},
        "jobs": len(records),
        "errors": 0,
    }
    (tmp_path / "robustness").mkdir()
    (tmp_path / "robustness" / "summary.json").write_text(json.dumps(summary))
    text = "\n".join(_robustness_section(tmp_path))
    # Points in axis order whatever the record order; the forward pattern is recall >= 0.8.
    assert "- noise: meets at 0.0, 2.0; not at 8.0" in text
    assert "![forward](robustness/forward.png)" in text and "6 runs (0 refused" in text


@pytest.mark.slow
def test_a_tiny_grid_end_to_end(tmp_path):
    out = tmp_path / "r"
    flags = ["--seeds", "2", "--motions", "forward", "--axes", "noise", "--grid", "tiny"]
    assert robustness.main([*flags, "--workers", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "forward.png").stat().st_size > 0
    records = [json.loads(x) for x in (out / "runs.jsonl").read_text().splitlines()]
    assert len(records) == 4 and summary["errors"] == 0
    points = {p["value"]: p for p in summary["motions"]["forward"]["axes"]["noise"]["points"]}
    for value, point in points.items():
        mine = [r for r in records if r["settings"]["value"] == value]
        recall = [r["metrics"]["detector"]["obstacle_danger_recall"] for r in mine]
        assert point["detector"]["obstacle_danger_recall"]["mean"] == pytest.approx(np.mean(recall))
    # The ground truth does not see the image noise: the same at 0 and 8 grey levels.
    assert points[0.0]["ground_truth"] == points[8.0]["ground_truth"]
    assert points[0.0]["detector"] != points[8.0]["detector"]


@pytest.mark.slow
def test_reused_captures_give_the_records_of_fresh_ones(monkeypatch):
    # The frame-count points of a seed reuse the longest capture's first frames, the noise points
    # one capture: each record must be the one a fresh capture gives.
    cache = robustness.CaptureCache()
    monkeypatch.setattr(robustness, "_CACHE", cache)
    jobs = {j.key: j for j in robustness_jobs(("forward",), ("frames", "noise"), 1, "tiny")}
    order = ["forward/frames/12/000", "forward/frames/5/000"]
    order += ["forward/noise/0.0/000", "forward/noise/8.0/000"]
    assert [k for k in jobs] == order  # longest first: the cache's order
    reused = {k: robustness.robustness_job(jobs[k]) for k in order}
    assert (cache.misses, cache.hits) == (2, 2)
    for key in ("forward/frames/5/000", "forward/noise/8.0/000"):
        monkeypatch.setattr(robustness, "_CACHE", robustness.CaptureCache())
        assert robustness.robustness_job(jobs[key]) == reused[key]
    cap = robustness._CACHE._cap
    with pytest.raises(ValueError, match="n must be"):
        robustness.first_frames(cap, cap.n_frames + 1)
