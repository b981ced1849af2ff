"""Texture generation time, this code against an earlier commit's, side by side in one run.

``python -m robots.texture_benchmark [--against REV] [--rounds N] [--out FILE]`` loads
``robots/textures.py`` as it was at git revision REV (default: the commit before the fast
generator) beside the current one, times ``make_texture`` for every family at the sizes the
scenes use (a gap-run slab and the wall behind it), alternating old and new in every round so that
machine drift falls on both alike, and prints and writes the median times and their ratio as
JSON. Families that the old code lacks are timed for the new code only. One thread.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_AGAINST = "1135590"  # the last commit with the per-texel Python loops
SIZES = {  # name: (rows, cols) texels, as robots.scene asks for them at the default densities
    "gap_slab": (1600, 1400),
    "gap_wall": (1136, 2788),
}


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def _old_module(revision: str, folder: Path):
    root = Path(__file__).resolve().parents[1]
    try:
        source = subprocess.run(
            ["git", "show", f"{revision}:robots/textures.py"],
            cwd=root,
            check=True,
            capture_output=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(
            f"error: cannot read robots/textures.py at {revision!r}: {error}"
        ) from None
    path = folder / "textures_old.py"
    path.write_bytes(source)
    return _load(path, "textures_old")


def run(revision: str, rounds: int) -> dict:
    from robots import textures as new

    with tempfile.TemporaryDirectory() as folder:
        old = _old_module(revision, Path(folder))
        for module in (old, new):  # warm-up: imports and compiled kernels
            for family in module.TEXTURE_FAMILIES:
                module.make_texture(family, 0, size_px=64)
        times: dict[tuple[str, str, str], list[float]] = {}
        for k in range(rounds):
            for family in new.TEXTURE_FAMILIES:
                for size_name, shape in SIZES.items():
                    for label, module in (("old", old), ("new", new)):
                        if family not in module.TEXTURE_FAMILIES:
                            continue
                        started = time.perf_counter()
                        module.make_texture(family, k + 1, size_px=shape)
                        elapsed = time.perf_counter() - started
                        times.setdefault((family, size_name, label), []).append(elapsed)
    rows = []
    for family in new.TEXTURE_FAMILIES:
        for size_name, shape in SIZES.items():
            new_s = float(np.median(times[(family, size_name, "new")]))
            old_t = times.get((family, size_name, "old"))
            old_s = float(np.median(old_t)) if old_t else None
            rows.append(
                {
                    "family": family,
                    "size": size_name,
                    "texels": list(shape),
                    "old_s": None if old_s is None else round(old_s, 4),
                    "new_s": round(new_s, 4),
                    "speedup": None if old_s is None else round(old_s / new_s, 1),
                }
            )
    return {"against": revision, "rounds": rounds, "results": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m robots.texture_benchmark", description=__doc__)
    parser.add_argument("--against", default=DEFAULT_AGAINST, help="git revision to compare with")
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    # One thread: scipy.fft runs on one worker and the numba kernels are serial unless told
    # otherwise; OpenCV is told here.
    import cv2

    cv2.setNumThreads(1)
    result = run(args.against, args.rounds)
    for row in result["results"]:
        old = "-" if row["old_s"] is None else f"{row['old_s']:.3f} s"
        speed = "" if row["speedup"] is None else f"  {row['speedup']}x"
        print(f"{row['family']:7s} {row['size']:9s} old {old:>8s}  new {row['new_s']:.3f} s{speed}")
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
