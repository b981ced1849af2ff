"""The pipeline every single-motion experiment (Figs. 3-6) shares, read top to bottom by `run`.

1. Check every setting, and check before rendering that the trajectory is sensible: the obstacle
   is in front of the camera and not reached, the predicted image motion (from the scene geometry,
   not from rendered frames) is within what the detector handles, and the arm can follow every pose
   (the rig solves all IK before it renders anything).
2. Capture: the arm carries the camera through the paper's Fig. 2 scene (robots.capture).
3. Add the sensor noise (seeded Gaussian, grey levels) to the rendered grey frames: the detector
   and the DIS baseline see these frames and nothing else.
4. Ground truth from the simulator's depth and the camera's exact twists, accumulated over the
   same frames the detector uses (divergence.ground_truth).
5. Score both hazard maps against the figure's expected pattern and against the ground truth.
6. Write figures and metrics.json (each file written under a temporary name, then renamed).

Thresholds: the hazard levels are distances at the "known speed" (divergence.hazard): for a
translating camera the speed of its translation; for pure rotation, where there is no translation,
the robot's cruise speed (the default forward speed), so that a rotating camera is judged by the
same levels as the forward run.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from control import trajectories
from divergence.baseline import detect_dis
from divergence.detection import Detection
from divergence.detector import DetectorParams, central_frames, detect
from divergence.files import write_bytes_atomically
from divergence.ground_truth import (
    accumulated_divergence,
    depth_discontinuities,
    flow_discontinuity_band,
    ground_truth_labels,
)
from divergence.hazard import HazardLevels, hazard_image, hazard_score
from divergence.scoring import interior, score_hazard_map
from robots.camera import Intrinsics
from robots.scene import Scene, fig2_scene
from robots.textures import NAMED_IMAGES, TEXTURE_FAMILIES, check_texture
from robots.worker import Worker

if TYPE_CHECKING:
    from experiments.gap_run import GapSettings
    from robots.capture import Capture

# [grey levels] the least noise the detector's error model is told: rendered frames are never
# exact (the renderer's samples are 8-bit RGB before the grey average), so --noise 0 must not
# tell the model they are. Used by every experiment (detector_noise_sigma).
NOISE_FLOOR_GREY = 0.5
CRUISE_SPEED_M_PER_FRAME = 0.003  # [m/frame] the robot's forward speed: the hazard levels' speed
HFOV_DEG = 30.0  # [deg] the paper's camera: about 30 x 20 degrees
MIN_CLEARANCE_M = 0.05  # [m] the camera must stay this far from the obstacle's face
# The piece of bark: about half the image width at the default distance, as in the paper's Fig. 2.
OBSTACLE_SIZE_M = (0.09, 0.07, 0.03)  # [m] width, height, thickness

# Expected patterns (docs/design.md §6): name -> list of (metric, comparison, threshold).
PATTERNS: dict[str, list[tuple[str, str, float]]] = {
    "obstacle": [("obstacle_danger_recall", ">=", 0.8), ("background_danger_rate", "<=", 0.05)],
    "boundaries": [
        ("boundary_to_interior_flag_ratio", ">=", 3.0),
        ("interior_danger_rate", "<=", 0.05),
    ],
    "empty": [("danger_fraction", "<=", 0.01), ("caution_fraction", "<=", 0.03)],
}


@dataclass(frozen=True)
class Experiment:
    """What one experiment script declares at its top."""

    name: str  # output folder and "experiment" in metrics.json
    figure: str  # the paper's figure it reproduces
    title: str  # one line for tables and plots
    motion: str  # forward, parallel, pan, tilt, roll, pan_forward
    speed_default: float  # [m/frame] for translations, [deg/frame] for rotations
    pattern: str  # key of PATTERNS: what the paper's figure shows

    @property
    def rotational(self) -> bool:
        return self.motion in ("pan", "tilt", "roll", "pan_forward")

    @property
    def speed_unit(self) -> str:
        return "deg/frame" if self.rotational else "m/frame"


@dataclass(frozen=True)
class Settings:
    """Every effective setting of a run (logged in metrics.json)."""

    seed: int = 0  # [-] scene textures and image noise
    texture: str = "bark"  # obstacle texture: family, named photograph or PNG / JPEG path
    background_texture: str | None = None  # wall texture; None: stone (brick behind stone)
    obstacle_distance_m: float = 0.35  # [m] camera start to the obstacle's front face
    frames: int = 24  # [-] frames captured
    speed: float | None = None  # [m/frame] or [deg/frame]; None: the experiment's speed_default
    noise_sigma_grey: float = 1.0  # [grey levels] additive Gaussian sensor noise
    width: int = 320  # [px]
    height: int = 210  # [px]
    forward_speed_m_per_frame: float = (
        CRUISE_SPEED_M_PER_FRAME  # [m/frame] pan_forward's forward part
    )


# ------------------------------------------------------------------------------------ settings


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H) pixels, or a ValueError saying what was expected."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--size must be WIDTHxHEIGHT in pixels, e.g. 320x210, got {text!r}")
    width, height = (int(p) for p in parts)
    if width < 32 or height < 32:
        raise ValueError(f"--size must be at least 32x32 pixels, got {text!r}")
    return width, height


def add_number_flag(
    ap: argparse.ArgumentParser, flag: str, *, default: float, metavar: str, help: str
) -> None:
    """A float flag whose help (with its unit) ends in its default."""
    ap.add_argument(
        flag, type=float, default=default, metavar=metavar, help=f"{help} (default: %(default)s)"
    )


def add_scene_flags(
    ap: argparse.ArgumentParser,
    *,
    out_default: Path,
    defaults: Settings | GapSettings,
    obstacle: str = "obstacle",
) -> None:
    """--out, --seed, --texture, --obstacle-distance and --noise: what every experiment takes.

    ``defaults``: the settings whose seed, texture, obstacle distance and noise are the defaults.
    """
    ap.add_argument(
        "--out", type=Path, default=out_default, help=f"output folder (default: {out_default})"
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=defaults.seed,
        help="seed of textures and image noise (default: %(default)s)",
    )
    ap.add_argument(
        "--texture",
        default=defaults.texture,
        help=f"{obstacle} texture: a family ({', '.join(TEXTURE_FAMILIES)}), a named photograph "
        f"({', '.join(NAMED_IMAGES)}) or a PNG / JPEG file (default: %(default)s)",
    )
    ap.add_argument(
        "--background-texture",
        default=None,
        metavar="NAME|PATH",
        help="texture of the wall behind, as --texture (default: stone, brick behind stone)",
    )
    add_number_flag(
        ap,
        "--obstacle-distance",
        default=defaults.obstacle_distance_m,
        metavar="M",
        help=f"distance from the camera's start to the {obstacle}'s front face, metres",
    )
    add_number_flag(
        ap,
        "--noise",
        default=defaults.noise_sigma_grey,
        metavar="SIGMA",
        help="additive Gaussian image noise, standard deviation in grey levels 0..255",
    )


def check_scene_values(settings: Settings | GapSettings) -> None:
    """ValueError for a bad texture, obstacle distance, noise level or background texture.

    Every experiment's check of the scene settings it shares (:func:`add_scene_flags`).
    """
    check_texture(settings.texture)
    distance = settings.obstacle_distance_m
    if not (math.isfinite(distance) and distance > 0):
        raise ValueError(
            f"obstacle distance must be positive (in front of the camera), got {distance!r} m"
        )
    noise = settings.noise_sigma_grey
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(
            f"noise must be a non-negative standard deviation in grey levels, got {noise!r}"
        )
    if settings.background_texture is not None:
        check_texture(settings.background_texture)


def parser(experiment: Experiment, description: str) -> argparse.ArgumentParser:
    """The flags every experiment takes, each with its unit."""
    ap = argparse.ArgumentParser(
        prog=f"python -m experiments.{experiment.name}",
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d = Settings()
    add_scene_flags(ap, out_default=Path("results") / experiment.name, defaults=d)
    ap.add_argument(
        "--frames",
        type=int,
        default=d.frames,
        help="number of frames captured (default: %(default)s)",
    )
    add_number_flag(
        ap,
        "--speed",
        default=experiment.speed_default,
        metavar="S",
        help=f"camera speed, {experiment.speed_unit}",
    )
    ap.add_argument(
        "--size",
        default=f"{d.width}x{d.height}",
        metavar="WxH",
        help="image size in pixels (default: %(default)s)",
    )
    add_video_flags(ap)
    add_verbose_flag(ap)
    return ap


def add_video_flags(ap: argparse.ArgumentParser) -> None:
    """--video PATH and --gui: watch the run (experiments._video)."""
    ap.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="PATH",
        help="also write a three-panel mp4 (arm, camera, hazard map) and a GIF beside it",
    )
    ap.add_argument("--gui", action="store_true", help="replay the run in PyBullet's GUI")


def add_verbose_flag(ap: argparse.ArgumentParser) -> None:
    """--verbose: let the simulator's C-level output (GL banner, plugin lines) through."""
    ap.add_argument(
        "--verbose",
        action="store_true",
        help="show what PyBullet and its EGL plugin print (kept in a log file otherwise)",
    )


def settings_from_args(args: argparse.Namespace) -> Settings:
    width, height = parse_size(args.size)
    return Settings(
        seed=args.seed,
        texture=args.texture,
        background_texture=args.background_texture,
        obstacle_distance_m=args.obstacle_distance,
        frames=args.frames,
        speed=args.speed,
        noise_sigma_grey=args.noise,
        width=width,
        height=height,
    )


def check_settings(settings: Settings) -> None:
    """ValueError naming the first bad setting (before anything is rendered)."""
    check_scene_values(settings)
    if settings.frames < 5:
        raise ValueError(
            "frames must be at least 5 (the detector needs 3, plus a margin), got "
            f"{settings.frames}"
        )
    if settings.speed is not None and not (math.isfinite(settings.speed) and settings.speed > 0):
        raise ValueError(f"speed must be positive and finite, got {settings.speed!r}")


def make_trajectory(
    experiment: Experiment, settings: Settings, start: np.ndarray
) -> trajectories.CameraTrajectory:
    """The experiment's camera path: its single motion, or pan_forward's pan and forward at once."""
    if experiment.motion == "pan_forward":
        return trajectories.compose(
            start,
            n_frames=settings.frames,
            forward_m_per_frame=settings.forward_speed_m_per_frame,
            pan_rad_per_frame=math.radians(settings.speed),
        )
    return trajectories.single_motion(
        experiment.motion, start, n_frames=settings.frames, speed=settings.speed
    )


def detector_noise_sigma(noise_sigma_grey: float) -> float:
    """[grey levels] the noise the detector is told: the added noise, at least NOISE_FLOOR_GREY."""
    return max(noise_sigma_grey, NOISE_FLOOR_GREY)


def known_speed_m_per_frame(twists: np.ndarray) -> float:
    """The speed the hazard levels are measured at (module docstring)."""
    translation = float(np.linalg.norm(twists[:, :3], axis=1).mean())
    return translation if translation > 1e-9 else CRUISE_SPEED_M_PER_FRAME


def _scene_points(scene: Scene, n: int = 9) -> np.ndarray:
    """(M, 3) world points on the obstacles' front faces and the background wall."""
    points = []
    grid = np.linspace(-0.5, 0.5, n)
    for ob in scene.obstacles:
        c = np.asarray(ob.center_m, float)
        w, h, t = ob.size_m
        normal = np.array(
            [-math.cos(ob.yaw_rad), -math.sin(ob.yaw_rad), 0.0]
        )  # front face faces -x at yaw 0
        across = np.array([-normal[1], normal[0], 0.0])
        for a in grid:
            for b in grid:
                points.append(c + normal * t / 2 + across * a * w + np.array([0, 0, b * h]))
    bg = scene.background
    for a in grid:
        for b in grid:
            points.append(
                [
                    bg.distance_x_m,
                    bg.center_yz_m[0] + a * bg.width_m,
                    bg.center_yz_m[1] + b * bg.height_m,
                ]
            )
    return np.asarray(points, float)


def predicted_max_image_motion_px(scene: Scene, poses: np.ndarray, intrinsics: Intrinsics) -> float:
    """Largest displacement (px/frame) of a visible scene point between consecutive poses.

    From the scene's geometry and the trajectory alone (no rendering): points on every obstacle
    face and on the wall are projected into each pose.
    """
    pts = _scene_points(scene)
    k = intrinsics.K
    homogeneous = np.c_[pts, np.ones(len(pts))]
    pixels, visible = [], []
    for pose in poses:
        cam = (np.linalg.inv(pose) @ homogeneous.T).T[:, :3]
        z = cam[:, 2]
        uv = (k @ cam.T).T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uv[:, :2] / uv[:, 2:3]
        inside = (
            (z > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < intrinsics.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < intrinsics.height)
        )
        pixels.append(uv)
        visible.append(inside)
    worst = 0.0
    for a in range(len(poses) - 1):
        both = visible[a] & visible[a + 1]
        if both.any():
            worst = max(
                worst, float(np.linalg.norm(pixels[a + 1][both] - pixels[a][both], axis=1).max())
            )
    return worst


def check_trajectory(
    scene: Scene,
    traj: trajectories.CameraTrajectory,
    intrinsics: Intrinsics,
    params: DetectorParams,
    settings: Settings,
) -> float:
    """Geometric checks before rendering; returns the predicted max image motion (px/frame)."""
    ob = scene.obstacles[0]
    face_x = ob.center_m[0] - ob.size_m[2] / 2
    closest = face_x - traj.world_T_camera[:, 0, 3].max()
    if closest < MIN_CLEARANCE_M:
        raise ValueError(
            f"the camera would come within {closest:.3f} m of the obstacle's face (at least "
            f"{MIN_CLEARANCE_M} m "
            f"needed): obstacle distance {settings.obstacle_distance_m} m is too short for "
            f"{settings.frames} frames "
            f"at {settings.speed} per frame"
        )
    motion = predicted_max_image_motion_px(scene, traj.world_T_camera, intrinsics)
    if motion > params.max_image_motion_px:
        raise ValueError(
            f"the image would move up to {motion:.2f} px per frame, more than the detector handles "
            f"({params.max_image_motion_px} px/frame): lower --speed or increase "
            "--obstacle-distance"
        )
    return motion


# ---------------------------------------------------------------------------- masks and scores


def boundary_margin_px(params: DetectorParams) -> int:
    """What "away from boundaries" means: the detector's spatial support radius (px).

    An estimate at a pixel uses data up to half the least-squares window away, each sample
    itself a Gaussian derivative reaching 3 sigma further; a pixel within that distance of a
    motion boundary sees both sides of it, whatever the method.
    """
    return params.window_px // 2 + math.ceil(3.0 * params.smoothing_sigma_px)


def region_masks(
    segmentation: np.ndarray, frames: list[int], margin_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle and background pixels over the whole accumulation, away from their boundaries.

    A pixel counts as obstacle interior when it sees an obstacle in every frame used and stays at
    least ``margin_px`` from any other label; likewise the background (the wall).
    """
    seg = segmentation[frames]
    obstacle = interior((seg > 0).all(axis=0), margin_px)
    background = interior((seg == 0).all(axis=0), margin_px)
    return obstacle, background


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    if b == 0:
        return math.inf if a > 0 else None
    return a / b


def score(labels: np.ndarray, masks: dict, reference: np.ndarray) -> dict:
    s = score_hazard_map(
        labels,
        obstacle_interior=masks["obstacle"],
        background_interior=masks["background"],
        boundary_band=masks["band"],
        reference=reference,
        valid=masks["valid"],
    )
    s["boundary_to_interior_flag_ratio"] = _ratio(s["boundary_flag_rate"], s["interior_flag_rate"])
    return s


def divergence_error(detection: Detection, truth: np.ndarray, region: np.ndarray) -> dict:
    """Median relative error |D - D_true| / |D_true| of informative estimates inside ``region``."""
    ok = detection.informative & np.isfinite(truth) & region[None] & (np.abs(truth) > 0)
    if not ok.any():
        return {"median_relative_error": None, "pixels": 0}
    rel = np.abs(detection.divergence[ok] - truth[ok]) / np.abs(truth[ok])
    return {"median_relative_error": float(np.median(rel)), "pixels": int(ok.sum())}


def expected_checks(pattern: str, scores: dict) -> list[dict]:
    checks = []
    for metric, op, threshold in PATTERNS[pattern]:
        value = scores.get(metric)
        passed = value is not None and (value >= threshold if op == ">=" else value <= threshold)
        checks.append(
            {
                "metric": metric,
                "comparison": op,
                "threshold": threshold,
                "value": value,
                "passed": bool(passed),
            }
        )
    return checks


# ------------------------------------------------------------------------------------ output


_replace_atomically = write_bytes_atomically  # the project's one atomic writer


def _json_safe(value):
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def write_json(path: Path, payload: dict) -> None:
    _replace_atomically(path, (json.dumps(_json_safe(payload), indent=2) + "\n").encode())


def write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3:
        image = image[..., ::-1]  # RGB -> OpenCV's BGR
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"could not encode {path} as PNG")
    _replace_atomically(path, buffer.tobytes())


def write_figure(path: Path, figure) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    _replace_atomically(path, buffer.getvalue())


def _summary_figure(
    experiment: Experiment,
    rgb: np.ndarray,
    maps: dict[str, np.ndarray],
    scores: dict[str, np.ndarray],
    d_max: float,
):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 5.6))
    axes[0, 0].imshow(rgb)
    axes[0, 0].set_title("camera view (first frame)")
    for ax, (title, labels) in zip(axes[0, 1:], maps.items(), strict=False):
        ax.imshow(hazard_image(labels), cmap="gray", vmin=0, vmax=255)
        ax.set_title(title)
    for ax, (title, values) in zip(axes[1], scores.items(), strict=False):
        im = ax.imshow(values, cmap="magma", vmin=0, vmax=d_max)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, fraction=0.035, label="1/frame")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        f"{experiment.figure}: {experiment.title} (white danger, grey caution, black safe)"
    )
    fig.tight_layout()
    return fig


def _divergence_figure(
    experiment: Experiment, rows: dict[str, np.ndarray], phis: np.ndarray, d_max: float
):
    """D_phi maps, one row per source (detector, ground truth, DIS), one column per direction.

    Blank (NaN) where a value carries no information or the truth is undefined.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(rows), len(phis), figsize=(3.1 * len(phis), 2.3 * len(rows)), squeeze=False
    )
    for i, (name, d) in enumerate(rows.items()):
        for j, phi in enumerate(phis):
            ax = axes[i, j]
            im = ax.imshow(d[j], cmap="RdBu_r", vmin=-d_max, vmax=d_max)
            ax.set_title(f"{name}, phi = {np.degrees(phi):.0f} deg", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes.ravel().tolist(), fraction=0.02, label="D_phi [1/frame]")
    fig.suptitle(f"{experiment.figure}: {experiment.title}, directional divergence D_phi")
    return fig


# ------------------------------------------------------------------------------------ the run


@dataclass(frozen=True)
class ExperimentResult:
    """What one experiment run found (:func:`run`); :func:`write_outputs` writes it."""

    experiment: Experiment
    metrics: dict  # metrics.json's content: settings, scores, checks, verdict ("passed")
    scene: Scene
    capture: Capture  # the rendered sequence with its depth, labels and twists
    frames: np.ndarray  # (N, H, W) float32 grey levels with the sensor noise: the detectors' input
    detection: Detection  # the detector's output
    baseline: Detection  # the DIS baseline's output
    truth: np.ndarray  # (n_phi, H, W) ground-truth D_phi [1/frame], NaN where undefined
    truth_labels: np.ndarray  # (H, W) hazard labels of the ground truth
    speed_m_per_frame: float  # [m/frame] the speed the hazard levels are measured at
    levels: HazardLevels

    @property
    def passed(self) -> bool:
        """Every check of the figure's expected pattern holds."""
        return bool(self.metrics["passed"])


def run(
    experiment: Experiment,
    settings: Settings,
    *,
    progress: bool = False,
    worker: Worker | None = None,
    capture_fn=None,
) -> ExperimentResult:
    """Run one experiment: render, detect, score against the ground truth. Writes nothing.

    Parameters
    ----------
    experiment : Experiment
        The motion, the figure and the pattern expected of it.
    settings : Settings
        The scene, the camera and the noise; ``speed`` None is the experiment's ``speed_default``.
    progress : bool
        Show a progress bar of the capture.
    worker : robots.worker.Worker, optional
        A warm worker to capture in (the same result as without one).
    capture_fn : callable, optional
        Called as ``robots.capture.capture`` is (the default), for a caller that reuses
        captures (experiments.robustness.CaptureCache).

    Returns
    -------
    ExperimentResult
        The metrics (what metrics.json holds) and the arrays they were computed from;
        :func:`write_outputs` writes the images, figures and metrics.json.

    Raises
    ------
    ValueError
        Before anything is rendered, for a bad setting, a camera path that comes too close to
        the obstacle or image motion the detector cannot follow; after, if a detector refuses.

    Examples
    --------
    ``result = run(forward.EXPERIMENT, Settings())`` (``from experiments import forward``)
    renders and scores Fig. 3 in several seconds; ``result.metrics["obstacle_danger_recall"]``
    is the recall it checks (>= 0.8), and ``write_outputs(result, Path("results/forward"))``
    writes it.
    """
    from robots.capture import capture

    if settings.speed is None:
        settings = replace(settings, speed=experiment.speed_default)
    check_settings(settings)
    intrinsics = Intrinsics.from_fov(settings.width, settings.height, HFOV_DEG)
    params = DetectorParams(noise_sigma_grey=detector_noise_sigma(settings.noise_sigma_grey))
    start = trajectories.default_start_pose()
    scene = fig2_scene(
        camera_start_world_T_camera=start,
        obstacle_distance_m=settings.obstacle_distance_m,
        texture=settings.texture,
        background_texture=settings.background_texture,
        seed=settings.seed,
        obstacle_size_m=OBSTACLE_SIZE_M,
    )
    traj = make_trajectory(experiment, settings, start)
    motion_px = check_trajectory(scene, traj, intrinsics, params, settings)

    cap = (capture if capture_fn is None else capture_fn)(
        scene, traj, intrinsics=intrinsics, progress=progress, worker=worker
    )

    rng = np.random.default_rng(settings.seed)
    frames = cap.grey.astype(np.float64) + rng.normal(
        0.0, settings.noise_sigma_grey, cap.grey.shape
    )
    frames = frames.astype(np.float32)
    speed = known_speed_m_per_frame(cap.twists)
    levels = HazardLevels()
    detection = detect(frames, intrinsics.K, speed_m_per_frame=speed, params=params, levels=levels)
    baseline = detect_dis(frames, intrinsics.K, speed_m_per_frame=speed, levels=levels)

    used = list(central_frames(settings.frames))
    margin = boundary_margin_px(params)
    truth = accumulated_divergence(
        cap.depth_m, intrinsics.K, cap.twists, detection.phis, frames=used
    )
    discontinuities = np.zeros(truth.shape[1:], bool)
    for k in used:
        discontinuities |= depth_discontinuities(cap.depth_m[k])
    truth_labels = ground_truth_labels(
        truth, speed_m_per_frame=speed, levels=levels, discontinuities=discontinuities
    )
    obstacle, background = region_masks(cap.segmentation, used, margin)
    band = flow_discontinuity_band(
        cap.depth_m, intrinsics.K, cap.twists, width_px=margin, frames=used
    )
    masks = {
        "obstacle": obstacle,
        "background": background,
        "band": band,
        "valid": ~discontinuities,
    }

    scores = score(detection.labels, masks, truth_labels)
    scores_dis = score(baseline.labels, masks, truth_labels)
    scores["divergence_error_obstacle"] = divergence_error(detection, truth, obstacle)
    scores_dis["divergence_error_obstacle"] = divergence_error(baseline, truth, obstacle)
    truth_scores = score(truth_labels, masks, truth_labels)
    checks = expected_checks(experiment.pattern, scores)
    metrics = {
        "experiment": experiment.name,
        "figure": experiment.figure,
        "title": experiment.title,
        "pattern": experiment.pattern,
        "settings": {
            **asdict(settings),
            "motion": experiment.motion,
            "speed_unit": experiment.speed_unit,
            "hazard_speed_m_per_frame": speed,
            "hazard_levels": asdict(levels),
            "detector": asdict(params),
            "hfov_deg": HFOV_DEG,
            "boundary_margin_px": margin,
            "frames_used": used,
        },
        **{k: v for k, v in scores.items()},
        "baseline": scores_dis,
        "ground_truth": {
            k: truth_scores[k]
            for k in (
                "danger_fraction",
                "caution_fraction",
                "obstacle_danger_recall",
                "background_danger_rate",
                "boundary_flag_rate",
                "interior_flag_rate",
            )
        },
        "thresholds": detection.thresholds,
        "rig": {
            "ik_max_position_error_m": float(cap.ik_position_error_m.max()),
            "ik_max_orientation_error_deg": float(cap.ik_orientation_error_deg.max()),
            "fk_max_disagreement_m": float(cap.fk_disagreement_m.max()),
            "contacts": int(cap.contacts.sum()),
            "robot_pixels": int(cap.robot_pixels.sum()),
            "render_ms_per_frame": cap.render_ms_per_frame,
            "predicted_max_image_motion_px": motion_px,
        },
        "expected": checks,
        "passed": all(c["passed"] for c in checks),
    }

    return ExperimentResult(
        experiment=experiment,
        metrics=metrics,
        scene=scene,
        capture=cap,
        frames=frames,
        detection=detection,
        baseline=baseline,
        truth=truth,
        truth_labels=truth_labels,
        speed_m_per_frame=speed,
        levels=levels,
    )


def write_outputs(result: ExperimentResult, out: Path) -> None:
    """Write a run's images and figures into ``out``, then its metrics.json (each atomically).

    scene.png (the first frame), hazard.png, ground_truth_hazard.png, baseline_hazard.png,
    figure.png (all of them with the max |D_phi| maps) and divergence.png (D_phi per direction).
    """
    import matplotlib.pyplot as plt

    experiment, detection, baseline = result.experiment, result.detection, result.baseline
    d_danger, _ = result.levels.thresholds_per_frame(result.speed_m_per_frame)
    score_maps = {
        "detector max|D_phi|": hazard_score(detection.divergence, detection.informative),
        "ground truth max|D_phi|": hazard_score(result.truth),
        "DIS baseline max|D_phi|": hazard_score(baseline.divergence, baseline.informative),
    }
    fig = _summary_figure(
        experiment,
        result.capture.rgb[0],
        {
            "detector hazard map": detection.labels,
            "ground-truth hazard map": result.truth_labels,
            "DIS baseline hazard map": baseline.labels,
        },
        score_maps,
        2.0 * d_danger,
    )
    write_png(out / "scene.png", result.capture.rgb[0])
    write_png(out / "hazard.png", hazard_image(detection.labels))
    write_png(out / "ground_truth_hazard.png", hazard_image(result.truth_labels))
    write_png(out / "baseline_hazard.png", hazard_image(baseline.labels))
    write_figure(out / "figure.png", fig)
    plt.close(fig)
    fig = _divergence_figure(
        experiment,
        {
            "detector": np.where(detection.informative, detection.divergence, np.nan),
            "ground truth": result.truth,
            "DIS": np.where(baseline.informative, baseline.divergence, np.nan),
        },
        detection.phis,
        2.0 * d_danger,
    )
    write_figure(out / "divergence.png", fig)
    plt.close(fig)
    write_json(out / "metrics.json", result.metrics)


def summary_line(experiment: Experiment, out: Path) -> str:
    """One line: the verdict and the checked metrics, read back from ``out/metrics.json``."""
    metrics = json.loads((Path(out) / "metrics.json").read_text())
    checks = ", ".join(
        f"{c['metric']} = {c['value'] if c['value'] is None else round(c['value'], 3)} "
        f"{c['comparison']} {c['threshold']}"
        for c in metrics["expected"]
    )
    verdict = "reproduced" if metrics["passed"] else "NOT reproduced"
    return f"{experiment.name} ({experiment.figure}): {verdict} ({checks}); wrote {out}"


def main(
    experiment: Experiment,
    description: str,
    argv: list[str] | None = None,
    *,
    worker: Worker | None = None,
) -> int:
    """Command line of an experiment script: parse, run, print the verdict.

    worker: a warm robots.worker.Worker to capture in (``python -m experiments all`` passes one).
    """
    args = parser(experiment, description).parse_args(argv)
    if args.verbose:
        from robots._output import set_verbose

        set_verbose(True)
    try:
        settings = settings_from_args(args)
        if args.gui:
            from experiments._video import check_gui

            check_gui()
        result = run(experiment, settings, progress=sys.stderr.isatty(), worker=worker)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    write_outputs(result, args.out)
    if args.video is not None or args.gui:
        from experiments import _video

        if args.video is not None:
            _video.write_video(
                args.video,
                result.scene,
                result.capture,
                result.frames,
                result.speed_m_per_frame,
                result.levels,
                worker=worker,
            )
        if args.gui:
            _video.replay_gui(result.scene, result.capture.q)
    metrics = result.metrics
    for check in metrics["expected"]:
        mark = "ok  " if check["passed"] else "FAIL"
        print(
            f"{mark} {check['metric']} = {check['value']} ({check['comparison']} "
            f"{check['threshold']})"
        )
    print(
        f"{experiment.name}: {'reproduced' if metrics['passed'] else 'NOT reproduced'}; wrote "
        f"{args.out}"
    )
    return 0
