"""The warm worker: a run after others in one client gives what a fresh client gives, bitwise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from control import trajectories
from robots.capture import Capture, Rig, RigSettings
from robots.render import egl_available
from robots.scene import fig2_scene, gap_scene
from robots.worker import Worker

START = trajectories.default_start_pose()
ARRAYS = (
    "grey",
    "rgb",
    "depth_m",
    "segmentation",
    "world_T_camera",
    "twists",
    "q",
    "ik_position_error_m",
    "fk_disagreement_m",
    "contacts",
    "min_clearance_m",
    "robot_pixels",
    "robot_links_in_view",
)


def _forward(n: int = 5) -> trajectories.CameraTrajectory:
    return trajectories.forward(START, n_frames=n, speed_m_per_frame=0.004)


def _capture(scene, worker: Worker | None = None) -> Capture:
    with Rig(scene, worker=worker) as rig:
        first = rig.capture(_forward())
        # A second capture from where the first ended (the closed loop's pattern), turning.
        turn = trajectories.compose(
            first.world_T_camera[-1], n_frames=4, pan_rad_per_frame=np.radians(1.5)
        )
        second = rig.capture(turn)
    return first, second


def _assert_identical(a: Capture, b: Capture) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert np.array_equal(x, y), f"{name} differs in {np.count_nonzero(x != y)} elements"


SCENE = fig2_scene(camera_start_world_T_camera=START, seed=4)
GAP = gap_scene(camera_start_world_T_camera=START, seed=2, gap_offset_m=0.03)
OTHER_FIG2 = fig2_scene(camera_start_world_T_camera=START, seed=7, texture="stone")
SMALLER_OBSTACLE = fig2_scene(
    camera_start_world_T_camera=START, seed=4, obstacle_size_m=(0.09, 0.07, 0.03)
)


@pytest.mark.slow
@pytest.mark.skipif(not egl_available(), reason="the EGL renderer does not start here")
def test_warm_worker_gives_the_captures_of_a_fresh_client():
    fresh = _capture(SCENE)
    # Before: a scene with as many bodies (its bodies go, the arm stays), or one with more (a new
    # client); either way SCENE's textures are loaded for the first time in the worker.
    with Worker() as worker:
        _capture(OTHER_FIG2, worker)
        warm_same_count = _capture(SCENE, worker)
        assert (worker.runs, worker.reconnects) == (2, 0)
    with Worker() as worker:
        _capture(GAP, worker)
        warm_other_count = _capture(SCENE, worker)
        _capture(GAP, worker)
        assert (worker.runs, worker.reconnects) == (3, 2)
    for warm in (warm_same_count, warm_other_count):
        for a, b in zip(fresh, warm, strict=True):
            _assert_identical(a, b)


@pytest.mark.skipif(not egl_available(), reason="the EGL renderer does not start here")
def test_scene_swaps_change_what_is_rendered():
    # The check above must be able to fail: another scene renders other frames.
    with Worker() as worker:
        a, _ = _capture(SCENE, worker)
        b, _ = _capture(OTHER_FIG2, worker)
    assert not np.array_equal(a.grey, b.grey)


def test_a_rig_refuses_a_worker_made_for_another_arm():
    with Worker(backend="tiny") as worker:
        with pytest.raises(ValueError, match="the worker was made for"):
            Rig(SCENE, worker=worker, settings=RigSettings(arm_name="ur5", backend="tiny"))
        with pytest.raises(ValueError, match=r"must be a robots\.worker\.Worker"):
            Rig(SCENE, worker=object())  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"must be a robots\.scene\.Scene"):
            worker.load("not a scene")  # type: ignore[arg-type]


def test_a_closed_worker_refuses_to_load():
    worker = Worker(backend="tiny")
    worker.close()
    worker.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        worker.load(SCENE)


def test_worker_key_is_what_the_rig_settings_ask_for():
    settings = RigSettings()
    with Worker(backend=settings.backend) as worker:
        assert dataclasses.asdict(worker.key) == {
            "arm_name": settings.arm_name,
            "mount": dataclasses.asdict(settings.mount),
            "backend": settings.backend,
        }


def test_a_scene_with_boxes_of_other_sizes_gets_a_new_client():
    # A box of another size built where a removed one stood renders with the removed box's mesh
    # in the same client: the worker must open a new client for it, and match a fresh one.
    fresh = _capture(SMALLER_OBSTACLE)
    with Worker() as worker:
        _capture(SCENE, worker)
        warm = _capture(SMALLER_OBSTACLE, worker)
        assert (worker.runs, worker.reconnects) == (2, 1)
    for a, b in zip(fresh, warm, strict=True):
        _assert_identical(a, b)


@pytest.mark.skipif(not egl_available(), reason="the EGL renderer does not start here")
def test_a_full_worker_starts_a_new_client_and_the_same_scene_is_kept_both_rendering_the_same():
    trajectory = _forward(3)
    with Rig(OTHER_FIG2) as rig:
        fresh = rig.capture(trajectory)
    with Worker(max_textures=3) as worker:
        with Rig(SCENE, worker=worker) as rig:
            rig.capture(trajectory)
        with Rig(OTHER_FIG2, worker=worker) as rig:  # 2 + 2 textures > 3: a new client
            warm = rig.capture(trajectory)
        with Rig(OTHER_FIG2, worker=worker) as rig:  # the same scene again: kept as it is
            again = rig.capture(trajectory)
        assert (worker.runs, worker.reconnects, worker.reuses) == (3, 1, 1)
    _assert_identical(fresh, warm)
    _assert_identical(fresh, again)


def test_max_textures_must_be_a_positive_integer():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="max_textures"):
            Worker(backend="tiny", max_textures=bad)
