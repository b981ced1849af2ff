"""Rigid-transform checks shared by every package (numpy only, so all of them can use it).

A pose is a 4 x 4 homogeneous matrix ``a_T_b`` in metres (docs/design.md §2), or any object with a
``homogeneous`` 4 x 4 matrix (a ``pinocchio.SE3``). It is accepted when it is finite, its rotation
block R is orthonormal with determinant +1 and its last row is (0, 0, 0, 1), each within
``POSE_TOLERANCE``: poses read back from PyBullet or composed over hundreds of frames are rigid to
about 1e-12, and a rotation off by 1e-6 turns a ray by at most 1e-6 rad (0.6 mpx at f = 600 px).
"""

from __future__ import annotations

import numpy as np

__all__ = ["POSE_TOLERANCE", "check_pose", "check_pose_sequence"]

POSE_TOLERANCE = 1e-6  # [-] max |R^T R - I| and max |last row - (0, 0, 0, 1)|


def check_pose(pose: object, name: str = "pose") -> np.ndarray:
    """Return ``pose`` as a float64 (4, 4) copy, or raise ValueError saying what is wrong."""
    return check_pose_sequence(getattr(pose, "homogeneous", pose), name, single=True)[0]


def check_pose_sequence(poses: object, name: str = "poses", *, single: bool = False) -> np.ndarray:
    """Return a (N, 4, 4) float64 copy of N >= 1 poses (one (4, 4) pose counts as N = 1).

    With ``single`` exactly one (4, 4) pose is expected. Raises ValueError naming the first bad
    pose and what is wrong with it.
    """
    try:
        array = np.array(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 4 x 4 homogeneous matrices, got {poses!r}") from None
    if single and array.shape != (4, 4):
        raise ValueError(f"{name} must be a 4 x 4 homogeneous matrix, got shape {array.shape}")
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != (4, 4) or array.shape[0] < 1:
        raise ValueError(f"{name} must have shape (N, 4, 4) with N >= 1, got {array.shape}")
    finite = np.isfinite(array).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"{name}{_which(np.flatnonzero(~finite)[0], single)} must be finite")
    rotations = array[:, :3, :3]
    orthogonality = np.abs(np.swapaxes(rotations, 1, 2) @ rotations - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rotations)
    bad = np.flatnonzero((orthogonality > POSE_TOLERANCE) | (det <= 0))
    if bad.size:
        i = bad[0]
        raise ValueError(
            f"{name}{_which(i, single)} must be a rigid transform (orthonormal rotation, det +1): "
            f"|R^T R - I| = {orthogonality[i]:.3g}, det = {det[i]:.6g}"
        )
    row = np.abs(array[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = np.flatnonzero(row > POSE_TOLERANCE)
    if bad.size:
        i = bad[0]
        raise ValueError(
            f"{name}{_which(i, single)} must have last row (0, 0, 0, 1), got {array[i, 3].tolist()}"
        )
    return array


def _which(i: int, single: bool) -> str:
    return "" if single else f" (pose {int(i)})"
