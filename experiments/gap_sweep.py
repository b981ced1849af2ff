"""Monte Carlo over gap layouts: how reliably does divergence alone find the gap?

Draws --runs random layouts (gap offset, gap width, obstacle distance, texture family) from a
seeded generator and runs the gap run (experiments.gap_run) on each with three policies on the
same layout: the divergence detector, the DIS dense-flow baseline feeding the same navigation
rule, and driving straight ahead. Runs in parallel across the local cores (one PyBullet client per
worker process). A layout the arm cannot reach (``LayoutUnreachable``, found before the run) is
reported and left out for every policy; any other error of a run is recorded with its message and
counted as a failed run of that policy (``errors`` in the summary).

Writes results/gap_sweep/summary.json ("runs", "success_rate", "success_rate_ci95" (Wilson 95 %
interval), "baselines" with "straight" and "dis", per-run records) and summary.png.

Run: `python -m experiments.gap_sweep [--runs N] [--seed N] [--workers N] [--out DIR]`.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from experiments._harness import write_figure, write_json
from experiments.gap_run import POLICIES, GapSettings, LayoutUnreachable, run
from robots.textures import TEXTURE_FAMILIES


@dataclass(frozen=True)
class LayoutRanges:
    """Where random layouts are drawn from (uniform), inside the arm's workspace."""

    gap_offset_m: tuple[float, float] = (-0.08, 0.08)  # [m] gap centre, positive left
    gap_width_m: tuple[float, float] = (0.10, 0.16)  # [m]
    obstacle_distance_m: tuple[float, float] = (0.35, 0.45)  # [m]


def draw_layouts(n: int, seed: int, ranges: LayoutRanges = LayoutRanges()) -> list[dict]:
    """``n`` layouts from ``default_rng(seed)``: the same seed gives the same layouts."""
    if n < 1:
        raise ValueError(f"--runs must be at least 1, got {n}")
    rng = np.random.default_rng(seed)
    layouts = []
    for i in range(n):
        layouts.append(
            {
                "run": i,
                "seed": int(rng.integers(0, 2**31 - 1)),
                "gap_offset_m": float(rng.uniform(*ranges.gap_offset_m)),
                "gap_width_m": float(rng.uniform(*ranges.gap_width_m)),
                "obstacle_distance_m": float(rng.uniform(*ranges.obstacle_distance_m)),
                "texture": str(TEXTURE_FAMILIES[int(rng.integers(0, len(TEXTURE_FAMILIES)))]),
            }
        )
    return layouts


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _one(job: tuple[dict, str]) -> dict:
    layout, policy = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    settings = GapSettings(
        seed=layout["seed"],
        gap_width_m=layout["gap_width_m"],
        gap_offset_m=layout["gap_offset_m"],
        obstacle_distance_m=layout["obstacle_distance_m"],
        texture=layout["texture"],
        policy=policy,
    )
    try:
        result = run(settings)
    except LayoutUnreachable as error:
        return {**layout, "policy": policy, "unreachable": str(error)}
    except Exception as error:  # recorded as a failed run of this policy, never dropped
        return {
            **layout,
            "policy": policy,
            "success": False,
            "collided": False,
            "error": f"{type(error).__name__}: {error}",
        }
    return {
        **layout,
        "policy": policy,
        "success": result["success"],
        "collided": result["collided"],
        "steps": result["steps"],
        "min_clearance_m": result["min_clearance_m"],
        "final_position_m": result["path"][-1],
        "headings_deg": result["headings_deg"],
    }


def summarise(records: list[dict]) -> dict:
    """Success, collisions and errors per policy over the reachable layouts.

    A layout with an ``unreachable`` record is left out for every policy; a record with an
    ``error`` is a failed run of its policy (in ``runs``, not in ``successes``, counted in
    ``errors``).
    """
    unreachable = sorted({r["run"] for r in records if "unreachable" in r})
    by_policy = {}
    for policy in POLICIES:
        done = [r for r in records if r["policy"] == policy and r["run"] not in unreachable]
        wins = sum(bool(r["success"]) for r in done)
        by_policy[policy] = {
            "runs": len(done),
            "successes": wins,
            "success_rate": wins / len(done) if done else None,
            "success_rate_ci95": list(wilson_interval(wins, len(done))),
            "collisions": sum(bool(r["collided"]) for r in done),
            "errors": sum("error" in r for r in done),
        }
    main = by_policy["detector"]
    return {
        "runs": main["runs"],
        "success_rate": main["success_rate"],
        "success_rate_ci95": main["success_rate_ci95"],
        "collisions": main["collisions"],
        "errors": main["errors"],
        "baselines": {"straight": by_policy["straight"], "dis": by_policy["dis"]},
        "unreachable_layouts": unreachable,
    }


def _figure(summary: dict, records: list[dict]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    names = {"detector": "divergence detector", "dis": "DIS baseline", "straight": "straight ahead"}
    stats = {"detector": summary, **summary["baselines"]}
    for i, policy in enumerate(POLICIES):
        s = stats[policy]
        rate = s["success_rate"] or 0.0
        lo, hi = s["success_rate_ci95"]
        ax1.bar(i, rate, color=("tab:green", "tab:orange", "tab:grey")[i])
        ax1.errorbar(i, rate, yerr=[[rate - lo], [hi - rate]], color="k", capsize=6)
    ax1.set_xticks(range(len(POLICIES)), [names[p] for p in POLICIES])
    ax1.set_ylim(0, 1.05)
    ax1.set_ylabel("success rate (95 % Wilson interval)")
    ax1.set_title(f"{summary['runs']} random layouts")
    for i, policy in enumerate(POLICIES):
        rs = [r for r in records if r["policy"] == policy and "success" in r]
        x = [r["gap_offset_m"] for r in rs]
        y = [i + (0.15 if r["success"] else -0.15) for r in rs]
        ax2.scatter(x, y, c=["tab:green" if r["success"] else "tab:red" for r in rs], s=14)
    ax2.set_yticks(range(len(POLICIES)), [names[p] for p in POLICIES])
    ax2.set_xlabel("gap offset [m] (positive: left of the start heading)")
    ax2.set_title("each run: green success (above), red failure (below)")
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.gap_sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--runs", type=int, default=20, help="number of random layouts (default: %(default)s)"
    )
    ap.add_argument(
        "--seed", type=int, default=0, help="seed of the layout generator (default: %(default)s)"
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel worker processes (default: the number of cores, %(default)s)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/gap_sweep"),
        help="output folder (default: %(default)s)",
    )
    args = ap.parse_args(argv)
    try:
        layouts = draw_layouts(args.runs, args.seed)
        if args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    jobs = [(layout, policy) for layout in layouts for policy in POLICIES]
    context = multiprocessing.get_context("spawn")
    records: list[dict] = []
    with context.Pool(args.workers) as pool:
        iterator = pool.imap(_one, jobs)
        if sys.stderr.isatty():
            from tqdm import tqdm

            iterator = tqdm(iterator, total=len(jobs), desc="gap sweep", unit="run")
        records.extend(iterator)
    summary = summarise(records)
    summary["settings"] = {
        "runs": args.runs,
        "seed": args.seed,
        "workers": args.workers,
        "ranges": asdict(LayoutRanges()),
        "policies": list(POLICIES),
    }
    summary["records"] = records
    import matplotlib.pyplot as plt

    fig = _figure(summary, records)
    write_figure(args.out / "summary.png", fig)
    plt.close(fig)
    write_json(args.out / "summary.json", summary)
    ci = summary["success_rate_ci95"]
    print(
        f"detector: {summary['success_rate']} success over {summary['runs']} layouts (95 % CI {ci[0]:.2f}-{ci[1]:.2f}); "
        f"straight {summary['baselines']['straight']['success_rate']}, DIS {summary['baselines']['dis']['success_rate']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
