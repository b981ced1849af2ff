"""What a captured frame costs with the arm's visual meshes always drawn, and drawn on demand.

``python -m robots.capture_benchmark [--frames N] [--rounds R] [--out FILE]``

One process, one warm client and one scene (the default gap layout of experiments.gap_run): a
forward capture of ``--frames`` frames is made ``--rounds`` times in each of two ways, alternating
so that both see the same machine load: ``always`` (the arm's visual body kept in the client, as
if every frame might show it) and ``on_demand`` (the default: the capture adds it only when the
arm's frustum test says it may be in view, robots.arm.set_arm_visible). The frames of both are
checked to be identical. Printed and written as JSON (``--out``): CPU and wall milliseconds per
frame of each way (median over rounds), the ratio always / on demand, and the renderer's stage
times per frame. CPU time (``time.process_time``) is the steadier measure on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def _capture_ms(rig, trajectory, *, always: bool) -> tuple[float, float, np.ndarray]:
    from robots import arm as robot_arm
    from robots import capture as capture_module

    shown = capture_module.set_arm_visible
    if always:
        robot_arm.set_arm_visible(rig.bullet_arm, True)
        capture_module.set_arm_visible = lambda arm, visible: None  # keep the meshes in
    try:
        rig.q = None  # every round starts from the same IK seed
        cpu, wall = time.process_time(), time.perf_counter()
        cap = rig.capture(trajectory)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        capture_module.set_arm_visible = shown
    n = trajectory.n_frames
    return 1e3 * cpu / n, 1e3 * wall / n, cap.grey


def measure(*, frames: int = 24, rounds: int = 5) -> dict:
    """Per-frame capture time both ways, alternating ``rounds`` times; see the module docstring."""
    if frames < 2 or rounds < 1:
        raise ValueError(f"need frames >= 2 and rounds >= 1, got {frames} and {rounds}")
    from control import trajectories
    from experiments.gap_run import GapSettings, build_scene
    from robots.camera import Intrinsics
    from robots.capture import Rig

    start = trajectories.default_start_pose()
    scene = build_scene(GapSettings(), start)
    trajectory = trajectories.forward(start, n_frames=frames, speed_m_per_frame=0.01)
    intrinsics = Intrinsics.from_fov(320, 210, 60.0)
    times: dict[str, list[tuple[float, float]]] = {"always": [], "on_demand": []}
    stages: dict[str, dict[str, float]] = {}
    with Rig(scene, intrinsics=intrinsics) as rig:
        _capture_ms(rig, trajectory, always=False)  # warm-up: kernels, buffers, caches
        reference = None
        for _ in range(rounds):
            for way in ("always", "on_demand"):
                before = dict(rig.renderer.stage_seconds)
                cpu, wall, grey = _capture_ms(rig, trajectory, always=way == "always")
                if reference is None:
                    reference = grey
                elif not np.array_equal(grey, reference):
                    raise RuntimeError("the two ways rendered different frames")
                times[way].append((cpu, wall))
                after = rig.renderer.stage_seconds
                for stage, seconds in after.items():
                    per_frame = 1e3 * (seconds - before.get(stage, 0.0)) / frames
                    stages.setdefault(way, {}).setdefault(stage, 0.0)
                    stages[way][stage] += per_frame / rounds
    result = {
        "frames": frames,
        "rounds": rounds,
        "size_px": [intrinsics.width, intrinsics.height],
        "frames_identical": True,
    }
    for way, rows in times.items():
        result[f"{way}_cpu_ms_per_frame"] = statistics.median(r[0] for r in rows)
        result[f"{way}_wall_ms_per_frame"] = statistics.median(r[1] for r in rows)
        result[f"{way}_render_stages_wall_ms_per_frame"] = stages[way]
    result["ratio_cpu_always_to_on_demand"] = (
        result["always_cpu_ms_per_frame"] / result["on_demand_cpu_ms_per_frame"]
    )
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=24, help="frames per capture [frames]")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds of both ways")
    ap.add_argument("--out", type=Path, default=None, help="write the result here (JSON)")
    args = ap.parse_args(argv)
    try:
        result = measure(frames=args.frames, rounds=args.rounds)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        from divergence.files import write_atomically

        write_atomically(args.out, lambda path: path.write_text(text + "\n"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
