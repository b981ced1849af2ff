"""Figs. 7-9: closed-loop navigation through the gap between two pieces of bark.

The paper's rule (Sec. III, control.navigation): the camera moves straight ahead a short distance
while capturing frames; the detector makes a hazard map from those frames alone; the map is cut by
a 3 x 3 grid; each section's hazard index is danger + 0.1 caution; the heading turns (yaw only)
toward the centre of the section with the lowest index. Repeat until the camera is past the
obstacles' far face or the step limit is reached. The arm carries the camera by inverse kinematics
all the way; every turn is captured too (as a pan), so contacts are checked at every frame.

Success: no contact between any robot link and any obstacle at any frame, and the camera ends
beyond the obstacles' far face, inside the gap. Writes into --out: path.png (seen from above, Fig.
7), step4_scene.png and step4_hazard.png (Figs. 8 and 9), steps.png (every step's hazard map and
chosen section) and metrics.json. A layout the arm cannot reach is a clear error before the run.

Run: `python -m experiments.gap_run [--seed N] [--gap-width M] [--gap-offset M]
[--obstacle-distance M] [--texture NAME] [--noise SIGMA] [--policy {detector,dis,straight,oracle}]
[--family F] [--out DIR]`. With --family, the layout is robots.layouts' draw of that family from
--seed (the gap flags are unused) and success means past its farthest obstacle without contact,
between the slabs where the family has one gap; the oracle steers by the ground-truth hazard map.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from control import trajectories
from control.ik import IKError
from control.navigation import NavigationParams, heading_change_rad, yawed
from divergence.baseline import detect_dis
from divergence.detector import DetectorParams, detect
from divergence.ground_truth import accumulated_divergence, ground_truth_labels
from divergence.hazard import HazardLevels, hazard_image
from experiments._harness import (
    HFOV_DEG,
    add_number_flag,
    add_scene_flags,
    add_verbose_flag,
    add_video_flags,
    check_scene_values,
    detector_noise_sigma,
    write_figure,
    write_json,
    write_png,
)
from robots.camera import Intrinsics
from robots.layouts import FAMILIES, draw_layout
from robots.scene import Scene, gap_scene
from robots.worker import Worker

POLICIES = ("detector", "dis", "straight", "oracle")  # oracle: the ground-truth hazard map


class LayoutUnreachable(ValueError):
    """The arm cannot carry the camera through this layout (raised before the run starts)."""


TURN_STEP_RAD = math.radians(2.0)  # [rad/frame] how fast a turn is carried out (captured as a pan)
# The wall seen through the gap is "distant" (the paper): beyond the caution distance for the whole
# run, so what the rule steers by is the slabs, not the wall.
BACKGROUND_DISTANCE_M = 2.5  # [m] from the camera's start
PAST_MARGIN_M = 0.02  # [m] the camera counts as past the obstacles this far beyond their far face


@dataclass(frozen=True)
class GapSettings:
    """Every effective setting of a gap run (logged in metrics.json)."""

    seed: int = 0  # [-] textures and image noise
    gap_width_m: float = (
        0.12  # [m] between the two slabs' inner edges (the camera housing is 0.04 m wide)
    )
    gap_offset_m: float = 0.05  # [m] the gap's centre, to the camera's left of its start heading
    obstacle_distance_m: float = 0.40  # [m] camera start to the slabs' front faces
    texture: str = "bark"  # slab texture: family, named photograph or PNG / JPEG path
    background_texture: str | None = None  # wall texture; None: stone (brick behind stone)
    noise_sigma_grey: float = 1.0  # [grey levels] additive Gaussian image noise
    policy: str = "detector"  # what steers: the detector, the DIS baseline, or nothing (straight)
    max_steps: int = 16  # [-] the run stops after this many steps
    family: str | None = None  # a robots.layouts family drawn from seed (the gap fields unused)
    navigation: NavigationParams = field(default_factory=NavigationParams)

    def __post_init__(self) -> None:
        check_scene_values(self)
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if not (math.isfinite(self.gap_width_m) and self.gap_width_m > 0):
            raise ValueError(f"gap width must be positive, got {self.gap_width_m!r} m")
        if not math.isfinite(self.gap_offset_m):
            raise ValueError(f"gap offset must be finite, got {self.gap_offset_m!r} m")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps!r}")
        if self.family is not None and self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")


def build_scene(settings: GapSettings, start: np.ndarray) -> Scene:
    return gap_scene(
        camera_start_world_T_camera=start,
        obstacle_distance_m=settings.obstacle_distance_m,
        gap_width_m=settings.gap_width_m,
        gap_offset_m=settings.gap_offset_m,
        texture=settings.texture,
        background_texture=settings.background_texture,
        seed=settings.seed,
        background_distance_m=BACKGROUND_DISTANCE_M,
    )


def layout(scene: Scene) -> dict:
    """Front and far face x, and the gap's inner edges in world y (start heading along +x)."""
    left, right = scene.obstacles
    thickness = left.size_m[2]
    return {
        "front_x_m": left.center_m[0] - thickness / 2,
        "far_x_m": left.center_m[0] + thickness / 2,
        "gap_left_y_m": left.center_m[1] - left.size_m[0] / 2,
        "gap_right_y_m": right.center_m[1] + right.size_m[0] / 2,
    }


def check_reachable(scene: Scene, start: np.ndarray, route_m: tuple | None = None) -> None:
    """:class:`LayoutUnreachable` before the run if the arm cannot carry the camera through the gap.

    The arm must follow the straight line from the start to the gap's centre beyond the far face,
    and turn there 30 degrees either way (the widest heading the rule allows per step); with
    ``route_m`` ((x, y) world points of a drawn layout's passable route) it follows that instead.
    """
    from control.ik import initial_configuration, solve_trajectory
    from robots.arm import load_pinocchio

    arm = load_pinocchio()
    if route_m is not None:
        poses = [start.copy() for _ in route_m]
        for pose, (x, y) in zip(poses, route_m, strict=True):
            pose[:2, 3] = (x, y)
    else:
        geo = layout(scene)
        goal = np.array(
            [
                geo["far_x_m"] + PAST_MARGIN_M + 0.03,
                (geo["gap_left_y_m"] + geo["gap_right_y_m"]) / 2,
                start[2, 3],
            ]
        )
        poses = []
        for s in np.linspace(0.0, 1.0, 12):
            pose = start.copy()
            pose[:3, 3] = start[:3, 3] + s * (goal - start[:3, 3])
            poses.append(pose)
    at_goal = poses[-1]
    sweep = np.r_[np.linspace(0.0, 30.0, 7)[1:], np.linspace(30.0, -30.0, 13)[1:]]
    poses.extend(yawed(at_goal, math.radians(a)) for a in sweep)
    try:
        q0 = initial_configuration(arm, poses[0])
        solve_trajectory(arm.model, arm.camera_frame_id, np.array(poses), q0)
    except IKError as error:
        raise LayoutUnreachable(
            f"the arm cannot carry the camera through this gap layout: {error}"
        ) from error


def contacts_at_first_contact(rig, cap) -> list[str]:
    """The pairs in contact, "robot link:obstacle name", at the first contact frame of ``cap``."""
    from robots.arm import set_configuration
    from robots.contacts import check_contacts

    k = int(np.flatnonzero(cap.contacts)[0])
    set_configuration(rig.bullet_arm, cap.q[k])
    report = check_contacts(
        rig.bullet_arm, rig.scene_bodies.obstacle_body_ids, settings=rig.settings.contacts
    )
    ids, obstacles = rig.scene_bodies.obstacle_body_ids, rig.scene.obstacles
    names = {body: o.name for body, o in zip(ids, obstacles, strict=True)}
    return sorted({f"{link}:{names[body]}" for link, body in report.pairs})


@dataclass(frozen=True)
class GapStep:
    """One forward step of a gap run: where it ended and what was decided there."""

    step: int  # [-] 0, 1, ...
    position_m: list[float]  # [m] the camera's world position at the end of the step
    heading_deg: float  # [deg] heading at the end of the step, before its turn (positive left)
    turn_deg: float | None = None  # [deg] the decided turn; None: no decision (run ended here)
    section: list[int] | None = None  # (row, column) of the 3 x 3 grid steered towards
    hazard_indices: list[list[float]] | None = None  # (3, 3) danger + 0.1 caution per section
    labels: np.ndarray | None = None  # (H, W) the hazard map decided on (None: straight policy)
    view: np.ndarray | None = None  # (H, W, 3) uint8 the step's last camera view (None: not drawn)

    def metrics(self) -> dict:
        """The step as metrics.json records it (no images)."""
        record = {"step": self.step, "position_m": self.position_m, "heading_deg": self.heading_deg}
        if self.turn_deg is not None:
            record.update(
                {
                    "turn_deg": self.turn_deg,
                    "section": self.section,
                    "hazard_indices": self.hazard_indices,
                }
            )
        return record


@dataclass(frozen=True)
class GapResult:
    """What a gap run found (:func:`run`); :func:`write_outputs` writes it."""

    success: bool  # no contact, the workspace kept, past the obstacles and inside the gap
    collided: bool  # a robot link touched an obstacle at some frame
    contact_pairs: list[str]  # "robot link:obstacle" in contact at the first contact frame
    left_workspace: str | None  # the IK error that ended the run, if one did
    past_obstacles: bool  # the camera ended beyond the obstacles' far face
    inside_gap: bool  # ... between the gap's edges (True where the layout has no single gap)
    min_clearance_m: float  # [m] the closest any robot part came to an obstacle
    steps: int  # [-] forward steps taken
    path: list[list[float]]  # [m] (x, y, z) world position of the camera at every frame
    headings_deg: list[float]  # [deg] heading after each step's turn, the start's 0 first
    layout: dict  # front and far face x, gap edges y [m] (:func:`layout`)
    settings: dict  # every effective setting, as metrics.json logs them
    steps_detail: tuple[GapStep, ...]  # the steps, in order
    scene: Scene  # the layout run through
    captures: tuple = ()  # ((robots.capture.Capture, "forward" | "turn"), ...) in order

    @property
    def collided_with(self) -> list[str]:
        """The obstacles in :attr:`contact_pairs`, sorted, each once."""
        return sorted({pair.split(":", 1)[1] for pair in self.contact_pairs})

    @property
    def final_position_m(self) -> list[float]:
        """[m] (x, y, z) where the camera ended."""
        return self.path[-1]

    def metrics(self) -> dict:
        """The run as metrics.json records it: the fields above but the images and the scene."""
        return {
            "experiment": "gap_run",
            "success": self.success,
            "collided": self.collided,
            "contact_pairs": self.contact_pairs,
            "left_workspace": self.left_workspace,
            "past_obstacles": self.past_obstacles,
            "inside_gap": self.inside_gap,
            "min_clearance_m": self.min_clearance_m,
            "steps": self.steps,
            "path": self.path,
            "headings_deg": self.headings_deg,
            "layout": self.layout,
            "settings": self.settings,
            "steps_detail": [s.metrics() for s in self.steps_detail],
            "passed": bool(self.success),
        }


def _looks_at(policy: str) -> bool | str:
    """What a policy needs of a forward capture: frames, depth only (the oracle) or nothing."""
    return {"detector": True, "dis": True, "oracle": "depth", "straight": False}[policy]


def run(
    settings: GapSettings,
    *,
    progress: bool = False,
    worker: Worker | None = None,
    views: bool = True,
) -> GapResult:
    """The closed loop of the module docstring: step, look, decide, turn, until past or stopped.

    Computes only; :func:`write_outputs` writes the figures and metrics.json.

    Parameters
    ----------
    settings : GapSettings
        The layout, the policy and the run's limits.
    progress : bool
        Show a progress bar of the steps.
    worker : robots.worker.Worker, optional
        A warm worker to run in (its client and arm are reused; the result is bit-identical to a
        run without one); None opens a client for this run only.
    views : bool
        Render the camera's frames even where the policy does not look at them (the turns, the
        straight-ahead policy, the oracle, which needs depth only: for figures and videos).
        Without them a run has the same path, contacts, clearance and decisions, and no views.

    Returns
    -------
    GapResult
        The verdict, path, headings, clearance, contacts, every step's decision and hazard map,
        and the captures.

    Raises
    ------
    LayoutUnreachable
        Before the run, if the arm cannot carry the camera through the layout.
    ValueError
        If the detector refuses the frames (e.g. image motion too fast).

    Examples
    --------
    Two steps straight ahead without drawing a frame (a second or two): the camera has not yet
    passed the slabs, so the run is no success; ``write_outputs(result, out)`` would write it.

    >>> result = run(GapSettings(policy="straight", max_steps=2), views=False)
    >>> result.steps, result.success, result.past_obstacles
    (2, False, False)
    """
    from robots.capture import Rig

    start = trajectories.default_start_pose()
    if settings.family is None:
        scene = build_scene(settings, start)
        check_reachable(scene, start)
        geo = layout(scene)
    else:
        drawn = draw_layout(settings.family, settings.seed, camera_start_world_T_camera=start)
        scene, geo = drawn.scene, drawn.geometry()
        check_reachable(scene, start, drawn.route_m)
    nav = settings.navigation
    intrinsics = Intrinsics.from_fov(320, 210, HFOV_DEG)
    # Near the slabs the image moves faster than 2 px/frame at the sides: two coarse levels
    # handle up to 4 px/frame (docs/detector.md), so those pixels answer, not "no information".
    params = DetectorParams(
        noise_sigma_grey=detector_noise_sigma(settings.noise_sigma_grey),
        coarse_levels=2,
        max_image_motion_px=4.0,
    )
    levels = HazardLevels()
    speed = nav.speed_m_per_frame
    rng = np.random.default_rng(settings.seed)

    path = [start[:3, 3].tolist()]
    headings_deg = [0.0]
    steps = []
    collided = False
    contact_pairs: list[str] = []  # "robot link:obstacle" in contact at the first contact frame
    left_workspace = None
    min_clearance = math.inf
    pose = start
    heading = 0.0
    steps_bar = range(settings.max_steps)
    if progress:
        from tqdm import tqdm

        steps_bar = tqdm(steps_bar, desc=f"gap run ({settings.policy})", unit="step")
    captures = []  # [(Capture, "forward" | "turn")], for --video
    with Rig(scene, intrinsics=intrinsics, worker=worker) as rig:
        for step in steps_bar:
            try:
                cap = rig.capture(
                    trajectories.forward(
                        pose, n_frames=nav.frames_per_step, speed_m_per_frame=speed
                    ),
                    render=views or _looks_at(settings.policy),
                )
            except IKError as error:
                left_workspace = str(error)
                break
            captures.append((cap, "forward"))
            min_clearance = min(min_clearance, float(cap.min_clearance_m.min()))
            pose = cap.world_T_camera[-1]
            path.extend(cap.world_T_camera[1:, :3, 3].tolist())
            record = GapStep(
                step=step, position_m=pose[:3, 3].tolist(), heading_deg=math.degrees(heading)
            )
            if cap.contacts.any():
                collided = True
                contact_pairs = contacts_at_first_contact(rig, cap)
                steps.append(record)
                break
            if pose[0, 3] >= geo["far_x_m"] + PAST_MARGIN_M:
                steps.append(record)
                break
            if settings.policy == "straight":
                yaw, section, labels, indices = 0.0, (1, 1), None, None
            else:
                if settings.policy in ("detector", "dis"):  # the oracle looks at no image
                    noise = rng.normal(0.0, settings.noise_sigma_grey, cap.grey.shape)
                    frames = (cap.grey + noise).astype(np.float32)
                if settings.policy == "detector":
                    det = detect(
                        frames, intrinsics.K, speed_m_per_frame=speed, params=params, levels=levels
                    )
                    labels = det.labels
                elif settings.policy == "dis":
                    det = detect_dis(frames, intrinsics.K, speed_m_per_frame=speed, levels=levels)
                    labels = det.labels
                else:  # oracle: the analytic divergence of the rendered depth and exact motion
                    truth = accumulated_divergence(
                        cap.depth_m, intrinsics.K, cap.twists, params.phis
                    )
                    labels = ground_truth_labels(truth, speed_m_per_frame=speed, levels=levels)
                yaw, section, indices = heading_change_rad(labels, intrinsics.K, nav)
            record = replace(
                record,
                turn_deg=math.degrees(yaw),
                section=list(section),
                hazard_indices=None if indices is None else indices.tolist(),
                labels=labels,
                view=None if cap.rgb is None else cap.rgb[-1],
            )
            steps.append(record)
            if abs(yaw) > 1e-9:
                n_turn = max(2, math.ceil(abs(yaw) / TURN_STEP_RAD) + 1)
                turn = trajectories.compose(
                    pose, n_frames=n_turn, pan_rad_per_frame=yaw / (n_turn - 1)
                )
                try:
                    cap = rig.capture(turn, render=views)  # no policy looks at a turn's frames
                except IKError as error:
                    left_workspace = str(error)
                    break
                captures.append((cap, "turn"))
                min_clearance = min(min_clearance, float(cap.min_clearance_m.min()))
                if cap.contacts.any():
                    collided = True
                    contact_pairs = contacts_at_first_contact(rig, cap)
                    break
                pose = cap.world_T_camera[-1]
                heading += yaw
            headings_deg.append(math.degrees(heading))

    end = np.asarray(path[-1])
    past = bool(end[0] >= geo["far_x_m"] + PAST_MARGIN_M)
    inside_gap = geo["gap_left_y_m"] is None or bool(
        geo["gap_right_y_m"] < end[1] < geo["gap_left_y_m"]
    )
    success = (not collided) and left_workspace is None and past and inside_gap
    return GapResult(
        success=success,
        collided=collided,
        contact_pairs=contact_pairs,
        left_workspace=left_workspace,
        past_obstacles=past,
        inside_gap=inside_gap,
        min_clearance_m=min_clearance,
        steps=len(steps),
        path=path,
        headings_deg=headings_deg,
        layout=geo,
        settings={
            **asdict(settings),
            "navigation": asdict(nav),
            "speed_m_per_frame": speed,
            "detector": asdict(params),
            "hazard_levels": asdict(levels),
        },
        steps_detail=tuple(steps),
        scene=scene,
        captures=tuple(captures),
    )


def _path_figure(result: GapResult):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(6, 6))
    for ob in result.scene.obstacles:
        cx, cy, _ = ob.center_m
        w, _, t = ob.size_m
        c, s = math.cos(ob.yaw_rad), math.sin(ob.yaw_rad)
        corners = [
            (cx + dx * c - dy * s, cy + dx * s + dy * c)
            for dx, dy in ((-t / 2, -w / 2), (t / 2, -w / 2), (t / 2, w / 2), (-t / 2, w / 2))
        ]
        ax.add_patch(Polygon(corners, closed=True, color="saddlebrown", alpha=0.8))
    path = np.asarray(result.path)
    ax.plot(path[:, 0], path[:, 1], "-", color="tab:blue", lw=1.5, label="camera path")
    for step in result.steps_detail:
        x, y, _ = step.position_m
        ax.plot(x, y, "o", color="tab:blue", ms=3)
        ax.annotate(str(step.step), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.plot(*path[0, :2], "ks", label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("world x [m] (start heading)")
    ax.set_ylabel("world y [m] (left)")
    verdict = "success" if result.success else ("collision" if result.collided else "failure")
    ax.set_title(f"Fig. 7: path seen from above ({result.settings['policy']}: {verdict})")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _decided(result: GapResult) -> list[GapStep]:
    """The steps that decided on a hazard map (not the straight policy's, not the last)."""
    return [s for s in result.steps_detail if s.labels is not None]


def _steps_figure(result: GapResult):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = _decided(result)
    n = max(1, len(steps))
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, step in zip(axes.ravel(), steps, strict=False):
        labels = step.labels
        ax.imshow(hazard_image(labels), cmap="gray", vmin=0, vmax=255)
        h, w = labels.shape
        for k in (1, 2):
            ax.axvline(k * w / 3, color="tab:red", lw=0.6)
            ax.axhline(k * h / 3, color="tab:red", lw=0.6)
        r, c = step.section
        ax.plot((c + 0.5) * w / 3, (r + 0.5) * h / 3, "x", color="tab:green", ms=10, mew=2)
        ax.set_title(f"step {step.step}: turn {step.turn_deg:+.1f} deg", fontsize=8)
    fig.tight_layout()
    return fig


def write_outputs(result: GapResult, out: Path) -> None:
    """Write a run's figures into ``out``, then its metrics.json (each file atomically).

    path.png (Fig. 7), and where a step decided on a hazard map steps.png, step4_scene.png and
    step4_hazard.png (Figs. 8 and 9: the fifth decision, or the last if there are fewer).
    """
    import matplotlib.pyplot as plt

    fig = _path_figure(result)
    write_figure(out / "path.png", fig)
    plt.close(fig)
    steps = _decided(result)
    if steps:
        fig = _steps_figure(result)
        write_figure(out / "steps.png", fig)
        plt.close(fig)
        step4 = steps[min(4, len(steps) - 1)]
        write_png(out / "step4_scene.png", step4.view)
        write_png(out / "step4_hazard.png", hazard_image(step4.labels))
    write_json(out / "metrics.json", result.metrics())


def parser() -> argparse.ArgumentParser:
    d = GapSettings()
    ap = argparse.ArgumentParser(
        prog="python -m experiments.gap_run",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scene_flags(ap, out_default=Path("results/gap_run"), defaults=d, obstacle="slab")
    add_number_flag(
        ap,
        "--gap-width",
        default=d.gap_width_m,
        metavar="M",
        help="gap between the slabs' inner edges, metres",
    )
    add_number_flag(
        ap,
        "--gap-offset",
        default=d.gap_offset_m,
        metavar="M",
        help="lateral offset of the gap's centre from the start heading, metres, positive to the "
        "camera's left",
    )
    ap.add_argument(
        "--policy",
        choices=POLICIES,
        default=d.policy,
        help="what steers: the divergence detector, the DIS baseline, none, or the ground-truth "
        "hazard map (default: %(default)s)",
    )
    ap.add_argument(
        "--family",
        choices=FAMILIES,
        help="draw the layout of this family from --seed (robots.layouts) instead of the two "
        "slabs of --gap-width and --gap-offset",
    )
    ap.add_argument(
        "--max-steps", type=int, default=d.max_steps, help="step limit (default: %(default)s)"
    )
    add_video_flags(ap)
    add_verbose_flag(ap)
    return ap


def main(argv: list[str] | None = None, *, worker: Worker | None = None) -> int:
    """Command line; ``worker``: a warm robots.worker.Worker to run in (same result)."""
    args = parser().parse_args(argv)
    if args.verbose:
        from robots._output import set_verbose

        set_verbose(True)
    try:
        settings = GapSettings(
            seed=args.seed,
            gap_width_m=args.gap_width,
            gap_offset_m=args.gap_offset,
            obstacle_distance_m=args.obstacle_distance,
            texture=args.texture,
            background_texture=args.background_texture,
            noise_sigma_grey=args.noise,
            policy=args.policy,
            max_steps=args.max_steps,
            family=args.family,
        )
        if args.gui:
            from experiments._video import check_gui

            check_gui()
        result = run(settings, progress=sys.stderr.isatty(), worker=worker)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    write_outputs(result, args.out)
    if args.video is not None:
        from experiments import _video

        _video.write_gap_video(args.video, result, worker=worker)
    if args.gui:
        from experiments import _video

        _video.replay_gui(result.scene, np.concatenate([c.q for c, _ in result.captures]))
    verdict = "success" if result.success else "failure"
    print(
        f"gap run ({settings.policy}): {verdict} in {result.steps} steps, "
        f"collided={result.collided}, min clearance {result.min_clearance_m:.3f} m; "
        f"wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
