"""The streaming command on a rendered clip: an approach to the bark, then a pan (results/stream/).

The arm carries the camera 3 mm / frame towards the paper's Fig. 2 scene (bark 0.35 m ahead,
wall 1.5 m) for ``--approach-frames`` frames, then pans at 0.15 deg / frame (1.6 px / frame at
the image centre) for ``--pan-frames`` frames. The clip is written as a video with
cv2.VideoWriter (MJPG, 30 fps) and run through ``python -m divergence.stream`` as a user would,
with the experiments' hazard levels turned into times: 0.5 m and 1 m at 3 mm / frame are 167
and 333 frames, 5.6 s and 11.1 s at 30 fps. Windows across the change of motion (part approach,
part pan) break the detector's assumption of a steady motion over the window; stream.json
reports them apart. Writes into --out: key frames of the overlay
(PNG), the command's summary.png and windows.jsonl, and stream.json: per window the centre
section's time to contact beside the analytic one (ground truth from the rendered depth and the
camera's exact motion, on the obstacle in the centre section), and the danger fraction.

    python -m experiments.stream_demo [--out results/stream]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

FPS = 30.0  # [frames / s] the clip's frame rate
SPEED = 0.003  # [m / frame] approach speed
PAN_RAD = np.deg2rad(0.15)  # [rad / frame]
WINDOW = 24  # [frames]
DANGER_TTC_S = 0.5 / SPEED / FPS  # [s] the experiments' 0.5 m danger distance at this speed
CAUTION_TTC_S = 1.0 / SPEED / FPS  # [s] the experiments' 1 m caution distance


def render_clip(approach_frames: int, pan_frames: int, *, worker=None):
    """The capture of the approach followed by the pan (one trajectory, one rig).

    ``worker``: a warm robots.worker.Worker to render in (the same frames as a fresh rig's).
    """
    from control import trajectories
    from robots.capture import Rig
    from robots.scene import fig2_scene

    start = trajectories.default_start_pose()
    forward = trajectories.forward(start, n_frames=approach_frames, speed_m_per_frame=SPEED)
    pan = trajectories.pan(
        forward.world_T_camera[-1], n_frames=pan_frames + 1, speed_rad_per_frame=PAN_RAD
    )
    poses = np.concatenate([forward.world_T_camera, pan.world_T_camera[1:]])
    clip = trajectories.CameraTrajectory(world_T_camera=poses, kind="sequence")
    scene = fig2_scene(camera_start_world_T_camera=start, obstacle_distance_m=0.35)
    with Rig(scene, worker=worker) as rig:
        return rig.capture(clip)


def _truth_ttc(cap, first: int) -> float | None:
    """Median analytic time to contact (s) on the obstacle in the centre section."""
    from divergence import ground_truth as gt
    from divergence.detector import DetectorParams, central_frames

    idx = [first + c for c in central_frames(WINDOW)]
    h, w = cap.grey.shape[1:]
    rows, cols = slice(round(h / 3), round(2 * h / 3)), slice(round(w / 3), round(2 * w / 3))
    truth = gt.accumulated_divergence(
        cap.depth_m, cap.intrinsics.K, cap.twists, DetectorParams().phis, frames=idx
    )
    on = (cap.segmentation[idx] == 1).all(axis=0)[rows, cols]
    d = truth.max(axis=0)[rows, cols][on]
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(1.0 / (FPS * d))) if d.size and on.mean() > 0.5 else None


def main(argv: list[str] | None = None, *, worker=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("results/stream"), help="output folder")
    parser.add_argument("--approach-frames", type=int, default=36, help="[frames] approach")
    parser.add_argument("--pan-frames", type=int, default=28, help="[frames] pan after it")
    args = parser.parse_args(argv)
    if args.approach_frames < WINDOW or args.pan_frames < 1:
        parser.error(f"--approach-frames must be >= {WINDOW} and --pan-frames >= 1")

    from divergence import stream

    cap = render_clip(args.approach_frames, args.pan_frames, worker=worker)
    n = cap.grey.shape[0]
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        clip = tmp / "clip.avi"
        height, width = cap.grey.shape[1:]
        writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (width, height))
        for frame in cap.rgb:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        command = [
            str(clip), "--out", str(tmp / "out"), "--hfov-deg", "30",
            "--danger-ttc-s", f"{DANGER_TTC_S:.4f}", "--caution-ttc-s", f"{CAUTION_TTC_S:.4f}",
            "--no-progress",
        ]  # fmt: skip
        code = stream.main(command)
        if code:
            return code
        records = [json.loads(s) for s in (tmp / "out" / "windows.jsonl").read_text().splitlines()]
        staging = tmp / "results"
        staging.mkdir()
        key = {
            "first_window": WINDOW - 1,
            "end_of_approach": args.approach_frames - 1,
            "window_across_the_change": args.approach_frames + WINDOW // 2,
            "pan_only_window": n - 1,
        }
        video = cv2.VideoCapture(str(tmp / "out" / "overlay.mp4"))
        frames = []
        while True:
            ok, image = video.read()
            if not ok:
                break
            frames.append(image)
        video.release()
        for name, index in key.items():
            cv2.imwrite(str(staging / f"frame_{index:03d}_{name}.png"), frames[index])
        shutil.copy(tmp / "out" / "summary.png", staging / "summary.png")
        shutil.copy(tmp / "out" / "windows.jsonl", staging / "windows.jsonl")
        rows = []
        for rec in records:
            in_approach = rec["last_frame"] < args.approach_frames
            rows.append(
                {
                    "first_frame": rec["first_frame"],
                    "last_frame": rec["last_frame"],
                    "part": "approach" if in_approach else "pan or mixed",
                    "centre_ttc_s": rec["region_ttc_s"][1][1],
                    "centre_ttc_truth_s": _truth_ttc(cap, rec["first_frame"])
                    if in_approach
                    else None,
                    "danger_fraction": rec["danger_fraction"],
                    "steer": rec["steer"]["direction"],
                }
            )
        approach = [r for r in rows if r["part"] == "approach" and r["centre_ttc_s"] is not None]
        errors = [abs(r["centre_ttc_s"] / r["centre_ttc_truth_s"] - 1) for r in approach]
        pan_only = [r for r in records if r["first_frame"] >= args.approach_frames]
        mixed = [r for r in records if r["first_frame"] < args.approach_frames <= r["last_frame"]]
        metrics = {
            "clip": {
                "approach_frames": args.approach_frames,
                "pan_frames": args.pan_frames,
                "speed_m_per_frame": SPEED,
                "pan_deg_per_frame": float(np.rad2deg(PAN_RAD)),
                "fps": FPS,
                "size": [width, height],
                "obstacle_distance_m": 0.35,
                "wall_distance_m": 1.5,
            },
            "command": "python -m divergence.stream CLIP --out OUT " + " ".join(command[3:]),
            "danger_ttc_s": DANGER_TTC_S,
            "caution_ttc_s": CAUTION_TTC_S,
            "approach_centre_ttc_max_rel_error": max(errors) if errors else None,
            "approach_centre_ttc_median_rel_error": float(np.median(errors)) if errors else None,
            "approach_windows_informative": f"{len(approach)} of "
            f"{sum(r['part'] == 'approach' for r in rows)}",
            "pan_only_windows": len(pan_only),
            "pan_only_max_danger_fraction": max(
                (r["danger_fraction"] for r in pan_only), default=None
            ),
            "mixed_windows": len(mixed),
            "mixed_max_danger_fraction": max((r["danger_fraction"] for r in mixed), default=None),
            "mixed_min_centre_ttc_s": min(
                (r["region_ttc_s"][1][1] for r in mixed if r["region_ttc_s"][1][1] is not None),
                default=None,
            ),
            "windows": rows,
        }
        (staging / "stream.json").write_text(json.dumps(metrics, indent=2) + "\n")
        # Copied beside --out, then swapped in: --out is never half-written.
        args.out.parent.mkdir(parents=True, exist_ok=True)
        sibling = args.out.with_name(f".{args.out.name}.tmp")
        old = args.out.with_name(f".{args.out.name}.old")
        for path in (sibling, old):
            shutil.rmtree(path, ignore_errors=True)
        shutil.copytree(staging, sibling)
        if args.out.exists():
            args.out.replace(old)
        sibling.replace(args.out)
        shutil.rmtree(old, ignore_errors=True)
    print(
        f"approach: centre TTC within {metrics['approach_centre_ttc_max_rel_error']:.3f} of the "
        f"truth ({metrics['approach_windows_informative']} windows); pan: danger at most "
        f"{metrics['pan_only_max_danger_fraction']}; wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
