"""One pose check for the whole project (divergence.poses), with one tolerance everywhere."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control.ik import check_pose_sequence as ik_check
from divergence import ground_truth as gt
from divergence.poses import POSE_TOLERANCE, check_pose, check_pose_sequence
from robots.camera import check_pose as camera_check


def _pose(seed: int = 0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = np.random.default_rng(seed).normal(size=3)
    return pose


def _scaled(pose: np.ndarray, factor: float) -> np.ndarray:
    out = pose.copy()
    out[:3, :3] *= factor  # R^T R - I = (factor^2 - 1) I
    return out


class _SE3Like:
    def __init__(self, matrix):
        self.homogeneous = matrix


def test_rigid_poses_pass_unchanged_as_float64_copies():
    pose = _pose(1)
    checked = check_pose(pose)
    np.testing.assert_array_equal(checked, pose)
    assert checked is not pose and checked.dtype == np.float64
    np.testing.assert_array_equal(check_pose(_SE3Like(pose)), pose)
    seq = check_pose_sequence(np.stack([_pose(2), _pose(3)]))
    assert seq.shape == (2, 4, 4)
    assert check_pose_sequence(pose).shape == (1, 4, 4)


def test_every_entry_point_has_the_same_tolerance():
    inside = 0.5 * POSE_TOLERANCE / 2  # |factor^2 - 1| ~ 2 (factor - 1)
    outside = 2.0 * POSE_TOLERANCE / 2
    a, b = _pose(4), _pose(5)
    for check in (check_pose, camera_check, lambda p: ik_check(p)[0]):
        check(_scaled(a, 1.0 + inside))
        with pytest.raises(ValueError, match="rigid transform"):
            check(_scaled(a, 1.0 + outside))
    gt.camera_twist(_scaled(a, 1.0 + inside), b)
    with pytest.raises(ValueError, match="rigid transform"):
        gt.camera_twist(_scaled(a, 1.0 + outside), b)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda p: p.__setitem__((0, 0), np.nan), "must be finite"),
        (lambda p: p.__setitem__((slice(None, 3), 0), -p[:3, 0]), "det \\+1"),
        (lambda p: p.__setitem__((3, 0), 1e-3), "last row"),
    ],
)
def test_bad_poses_are_named(change, match):
    bad = _pose(6)
    change(bad)
    with pytest.raises(ValueError, match=match):
        check_pose(bad, "world_T_camera")
    with pytest.raises(ValueError, match=f"poses \\(pose 1\\) .*{match}"):
        check_pose_sequence(np.stack([_pose(7), bad]), "poses")


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="4 x 4"):
        check_pose(np.eye(3))
    with pytest.raises(ValueError, match="4 x 4"):
        check_pose(np.stack([np.eye(4)] * 2))
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        check_pose_sequence(np.zeros((0, 4, 4)))
    with pytest.raises(ValueError, match="homogeneous"):
        check_pose("not a pose")
