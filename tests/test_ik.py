"""Inverse kinematics: every trajectory kind tracked within tolerance, failures raise IKError."""

from __future__ import annotations

import re

import numpy as np
import pinocchio as pin
import pytest

from control import ik
from control import trajectories as tr
from robots import arm as robot_arm

START = tr.default_start_pose()


@pytest.fixture(scope="module")
def pin_arm():
    return robot_arm.load_pinocchio()


@pytest.fixture(scope="module")
def q_start(pin_arm):
    return ik.initial_configuration(pin_arm, START)


def _fk_errors(pin_arm, q_seq, poses):
    """Errors recomputed by forward kinematics, independently of what the solver reports."""
    data = pin_arm.model.createData()
    position, orientation = [], []
    for q, target in zip(q_seq, poses, strict=True):
        reached = robot_arm.camera_pose_pinocchio(pin_arm, data, q)
        position.append(np.linalg.norm(reached[:3, 3] - target[:3, 3]))
        cos_angle = (np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2
        orientation.append(np.degrees(np.arccos(np.clip(cos_angle, -1, 1))))
    return np.array(position), np.array(orientation)


TRAJECTORIES = {
    "forward": lambda: tr.forward(START, n_frames=24, speed_m_per_frame=0.005),
    "parallel": lambda: tr.parallel(START, n_frames=24, speed_m_per_frame=0.005),
    "pan": lambda: tr.pan(START, n_frames=24, speed_rad_per_frame=np.radians(0.2)),
    "tilt": lambda: tr.tilt(START, n_frames=24, speed_rad_per_frame=np.radians(0.2)),
    "roll": lambda: tr.roll(START, n_frames=24, speed_rad_per_frame=np.radians(0.2)),
    "compose": lambda: tr.compose(
        START,
        n_frames=24,
        forward_m_per_frame=0.005,
        pan_rad_per_frame=np.radians(-0.5),
        roll_rad_per_frame=np.radians(0.1),
    ),
    # The gap run's largest manoeuvre: turn 30 degrees, in one direction or the other.
    "pan 30 deg left": lambda: tr.pan(START, n_frames=31, speed_rad_per_frame=np.radians(1.0)),
    "pan 30 deg right": lambda: tr.compose(START, n_frames=31, pan_rad_per_frame=np.radians(-1.0)),
}


@pytest.mark.parametrize("name", list(TRAJECTORIES))
def test_ik_tracks_every_trajectory_kind(pin_arm, q_start, name):
    trajectory = TRAJECTORIES[name]()
    solution = ik.solve_trajectory(
        pin_arm.model, pin_arm.camera_frame_id, trajectory.world_T_camera, q_start
    )
    n = trajectory.n_frames
    assert solution.q.shape == (n, 6)
    position, orientation = _fk_errors(pin_arm, solution.q, trajectory.world_T_camera)
    assert position.max() < ik.POSITION_LIMIT_M
    assert orientation.max() < ik.ORIENTATION_LIMIT_DEG
    np.testing.assert_allclose(solution.position_error_m, position, atol=1e-9)
    assert np.all(solution.q >= pin_arm.model.lowerPositionLimit)
    assert np.all(solution.q <= pin_arm.model.upperPositionLimit)
    # Warm-started: docs/design.md §7 says one or two iterations per waypoint.
    assert solution.iterations[1:].max() <= 3


def test_roll_turns_only_the_last_joint(pin_arm, q_start):
    # The camera is on the wrist_3 axis, so a roll of w per frame is wrist_3 moving w per frame.
    w = np.radians(0.2)
    trajectory = tr.roll(START, n_frames=10, speed_rad_per_frame=w)
    solution = ik.solve_trajectory(
        pin_arm.model, pin_arm.camera_frame_id, trajectory.world_T_camera, q_start
    )
    steps = np.diff(solution.q, axis=0)
    np.testing.assert_allclose(np.abs(steps[:, 5]), w, atol=1e-7)
    np.testing.assert_allclose(steps[:, :5], 0, atol=1e-7)


def _frame_index(error: ik.IKError) -> int:
    # The attribute, and the message naming the same frame.
    found = re.search(r"frame (\d+) of (\d+)", str(error))
    assert found, str(error)
    assert error.frame_index == int(found.group(1)) and error.n_frames == int(found.group(2))
    return error.frame_index


def test_unreachable_pose_raises_naming_the_frame_and_pose(pin_arm, q_start):
    poses = np.array(tr.forward(START, n_frames=6, speed_m_per_frame=0.005).world_T_camera)
    poses[3, :3, 3] = [5.0, 0.0, 0.45]  # 5 m away: far beyond the UR10's 1.3 m reach
    with pytest.raises(ik.IKError) as raised:
        ik.solve_trajectory(pin_arm.model, pin_arm.camera_frame_id, poses, q_start)
    assert _frame_index(raised.value) == 3
    assert "position [5.   0.   0.45] m" in str(raised.value)
    np.testing.assert_array_equal(raised.value.world_T_target, poses[3])
    assert raised.value.n_frames == 6 and "no convergence" in raised.value.reason


def test_running_into_the_stretched_arm_raises_and_earlier_frames_are_exact(pin_arm, q_start):
    # Straight ahead until the arm is stretched out: the solver must refuse at the singular
    # boundary, not return a pose that is off.
    trajectory = tr.forward(START, n_frames=400, speed_m_per_frame=0.005)
    with pytest.raises(ik.IKError) as raised:
        ik.solve_trajectory(
            pin_arm.model, pin_arm.camera_frame_id, trajectory.world_T_camera, q_start
        )
    k = _frame_index(raised.value)
    # Shoulder to wrist is at most 0.612 + 0.5723 m (UR10): the failing pose must be past what the
    # docs promise (0.6 m ahead) and every frame before it must be solvable exactly.
    assert 0.6 < k * 0.005 < 1.3
    solution = ik.solve_trajectory(
        pin_arm.model, pin_arm.camera_frame_id, trajectory.world_T_camera[:k], q_start
    )
    position, orientation = _fk_errors(pin_arm, solution.q, trajectory.world_T_camera[:k])
    assert position.max() < ik.POSITION_LIMIT_M
    assert orientation.max() < ik.ORIENTATION_LIMIT_DEG


def test_a_joint_limit_in_the_way_raises_at_the_frame_that_breaks_it(pin_arm, q_start):
    # Narrow wrist_3's range to 0.05 rad beyond its start: a roll of 0.2 deg/frame (wrist_3 alone)
    # must be refused at the first frame past 0.05 rad, i.e. frame ceil(0.05 / w) = 15.
    model = pin_arm.model.copy()
    w = np.radians(0.2)
    trajectory = tr.roll(START, n_frames=24, speed_rad_per_frame=w)
    direction = np.sign(
        ik.solve_trajectory(
            model, pin_arm.camera_frame_id, trajectory.world_T_camera[:2], q_start
        ).q[1, 5]
        - q_start[5]
    )
    if direction > 0:
        model.upperPositionLimit = np.r_[model.upperPositionLimit[:5], q_start[5] + 0.05]
    else:
        model.lowerPositionLimit = np.r_[model.lowerPositionLimit[:5], q_start[5] - 0.05]
    with pytest.raises(ik.IKError, match="wrist_3_joint") as raised:
        ik.solve_trajectory(model, pin_arm.camera_frame_id, trajectory.world_T_camera, q_start)
    assert _frame_index(raised.value) == int(np.ceil(0.05 / w))


def test_start_configuration_outside_the_limits_raises(pin_arm, q_start):
    q = q_start.copy()
    q[2] = 3.5  # elbow limit is pi
    with pytest.raises(ValueError, match="elbow_joint"):
        ik.solve_trajectory(pin_arm.model, pin_arm.camera_frame_id, START[None], q)


def test_singular_solution_is_refused(pin_arm):
    # Wrist singularity: wrist_2 = 0 aligns wrist_1 and wrist_3 axes. Its own FK pose is exactly
    # reachable, so only the singularity check can refuse it.
    q = robot_arm.seed_configuration().copy()
    q[4] = 0.0
    data = pin_arm.model.createData()
    pose = robot_arm.camera_pose_pinocchio(pin_arm, data, q)
    with pytest.raises(ik.IKError, match="singular"):
        ik.solve_trajectory(pin_arm.model, pin_arm.camera_frame_id, pose[None], q)


def test_a_branch_flip_between_frames_raises(pin_arm, q_start):
    # A pose that the arm can reach, but only by jumping: a 40 degree pan between two frames.
    poses = tr.pan(START, n_frames=2, speed_rad_per_frame=np.radians(40)).world_T_camera
    with pytest.raises(ik.IKError, match="jump") as raised:
        ik.solve_trajectory(pin_arm.model, pin_arm.camera_frame_id, poses, q_start)
    assert _frame_index(raised.value) == 1


def test_solve_pose_reaches_the_start_from_the_seed(pin_arm):
    q = ik.solve_pose(pin_arm.model, pin_arm.camera_frame_id, START, robot_arm.seed_configuration())
    data = pin_arm.model.createData()
    reached = robot_arm.camera_pose_pinocchio(pin_arm, data, q)
    assert np.linalg.norm(reached[:3, 3] - START[:3, 3]) < 1e-7
    assert np.linalg.norm(pin.log3(reached[:3, :3].T @ START[:3, :3])) < 1e-7


def test_ik_settings_are_validated():
    with pytest.raises(ValueError, match="damping"):
        ik.IKSettings(damping=0.0)
    with pytest.raises(ValueError, match="acceptance"):
        ik.IKSettings(position_tolerance_m=1e-3)
    with pytest.raises(ValueError, match="max_iterations"):
        ik.IKSettings(max_iterations=0)
