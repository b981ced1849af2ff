"""Inverse kinematics: the arm's joint angles that put a frame (the camera) at given poses.

Damped least squares closed-loop IK (CLIK) on Pinocchio, one waypoint after another, each
warm-started from the previous solution (docs/design.md §7: it then converges in one or two
iterations). For a target ``world_T_target`` and the frame's current pose ``world_T_frame``:

    e  = log6(world_T_frame^-1 world_T_target)        (6,) in the frame, [linear m, angular rad]
    J  = frame Jacobian in the LOCAL frame             (6, nq)
    dq = J^T (J J^T + lambda^2 I)^-1 e,  q <- integrate(q, dq)   (step capped, within limits)

until the position error is below ``position_tolerance_m`` and the rotation angle below
``orientation_tolerance_rad``. The tolerances default far below the project's acceptance limits
(0.1 mm and 0.01 deg at every frame: ``POSITION_LIMIT_M``, ``ORIENTATION_LIMIT_DEG``), so meeting
them means meeting the limits.

Never a silently wrong result: :class:`IKError` (a ``ValueError``) is raised, carrying the frame
index and the target pose as attributes and naming them in its message, when a waypoint does not
converge (unreachable, or a singularity it cannot leave), when the solution can only be had outside
a joint limit, when the solution is singular (smallest singular value of J below
``min_singular_value``), or when consecutive frames need a joint jump larger than
``max_joint_jump_rad`` (a branch flip, not a motion the arm could follow).

Configurations ``q`` are (nq,) radians in the model's joint order; poses are (4, 4) homogeneous
matrices in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from divergence.poses import check_pose_sequence as _check_pose_sequence

# The project's acceptance limits: every frame of every trajectory must be within both.
POSITION_LIMIT_M = 1e-4  # [m]
ORIENTATION_LIMIT_DEG = 0.01  # [deg]


class IKError(ValueError):
    """A pose the arm cannot reach exactly, within its joint limits, away from singularities.

    Attributes: ``frame_index`` (int, the failing frame of a trajectory; None for a single pose),
    ``n_frames`` (int or None, the trajectory's length), ``world_T_target`` ((4, 4) the pose that
    failed) and ``reason`` (str, why).
    """

    def __init__(
        self,
        message: str,
        *,
        world_T_target: np.ndarray,
        reason: str,
        frame_index: int | None = None,
        n_frames: int | None = None,
    ) -> None:
        super().__init__(message)
        self.frame_index = frame_index
        self.n_frames = n_frames
        self.world_T_target = np.array(world_T_target, dtype=np.float64)
        self.reason = reason


@dataclass(frozen=True)
class IKSettings:
    """Tunables of the damped least squares solver."""

    max_iterations: int = 100  # [-] per waypoint (warm-started waypoints need 1-3)
    damping: float = 1e-6  # [-] lambda^2 added to J J^T (small: nearly Gauss-Newton)
    max_step_rad: float = 0.2  # [rad] largest joint change in one iteration (trust region)
    position_tolerance_m: float = 1e-7  # [m] converged below this position error
    orientation_tolerance_rad: float = 1e-7  # [rad] converged below this rotation angle
    max_joint_jump_rad: float = 0.3  # [rad] largest joint change between consecutive frames
    min_singular_value: float = 1e-3  # [-] smallest singular value of J allowed at a solution

    def __post_init__(self) -> None:
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(
                f"max_iterations must be a positive integer, got {self.max_iterations!r}"
            )
        for name in (
            "damping",
            "max_step_rad",
            "position_tolerance_m",
            "orientation_tolerance_rad",
            "max_joint_jump_rad",
            "min_singular_value",
        ):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"IKSettings.{name} must be positive and finite, got {value!r}")
        if self.position_tolerance_m > POSITION_LIMIT_M:
            raise ValueError(
                f"position_tolerance_m must not exceed the {POSITION_LIMIT_M} m acceptance limit, "
                f"got {self.position_tolerance_m!r}"
            )
        if np.degrees(self.orientation_tolerance_rad) > ORIENTATION_LIMIT_DEG:
            raise ValueError(
                f"orientation_tolerance_rad must not exceed the {ORIENTATION_LIMIT_DEG} deg "
                f"acceptance limit, got {self.orientation_tolerance_rad!r} rad"
            )


@dataclass(frozen=True)
class IKSolution:
    """Joint angles along a pose sequence and the residual error at every frame."""

    q: np.ndarray  # (N, nq) [rad]
    position_error_m: np.ndarray  # (N,) [m] |p_reached - p_target|
    orientation_error_deg: np.ndarray  # (N,) [deg] angle of R_reached^T R_target
    iterations: np.ndarray  # (N,) [-] solver iterations used per frame


def format_pose(world_T_frame: np.ndarray) -> str:
    """One-line description of a pose for error messages: position and axes of the frame."""
    matrix = np.asarray(world_T_frame, dtype=float)
    with np.printoptions(precision=4, suppress=True):
        return (
            f"position {matrix[:3, 3]} m, x axis {matrix[:3, 0]}, "
            f"y axis {matrix[:3, 1]}, z axis {matrix[:3, 2]}"
        )


def check_pose_sequence(world_T_frame_seq: np.ndarray) -> np.ndarray:
    """Return a (N, 4, 4) float64 copy of a sequence of rigid transforms, or raise ValueError.

    One (4, 4) pose counts as N = 1; the check is :func:`divergence.poses.check_pose_sequence`.
    """
    return _check_pose_sequence(world_T_frame_seq, "poses")


def _check_configuration(model: pin.Model, q: np.ndarray, name: str) -> np.ndarray:
    q = np.array(q, dtype=float)
    if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be {model.nq} finite joint angles in rad, got {q!r}")
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    outside = np.flatnonzero((q < lower) | (q > upper))
    if outside.size:
        j = outside[0]
        raise ValueError(
            f"{name} breaks the limit of joint {model.names[int(j) + 1]!r}: {q[j]:.6f} rad not in "
            f"[{lower[j]:.6f}, {upper[j]:.6f}]"
        )
    return q


def pose_errors(world_T_reached: np.ndarray, world_T_target: np.ndarray) -> tuple[float, float]:
    """(position error m, orientation error deg) between two (4, 4) poses."""
    position = float(np.linalg.norm(world_T_reached[:3, 3] - world_T_target[:3, 3]))
    relative = world_T_reached[:3, :3].T @ world_T_target[:3, :3]
    angle = float(np.linalg.norm(pin.log3(relative)))
    return position, float(np.degrees(angle))


def _solve_waypoint(
    model: pin.Model,
    data: pin.Data,
    frame_id: int,
    world_T_target: pin.SE3,
    q: np.ndarray,
    settings: IKSettings,
    max_iterations: int,
) -> tuple[np.ndarray, int, bool]:
    """CLIK from ``q``; returns (q, iterations, converged). q stays inside the joint limits."""
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    damping = settings.damping * np.eye(6)
    for iteration in range(max_iterations + 1):
        pin.framesForwardKinematics(model, data, q)
        frame_T_target = data.oMf[frame_id].actInv(world_T_target)
        error = pin.log6(frame_T_target).vector
        if (
            np.linalg.norm(frame_T_target.translation) < settings.position_tolerance_m
            and np.linalg.norm(error[3:]) < settings.orientation_tolerance_rad
        ):
            return q, iteration, True
        if iteration == max_iterations:
            break
        jacobian = pin.computeFrameJacobian(model, data, q, frame_id, pin.ReferenceFrame.LOCAL)
        # The error is log6 of the remaining motion: map it through Jlog6 so the step is exact to
        # first order even far from the target.
        jacobian = pin.Jlog6(frame_T_target.inverse()) @ jacobian
        dq = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping, error)
        largest = np.abs(dq).max()
        if largest > settings.max_step_rad:
            dq *= settings.max_step_rad / largest
        q = np.clip(pin.integrate(model, q, dq), lower, upper)
    return q, max_iterations, False


def solve_pose(
    model: pin.Model,
    frame_id: int,
    world_T_target: np.ndarray,
    q_seed: np.ndarray,
    *,
    settings: IKSettings | None = None,
    max_iterations: int = 1000,
) -> np.ndarray:
    """(nq,) joint angles putting frame ``frame_id`` at ``world_T_target`` (4, 4), from ``q_seed``.

    For the initial configuration: from a good seed (for the UR arms here elbow up, wrist behind the
    camera; see ``robots.arm.seed_configuration``) solve for the trajectory's start pose. The seed
    chooses the IK branch; the joint-jump check does not apply. Raises :class:`IKError`.
    """
    settings = IKSettings() if settings is None else settings
    target = check_pose_sequence(world_T_target)
    if target.shape[0] != 1:
        raise ValueError(f"solve_pose takes one (4, 4) pose, got {target.shape[0]}")
    q_seed = _check_configuration(model, q_seed, "q_seed")
    data = model.createData()
    q, _, converged = _solve_waypoint(
        model, data, frame_id, pin.SE3(target[0]), q_seed, settings, max_iterations
    )
    _check_solution(model, data, frame_id, q, converged, target[0], settings, None, None)
    return q


def initial_configuration(
    arm, world_T_camera: np.ndarray, *, q_seed: np.ndarray | None = None
) -> np.ndarray:
    """(nq,) rad putting the arm's camera at (4, 4) ``world_T_camera``, solved from a seed.

    ``arm``: the arm's Pinocchio model with its camera frame (``robots.arm.PinocchioArm``: its
    ``model``, ``camera_frame_id`` and IK seed ``q_seed`` are used). ``q_seed`` (nq,) rad: another
    seed instead of the arm's. :func:`solve_pose` from the seed, whose branch (for the UR arms
    here: elbow up, wrist behind the camera) the solution keeps. Raises :class:`IKError` if the
    pose cannot be reached from it.
    """
    seed = np.asarray(arm.q_seed if q_seed is None else q_seed, dtype=float)
    return solve_pose(arm.model, arm.camera_frame_id, world_T_camera, seed)


def _check_solution(
    model: pin.Model,
    data: pin.Data,
    frame_id: int,
    q: np.ndarray,
    converged: bool,
    world_T_target: np.ndarray,
    settings: IKSettings,
    frame_index: int | None,
    n_frames: int | None,
) -> None:
    where = "start pose" if frame_index is None else f"frame {frame_index} of {n_frames}"
    at = dict(world_T_target=world_T_target, frame_index=frame_index, n_frames=n_frames)
    if not converged:
        lower, upper = model.lowerPositionLimit, model.upperPositionLimit
        at_limit = np.flatnonzero((q <= lower) | (q >= upper))
        pin.framesForwardKinematics(model, data, q)
        position, orientation = pose_errors(data.oMf[frame_id].homogeneous, world_T_target)
        reason = (
            f"joint {model.names[int(at_limit[0]) + 1]!r} is at its limit {q[at_limit[0]]:.4f} rad"
            if at_limit.size
            else "unreachable, or a singularity the solver cannot leave"
        )
        raise IKError(
            f"IK failed at {where}: no convergence ({reason}); residual {position:.3e} m, "
            f"{orientation:.3e} deg; target {format_pose(world_T_target)}",
            reason=f"no convergence ({reason})",
            **at,
        )
    jacobian = pin.computeFrameJacobian(model, data, q, frame_id, pin.ReferenceFrame.LOCAL)
    smallest = np.linalg.svd(jacobian, compute_uv=False)[-1]
    if smallest < settings.min_singular_value:
        raise IKError(
            f"IK failed at {where}: the solution is singular (smallest singular value of the "
            f"Jacobian {smallest:.2e} < {settings.min_singular_value:.2e}); "
            f"target {format_pose(world_T_target)}",
            reason="singular",
            **at,
        )


def solve_trajectory(
    model: pin.Model,
    camera_frame_id: int,
    world_T_camera_seq: np.ndarray,
    q_start: np.ndarray,
    *,
    settings: IKSettings | None = None,
) -> IKSolution:
    """Joint angles putting frame ``camera_frame_id`` at every pose of ``world_T_camera_seq``.

    ``world_T_camera_seq``: (N, 4, 4) poses.

    Frame 0 is solved from ``q_start`` (nq,) rad, each later frame from the previous solution.
    Every frame is checked (converged within the tolerances, joint limits, not singular, no joint
    jump between consecutive frames); the first failure raises :class:`IKError` naming the frame
    index and the pose, before any later frame is attempted.
    """
    settings = IKSettings() if settings is None else settings
    poses = check_pose_sequence(world_T_camera_seq)
    q = _check_configuration(model, q_start, "q_start")
    if not 0 <= camera_frame_id < model.nframes:
        raise ValueError(f"camera_frame_id must index a frame of the model, got {camera_frame_id}")
    data = model.createData()
    n_frames = poses.shape[0]
    q_seq = np.empty((n_frames, model.nq))
    position_error = np.empty(n_frames)
    orientation_error = np.empty(n_frames)
    iterations = np.empty(n_frames, dtype=int)
    for k in range(n_frames):
        q_next, iterations[k], converged = _solve_waypoint(
            model,
            data,
            camera_frame_id,
            pin.SE3(poses[k]),
            q,
            settings,
            settings.max_iterations,
        )
        _check_solution(
            model, data, camera_frame_id, q_next, converged, poses[k], settings, k, n_frames
        )
        if k > 0:
            jump = np.abs(q_next - q)
            j = int(np.argmax(jump))
            if jump[j] > settings.max_joint_jump_rad:
                raise IKError(
                    f"IK failed at frame {k} of {n_frames}: joint {model.names[int(j) + 1]!r} "
                    f"would jump {jump[j]:.3f} rad > {settings.max_joint_jump_rad} rad from frame "
                    f"{k - 1} (a branch flip near a singularity); target {format_pose(poses[k])}",
                    reason="joint jump",
                    world_T_target=poses[k],
                    frame_index=k,
                    n_frames=n_frames,
                )
        q = q_next
        pin.framesForwardKinematics(model, data, q)
        position_error[k], orientation_error[k] = pose_errors(
            data.oMf[camera_frame_id].homogeneous, poses[k]
        )
        q_seq[k] = q
    return IKSolution(
        q=q_seq,
        position_error_m=position_error,
        orientation_error_deg=orientation_error,
        iterations=iterations,
    )
