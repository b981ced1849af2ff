"""Detector accuracy on rendered sequences from the rig, against the analytic ground truth.

Two scenes of the paper's Fig. 2 (two texture families, two obstacle distances), each rendered
once for the module: scene A (bark obstacle 0.35 m ahead) moves forward, pans and tilts; scene B
(stone obstacle 0.45 m ahead) moves forward, rolls and translates sideways. The background wall is
at 1.5 m. Forward speed 3 mm / frame: the obstacles' time to contact (117 and 150 frames) is inside
the danger level (0.5 m / v = 167 frames) and the wall's (500 frames) outside caution (333 frames).
Scored against the analytic ground truth accumulated over the frames the detector measures
(divergence.ground_truth), away from depth discontinuities. The DIS baseline's figures are printed
beside the detector's (run with ``-s``); they are not asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

from control import trajectories
from divergence import ground_truth as gt
from divergence.baseline import detect_dis
from divergence.detector import DetectorParams, central_frames, detect
from divergence.hazard import Hazard
from divergence.scoring import interior
from robots.capture import Rig
from robots.scene import fig2_scene

pytestmark = pytest.mark.slow

SPEED = 0.003  # [m / frame] forward; the hazard levels of every sequence follow from it
N_FRAMES = 16
ROTATION_DEG = 0.12  # [deg / frame] 1.25 px / frame at the image centre (f = 597 px)
ROLL_DEG = 0.3  # [deg / frame] 1 px / frame at the corners
PARALLEL_SPEED = 0.001  # [m / frame] 1.3 px / frame on the obstacle of scene B (2 px limit)
SPEEDS = {  # control.trajectories.single_motion's units: m / frame and deg / frame
    "forward": SPEED,
    "parallel": PARALLEL_SPEED,
    "pan": ROTATION_DEG,
    "tilt": ROTATION_DEG,
    "roll": ROLL_DEG,
}
BOUNDARY_PX = 14  # [px] "away from boundaries": the detector's window radius (10) plus margin

SCENES = {
    "A": {"texture": "bark", "distance": 0.35, "seed": 0, "motions": ("forward", "pan", "tilt")},
    "B": {
        "texture": "stone",
        "distance": 0.45,
        "seed": 1,
        "motions": ("forward", "roll", "parallel"),
    },
}


@pytest.fixture(scope="module")
def captures():
    start = trajectories.default_start_pose()
    out = {}
    for name, spec in SCENES.items():
        scene = fig2_scene(
            camera_start_world_T_camera=start,
            obstacle_distance_m=spec["distance"],
            texture=spec["texture"],
            seed=spec["seed"],
        )
        with Rig(scene) as rig:
            for motion in spec["motions"]:
                trajectory = trajectories.single_motion(
                    motion, start, n_frames=N_FRAMES, speed=SPEEDS[motion]
                )
                out[(name, motion)] = rig.capture(trajectory)
    return out


def _away(mask: np.ndarray) -> np.ndarray:
    # At least BOUNDARY_PX from any pixel outside ``mask`` and from the image border.
    inner = np.zeros(mask.shape, bool)
    inner[BOUNDARY_PX:-BOUNDARY_PX, BOUNDARY_PX:-BOUNDARY_PX] = True
    return interior(mask, BOUNDARY_PX) & inner


def _forward_scores(det, cap, frames) -> dict[str, float]:
    frames = list(frames)
    k = cap.intrinsics.K
    truth = gt.accumulated_divergence(cap.depth_m, k, cap.twists, det.phis, frames=frames)
    seg = cap.segmentation[frames]
    on = _away((seg == 1).all(axis=0))
    off = _away((seg == 0).all(axis=0))
    ok = det.informative & on[None] & np.isfinite(truth)
    rel = np.abs(det.divergence[ok] - truth[ok]) / np.abs(truth[ok])
    return {
        "median_rel_error": float(np.median(rel)),
        "obstacle_danger": float((det.labels[on] == Hazard.DANGER).mean()),
        "background_danger": float((det.labels[off] == Hazard.DANGER).mean()),
        "obstacle_pixels": int(on.sum()),
        "background_pixels": int(off.sum()),
        "informative_obstacle_fraction": float(ok.sum() / (on.sum() * len(det.phis))),
    }


def _fractions(labels: np.ndarray) -> dict[str, float]:
    return {
        "danger": float((labels == Hazard.DANGER).mean()),
        "caution": float((labels == Hazard.CAUTION).mean()),
    }


@pytest.mark.parametrize("scene", ["A", "B"])
def test_forward_matches_ground_truth_and_flags_the_obstacle(captures, scene):
    cap = captures[(scene, "forward")]
    det = detect(cap.grey, cap.intrinsics, speed_m_per_frame=SPEED)
    base = detect_dis(cap.grey, cap.intrinsics, speed_m_per_frame=SPEED)
    scores = _forward_scores(det, cap, central_frames(cap.n_frames))
    dis_scores = _forward_scores(base, cap, range(cap.n_frames - 1))
    print(f"\nforward scene {scene}: detector {scores}\n                  DIS      {dis_scores}")
    assert scores["obstacle_pixels"] > 2000 and scores["background_pixels"] > 500
    assert scores["informative_obstacle_fraction"] > 0.8
    assert scores["median_rel_error"] < 0.15
    assert scores["obstacle_danger"] >= 0.80
    assert scores["background_danger"] < 0.05


@pytest.mark.parametrize(("scene", "motion"), [("A", "pan"), ("A", "tilt"), ("B", "roll")])
def test_rotation_is_not_hazard(captures, scene, motion):
    cap = captures[(scene, motion)]
    det = detect(cap.grey, cap.intrinsics, speed_m_per_frame=SPEED)
    base = detect_dis(cap.grey, cap.intrinsics, speed_m_per_frame=SPEED)
    fractions, dis_fractions = _fractions(det.labels), _fractions(base.labels)
    print(f"\n{motion} scene {scene}: detector {fractions}  DIS {dis_fractions}")
    assert fractions["danger"] < 0.01
    assert fractions["caution"] < 0.03


def test_parallel_motion_flags_the_flow_discontinuities(captures):
    # Fig. 4: sideways past fronto-parallel surfaces the flow is constant on each (D = 0) and
    # jumps at the obstacle's outline; whatever is flagged must lie near that outline.
    cap = captures[("B", "parallel")]
    k = cap.intrinsics.K
    frames = list(central_frames(cap.n_frames))
    det = detect(cap.grey, cap.intrinsics, speed_m_per_frame=PARALLEL_SPEED)
    band = gt.flow_discontinuity_band(
        cap.depth_m, k, cap.twists, width_px=BOUNDARY_PX, frames=frames
    )
    flagged = det.labels >= Hazard.CAUTION
    away = ~band & _away(np.ones(band.shape, bool))
    base = detect_dis(cap.grey, cap.intrinsics, speed_m_per_frame=PARALLEL_SPEED)
    print(
        f"\nparallel: detector flagged in band {flagged[band].mean():.3f}, away from it "
        f"{flagged[away].mean():.3f}; DIS band {(base.labels >= 2)[band].mean():.3f}, "
        f"away {(base.labels >= 2)[away].mean():.3f}"
    )
    assert band.any() and away.sum() > 10000
    assert flagged[away].mean() < 0.03
    assert flagged[band].mean() > 5 * max(flagged[away].mean(), 1e-3)


@pytest.mark.parametrize("scene", ["A", "B"])
def test_forward_standard_errors_cover_the_ground_truth(captures, scene):
    # The approach's flow grows during the sequence: with the changing flow's terms (time
    # slopes chosen per window, step 13 of divergence.detector) the errors against the
    # accumulated ground truth are within 2 and 3 standard errors as often as the calibration
    # targets ask (1 grey level of noise, 8-bit), away from depth discontinuities.
    cap = captures[(scene, "forward")]
    noisy = cap.grey + np.random.default_rng(3).normal(0.0, 1.0, cap.grey.shape)
    noisy = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    frames = list(central_frames(cap.n_frames))
    coverage = {}
    for changing in (False, True):
        params = DetectorParams(noise_sigma_grey=float(np.sqrt(1.0 + 1.0 / 12.0)),
                                changing_flow=changing)  # fmt: skip
        det = detect(noisy, cap.intrinsics, speed_m_per_frame=SPEED, params=params)
        truth = gt.accumulated_divergence(
            cap.depth_m, cap.intrinsics.K, cap.twists, det.phis, frames=frames
        )
        edges = np.zeros(truth.shape[1:], bool)
        for k in frames:
            edges |= gt.depth_discontinuities(cap.depth_m[k])
        scored = _away(~edges) & np.isfinite(truth).all(axis=0)
        ok = det.informative & scored[None]
        z = np.abs(det.divergence[ok] - truth[ok]) / det.stderr[ok]
        coverage[changing] = (float(np.mean(z <= 2)), float(np.mean(z <= 3)), int(z.size))
    print(f"\nforward scene {scene}: (coverage_2, coverage_3, n) without / with {coverage}")
    assert coverage[True][2] > 50000
    assert coverage[True][1] >= 0.99 and coverage[True][0] >= 0.95
