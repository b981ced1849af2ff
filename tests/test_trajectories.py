"""Camera trajectories: geometry of each motion against closed forms, twists, input checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from control import trajectories as tr

START = tr.default_start_pose()


def test_default_start_is_level_and_looks_along_world_x():
    rotation = START[:3, :3]
    np.testing.assert_array_equal(rotation[:, 2], [1, 0, 0])  # optical axis forward = world +x
    np.testing.assert_array_equal(rotation[:, 1], [0, 0, -1])  # image down = world down
    np.testing.assert_array_equal(rotation[:, 0], [0, -1, 0])  # image right = world right (-y)
    assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_forward_moves_along_the_optical_axis_with_exact_twists():
    v = 0.005
    trajectory = tr.forward(START, n_frames=24, speed_m_per_frame=v)
    assert trajectory.world_T_camera.shape == (24, 4, 4)
    k = np.arange(24)
    expected = START[:3, 3] + np.outer(k * v, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(trajectory.world_T_camera[:, :3, 3], expected, atol=1e-15)
    twists = trajectory.twists()
    assert twists.shape == (23, 6)
    np.testing.assert_allclose(twists, np.tile([0, 0, v, 0, 0, 0], (23, 1)), rtol=0, atol=1e-12)


def test_parallel_moves_along_camera_x_which_is_world_right():
    v = 0.004
    trajectory = tr.parallel(START, n_frames=10, speed_m_per_frame=v)
    k = np.arange(10)
    expected = START[:3, 3] + np.outer(k * v, [0.0, -1.0, 0.0])
    np.testing.assert_allclose(trajectory.world_T_camera[:, :3, 3], expected, atol=1e-15)
    for pose in trajectory.world_T_camera:
        np.testing.assert_allclose(pose[:3, :3], START[:3, :3], atol=1e-15)


def test_pan_turns_left_about_world_up_in_place():
    w = np.radians(0.5)
    trajectory = tr.pan(START, n_frames=12, speed_rad_per_frame=w)
    for k, pose in enumerate(trajectory.world_T_camera):
        heading = k * w
        np.testing.assert_allclose(pose[:3, 2], [np.cos(heading), np.sin(heading), 0], atol=1e-14)
        np.testing.assert_allclose(pose[:3, 1], [0, 0, -1], atol=1e-14)  # stays level
        np.testing.assert_allclose(pose[:3, 3], START[:3, 3], atol=1e-15)


def test_tilt_turns_the_view_up():
    w = np.radians(0.3)
    trajectory = tr.tilt(START, n_frames=8, speed_rad_per_frame=w)
    for k, pose in enumerate(trajectory.world_T_camera):
        elevation = k * w
        np.testing.assert_allclose(
            pose[:3, 2], [np.cos(elevation), 0, np.sin(elevation)], atol=1e-14
        )
        np.testing.assert_allclose(pose[:3, 0], START[:3, 0], atol=1e-14)  # rotation axis fixed


def test_roll_turns_camera_x_towards_camera_y_about_the_optical_axis():
    w = np.radians(1.0)
    trajectory = tr.roll(START, n_frames=8, speed_rad_per_frame=w)
    for k, pose in enumerate(trajectory.world_T_camera):
        angle = k * w
        np.testing.assert_allclose(pose[:3, 2], START[:3, 2], atol=1e-14)
        np.testing.assert_allclose(
            pose[:3, 0], np.cos(angle) * START[:3, 0] + np.sin(angle) * START[:3, 1], atol=1e-14
        )


def test_pan_while_moving_forward_is_a_circular_arc():
    v, w = 0.005, np.radians(0.4)
    trajectory = tr.compose(START, n_frames=30, forward_m_per_frame=v, pan_rad_per_frame=w)
    radius = v / w
    # Turning left: the centre of the arc is to the left of the start (world +y).
    centre = START[:3, 3] + radius * np.array([0.0, 1.0, 0.0])
    distances = np.linalg.norm(trajectory.world_T_camera[:, :3, 3] - centre, axis=1)
    np.testing.assert_allclose(distances, radius, rtol=1e-12)
    headings = np.arctan2(trajectory.world_T_camera[:, 1, 2], trajectory.world_T_camera[:, 0, 2])
    np.testing.assert_allclose(headings, np.arange(30) * w, atol=1e-13)


@pytest.mark.parametrize(
    "make",
    [
        lambda: tr.forward(START, n_frames=7, speed_m_per_frame=0.01),
        lambda: tr.pan(START, n_frames=7, speed_rad_per_frame=0.02),
        lambda: tr.compose(
            START,
            n_frames=7,
            forward_m_per_frame=0.01,
            parallel_m_per_frame=-0.003,
            pan_rad_per_frame=0.01,
            tilt_rad_per_frame=-0.02,
            roll_rad_per_frame=0.03,
        ),
    ],
)
def test_twists_round_trip_to_the_poses(make):
    trajectory = make()
    pose = trajectory.world_T_camera[0]
    for k, twist in enumerate(trajectory.twists()):
        pose = pose @ pin.exp6(twist).homogeneous
        np.testing.assert_allclose(pose, trajectory.world_T_camera[k + 1], atol=1e-12)


def test_twists_of_a_composed_motion_are_the_requested_rates():
    trajectory = tr.compose(
        START,
        n_frames=5,
        forward_m_per_frame=0.01,
        tilt_rad_per_frame=0.02,
        roll_rad_per_frame=-0.01,
    )
    np.testing.assert_allclose(
        trajectory.twists(), np.tile([0, 0, 0.01, 0.02, 0, -0.01], (4, 1)), atol=1e-12
    )


@pytest.mark.parametrize("n_frames", [1, 0, -3, 2.5, True])
def test_bad_frame_counts_raise(n_frames):
    with pytest.raises(ValueError, match="n_frames"):
        tr.forward(START, n_frames=n_frames, speed_m_per_frame=0.005)


@pytest.mark.parametrize("speed", [0.0, -0.001, float("nan"), float("inf")])
def test_bad_speeds_raise_naming_the_value(speed):
    with pytest.raises(ValueError, match=rf"speed_m_per_frame .*{speed!r}"):
        tr.forward(START, n_frames=5, speed_m_per_frame=speed)
    with pytest.raises(ValueError, match=rf"speed_rad_per_frame .*{speed!r}"):
        tr.roll(START, n_frames=5, speed_rad_per_frame=speed)


def test_compose_needs_a_motion_and_finite_rates():
    with pytest.raises(ValueError, match="nonzero"):
        tr.compose(START, n_frames=5)
    with pytest.raises(ValueError, match="tilt_rad_per_frame"):
        tr.compose(START, n_frames=5, forward_m_per_frame=0.01, tilt_rad_per_frame=float("nan"))


def test_bad_poses_and_kinds_raise():
    sheared = START.copy()
    sheared[0, 1] = 0.1
    with pytest.raises(ValueError, match="rigid"):
        tr.forward(sheared, n_frames=3, speed_m_per_frame=0.01)
    with pytest.raises(ValueError, match="at least 2"):
        tr.CameraTrajectory(world_T_camera=START[None], kind="forward")
    with pytest.raises(ValueError, match="kind"):
        tr.CameraTrajectory(world_T_camera=np.stack([START, START]), kind="spin")


def test_trajectory_poses_are_read_only():
    trajectory = tr.forward(START, n_frames=3, speed_m_per_frame=0.01)
    with pytest.raises(ValueError):
        trajectory.world_T_camera[0, 0, 3] = 1.0


def test_concatenate_turns_then_goes_straight():
    w, v = np.radians(2.0), 0.01
    turn = tr.pan(START, n_frames=6, speed_rad_per_frame=w)
    ahead = tr.forward(turn.world_T_camera[-1], n_frames=4, speed_m_per_frame=v)
    joined = tr.concatenate(turn, ahead)
    assert joined.kind == "sequence"
    assert joined.n_frames == 6 + 4 - 1
    expected = np.array([[0, 0, 0, 0, -w, 0]] * 5 + [[0, 0, v, 0, 0, 0]] * 3)
    np.testing.assert_allclose(joined.twists(), expected, atol=1e-12)
    # After a 10 deg left turn, 3 steps of 1 cm go along the new heading.
    heading = 5 * w
    np.testing.assert_allclose(
        joined.world_T_camera[-1, :3, 3],
        START[:3, 3] + 3 * v * np.array([np.cos(heading), np.sin(heading), 0.0]),
        atol=1e-14,
    )


def test_concatenate_refuses_a_jump():
    first = tr.forward(START, n_frames=3, speed_m_per_frame=0.01)
    elsewhere = tr.forward(START, n_frames=3, speed_m_per_frame=0.01)
    with pytest.raises(ValueError, match="must start where trajectory 0 ends"):
        tr.concatenate(first, elsewhere)
    with pytest.raises(ValueError, match="CameraTrajectory"):
        tr.concatenate(first, START)


@pytest.mark.parametrize(
    ("motion", "make", "rate"),
    [
        ("forward", lambda s, n: tr.forward(s, n_frames=n, speed_m_per_frame=0.004), 0.004),
        ("parallel", lambda s, n: tr.parallel(s, n_frames=n, speed_m_per_frame=0.004), 0.004),
        ("pan", lambda s, n: tr.pan(s, n_frames=n, speed_rad_per_frame=np.pi / 360), 0.5),
        ("tilt", lambda s, n: tr.tilt(s, n_frames=n, speed_rad_per_frame=np.pi / 360), 0.5),
        ("roll", lambda s, n: tr.roll(s, n_frames=n, speed_rad_per_frame=np.pi / 360), 0.5),
    ],
)
def test_single_motion_by_name_is_the_named_motion(motion, make, rate):
    start = tr.default_start_pose()
    by_name = tr.single_motion(motion, start, n_frames=5, speed=rate)
    np.testing.assert_allclose(by_name.world_T_camera, make(start, 5).world_T_camera, atol=1e-15)
    assert by_name.kind == motion


def test_single_motion_refuses_an_unknown_name_or_speed():
    start = tr.default_start_pose()
    with pytest.raises(ValueError, match="motion must be one of"):
        tr.single_motion("zoom", start, n_frames=5, speed=1.0)
    for speed in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="deg/frame"):
            tr.single_motion("pan", start, n_frames=5, speed=speed)
        with pytest.raises(ValueError, match="speed_m_per_frame"):
            tr.single_motion("forward", start, n_frames=5, speed=speed)
