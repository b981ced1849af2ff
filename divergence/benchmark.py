"""Time and score the directional-divergence detector against the DIS baseline, side by side.

Single-threaded (cv2.setNumThreads(1), OMP / OPENBLAS / MKL threads 1), in the same run, on the
same frames: a default forward sequence at 320 x 210 (docs/design.md §8). By default the sequence
is synthetic: the paper's Fig. 2 as two exact homography layers (a textured obstacle 0.35 m ahead,
a textured background at 1.5 m, approached at 3 mm / frame for 24 frames). ``--frames FILE.npz``
loads a rendered one instead: the ``capture.npz`` that ``python -m robots.capture --motion forward
--speed 0.003 --out DIR`` writes (keys ``grey``, ``K``, ``twists``, ``depth_m``, ``segmentation``),
or any file with ``frames``, ``K``, ``speed_m_per_frame`` or ``twists``, and for accuracy
``depth_m`` and ``obstacle`` (N, H, W) bool. This module never imports the simulator
(divergence/ sees frames and numbers only).

Accuracy, for both methods, against the analytic truth (divergence.ground_truth) accumulated over
the frames each one uses (the detector: its central frames; DIS: the first frame of every pair),
away from depth discontinuities: median |D - D_true| / D_true
on the obstacle away from its boundary, the fraction of those pixels labelled danger, and the
fraction of background pixels away from boundaries labelled danger; and, on pure pan, tilt and
roll sequences, the fractions of the image labelled danger and caution.

The streaming detector (divergence.stream) is timed in the same rounds: each round pushes the
next 8 frames of a long synthetic approach (48 frames at 2 mm / frame, played forwards and
backwards) into one StreamingDetector (window N, stride 1, and stride 8), so its figure is the
steady state, flow re-estimations included; ``ratio_stream_to_baseline`` is its time per new
frame over the DIS baseline's per frame pair.

    python -m divergence.benchmark [--out results/benchmark/benchmark.json] [--repeats 15]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from divergence import _synthetic  # noqa: E402
from divergence import ground_truth as gt  # noqa: E402
from divergence.baseline import detect_dis, dis_flows  # noqa: E402
from divergence.detection import Detection  # noqa: E402
from divergence.detector import DetectorParams, central_frames, detect  # noqa: E402
from divergence.hazard import Hazard  # noqa: E402
from divergence.scoring import interior  # noqa: E402
from divergence.stream import FLOW_EVERY, StreamingDetector  # noqa: E402

DEFAULT_OUT = Path("results/benchmark/benchmark.json")
# Frames pushed into the stream per timed round: a multiple of the stream's flow re-estimation
# period (4) and of the larger stride timed (8), so that every round is the same steady state.
STREAM_PUSHES = 8


def forward_accuracy(
    det: Detection,
    depth_m: np.ndarray,
    obstacle: np.ndarray,
    twists: np.ndarray,
    k_matrix: np.ndarray,
    frames: range | list[int],
    boundary_px: int,
) -> dict[str, float]:
    """Forward-motion scores of one Detection against the accumulated analytic ground truth.

    ``depth_m`` (N, H, W), ``obstacle`` (N, H, W) bool, ``twists`` (N - 1, 6); the truth is
    :func:`divergence.ground_truth.accumulated_divergence` over ``frames`` (NaN at depth
    discontinuities). Obstacle interior: on the obstacle in every one of ``frames`` and at least
    ``boundary_px`` from the background (:func:`divergence.scoring.interior`) and from the image
    border; background interior likewise.
    """
    idx = list(frames)
    truth = gt.accumulated_divergence(depth_m, k_matrix, twists, det.phis, frames=idx)
    height, width = obstacle.shape[1:]
    inner = np.zeros((height, width), bool)
    inner[boundary_px : height - boundary_px, boundary_px : width - boundary_px] = True
    on = interior(obstacle[idx].all(axis=0), boundary_px) & inner
    off = interior((~obstacle[idx]).all(axis=0), boundary_px) & inner
    ok = det.informative & on[None] & np.isfinite(truth)
    errors = np.abs(det.divergence[ok] - truth[ok]) / np.abs(truth[ok])
    return {
        "obstacle_median_rel_error": float(np.median(errors)) if errors.size else float("nan"),
        "obstacle_danger_fraction": float((det.labels[on] == Hazard.DANGER).mean()),
        "background_danger_fraction": float((det.labels[off] == Hazard.DANGER).mean()),
        "obstacle_informative_fraction": float(ok.sum() / max(1, on.sum() * len(det.phis))),
        "obstacle_pixels": int(on.sum()),
        "background_pixels": int(off.sum()),
    }


def rotation_fractions(det: Detection) -> dict[str, float]:
    return {
        "danger_fraction": float((det.labels == Hazard.DANGER).mean()),
        "caution_fraction": float((det.labels == Hazard.CAUTION).mean()),
    }


def _interleaved_times(fns: dict, repeats: int) -> dict[str, np.ndarray]:
    """Wall times (s) of each function over ``repeats`` rounds, the runs interleaved (a, b, c,
    a, b, c, ...) so that a shared machine's drift falls on all of them alike; one warm-up run
    each first (compilation, allocations, OpenCV's first-call costs)."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: np.asarray(t) for name, t in times.items()}


def _rotation_sequences(k_matrix, n_frames, width, height, seed):
    tex = _synthetic.texture(seed + 5, (height + 200, width + 200))
    rate = 1.5 / k_matrix[0, 0]  # 1.5 px / frame at the image centre
    motions = {
        "pan": ((0.0, 1.0, 0.0), rate),
        "tilt": ((1.0, 0.0, 0.0), rate),
        "roll": ((0.0, 0.0, 1.0), np.deg2rad(0.4)),
    }
    return {
        name: _synthetic.render(
            _synthetic.rotation_homographies(k_matrix, n_frames, axis, omega),
            tex,
            width,
            height,
            (100.0, 100.0),
        )
        for name, (axis, omega) in motions.items()
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    parser.add_argument("--frames", type=Path, default=None, help="a rendered sequence (.npz)")
    parser.add_argument("--repeats", type=int, default=15, help="timed repetitions (median)")
    parser.add_argument("--n-frames", type=int, default=24, help="frames of the synthetic sequence")
    parser.add_argument("--speed", type=float, default=0.003, help="[m / frame] synthetic speed")
    parser.add_argument("--seed", type=int, default=0, help="texture seed of the synthetic scene")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    cv2.setNumThreads(1)

    capture_settings = None
    if args.frames is not None:
        data = dict(np.load(args.frames))
        source = f"loaded from {args.frames}"
        capture_json = args.frames.parent / "capture.json"
        if capture_json.exists():  # written by robots.capture beside capture.npz
            capture_settings = json.loads(capture_json.read_text()).get("settings")
        if "frames" not in data and "grey" in data:  # a robots.capture capture.npz
            data["frames"] = data["grey"]
        if "obstacle" not in data and "segmentation" in data:
            data["obstacle"] = data["segmentation"] == 1
        if "speed_m_per_frame" in data:
            speed = float(data["speed_m_per_frame"])
        elif "twists" in data:
            speed = float(np.mean(data["twists"][:, 2]))  # forward: translation along +z
        else:
            parser.error(f"{args.frames} holds neither speed_m_per_frame nor twists")
    else:
        data = _synthetic.two_plane_approach(
            n_frames=args.n_frames, speed_m_per_frame=args.speed, seed=args.seed
        )
        source = (
            "synthetic: two fronto-parallel homography layers (obstacle 0.35 m, background 1.5 m), "
            "no renderer"
        )
        speed = args.speed
        data["twists"] = np.tile([0.0, 0.0, speed, 0.0, 0.0, 0.0], (args.n_frames - 1, 1))
    frames = np.asarray(data["frames"], dtype=np.float32)
    k_matrix = np.asarray(data["K"], dtype=np.float64)
    n_frames, height, width = frames.shape
    params = DetectorParams()

    streams = {stride: _stream_runner(n_frames, stride, args.seed) for stride in (1, 8)}
    timed = _interleaved_times(
        {
            "detector": lambda: detect(frames, k_matrix, speed_m_per_frame=speed),
            "baseline": lambda: detect_dis(frames, k_matrix, speed_m_per_frame=speed),
            "flow": lambda: dis_flows(frames),
            "stream": streams[1],
            "stream_stride_8": streams[8],
        },
        args.repeats,
    )
    stream_s = float(np.median(timed["stream"])) / STREAM_PUSHES
    stream8_s = float(np.median(timed["stream_stride_8"])) / STREAM_PUSHES
    pair_s = float(np.median(timed["baseline"])) / (n_frames - 1)
    stream_round = np.quantile(
        timed["stream"] / timed["baseline"] * (n_frames - 1) / STREAM_PUSHES, [0.25, 0.5, 0.75]
    )
    det_s, dis_s, flow_s = (float(np.median(timed[k])) for k in ("detector", "baseline", "flow"))
    # The ratio within each round (the two runs a few tens of ms apart) spreads less than the
    # times themselves on a machine whose speed drifts; its quartiles say how firm the ratio is.
    round_ratio = np.quantile(timed["detector"] / timed["baseline"], [0.25, 0.5, 0.75])

    det = detect(frames, k_matrix, speed_m_per_frame=speed)
    base = detect_dis(frames, k_matrix, speed_m_per_frame=speed)
    accuracy: dict[str, dict] = {"detector": {}, "dis_baseline": {}}
    if all(key in data for key in ("depth_m", "obstacle", "twists")):
        boundary = params.window_px // 2 + 4
        depth, obstacle = np.asarray(data["depth_m"]), np.asarray(data["obstacle"], bool)
        twists = np.asarray(data["twists"])
        accuracy["detector"]["forward"] = forward_accuracy(
            det, depth, obstacle, twists, k_matrix, central_frames(n_frames), boundary
        )
        accuracy["dis_baseline"]["forward"] = forward_accuracy(
            base, depth, obstacle, twists, k_matrix, range(n_frames - 1), boundary
        )
    for name, seq in _rotation_sequences(k_matrix, n_frames, width, height, args.seed).items():
        accuracy["detector"][name] = rotation_fractions(
            detect(seq, k_matrix, speed_m_per_frame=speed)
        )
        accuracy["dis_baseline"][name] = rotation_fractions(
            detect_dis(seq, k_matrix, speed_m_per_frame=speed)
        )

    result = {
        "detector_ms_per_frame": 1e3 * det_s / n_frames,
        "baseline_ms_per_frame": 1e3 * dis_s / n_frames,
        "dis_flow_only_ms_per_frame": 1e3 * flow_s / n_frames,
        "ratio_detector_to_baseline": det_s / dis_s,
        "ratio_detector_to_dis_flow_only": det_s / flow_s,
        "ratio_per_round_quartiles": [float(q) for q in round_ratio],
        "stream_ms_per_frame": 1e3 * stream_s,
        "stream_stride_8_ms_per_frame": 1e3 * stream8_s,
        "baseline_ms_per_frame_pair": 1e3 * pair_s,
        "ratio_stream_to_baseline": stream_s / pair_s,
        "ratio_stream_to_baseline_per_round_quartiles": [float(q) for q in stream_round],
        "stream_setting": f"window {n_frames}, stride 1 (and 8), coarse flow re-estimated every "
        f"{FLOW_EVERY} frames, one thread, steady state ({STREAM_PUSHES} frames per round)",
        "detector_ms_per_frame_range": [
            1e3 * float(t) / n_frames for t in _range(timed["detector"])
        ],
        "baseline_ms_per_frame_range": [
            1e3 * float(t) / n_frames for t in _range(timed["baseline"])
        ],
        "size": [width, height],
        "frames": n_frames,
        "threads": 1,
        "repeats": args.repeats,
        "speed_m_per_frame": speed,
        "sequence": source,
        "rotation_sequences": "synthetic rotation homographies H = K R K^-1 (1.5 px / frame pan "
        "and tilt at the centre, 0.4 deg / frame roll), same size and frame count",
        "accuracy": accuracy,
        "detector_params": {k: getattr(params, k) for k in params.__dataclass_fields__},
        "capture_settings": capture_settings,
        "machine": {
            "python": platform.python_version(),
            "opencv": cv2.__version__,
            "cpu_count": os.cpu_count(),
            # Shared machines drift: the load during the run, for reading the absolute times.
            "load_average_1_5_15_min": list(os.getloadavg()),
        },
    }
    _print_table(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=float) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return result


def _stream_runner(window: int, stride: int, seed: int):
    """A function pushing the next STREAM_PUSHES frames of a long approach into one stream
    (warmed up by the first call, which fills the window)."""
    data = _synthetic.two_plane_approach(n_frames=48, speed_m_per_frame=0.002, seed=seed)
    seq = data["frames"]
    order = np.concatenate([np.arange(48), np.arange(46, 0, -1)])  # forwards, then back
    stream = StreamingDetector(data["K"], fps=30.0, window=window, stride=stride)
    state = {"i": 0}
    for _ in range(window - STREAM_PUSHES):  # with the warm-up call: a full window
        stream.push(seq[order[state["i"]]])
        state["i"] += 1

    def run() -> None:
        for _ in range(STREAM_PUSHES):
            stream.push(seq[order[state["i"] % order.size]])
            state["i"] += 1

    return run


def _range(times: np.ndarray) -> tuple[float, float]:
    return float(times.min()), float(times.max())


def _print_table(result: dict) -> None:
    w, h = result["size"]
    print(f"{w} x {h}, {result['frames']} frames, 1 thread, median of {result['repeats']}")
    print(f"  sequence: {result['sequence']}")
    print(f"  {'':34s}{'detector':>12s}{'DIS baseline':>14s}")
    print(
        f"  {'ms / frame':34s}{result['detector_ms_per_frame']:12.3f}"
        f"{result['baseline_ms_per_frame']:14.3f}"
        f"   (DIS flow alone {result['dis_flow_only_ms_per_frame']:.3f})"
    )
    det, base = result["accuracy"]["detector"], result["accuracy"]["dis_baseline"]
    rows = []
    if "forward" in det:
        for key in (
            "obstacle_median_rel_error",
            "obstacle_danger_fraction",
            "background_danger_fraction",
        ):
            rows.append((f"forward {key}", det["forward"][key], base["forward"][key]))
    for motion in ("pan", "tilt", "roll"):
        for key in ("danger_fraction", "caution_fraction"):
            rows.append((f"{motion} {key}", det[motion][key], base[motion][key]))
    for name, a, b in rows:
        print(f"  {name:34s}{a:12.4f}{b:14.4f}")
    print(
        f"  stream (window {result['frames']}, stride 1): {result['stream_ms_per_frame']:.3f} ms / "
        f"new frame (stride 8: {result['stream_stride_8_ms_per_frame']:.3f}); DIS baseline "
        f"{result['baseline_ms_per_frame_pair']:.3f} ms / frame pair; ratio "
        f"{result['ratio_stream_to_baseline']:.3f}"
    )
    q25, q50, q75 = result["ratio_per_round_quartiles"]
    print(
        f"  ratio detector / baseline: {result['ratio_detector_to_baseline']:.3f} "
        f"(per round: median {q50:.3f}, quartiles {q25:.3f}-{q75:.3f})"
    )


if __name__ == "__main__":
    main()
