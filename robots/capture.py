"""Capture a camera trajectory with the arm: `python -m robots.capture --motion forward`.

The arm (UR10, camera on the flange) follows the trajectory by inverse kinematics; PyBullet renders
what the camera sees in the paper's Fig. 2 scene (a piece of bark before a distant wall). Writes,
into --out: one PNG per frame (frame_000.png, RGB), capture.npz with every array of
robots.capture.Capture, and capture.json with the metrics and the effective settings. Output is
written to a temporary folder that replaces --out only when complete.

Order of work, so no rendering is wasted on a trajectory the arm cannot follow: (1) IK for every
frame, checked (an unreachable frame raises control.ik.IKError naming it); (2) per frame, PyBullet's
arm set to the IK angles, its camera pose checked against Pinocchio's forward kinematics, contacts
and clearance to the obstacles; (3) rendering. Frames are rendered at the requested (target)
camera poses, which are the poses stored and the ones the twists come from; the arm's camera is
within the reported IK error (< 0.1 mm, < 0.01 deg) and FK disagreement (< 1e-6 m) of them.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p

from control.ik import IKError, IKSettings, initial_configuration, solve_trajectory
from control.trajectories import MOTIONS, CameraTrajectory, default_start_pose, single_motion
from divergence.ground_truth import camera_twists
from robots._closing import ClosedOnExit
from robots.arm import (
    DEFAULT_ARM,
    CameraMount,
    PyBulletArm,
    camera_pose_pinocchio,
    camera_pose_pybullet,
    load_pinocchio,
    load_pybullet,
    set_arm_visible,
    set_configuration,
)
from robots.camera import Intrinsics
from robots.contacts import ContactSettings, check_contacts
from robots.render import Renderer, connect
from robots.scene import Scene, build_scene, fig2_scene
from robots.textures import TEXTURE_FAMILIES
from robots.worker import Worker, WorkerKey

DEFAULT_FRAMES = 24
DEFAULT_SPEED_M_PER_FRAME = 0.005  # [m/frame] forward and parallel
DEFAULT_SPEED_DEG_PER_FRAME = 0.2  # [deg/frame] pan, tilt and roll
# [m] margin on the arm's collision boxes for the test that lets the renderer skip its
# segmentation pass: the visual meshes need not lie inside the collision boxes (not measured;
# a safety margin, a frame within it is rendered with the pass, exactly as before)
VISUAL_MARGIN_M = 0.05


class RigError(RuntimeError):
    """The two simulators disagree about where the camera is (a broken invariant, not bad input)."""


@dataclass(frozen=True)
class RigSettings:
    """The rig's tunables; the defaults are the project's setting (docs/rig.md)."""

    arm_name: str = DEFAULT_ARM  # example-robot-data UR arm, "ur5" or "ur10"
    mount: CameraMount = field(default_factory=CameraMount)  # camera on the flange
    supersample: int = 2  # [-] render this many times finer and area-average (docs/rendering.md)
    backend: str = "auto"  # renderer: "auto" (EGL if it starts, else Tiny), "tiny", "egl"
    ik: IKSettings = field(default_factory=IKSettings)  # inverse kinematics tolerances
    contacts: ContactSettings = field(default_factory=ContactSettings)  # contact margin
    fk_tolerance_m: float = 1e-6  # [m] PyBullet vs Pinocchio camera position must agree this well

    def __post_init__(self) -> None:
        if not np.isfinite(self.fk_tolerance_m) or self.fk_tolerance_m <= 0:
            raise ValueError(f"fk_tolerance_m must be positive, got {self.fk_tolerance_m!r}")


@dataclass(frozen=True)
class Capture:
    """A captured sequence of N frames (H x W) and everything known about it.

    Camera frame OpenCV (x right, y down, z forward); twists per frame in camera frame k
    (docs/design.md §2), the layout ``divergence`` expects.
    """

    grey: np.ndarray | None  # (N, H, W) float32, grey levels 0..255 (None: not rendered)
    rgb: np.ndarray | None  # (N, H, W, 3) uint8
    depth_m: np.ndarray | None  # (N, H, W) float32 [m] along the optical axis
    segmentation: np.ndarray | None  # (N, H, W) int32: 0 wall, i + 1 obstacle i, -1 else
    world_T_camera: np.ndarray  # (N, 4, 4) [m] rendered camera poses (the trajectory's)
    twists: np.ndarray  # (N - 1, 6) [m/frame, rad/frame] log6(T_k^-1 T_k+1) in camera frame k
    q: np.ndarray  # (N, nq) [rad] the arm's joint angles
    ik_position_error_m: np.ndarray  # (N,) [m] camera position reached by IK vs target
    ik_orientation_error_deg: np.ndarray  # (N,) [deg] camera orientation reached vs target
    fk_disagreement_m: np.ndarray  # (N,) [m] PyBullet vs Pinocchio camera position
    contacts: np.ndarray  # (N,) int: (robot link, obstacle) pairs in contact
    min_clearance_m: np.ndarray  # (N,) [m] smallest robot-obstacle distance (inf: none near)
    robot_pixels: np.ndarray  # (N,) int: pixels that are neither wall nor obstacle (must be 0)
    robot_links_in_view: np.ndarray  # (N,) int: arm links whose bounding box meets the frustum
    intrinsics: Intrinsics
    render_ms_per_frame: float | None  # [ms] rendering only (None: not rendered)
    ik_ms_per_frame: float  # [ms] inverse kinematics only
    capture_ms_per_frame: float  # [ms] everything (IK, checks, rendering)
    settings: dict  # the effective settings (JSON-serialisable)

    @property
    def n_frames(self) -> int:
        """Number of frames N."""
        return int(self.world_T_camera.shape[0])


def count_robot_pixels(segmentation: np.ndarray) -> np.ndarray:
    """(N,) int: pixels of (N, H, W) segmentations that are neither the wall nor an obstacle.

    The renderer labels the robot and empty space alike (-1); the background wall fills the view
    of every trajectory (robots.scene), so in a captured frame a -1 pixel is the robot in its own
    camera's view, or a hole in the scene: either must not happen. A sliver of robot thinner than
    half an output pixel can lose the renderer's per-pixel majority vote and go uncounted.
    """
    labels = np.asarray(segmentation)
    if labels.ndim == 2:
        labels = labels[None]
    return (labels == -1).sum(axis=(1, 2)).astype(np.int64)


def links_in_view(
    arm: PyBulletArm,
    world_T_camera: np.ndarray,
    intrinsics: Intrinsics,
    *,
    margin_m: float = 0.0,
) -> tuple[int, ...]:
    """PyBullet link indices of the arm whose bounding box may be inside the camera's view.

    Conservative (a frustum-culling test): a link is cleared only if all 8 corners of its
    world-aligned collision bounding box (``getAABB``) lie beyond one plane of the view frustum
    (the near plane, or one of the four image-border planes through the optical centre, at the
    outer edges of the border pixels). So an empty result proves the arm is out of view, whatever
    the renderer's segmentation rule; a non-empty one means "look at the pixels". The camera
    housing has no visual shape and is not checked. ``margin_m`` grows every box on all sides,
    for a test that must also cover the visual meshes, which need not lie inside the collision
    boxes.
    """
    camera_T_world = np.linalg.inv(np.asarray(world_T_camera, dtype=float))
    x_min = (-0.5 - intrinsics.cx) / intrinsics.fx
    x_max = (intrinsics.width - 0.5 - intrinsics.cx) / intrinsics.fx
    y_min = (-0.5 - intrinsics.cy) / intrinsics.fy
    y_max = (intrinsics.height - 0.5 - intrinsics.cy) / intrinsics.fy
    signs = np.array(list(itertools.product((0, 1), repeat=3)))
    seen = []
    for link in arm.link_indices:
        low, high = (
            np.array(corner)
            for corner in p.getAABB(arm.body_id, link, physicsClientId=arm.client_id)
        )
        corners = np.where(signs == 0, low - margin_m, high + margin_m)
        x, y, z = (corners @ camera_T_world[:3, :3].T + camera_T_world[:3, 3]).T
        outside = (
            np.all(z < intrinsics.near_m)
            or np.all(x < x_min * z)
            or np.all(x > x_max * z)
            or np.all(y < y_min * z)
            or np.all(y > y_max * z)
        )
        if not outside:
            seen.append(int(link))
    return tuple(seen)


def _check_trajectory(trajectory: object) -> CameraTrajectory:
    if not isinstance(trajectory, CameraTrajectory):
        raise ValueError(
            f"trajectory must be a control.trajectories.CameraTrajectory, got "
            f"{type(trajectory).__name__}"
        )
    return trajectory


class Rig(ClosedOnExit):
    """One PyBullet client with the scene built once and the arm, for capture after capture.

    Use as a context manager. The arm's configuration is carried from one :meth:`capture` to the
    next, so a closed loop (the gap run) warm-starts IK from where the last capture ended. Before
    the first capture the arm is put at the trajectory's start by IK from ``q_start`` (default: the
    arm's seed, elbow up, wrist behind the camera).

    Parameters
    ----------
    scene : robots.scene.Scene
        What the camera looks at; built when the rig is entered.
    intrinsics : robots.camera.Intrinsics, optional
        The camera; default ``Intrinsics.default()`` (the paper's 320 x 210, 30 deg).
    settings : RigSettings, optional
        The arm, camera mount, renderer and tolerances; default ``RigSettings()``.
    q_start : array_like, shape (nq,), optional
        [rad] the IK seed of the first capture's first pose (default: the arm's seed).
    worker : robots.worker.Worker, optional
        A warm worker whose client, arm and scene the rig uses instead of its own (it must have
        been made for the same arm, mount and backend).

    Raises
    ------
    ValueError
        For a scene, intrinsics or worker of the wrong type, or a worker made for another arm.

    Examples
    --------
    Three frames straight ahead in the Fig. 2 scene: the obstacle 0.35 m ahead fills the centre.

    >>> from control import trajectories
    >>> from robots.scene import fig2_scene
    >>> start = trajectories.default_start_pose()
    >>> with Rig(fig2_scene(camera_start_world_T_camera=start)) as rig:
    ...     cap = rig.capture(trajectories.forward(start, n_frames=3, speed_m_per_frame=0.003))
    >>> cap.grey.shape, round(float(cap.depth_m[0, 105, 160]), 6), int(cap.contacts.sum())
    ((3, 210, 320), 0.35, 0)
    """

    def __init__(
        self,
        scene: Scene,
        *,
        intrinsics: Intrinsics | None = None,
        settings: RigSettings | None = None,
        q_start: np.ndarray | None = None,
        worker: Worker | None = None,
    ) -> None:
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a robots.scene.Scene, got {type(scene).__name__}")
        intrinsics = Intrinsics.default() if intrinsics is None else intrinsics
        if not isinstance(intrinsics, Intrinsics):
            raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
        self.scene = scene
        self.intrinsics = intrinsics
        self.settings = RigSettings() if settings is None else settings
        if worker is not None:
            if not isinstance(worker, Worker):
                raise ValueError(
                    f"worker must be a robots.worker.Worker, got {type(worker).__name__}"
                )
            wanted = WorkerKey(
                arm_name=self.settings.arm_name,
                mount=self.settings.mount,
                backend=self.settings.backend,
            )
            if worker.key != wanted:
                raise ValueError(f"the worker was made for {worker.key}, this rig needs {wanted}")
        self.worker = worker
        self.pin_arm = (
            worker.pin_arm
            if worker is not None
            else load_pinocchio(self.settings.arm_name, mount=self.settings.mount)
        )
        self._pin_data = self.pin_arm.model.createData()
        self._q_seed = None if q_start is None else np.array(q_start, dtype=float)
        self.q: np.ndarray | None = None  # (nq,) [rad] where the arm is; None before a capture
        # (4, 4) [m] the camera pose of the last captured frame; None before a capture
        self.world_T_camera: np.ndarray | None = None
        self.client_id: int | None = None
        self._stack: contextlib.ExitStack | None = None
        # Seconds per stage of set-up and capture, summed (python -m robots.capture --profile).
        self.stage_seconds: collections.Counter[str] = collections.Counter()

    def __enter__(self) -> Rig:
        stack = contextlib.ExitStack()
        clock = time.perf_counter
        stages = self.stage_seconds
        try:
            if self.worker is not None:
                t0 = clock()
                self.client_id = self.worker.client_id
                self.scene_bodies, self.bullet_arm = self.worker.load(self.scene)
                stages["set-up: scene swap in the warm worker"] += clock() - t0
            else:
                t0 = clock()
                asset_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rig-")))
                # The renderer is chosen when the client opens: EGL must be loaded before any body.
                self.client_id = stack.enter_context(connect(renderer=self.settings.backend))
                t1 = clock()
                self.scene_bodies = build_scene(self.client_id, self.scene, asset_dir=asset_dir)
                t2 = clock()
                self.bullet_arm = load_pybullet(
                    self.client_id,
                    asset_dir,
                    self.settings.arm_name,
                    mount=self.settings.mount,
                    visible=False,  # each capture shows it if the arm may be in view
                )
                stages["set-up: connect (EGL plugin)"] += t1 - t0
                stages["set-up: scene (textures, meshes, upload)"] += t2 - t1
                stages["set-up: arm (URDF, meshes)"] += clock() - t2
            self.renderer = Renderer(
                self.client_id,
                self.intrinsics,
                self.scene_bodies,
                supersample=self.settings.supersample,
            )
        except BaseException:
            stack.close()
            self.client_id = None
            raise
        self._stack = stack
        return self

    def close(self) -> None:
        """Disconnect the PyBullet client and remove the assets (idempotent)."""
        if self._stack is not None:
            self._stack.close()
            self._stack = None
        self.client_id = None

    def check_reachable(self, trajectory: CameraTrajectory) -> None:
        """Solve IK for ``trajectory`` from the rig's current state; raise ``IKError`` if it fails.

        Needs no PyBullet client (Pinocchio only), so it can run before the scene is built.
        """
        trajectory = _check_trajectory(trajectory)
        q_warm = self.q
        if q_warm is None:
            q_warm = initial_configuration(
                self.pin_arm, trajectory.world_T_camera[0], q_seed=self._q_seed
            )
        solve_trajectory(
            self.pin_arm.model,
            self.pin_arm.camera_frame_id,
            trajectory.world_T_camera,
            q_warm,
            settings=self.settings.ik,
        )

    def capture(
        self,
        trajectory: CameraTrajectory,
        *,
        progress: bool = False,
        render: bool | str = True,
    ) -> Capture:
        """Follow ``trajectory`` with the arm and render every pose; see the module docstring.

        Parameters
        ----------
        trajectory : control.trajectories.CameraTrajectory
            The camera poses, (N, 4, 4) [m]; the arm follows them by inverse kinematics from
            where it is (or, for the first capture, from the seed).
        progress : bool
            Show a progress bar of the frames.
        render : {True, False, "depth"}
            True: every image. False skips step 3: the capture then has the arm's motion,
            contacts and clearance (bit-identical to a rendered one's) and no images (``grey``,
            ``rgb``, ``depth_m``, ``segmentation`` are None, ``robot_pixels`` zero) - for runs
            that never look. "depth": depth and labels (bit-identical to a rendered capture's),
            no ``grey`` or ``rgb``; a frame in which the arm may be in view is rendered in full
            for them, the others are only ray cast (``Renderer.depth``) - for the analytic
            ground truth alone.

        Returns
        -------
        Capture
            The frames, depth, labels, poses, twists, joint angles, IK and contact checks.

        Raises
        ------
        control.ik.IKError
            If a pose cannot be reached (its ``frame_index`` says which); nothing is rendered.
        RigError
            If PyBullet and Pinocchio disagree on the camera position (a broken invariant).
        ValueError
            For a trajectory that is not a ``CameraTrajectory`` or a bad ``render``.
        RuntimeError
            Outside a ``with`` block.

        Examples
        --------
        See :class:`Rig`.
        """
        if render not in (True, False, "depth"):
            raise ValueError(f'render must be True, False or "depth", got {render!r}')
        trajectory = _check_trajectory(trajectory)
        if self.client_id is None:
            raise RuntimeError("use the Rig as a context manager: `with Rig(scene) as rig:`")
        started = time.perf_counter()
        poses = trajectory.world_T_camera
        n_frames = trajectory.n_frames

        # 1. Inverse kinematics for every frame, before anything else.
        ik_started = time.perf_counter()
        q_warm = self.q
        if q_warm is None:
            q_warm = initial_configuration(self.pin_arm, poses[0], q_seed=self._q_seed)
        solution = solve_trajectory(
            self.pin_arm.model,
            self.pin_arm.camera_frame_id,
            poses,
            q_warm,
            settings=self.settings.ik,
        )
        ik_seconds = time.perf_counter() - ik_started

        # 2. PyBullet's arm at the IK angles: camera pose agreement, contacts, clearance.
        fk_disagreement = np.empty(n_frames)
        links_seen = np.empty(n_frames, dtype=np.int64)
        arm_may_show = np.empty(n_frames, dtype=bool)
        contacts = np.empty(n_frames, dtype=np.int64)
        clearance = np.empty(n_frames)
        clock = time.perf_counter
        stages = self.stage_seconds
        stages["inverse kinematics"] += ik_seconds
        for k in range(n_frames):
            t0 = clock()
            set_configuration(self.bullet_arm, solution.q[k])
            bullet = camera_pose_pybullet(self.bullet_arm)
            pinocchio = camera_pose_pinocchio(self.pin_arm, self._pin_data, solution.q[k])
            fk_disagreement[k] = float(np.linalg.norm(bullet[:3, 3] - pinocchio[:3, 3]))
            if fk_disagreement[k] > self.settings.fk_tolerance_m:
                raise RigError(
                    f"frame {k} of {n_frames}: PyBullet and Pinocchio disagree on the camera "
                    f"position by {fk_disagreement[k]:.3e} m > {self.settings.fk_tolerance_m} m"
                )
            t1 = clock()
            report = check_contacts(
                self.bullet_arm,
                self.scene_bodies.obstacle_body_ids,
                settings=self.settings.contacts,
            )
            contacts[k] = report.count
            t2 = clock()
            links_seen[k] = len(links_in_view(self.bullet_arm, poses[k], self.intrinsics))
            # Whether the renderer must look for the arm in its segmentation buffer.
            arm_may_show[k] = bool(
                links_seen[k]
                or links_in_view(
                    self.bullet_arm, poses[k], self.intrinsics, margin_m=VISUAL_MARGIN_M
                )
            )
            clearance[k] = report.min_clearance_m
            stages["checks: joints set, FK agreement"] += t1 - t0
            stages["checks: contacts and clearance"] += t2 - t1
            stages["checks: arm-in-view frustum test"] += clock() - t2

        # 3. Rendering.
        shape = (n_frames, self.intrinsics.height, self.intrinsics.width)
        images = render is True  # grey and rgb kept; "depth" keeps depth and labels only
        grey = np.empty(shape, dtype=np.float32) if images else None
        rgb = np.empty((*shape, 3), dtype=np.uint8) if images else None
        depth = np.empty(shape, dtype=np.float32) if render else None
        segmentation = np.empty(shape, dtype=np.int32) if render else None
        render_seconds = 0.0
        frames = range(n_frames if render else 0)
        if render:
            # The arm's visual meshes cost the renderer about half of a frame's time, in view or
            # not (robots.arm): draw them only for a capture in which the arm may be seen.
            set_arm_visible(self.bullet_arm, bool(arm_may_show.any()))
        if progress and render:
            from tqdm import tqdm

            frames = tqdm(frames, desc=f"rendering {trajectory.kind}", unit="frame")
        for k in frames:
            t0 = clock()
            set_configuration(self.bullet_arm, solution.q[k])
            stages["checks: joints set, FK agreement"] += clock() - t0
            render_started = time.perf_counter()
            if render == "depth" and not arm_may_show[k]:
                depth[k], segmentation[k] = self.renderer.depth(poses[k])
            else:
                frame = self.renderer.render(poses[k], others_in_view=bool(arm_may_show[k]))
                depth[k], segmentation[k] = frame.depth_m, frame.segmentation
                if images:
                    grey[k], rgb[k] = frame.grey, frame.rgb
            render_seconds += time.perf_counter() - render_started
        if render:
            robot_pixels = count_robot_pixels(segmentation)
        else:
            robot_pixels = np.zeros(n_frames, dtype=np.int64)

        self.q = solution.q[-1].copy()
        self.world_T_camera = np.array(poses[-1])
        total_seconds = time.perf_counter() - started
        return Capture(
            grey=grey,
            rgb=rgb,
            depth_m=depth,
            segmentation=segmentation,
            world_T_camera=np.array(poses),
            twists=camera_twists(poses),
            q=solution.q,
            ik_position_error_m=solution.position_error_m,
            ik_orientation_error_deg=solution.orientation_error_deg,
            fk_disagreement_m=fk_disagreement,
            contacts=contacts,
            min_clearance_m=clearance,
            robot_pixels=robot_pixels,
            robot_links_in_view=links_seen,
            intrinsics=self.intrinsics,
            render_ms_per_frame=1e3 * render_seconds / n_frames if render else None,
            ik_ms_per_frame=1e3 * ik_seconds / n_frames,
            capture_ms_per_frame=1e3 * total_seconds / n_frames,
            settings=self._settings_dict(trajectory),
        )

    def _settings_dict(self, trajectory: CameraTrajectory) -> dict:
        return {
            "trajectory_kind": trajectory.kind,
            "arm": self.settings.arm_name,
            "camera_mount": asdict(self.settings.mount),
            "supersample": self.settings.supersample,
            "backend": self.renderer.backend,
            "intrinsics": asdict(self.intrinsics),
            "ik": asdict(self.settings.ik),
            "contacts": asdict(self.settings.contacts),
            "fk_tolerance_m": self.settings.fk_tolerance_m,
            "start_world_T_camera": np.asarray(trajectory.world_T_camera[0]).tolist(),
        }


def capture(
    scene: Scene,
    trajectory: CameraTrajectory,
    *,
    intrinsics: Intrinsics | None = None,
    q_start: np.ndarray | None = None,
    settings: RigSettings | None = None,
    progress: bool = False,
    worker: Worker | None = None,
) -> Capture:
    """Capture one trajectory in a fresh :class:`Rig` (its own PyBullet client, always closed).

    ``intrinsics`` default: ``Intrinsics.default()`` (the paper's 320 x 210, 30 deg camera).
    ``q_start`` (nq,) rad: IK seed for the first pose (default: the arm's elbow-up seed).
    ``worker``: a :class:`robots.worker.Worker` whose client the rig uses instead of its own.
    """
    trajectory = _check_trajectory(trajectory)
    rig = Rig(scene, intrinsics=intrinsics, settings=settings, q_start=q_start, worker=worker)
    rig.check_reachable(trajectory)  # IK is cheap: refuse before textures and scene are built
    with rig:
        return rig.capture(trajectory, progress=progress)


# --------------------------------------------------------------------------------------------
# Command line


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m robots.capture",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--motion", required=True, choices=MOTIONS, help="camera motion")
    parser.add_argument(
        "--frames", type=int, default=DEFAULT_FRAMES, help="number of frames (>= 2) [frames]"
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=None,
        help=(
            f"speed per frame: m/frame for forward and parallel (default "
            f"{DEFAULT_SPEED_M_PER_FRAME}), deg/frame for pan, tilt and roll (default "
            f"{DEFAULT_SPEED_DEG_PER_FRAME})"
        ),
    )
    parser.add_argument("--seed", type=int, default=0, help="texture seed (integer >= 0)")
    parser.add_argument(
        "--texture", choices=TEXTURE_FAMILIES, default="bark", help="obstacle texture family"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default results/captures/<motion>); replaced when complete",
    )
    parser.add_argument(
        "--backend",
        choices=("auto", "tiny", "egl"),
        default="auto",
        help="renderer (auto: EGL if it starts, else TinyRenderer)",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also print where the capture's time went (ms per frame per stage)",
    )
    parser.add_argument(
        "--verbose",
        action="store_true",
        help="show what PyBullet and its EGL plugin print (kept in a log file otherwise)",
    )
    return parser


def profile_table(stage_seconds: dict[str, float], n_frames: int, total_s: float) -> str:
    """Text table of seconds per stage: total, ms per frame and share of ``total_s``."""
    width = max(len(name) for name in [*stage_seconds, "other (Python glue, bookkeeping)"])
    lines = [f"{'stage':{width}s}  {'s':>7s}  {'ms/frame':>9s}  {'share':>6s}"]
    other = total_s - sum(stage_seconds.values())
    for name, seconds in [*stage_seconds.items(), ("other (Python glue, bookkeeping)", other)]:
        lines.append(
            f"{name:{width}s}  {seconds:7.3f}  {1e3 * seconds / n_frames:9.2f}  "
            f"{100 * seconds / total_s:5.1f}%"
        )
    lines.append(f"{'total':{width}s}  {total_s:7.3f}  {1e3 * total_s / n_frames:9.2f}  100.0%")
    return "\n".join(lines)


def _json_value(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def write_capture(result: Capture, out: Path, *, extra_settings: dict | None = None) -> dict:
    """Write PNG frames, capture.npz and capture.json into ``out`` (replaced atomically).

    Returns the metrics written to capture.json.
    """
    import cv2

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    settings = dict(result.settings)
    settings.update(extra_settings or {})
    metrics = {
        "frames": result.n_frames,
        "ik_max_position_error_m": float(result.ik_position_error_m.max()),
        "ik_max_orientation_error_deg": float(result.ik_orientation_error_deg.max()),
        "fk_max_disagreement_m": float(result.fk_disagreement_m.max()),
        "render_ms_per_frame": result.render_ms_per_frame,
        "ik_ms_per_frame": result.ik_ms_per_frame,
        "capture_ms_per_frame": result.capture_ms_per_frame,
        "contacts": int(result.contacts.sum()),
        "min_clearance_m": _json_value(float(result.min_clearance_m.min())),
        "robot_pixels": int(result.robot_pixels.sum()),
        "robot_links_in_view": int(result.robot_links_in_view.sum()),
        "settings": settings,
    }
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        for k in range(result.n_frames):
            path = staging / f"frame_{k:03d}.png"
            if not cv2.imwrite(str(path), cv2.cvtColor(result.rgb[k], cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {path}")
        np.savez_compressed(
            staging / "capture.npz",
            grey=result.grey,
            rgb=result.rgb,
            depth_m=result.depth_m,
            segmentation=result.segmentation,
            world_T_camera=result.world_T_camera,
            twists=result.twists,
            q=result.q,
            ik_position_error_m=result.ik_position_error_m,
            ik_orientation_error_deg=result.ik_orientation_error_deg,
            fk_disagreement_m=result.fk_disagreement_m,
            contacts=result.contacts,
            min_clearance_m=result.min_clearance_m,
            robot_pixels=result.robot_pixels,
            robot_links_in_view=result.robot_links_in_view,
            K=result.intrinsics.K,
        )
        (staging / "capture.json").write_text(json.dumps(metrics, indent=1) + "\n")
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(staging, out)
            shutil.rmtree(old)
        else:
            os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return metrics


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit code (0 on success)."""
    parser = _parser()
    args = parser.parse_args(argv)
    rotation = args.motion in ("pan", "tilt", "roll")
    speed = args.speed
    if speed is None:
        speed = DEFAULT_SPEED_DEG_PER_FRAME if rotation else DEFAULT_SPEED_M_PER_FRAME
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    out = args.out if args.out is not None else Path("results") / "captures" / args.motion
    start = default_start_pose()
    try:
        trajectory = single_motion(args.motion, start, n_frames=args.frames, speed=speed)
        scene = fig2_scene(camera_start_world_T_camera=start, texture=args.texture, seed=args.seed)
    except ValueError as error:
        parser.error(str(error))
    if args.verbose:
        from robots._output import set_verbose

        set_verbose(True)
    started = time.perf_counter()
    rig = Rig(scene, settings=RigSettings(backend=args.backend))
    try:
        rig.check_reachable(trajectory)  # IK is cheap: refuse before the scene is built
        with rig:
            result = rig.capture(trajectory, progress=sys.stderr.isatty() and not args.profile)
            stages = collections.Counter(rig.stage_seconds)
            stages.update(rig.renderer.stage_seconds)
    except IKError as error:  # e.g. --frames so many that the camera leaves the arm's reach
        parser.error(str(error))
    written = time.perf_counter()
    metrics = write_capture(
        result,
        out,
        extra_settings={
            "motion": args.motion,
            "speed": speed,
            "speed_unit": "deg/frame" if rotation else "m/frame",
            "seed": args.seed,
            "texture": args.texture,
            "scene": asdict(scene),
        },
    )
    summary = {key: value for key, value in metrics.items() if key != "settings"}
    print(json.dumps({"out": str(out), **summary}))
    if args.profile:
        stages["writing PNGs, capture.npz, capture.json"] = time.perf_counter() - written
        total = time.perf_counter() - started
        print(f"profile of {result.n_frames} frames ({args.motion}), {total:.2f} s in all:")
        print(profile_table(dict(stages), result.n_frames, total))
    return 0


if __name__ == "__main__":
    sys.exit(main())
