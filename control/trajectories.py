"""Camera trajectories: sequences of camera poses for the paper's test motions (Sec. IV).

Every trajectory here is a constant camera twist: with ``xi = (T, Omega)`` (6,) in the camera frame
(T in metres per frame, Omega in radians per frame, OpenCV axes: x right, y down, z forward),

    world_T_camera[k] = start_world_T_camera @ exp6(k xi),   k = 0 .. n_frames - 1,

so that ``log6(world_T_camera[k]^-1 world_T_camera[k+1]) = xi`` for every k (docs/design.md §2): the
per-frame camera motion of the ground-truth flow field is exactly the requested one. The poses are
computed in closed form from k (not by accumulating steps), so there is no drift.

The motions (positive speed; signs are the camera's own axes):

- ``forward``: T = (0, 0, v), along the optical axis.
- ``parallel``: T = (v, 0, 0), camera +x (to the right in the image): horizontal and perpendicular
  to the optical axis when the start pose is level, as :func:`default_start_pose` is.
- ``pan``: Omega = (0, -w, 0), about camera -y, which is world up for a level camera: a positive
  pan turns the optical axis to the LEFT (counter-clockwise seen from above); the image content
  flows to the right (+u).
- ``tilt``: Omega = (w, 0, 0), about camera +x: a positive tilt turns the optical axis UP
  (towards -y); the image content flows down (+v).
- ``roll``: Omega = (0, 0, w), about the optical axis +z: the camera's x axis turns towards its y
  axis (clockwise on screen); the image content turns counter-clockwise on screen.
- ``compose``: any sum of the above, e.g. pan while moving forward (a circular arc, like a car
  turning at constant speed and steering).
- ``sequence``: trajectories joined end to start by :func:`concatenate` (e.g. turn in place, then
  go straight: one step of the gap run). Its twist is constant only piecewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from control.ik import check_pose_sequence
from divergence.ground_truth import camera_twists

KINDS = ("forward", "parallel", "pan", "tilt", "roll", "compose", "sequence")

# The default start pose (docs/rig.md): optical centre in world metres, looking along world +x,
# level (camera x = world -y, camera y = world -z). Chosen from the UR10 reach study.
DEFAULT_START_POSITION_M = (0.55, 0.0, 0.45)


@dataclass(frozen=True)
class CameraTrajectory:
    """A sequence of camera poses (OpenCV camera frame) and the motion that made it."""

    world_T_camera: np.ndarray  # (N, 4, 4) [m] camera poses, N >= 2
    kind: str  # one of KINDS

    def __post_init__(self) -> None:
        poses = check_pose_sequence(self.world_T_camera)
        if poses.shape[0] < 2:
            raise ValueError(f"a trajectory needs at least 2 poses, got {poses.shape[0]}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        poses.setflags(write=False)
        object.__setattr__(self, "world_T_camera", poses)

    @property
    def n_frames(self) -> int:
        """Number of poses N."""
        return int(self.world_T_camera.shape[0])

    def twists(self) -> np.ndarray:
        """(N - 1, 6) per-frame twists [T (m/frame), Omega (rad/frame)] in camera frame k.

        :func:`divergence.ground_truth.camera_twists`, the project's one implementation.
        """
        return camera_twists(self.world_T_camera)


def default_start_pose() -> np.ndarray:
    """(4, 4) ``world_T_camera`` the UR10 reaches comfortably: level, looking along world +x.

    At :data:`DEFAULT_START_POSITION_M`; docs/rig.md has the reach study (forward travel and
    heading changes it supports).
    """
    world_T_camera = np.eye(4)
    # Columns: camera x (right) = world -y, camera y (down) = world -z,
    # camera z (forward) = world +x.
    world_T_camera[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    world_T_camera[:3, 3] = DEFAULT_START_POSITION_M
    return world_T_camera


def _check_n_frames(n_frames: int) -> int:
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"n_frames must be an integer >= 2, got {n_frames!r}")
    return int(n_frames)


def _check_speed(name: str, value: float) -> float:
    speed = float(value)
    if not np.isfinite(speed) or speed <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return speed


def _check_start(start_world_T_camera: np.ndarray) -> np.ndarray:
    start = check_pose_sequence(start_world_T_camera)
    if start.shape[0] != 1:
        raise ValueError(f"the start pose must be one (4, 4) pose, got shape {start.shape}")
    return start[0]


def from_twist(
    start_world_T_camera: np.ndarray, twist: np.ndarray, *, n_frames: int, kind: str
) -> CameraTrajectory:
    """The constant-twist trajectory ``start @ exp6(k twist)``, twist (6,) [m/frame, rad/frame]."""
    start = _check_start(start_world_T_camera)
    n_frames = _check_n_frames(n_frames)
    xi = np.array(twist, dtype=float)
    if xi.shape != (6,) or not np.all(np.isfinite(xi)):
        raise ValueError(f"twist must be 6 finite numbers [m/frame, rad/frame], got {twist!r}")
    if not np.any(xi):
        raise ValueError("twist must not be zero: the camera would not move")
    poses = np.array([start @ pin.exp6(k * xi).homogeneous for k in range(n_frames)])
    return CameraTrajectory(world_T_camera=poses, kind=kind)


def forward(
    start_world_T_camera: np.ndarray, *, n_frames: int, speed_m_per_frame: float
) -> CameraTrajectory:
    """Translation along the optical axis (+z) at ``speed_m_per_frame``: (n_frames, 4, 4) poses."""
    v = _check_speed("speed_m_per_frame", speed_m_per_frame)
    return from_twist(start_world_T_camera, [0, 0, v, 0, 0, 0], n_frames=n_frames, kind="forward")


def parallel(
    start_world_T_camera: np.ndarray, *, n_frames: int, speed_m_per_frame: float
) -> CameraTrajectory:
    """Translation along camera +x (image right), perpendicular to the optical axis."""
    v = _check_speed("speed_m_per_frame", speed_m_per_frame)
    return from_twist(start_world_T_camera, [v, 0, 0, 0, 0, 0], n_frames=n_frames, kind="parallel")


def pan(
    start_world_T_camera: np.ndarray, *, n_frames: int, speed_rad_per_frame: float
) -> CameraTrajectory:
    """Rotation about camera -y (world up when level): positive turns the view to the left."""
    w = _check_speed("speed_rad_per_frame", speed_rad_per_frame)
    return from_twist(start_world_T_camera, [0, 0, 0, 0, -w, 0], n_frames=n_frames, kind="pan")


def tilt(
    start_world_T_camera: np.ndarray, *, n_frames: int, speed_rad_per_frame: float
) -> CameraTrajectory:
    """Rotation about camera +x: positive turns the view up."""
    w = _check_speed("speed_rad_per_frame", speed_rad_per_frame)
    return from_twist(start_world_T_camera, [0, 0, 0, w, 0, 0], n_frames=n_frames, kind="tilt")


def roll(
    start_world_T_camera: np.ndarray, *, n_frames: int, speed_rad_per_frame: float
) -> CameraTrajectory:
    """Rotation about the optical axis +z (camera x turns towards camera y)."""
    w = _check_speed("speed_rad_per_frame", speed_rad_per_frame)
    return from_twist(start_world_T_camera, [0, 0, 0, 0, 0, w], n_frames=n_frames, kind="roll")


MOTIONS = ("forward", "parallel", "pan", "tilt", "roll")  # the single motions, by name
_TRANSLATIONS = {"forward": forward, "parallel": parallel}
_ROTATIONS = {"pan": pan, "tilt": tilt, "roll": roll}


def single_motion(
    motion: str, start_world_T_camera: np.ndarray, *, n_frames: int, speed: float
) -> CameraTrajectory:
    """One of :data:`MOTIONS` by name, at ``speed`` in the units a command line takes.

    Parameters
    ----------
    motion : str
        "forward", "parallel", "pan", "tilt" or "roll".
    start_world_T_camera : ndarray, shape (4, 4)
        The first pose.
    n_frames : int
        Poses in the trajectory, at least 2.
    speed : float
        [m / frame] for forward and parallel, [deg / frame] for pan, tilt and roll; > 0.

    Returns
    -------
    CameraTrajectory
        What :func:`forward`, :func:`parallel`, :func:`pan`, :func:`tilt` or :func:`roll` give.

    Raises
    ------
    ValueError
        For an unknown motion, a speed that is not finite and positive, or a bad pose or count.

    Examples
    --------
    Panning at 0.5 deg / frame turns the optical axis by 1 deg over two frames:

    >>> import math
    >>> poses = single_motion("pan", default_start_pose(), n_frames=3, speed=0.5).world_T_camera
    >>> round(math.degrees(math.acos(float(poses[0, :3, 2] @ poses[2, :3, 2]))), 6)
    1.0
    """
    if motion in _TRANSLATIONS:
        return _TRANSLATIONS[motion](
            start_world_T_camera, n_frames=n_frames, speed_m_per_frame=speed
        )
    if motion not in _ROTATIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    if not math.isfinite(speed) or speed <= 0:
        raise ValueError(f"speed must be finite and > 0 deg/frame, got {speed!r}")
    return _ROTATIONS[motion](
        start_world_T_camera, n_frames=n_frames, speed_rad_per_frame=math.radians(speed)
    )


def compose(
    start_world_T_camera: np.ndarray,
    *,
    n_frames: int,
    forward_m_per_frame: float = 0.0,
    parallel_m_per_frame: float = 0.0,
    pan_rad_per_frame: float = 0.0,
    tilt_rad_per_frame: float = 0.0,
    roll_rad_per_frame: float = 0.0,
) -> CameraTrajectory:
    """Several motions at once (a constant twist), with the signs of the single motions.

    Each rate may be zero or negative (the reverse motion), but they must be finite and not all
    zero. E.g. ``compose(start, n_frames=24, forward_m_per_frame=0.005, pan_rad_per_frame=0.004)``
    pans left while moving forward: an arc of radius 1.25 m.
    """
    rates = {
        "forward_m_per_frame": forward_m_per_frame,
        "parallel_m_per_frame": parallel_m_per_frame,
        "pan_rad_per_frame": pan_rad_per_frame,
        "tilt_rad_per_frame": tilt_rad_per_frame,
        "roll_rad_per_frame": roll_rad_per_frame,
    }
    for name, value in rates.items():
        if not np.isfinite(float(value)):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if not any(float(value) for value in rates.values()):
        raise ValueError(f"compose needs at least one nonzero rate, got {rates}")
    twist = [
        parallel_m_per_frame,
        0.0,
        forward_m_per_frame,
        tilt_rad_per_frame,
        -pan_rad_per_frame,
        roll_rad_per_frame,
    ]
    return from_twist(start_world_T_camera, twist, n_frames=n_frames, kind="compose")


def concatenate(*trajectories: CameraTrajectory) -> CameraTrajectory:
    """Join trajectories end to start into one of kind ``"sequence"``.

    Each must start where the previous one ended (poses equal to 1e-9); the shared pose is kept
    once, so the result has ``sum(n_frames) - (len(trajectories) - 1)`` poses and its twists are
    those of the parts, in order.
    """
    if len(trajectories) < 1:
        raise ValueError("concatenate needs at least one trajectory, got none")
    for index, trajectory in enumerate(trajectories):
        if not isinstance(trajectory, CameraTrajectory):
            raise ValueError(
                f"argument {index} must be a CameraTrajectory, got {type(trajectory).__name__}"
            )
    parts = [trajectories[0].world_T_camera]
    for index in range(1, len(trajectories)):
        end = trajectories[index - 1].world_T_camera[-1]
        start = trajectories[index].world_T_camera[0]
        gap = float(np.abs(end - start).max())
        if gap > 1e-9:
            raise ValueError(
                f"trajectory {index} must start where trajectory {index - 1} ends; their poses "
                f"differ by {gap:.3e} (largest matrix entry)"
            )
        parts.append(trajectories[index].world_T_camera[1:])
    return CameraTrajectory(world_T_camera=np.concatenate(parts), kind="sequence")
