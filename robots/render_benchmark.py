"""Renderer benchmark: ms per frame and sub-pixel flicker of the Fig. 2 scene, per backend.

``python -m robots.render_benchmark [--backends tiny egl] [--supersample 1 2 3] [--frames N]
[--out FILE]`` renders the Fig. 2 scene with each backend and supersampling factor, times
``--frames`` frames of a forward move after a warm-up render, measures the flicker of a
quarter-pixel camera move on three planes (:func:`robots.flicker.subpixel_flicker`) and prints
the results as JSON (docs/rendering.md has the measured values).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from divergence.files import write_bytes_atomically
from robots.camera import Intrinsics, look_along_x_pose
from robots.flicker import subpixel_flicker
from robots.render import Renderer, connect, egl_available
from robots.scene import build_scene, fig2_scene


def benchmark(
    backends: tuple[str, ...], supersamples: tuple[int, ...], frames: int
) -> list[dict[str, object]]:
    """Render ms per frame and sub-pixel flicker of the Fig. 2 scene per backend / supersample."""
    intrinsics = Intrinsics.default()
    start = look_along_x_pose((0.0, 0.0, 0.5))
    views = {  # name: (camera position, depth of the plane seen in the centre)
        "bark_0.35m": ((0.0, 0.0, 0.5), 0.35),
        "bark_0.10m": ((0.25, 0.0, 0.5), 0.10),
        "wall_1.5m": ((0.0, 0.4, 0.5), 1.5),
    }
    centre = (slice(40, 170), slice(80, 240))
    results = []
    for backend in backends:
        if backend == "egl" and not egl_available():
            continue
        with tempfile.TemporaryDirectory() as asset_dir, connect(renderer=backend) as client_id:
            t0 = time.perf_counter()
            bodies = build_scene(
                client_id, fig2_scene(camera_start_world_T_camera=start), asset_dir=Path(asset_dir)
            )
            build_s = time.perf_counter() - t0
            for s in supersamples:
                renderer = Renderer(client_id, intrinsics, bodies, supersample=s, backend=backend)
                renderer.render(start)  # warm-up: first renders set up buffers
                t0 = time.perf_counter()
                for i in range(frames):
                    pose = start.copy()
                    pose[:3, 3] += pose[:3, 2] * 0.002 * i
                    renderer.render(pose)
                ms = 1000.0 * (time.perf_counter() - t0) / frames
                flicker = {}
                for name, (position, depth) in views.items():
                    pose = look_along_x_pose(position)
                    moved = pose.copy()
                    moved[:3, 3] += moved[:3, 0] * 0.25 * depth / intrinsics.fx
                    before, after = renderer.render(pose), renderer.render(moved)
                    flicker[name] = round(
                        subpixel_flicker(before.grey, after.grey, 0.25, region=centre), 4
                    )
                    flicker[name + "_unsmoothed"] = round(
                        subpixel_flicker(
                            before.grey, after.grey, 0.25, sigma_px=0.0, region=centre
                        ),
                        4,
                    )
                results.append(
                    {
                        "backend": backend,
                        "supersample": s,
                        "image": [intrinsics.width, intrinsics.height],
                        "render_ms_per_frame": round(ms, 1),
                        "scene_build_s": round(build_s, 2),
                        "flicker_quarter_px": flicker,
                    }
                )
                print(results[-1], file=sys.stderr, flush=True)
    return results


def main(argv: list[str] | None = None) -> None:
    """Benchmark the renderers on the Fig. 2 scene; print JSON (docs/rendering.md)."""
    parser = argparse.ArgumentParser(
        prog="python -m robots.render_benchmark",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--backends", nargs="+", default=["tiny", "egl"], choices=["tiny", "egl"])
    parser.add_argument("--supersample", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--frames", type=int, default=10, help="frames timed per setting")
    parser.add_argument("--out", type=str, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    results = benchmark(tuple(args.backends), tuple(args.supersample), args.frames)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        write_bytes_atomically(Path(args.out), (text + "\n").encode())


if __name__ == "__main__":
    main()
