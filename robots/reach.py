"""Reach study (docs/rig.md): how far the camera can go from a start pose, per heading.

``python -m robots.reach [--arm ur5|ur10] [--start X Y Z] [--headings DEG ...]`` prints, for each
heading, the forward travel before inverse kinematics first fails, the smallest singular value of
the camera Jacobian on the way and the deepest joint origin along the optical axis, as JSON.
Pinocchio only: no simulator.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pinocchio as pin

from control import trajectories
from control.ik import IKError, initial_configuration, solve_trajectory
from robots.arm import ARM_NAMES, DEFAULT_ARM, PinocchioArm, load_pinocchio


def reach_along_heading(
    arm: PinocchioArm,
    world_T_start: np.ndarray,
    heading_deg: float,
    *,
    step_m: float = 0.005,
    max_travel_m: float = 1.5,
) -> dict[str, float]:
    """Turn in place by ``heading_deg`` (positive left, 1 deg/frame), then go straight ahead.

    Returns the forward travel in m reached before the first IK failure (or ``max_travel_m``),
    the smallest singular value of the camera Jacobian on the way, and the largest depth (m along
    the optical axis, negative = behind the camera) of any joint origin: all from Pinocchio.
    """
    model = arm.model
    data = model.createData()
    q = initial_configuration(arm, world_T_start)
    poses = [np.asarray(world_T_start, dtype=float)[None]]
    if heading_deg:
        turn = trajectories.compose(
            world_T_start,
            n_frames=round(abs(heading_deg)) + 1,
            pan_rad_per_frame=float(np.radians(np.sign(heading_deg))),
        )
        poses.append(turn.world_T_camera[1:])
    turned = poses[-1][-1]
    ahead = trajectories.forward(
        turned, n_frames=round(max_travel_m / step_m) + 1, speed_m_per_frame=step_m
    )
    poses.append(ahead.world_T_camera[1:])
    sequence = np.concatenate(poses)
    n_turn = sequence.shape[0] - ahead.n_frames + 1
    try:
        solution = solve_trajectory(model, arm.camera_frame_id, sequence, q)
        solved = solution.q
    except IKError as error:
        failed = error.frame_index
        solution = solve_trajectory(model, arm.camera_frame_id, sequence[:failed], q)
        solved = solution.q
    travel = max(0.0, (solved.shape[0] - n_turn) * step_m)
    smallest_singular, deepest_joint = np.inf, -np.inf
    for q_k, pose in zip(solved, sequence, strict=False):
        pin.computeJointJacobians(model, data, q_k)
        pin.framesForwardKinematics(model, data, q_k)
        jacobian = pin.getFrameJacobian(model, data, arm.camera_frame_id, pin.ReferenceFrame.LOCAL)
        smallest_singular = min(smallest_singular, np.linalg.svd(jacobian, compute_uv=False)[-1])
        joints = np.array([data.oMi[j].translation for j in range(1, model.njoints)])
        deepest_joint = max(deepest_joint, float(((joints - pose[:3, 3]) @ pose[:3, 2]).max()))
    return {
        "heading_deg": float(heading_deg),
        "forward_travel_m": float(min(travel, max_travel_m)),
        "min_singular_value": float(smallest_singular),
        "max_joint_depth_along_axis_m": deepest_joint,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m robots.reach``: print the reach study of docs/rig.md as JSON."""
    parser = argparse.ArgumentParser(
        prog="python -m robots.reach",
        description="Reach study: forward travel of the camera from a start pose, per heading.",
    )
    parser.add_argument("--arm", choices=ARM_NAMES, default=DEFAULT_ARM, help="which UR arm")
    parser.add_argument(
        "--start",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="camera start position in world metres (default: default_start_pose())",
    )
    parser.add_argument(
        "--headings",
        type=float,
        nargs="+",
        default=[-30.0, -15.0, 0.0, 15.0, 30.0],
        help="heading changes to test, degrees (positive left)",
    )
    args = parser.parse_args(argv)
    start = trajectories.default_start_pose()
    if args.start is not None:
        start[:3, 3] = args.start
    arm = load_pinocchio(args.arm)
    rows = [reach_along_heading(arm, start, heading) for heading in args.headings]
    print(json.dumps({"arm": args.arm, "start_m": start[:3, 3].tolist(), "reach": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
