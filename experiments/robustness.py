"""Robustness curves: how the scored figures of Figs. 3-6 degrade with noise, speed, distance,
texture and the number of frames.

For each motion (forward, Fig. 3; parallel, Fig. 4; pan, Fig. 5; tilt and roll, Fig. 6) and each
axis, one setting is varied from the experiment's default (everything else at its default) and the
experiment (experiments._harness) is run for --seeds seeds per point; the detector, the DIS
baseline and the ground truth are scored on the same frames. Axes:

- ``noise``: additive Gaussian image noise, grey levels;
- ``speed``: image motion in px/frame, the largest over the run of any visible point of the
  obstacle or the wall (``experiments._harness.predicted_max_image_motion_px``, the figure the
  pipeline checks against the detector's limit), turned into the motion's speed by bisection
  from the pinhole model's first guess at the start (parallel ``v = u Z / f``, forward
  ``v = u Z^2 / (f R)`` and roll ``omega = u Z / (f R)`` at the obstacle's corner, ``R`` its
  distance from the optical axis, pan and tilt ``omega = u / f``; ``f`` focal length in px,
  ``Z`` the obstacle distance). A forward run's image motion grows as the camera closes in, so
  its start's is lower;
- ``distance``: the obstacle's distance, metres;
- ``texture``: the obstacle's texture family;
- ``frames``: the number of frames captured and accumulated.

Figures per source: obstacle danger recall, background danger rate, boundary-to-interior flag
ratio, interior danger rate, danger and caution fractions, and the median relative error of D on
the obstacle (detector and DIS). A setting the pipeline refuses (for example image motion beyond
what the detector handles) is an ``error`` job, counted at its point. Each point gives the mean
over seeds and a 95 % interval of the mean (Student t); ``breakdown`` says, per motion and axis,
at which values the detector's mean meets the motion's expected pattern (experiments._harness
PATTERNS) and at which it does not.

The jobs run on the sweep engine (experiments._sweep), resumable from OUT/runs.jsonl. Writes
OUT/summary.json and one PNG per motion (OUT/<motion>.png).

Run: `python -m experiments.robustness [--seeds N] [--motions M,...] [--axes A,...] [--grid
full|tiny] [--workers N | --scheduler ADDRESS] [--out DIR] [--restart]`.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments import _harness
from experiments._sweep import (
    RUNS_FILE,
    Job,
    add_engine_flags,
    add_resume_flags,
    check_resume_flags,
    engine_from_args,
    recorded_runs,
    run_jobs,
    warm_worker,
)
from robots.textures import TEXTURE_FAMILIES

MOTIONS = ("forward", "parallel", "pan", "tilt", "roll")
AXES = ("noise", "speed", "distance", "texture", "frames")
SOURCES = ("detector", "dis", "ground_truth")
GRIDS = {
    "full": {
        "noise": [0.0, 1.0, 2.0, 4.0, 6.0, 8.0],  # [grey levels]
        "speed": [0.25, 0.5, 1.0, 1.5, 2.0],  # [px/frame]
        "distance": [0.25, 0.3, 0.35, 0.45, 0.6],  # [m]
        "texture": list(TEXTURE_FAMILIES),
        "frames": [5, 8, 12, 24, 48],  # [-]
    },
    "tiny": {
        "noise": [0.0, 8.0],
        "speed": [0.25, 1.0],
        "distance": [0.35, 0.6],
        "texture": list(TEXTURE_FAMILIES[:2]),
        "frames": [5, 12],
    },
}
METRICS = (
    "obstacle_danger_recall",
    "background_danger_rate",
    "boundary_to_interior_flag_ratio",
    "interior_danger_rate",
    "danger_fraction",
    "caution_fraction",
    "median_relative_error",
)


def _experiment(motion: str) -> _harness.Experiment:
    return importlib.import_module(f"experiments.{motion}").EXPERIMENT


def speed_for_image_motion(motion: str, px_per_frame: float, distance_m: float) -> float:
    """The motion's speed (m/frame or deg/frame) that moves the obstacle ``px_per_frame`` px/frame.

    Pinhole model at the default image size and field of view; see the module docstring.
    """
    d = _harness.Settings()
    f = (d.width / 2) / math.tan(math.radians(_harness.HFOV_DEG) / 2)  # [px]
    corner = math.hypot(_harness.OBSTACLE_SIZE_M[0] / 2, _harness.OBSTACLE_SIZE_M[1] / 2)  # [m]
    if motion == "parallel":
        return px_per_frame * distance_m / f
    if motion == "forward":
        return px_per_frame * distance_m**2 / (f * corner)
    if motion == "roll":
        return math.degrees(px_per_frame * distance_m / (f * corner))
    if motion in ("pan", "tilt"):
        return math.degrees(px_per_frame / f)
    raise ValueError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")


def speed_for_max_image_motion(
    motion: str, px_per_frame: float, settings: _harness.Settings
) -> float:
    """The largest speed (m/frame or deg/frame) at which no visible scene point moves more than
    ``px_per_frame`` px between frames anywhere along the run of ``settings``.

    The image motion is ``experiments._harness.predicted_max_image_motion_px`` of the run's
    scene and trajectory (geometry only), found to within 1e-9 of the speed by bisection
    between 0 and a bracket grown from :func:`speed_for_image_motion`.
    """
    from dataclasses import replace

    from control.trajectories import default_start_pose
    from robots.camera import Intrinsics
    from robots.scene import fig2_scene

    if not (math.isfinite(px_per_frame) and px_per_frame > 0):
        raise ValueError(f"image motion must be positive, got {px_per_frame!r} px/frame")
    experiment = _experiment(motion)
    start = default_start_pose()
    scene = fig2_scene(
        camera_start_world_T_camera=start,
        obstacle_distance_m=settings.obstacle_distance_m,
        texture=settings.texture,
        seed=settings.seed,
        obstacle_size_m=_harness.OBSTACLE_SIZE_M,
    )
    intrinsics = Intrinsics.from_fov(settings.width, settings.height, _harness.HFOV_DEG)

    def image_motion(speed: float) -> float:
        trajectory = _harness.make_trajectory(experiment, replace(settings, speed=speed), start)
        return _harness.predicted_max_image_motion_px(scene, trajectory.world_T_camera, intrinsics)

    low, high = 0.0, speed_for_image_motion(motion, px_per_frame, settings.obstacle_distance_m)
    for _ in range(60):
        if image_motion(high) > px_per_frame:
            break
        low, high = high, 2.0 * high
    else:
        raise ValueError(f"no {motion} speed moves the image {px_per_frame} px/frame")
    while high - low > 1e-9 * high:
        middle = 0.5 * (low + high)
        if image_motion(middle) > px_per_frame:
            high = middle
        else:
            low = middle
    return low


def settings_at(motion: str, axis: str, value, seed: int) -> _harness.Settings:
    """The experiment's settings with one axis moved to ``value``."""
    base = _harness.Settings(seed=seed, speed=_experiment(motion).speed_default)
    if axis == "noise":
        return _replace(base, noise_sigma_grey=float(value))
    if axis == "speed":
        return _replace(base, speed=speed_for_max_image_motion(motion, float(value), base))
    if axis == "distance":
        return _replace(base, obstacle_distance_m=float(value))
    if axis == "texture":
        return _replace(base, texture=str(value))
    if axis == "frames":
        return _replace(base, frames=int(value))
    raise ValueError(f"unknown axis {axis!r}; expected one of {', '.join(AXES)}")


def _replace(settings: _harness.Settings, **changes) -> _harness.Settings:
    from dataclasses import replace

    return replace(settings, **changes)


def robustness_jobs(
    motions: tuple[str, ...], axes: tuple[str, ...], seeds: int, grid: str = "full"
) -> list[Job]:
    """One job per (motion, axis, value, seed); seeds 0 .. seeds - 1 at every point.

    Ordered motion, axis, seed, then value (the frame counts longest first), so the jobs that
    can share a capture (``CaptureCache``) follow each other.
    """
    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    if grid not in GRIDS:
        raise ValueError(f"--grid must be one of {', '.join(GRIDS)}, got {grid!r}")
    jobs = []
    for motion in motions:
        for axis in axes:
            values = GRIDS[grid][axis]
            if axis == "frames":
                values = sorted(values, reverse=True)
            for seed in range(seeds):
                for value in values:
                    jobs.append(
                        Job(
                            key=f"{motion}/{axis}/{value}/{seed:03d}",
                            seed=seed,
                            policy=motion,
                            settings={"motion": motion, "axis": axis, "value": value},
                        )
                    )
    return jobs


def _figures(scores: dict, truth: bool = False) -> dict:
    out = {m: scores.get(m) for m in METRICS if m != "median_relative_error"}
    if truth:
        out["boundary_to_interior_flag_ratio"] = _harness._ratio(
            scores.get("boundary_flag_rate"), scores.get("interior_flag_rate")
        )
        out["interior_danger_rate"] = None
    else:
        out["median_relative_error"] = scores["divergence_error_obstacle"]["median_relative_error"]
    return out


def scene_of(job: Job) -> str:
    """Jobs of one motion, axis and seed share their scene (but on the distance and texture axes)
    and run on one worker in turn."""
    s = job.settings
    return f"{s['motion']}/{s['axis']}/{job.seed}"


_PER_FRAME = (
    "grey",
    "rgb",
    "depth_m",
    "segmentation",
    "world_T_camera",
    "q",
    "ik_position_error_m",
    "ik_orientation_error_deg",
    "fk_disagreement_m",
    "contacts",
    "min_clearance_m",
    "robot_pixels",
    "robot_links_in_view",
)


def first_frames(cap, n: int):
    """The capture of the first ``n`` frames of ``cap`` (its arrays cut; the timings kept).

    A capture is made frame by frame (IK from the previous frame, each frame rendered on its
    own), so the first n frames of a longer capture along the same poses are the capture of
    those n poses (tested: bit-identical).
    """
    from dataclasses import replace

    if not 2 <= n <= cap.n_frames:
        raise ValueError(f"n must be 2..{cap.n_frames} frames, got {n}")
    cut = {k: None if getattr(cap, k) is None else getattr(cap, k)[:n] for k in _PER_FRAME}
    return replace(cap, twists=cap.twists[: n - 1], **cut)


class CaptureCache:
    """The captures of this process's last scene, reused by the next jobs that need them.

    The noise points of one motion and seed see the same frames (noise is added after the
    capture) and the frame-count points see the first frames of the longest: those jobs run one
    after the other on one worker (``scene_of``), longest first (``robustness_jobs``), and this
    cache hands each the capture it would have made. Only equal scenes, intrinsics and workers
    and exactly equal poses count (``numpy.array_equal``).
    """

    def __init__(self) -> None:
        self._key = None
        self._cap = None
        self.hits = 0  # captures handed out from the cache
        self.misses = 0  # captures made

    def __call__(self, scene, trajectory, *, intrinsics, progress=False, worker=None):
        from robots.capture import capture

        poses = np.asarray(trajectory.world_T_camera)
        key = (scene, intrinsics, id(worker))
        cap = self._cap
        if (
            cap is not None
            and self._key == key
            and poses.shape[0] <= cap.n_frames
            and np.array_equal(cap.world_T_camera[: poses.shape[0]], poses)
        ):
            self.hits += 1
            return cap if poses.shape[0] == cap.n_frames else first_frames(cap, poses.shape[0])
        cap = capture(scene, trajectory, intrinsics=intrinsics, progress=progress, worker=worker)
        self._key, self._cap = key, cap
        self.misses += 1
        return cap


_CACHE = CaptureCache()  # this process's


def robustness_job(job: Job) -> dict:
    """One experiment run; the scored figures of the detector, the DIS baseline and the truth.

    Runs in this process's warm rig (experiments._sweep.warm_worker) with its capture cache, and
    writes no figures: the same metrics as ``experiments._harness.run`` alone.
    """
    s = job.settings
    experiment = _experiment(s["motion"])
    settings = settings_at(s["motion"], s["axis"], s["value"], job.seed)
    metrics = _harness.run(  # computed only: nothing is written
        experiment, settings, worker=warm_worker(), capture_fn=_CACHE
    ).metrics
    return {
        "outcome": "passed" if metrics["passed"] else "failed",
        "metrics": {
            "detector": _figures(metrics),
            "dis": _figures(metrics["baseline"]),
            "ground_truth": _figures(metrics["ground_truth"], truth=True),
            "speed": settings.speed,
        },
    }


def mean_interval(values: list[float], confidence: float = 0.95) -> dict:
    """Mean and Student-t interval of the mean of the finite ``values`` (None if there are none)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": None, "low": None, "high": None}
    mean = float(x.mean())
    if x.size == 1:
        return {"n": 1, "mean": mean, "low": None, "high": None}
    half = float(stats.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return {"n": int(x.size), "mean": mean, "low": mean - half, "high": mean + half}


def _number(value) -> float | None:
    if value is None:
        return None
    if isinstance(value, str):  # "inf": a ratio over zero interior flags
        return math.inf if value == "inf" else None
    return float(value)


def _meets(pattern: str, figures: dict) -> bool | None:
    ok = True
    for metric, op, threshold in _harness.PATTERNS[pattern]:
        value = figures.get(metric)
        if value is None:
            return None
        ok &= value >= threshold if op == ">=" else value <= threshold
    return bool(ok)


def summarise(records: list[dict]) -> dict:
    """Per motion, axis and value: each source's figures (mean, 95 % interval) and the breakdown."""
    curves: dict = {}
    for r in records:
        s = r["settings"]
        point = curves.setdefault(s["motion"], {}).setdefault(s["axis"], {})
        point.setdefault(str(s["value"]), []).append(r)
    out: dict = {}
    for motion, axes in curves.items():
        pattern = _experiment(motion).pattern
        out[motion] = {"pattern": pattern, "axes": {}}
        for axis, points in axes.items():
            rows, meets, truth_meets = [], {}, {}
            order = list(points.items())  # textures as drawn; numbers ascending
            if axis != "texture":
                order.sort(key=lambda kv: float(kv[1][0]["settings"]["value"]))
            for value, rs in order:
                ok = [r for r in rs if r["outcome"] != "error"]
                row = {
                    "value": rs[0]["settings"]["value"],
                    "runs": len(rs),
                    "errors": sum(r["outcome"] == "error" for r in rs),
                    "error_messages": sorted({r["error"] for r in rs if r["error"]}),
                }
                for source in SOURCES:
                    row[source] = {
                        m: mean_interval([_number(r["metrics"][source].get(m)) for r in ok])
                        for m in METRICS
                    }
                means = {m: row["detector"][m]["mean"] for m in METRICS}
                meets[value] = False if row["errors"] == len(rs) else _meets(pattern, means)
                truth = {m: row["ground_truth"][m]["mean"] for m in METRICS}
                truth_meets[value] = None if row["errors"] == len(rs) else _meets(pattern, truth)
                rows.append(row)
            out[motion]["axes"][axis] = {
                "points": rows,
                "breakdown": {
                    "detector_meets_pattern_at": [k for k, v in meets.items() if v],
                    "detector_fails_pattern_at": [k for k, v in meets.items() if v is False],
                    # a pattern metric without a value (e.g. a ratio over no flags at all)
                    "detector_undetermined_at": [k for k, v in meets.items() if v is None],
                    # every run of the point refused by the pipeline (counted as failing)
                    "refused_at": [r["value"] for r in rows if r["errors"] == r["runs"]],
                    # the ground truth's own map against the same pattern (None: a metric the
                    # truth has no value of, such as the interior danger rate)
                    "ground_truth_meets_pattern_at": [k for k, v in truth_meets.items() if v],
                    "ground_truth_fails_pattern_at": [
                        k for k, v in truth_meets.items() if v is False
                    ],
                },
            }
    return out


_COLOURS = {"detector": "tab:green", "dis": "tab:orange", "ground_truth": "tab:blue"}
_UNITS = {
    "noise": "image noise [grey levels]",
    "speed": "image motion [px/frame]",
    "distance": "obstacle distance [m]",
    "texture": "texture family",
    "frames": "frames accumulated",
}


def _figure(motion: str, summary: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_data = summary["axes"]
    names = list(axes_data)
    fig, grid = plt.subplots(
        len(METRICS), len(names), figsize=(3.2 * len(names), 1.9 * len(METRICS)), squeeze=False
    )
    for j, axis in enumerate(names):
        points = axes_data[axis]["points"]
        categorical = axis == "texture"
        x = np.arange(len(points)) if categorical else np.array([p["value"] for p in points], float)
        for i, metric in enumerate(METRICS):
            ax = grid[i, j]
            for source in ("ground_truth", "dis", "detector"):  # the detector drawn on top
                cells = [p[source][metric] for p in points]
                mean = np.array([np.nan if c["mean"] is None else c["mean"] for c in cells])
                if np.all(np.isnan(mean)):
                    continue
                low = np.array([np.nan if c["low"] is None else c["low"] for c in cells])
                high = np.array([np.nan if c["high"] is None else c["high"] for c in cells])
                ax.plot(x, mean, "o-", ms=3, color=_COLOURS[source], label=source)
                ax.fill_between(x, low, high, color=_COLOURS[source], alpha=0.2, lw=0)
            if categorical:
                ax.set_xticks(x, [str(p["value"]) for p in points], fontsize=7)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(metric.replace("_", " "), fontsize=7)
            if i == len(METRICS) - 1:
                ax.set_xlabel(_UNITS[axis], fontsize=8)
    grid[0, 0].legend(fontsize=7)
    fig.suptitle(f"{motion}: mean over seeds and 95 % interval of the mean", fontsize=10)
    fig.tight_layout()
    return fig


def _parse(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    if text == "all":
        return allowed
    items = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    if not items or any(t not in allowed for t in items):
        raise ValueError(
            f"{what} must be 'all' or a comma list of {', '.join(allowed)}, got {text!r}"
        )
    return items


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.robustness",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--seeds", type=int, default=10, help="seeds per point (default: %(default)s)")
    ap.add_argument("--motions", default="all", help=f"'all' or of {', '.join(MOTIONS)}")
    ap.add_argument("--axes", default="all", help=f"'all' or of {', '.join(AXES)}")
    ap.add_argument(
        "--grid",
        default="full",
        choices=tuple(GRIDS),
        help="values per axis (default: %(default)s)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/robustness"),
        help="output folder (default: %(default)s)",
    )
    add_resume_flags(ap, summary="the summary and curves")
    add_engine_flags(ap)
    args = ap.parse_args(argv)
    try:
        motions = _parse(args.motions, MOTIONS, "--motions")
        axes = _parse(args.axes, AXES, "--axes")
        engine = engine_from_args(args)
        check_resume_flags(args)
        jobs = robustness_jobs(motions, axes, args.seeds, args.grid)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    if args.summary_only:
        records = recorded_runs(args.out, jobs)
    else:
        if args.restart:
            (args.out / RUNS_FILE).unlink(missing_ok=True)
        try:
            records = run_jobs(
                robustness_job, jobs, args.out, engine=engine, desc="robustness", group=scene_of
            )
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    if not records:
        print(f"error: no runs of this sweep in {args.out / RUNS_FILE}", file=sys.stderr)
        return 2
    summary = {
        "complete": len(records) == len(jobs),
        "jobs_planned": len(jobs),
        "command": (
            f"python -m experiments.robustness --seeds {args.seeds} --motions {args.motions} "
            f"--axes {args.axes} --grid {args.grid} --out {args.out}"
        ),
        "motions": summarise(records),
        "settings": {
            "seeds": args.seeds,
            "grid": {axis: GRIDS[args.grid][axis] for axis in axes},
            "motions": list(motions),
        },
        "sweep_seconds": None if args.summary_only else time.perf_counter() - started,
        "job_seconds": sum(r["duration_s"] for r in records),
        "jobs": len(records),
        "errors": sum(r["outcome"] == "error" for r in records),
    }
    import matplotlib.pyplot as plt

    for motion, data in summary["motions"].items():
        fig = _figure(motion, data)
        _harness.write_figure(args.out / f"{motion}.png", fig)
        plt.close(fig)
    _harness.write_json(args.out / "summary.json", summary)
    for motion, data in summary["motions"].items():
        for axis, a in data["axes"].items():
            b = a["breakdown"]
            print(
                f"{motion} / {axis}: detector meets the pattern at "
                f"{b['detector_meets_pattern_at']}, "
                f"not at {b['detector_fails_pattern_at']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
