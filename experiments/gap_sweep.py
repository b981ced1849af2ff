"""Monte Carlo over gap layouts: how reliably does divergence alone find the way through?

Draws --runs seeded layouts of each layout family (robots.layouts: gap, narrow, offset, staggered,
second-obstacle, clutter) and runs the closed loop of experiments.gap_run on each with every
policy on the same layout: the divergence detector, the DIS dense-flow baseline feeding the same
navigation rule, driving straight ahead, and an oracle steering by the analytic ground-truth
hazard map. The ``gap`` family's layouts are drawn in sequence from --seed by
:func:`draw_layouts` (gap offset, width, obstacle distance, texture among bark, brick and stone),
as the sweep has always drawn them; every other family's layout i is ``robots.layouts`` drawn
from its own seed, which ``python -m experiments.gap_run --family F --seed N`` reproduces.

The jobs run on the sweep engine (experiments._sweep: a local Dask cluster on 127.0.0.1, or an
existing one with --scheduler); each finished run is appended to OUT/runs.jsonl at once and a
rerun of the same command resumes from it (--restart starts again). A layout the arm cannot reach
(``LayoutUnreachable``, found before the run) is reported and left out for every policy; any
other error of a run is recorded with its message and counted as a failed run of that policy.

Outcomes: ``success`` (no contact, past the finish line, inside the gap where there is one),
``collision`` (with which obstacles, and by which robot link, at the first contact),
``left_workspace`` (the arm could not follow), ``stuck`` (the step limit came first),
``missed_gap`` (past the slabs but not between them), ``error``, ``unreachable``.

Writes OUT/summary.json (per family and policy: runs, successes, success rate with its Wilson 95 %
interval, collisions, errors, minimum clearance, steps, failure taxonomy, failing seeds with the
command that reproduces each; for the gap family also the top-level "runs", "success_rate",
"success_rate_ci95" and "baselines" of earlier versions) and OUT/summary.png.

Run: `python -m experiments.gap_sweep [--runs N] [--family F|all] [--policies P,...|all]
[--seed N] [--workers N | --scheduler ADDRESS] [--out DIR] [--restart]`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from experiments._harness import _replace_atomically, write_figure, write_json
from experiments._sweep import (
    RUNS_FILE,
    Job,
    add_engine_flags,
    add_resume_flags,
    check_resume_flags,
    engine_from_args,
    read_runs,
    recorded_runs,
    run_jobs,
    warm_worker,
)
from experiments.gap_run import POLICIES, GapSettings, LayoutUnreachable, run
from robots.layouts import FAMILIES
from robots.textures import TEXTURE_FAMILIES

# The gap family's textures: the three families it has always drawn from, so its layouts stay
# the same when robots.textures gains families (the other families draw from all of them).
GAP_TEXTURES = ("bark", "brick", "stone")
PARTS_FILE = "parts.jsonl"  # an invocation's start (command, where) and end events
OUTCOMES = ("success", "collision", "left_workspace", "stuck", "missed_gap", "error")


@dataclass(frozen=True)
class LayoutRanges:
    """Where the gap family's layouts are drawn from (uniform), inside the arm's workspace."""

    gap_offset_m: tuple[float, float] = (-0.08, 0.08)  # [m] gap centre, positive left
    gap_width_m: tuple[float, float] = (0.10, 0.16)  # [m]
    obstacle_distance_m: tuple[float, float] = (0.35, 0.45)  # [m]


def draw_layouts(n: int, seed: int, ranges: LayoutRanges = LayoutRanges()) -> list[dict]:
    """``n`` gap-family layouts from ``default_rng(seed)``: the same seed gives the same layouts.

    Layouts are drawn one after the other, so the first k of ``n`` are the layouts of ``k``.
    """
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
                "texture": str(GAP_TEXTURES[int(rng.integers(0, len(GAP_TEXTURES)))]),
            }
        )
    return layouts


def family_seed(seed: int, family: str, run_index: int) -> int:
    """The layout seed of run ``run_index`` of a drawn family (independent of --runs)."""
    state = np.random.SeedSequence([int(seed), FAMILIES.index(family), int(run_index)])
    return int(state.generate_state(1)[0] >> 1)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 (n) successes the lower (upper) end is exactly 0 (1); in floating point centre - half
    # can come out as +3e-18 (0 of 100), above the rate itself.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def sweep_jobs(
    families: tuple[str, ...],
    runs: int,
    seed: int,
    policies: tuple[str, ...],
    *,
    max_steps: int = GapSettings().max_steps,
    noise_sigma_grey: float = GapSettings().noise_sigma_grey,
) -> list[Job]:
    """Every (family, layout, policy) run of a sweep, as engine jobs (keys ``family/run/policy``).

    Ordered layout index first (layout 0 of every family, then layout 1, ...), so a sweep stopped
    part-way has covered every family alike.
    """
    if runs < 1:
        raise ValueError(f"--runs must be at least 1, got {runs}")
    common = {"max_steps": max_steps, "noise_sigma_grey": noise_sigma_grey}
    per_family = []
    for family in families:
        if family == "gap":
            layouts = [
                ({**{k: v for k, v in lay.items() if k != "seed"}, "family": "gap"}, lay["seed"])
                for lay in draw_layouts(runs, seed)
            ]
        else:
            layouts = [
                ({"run": i, "family": family, "textures": list(TEXTURE_FAMILIES)}, s)
                for i, s in ((i, family_seed(seed, family, i)) for i in range(runs))
            ]
        per_family.append((family, layouts))
    jobs = []
    for i in range(runs):
        for family, layouts in per_family:
            lay, lay_seed = layouts[i]
            for policy in policies:
                key = f"{family}/{lay['run']:04d}/{policy}"
                jobs.append(Job(key=key, seed=lay_seed, policy=policy, settings={**lay, **common}))
    return jobs


def _settings(job: Job) -> GapSettings:
    s = job.settings
    common = {
        "seed": job.seed,
        "policy": job.policy,
        "max_steps": s["max_steps"],
        "noise_sigma_grey": s["noise_sigma_grey"],
    }
    if s["family"] == "gap":
        return GapSettings(
            gap_width_m=s["gap_width_m"],
            gap_offset_m=s["gap_offset_m"],
            obstacle_distance_m=s["obstacle_distance_m"],
            texture=s["texture"],
            **common,
        )
    return GapSettings(family=s["family"], **common)


def reproduce_command(job: Job) -> str:
    """The command that runs this job alone (experiments.gap_run)."""
    s = job.settings
    parts = ["python -m experiments.gap_run", f"--seed {job.seed}"]
    if s["family"] == "gap":
        parts += [
            f"--gap-width {s['gap_width_m']!r}",
            f"--gap-offset {s['gap_offset_m']!r}",
            f"--obstacle-distance {s['obstacle_distance_m']!r}",
            f"--texture {s['texture']}",
        ]
    else:
        parts.append(f"--family {s['family']}")
    parts += [
        f"--policy {job.policy}",
        f"--max-steps {s['max_steps']}",
        f"--noise {s['noise_sigma_grey']!r}",
    ]
    return " ".join(parts)


def outcome_of(result) -> str:
    """The failure taxonomy of one gap run's result (``success`` if it succeeded)."""
    if result.success:
        return "success"
    if result.collided:
        return "collision"
    if result.left_workspace is not None:
        return "left_workspace"
    if not result.past_obstacles:
        return "stuck"
    return "missed_gap"


def layout_of(job: Job) -> str:
    """The layout a job runs on ("family/run"): a layout's policies run on one worker in turn."""
    return job.key.rsplit("/", 1)[0]


def gap_job(job: Job) -> dict:
    """One gap run of the sweep: its outcome and metrics (a pure function of the job)."""
    try:
        result = run(_settings(job), worker=warm_worker(), views=False)
    except LayoutUnreachable as error:
        return {"outcome": "unreachable", "metrics": {"reason": str(error)}}
    return {
        "outcome": outcome_of(result),
        "metrics": {
            "success": result.success,
            "collided": result.collided,
            "collided_with": result.collided_with,
            "contact_pairs": result.contact_pairs,
            "left_workspace": result.left_workspace,
            "past_obstacles": result.past_obstacles,
            "inside_gap": result.inside_gap,
            "steps": result.steps,
            "min_clearance_m": result.min_clearance_m,
            "final_position_m": result.final_position_m,
            "headings_deg": result.headings_deg,
        },
    }


def _clearance(record: dict) -> float | None:
    value = record["metrics"].get("min_clearance_m")
    return None if value is None or isinstance(value, str) else float(value)


def _targets(by_policy: dict) -> dict:
    """The detector's targets on one family: >= 95 % success, its interval's lower end above the
    DIS baseline's rate, within 3 points of the oracle (None where a policy is missing)."""
    det = by_policy.get("detector")
    if det is None or det["success_rate"] is None:
        return {}
    dis, oracle = by_policy.get("dis"), by_policy.get("oracle")
    return {
        "success_at_least_0.95": det["success_rate"] >= 0.95,
        "ci_low_above_dis": None
        if dis is None or dis["success_rate"] is None
        else det["success_rate_ci95"][0] > dis["success_rate"],
        "within_0.03_of_oracle": None
        if oracle is None or oracle["success_rate"] is None
        else oracle["success_rate"] - det["success_rate"] <= 0.03,
    }


def _failing_layouts(by_policy: dict) -> list[dict]:
    """Every layout some policy failed on: its seed, which policies failed it and how, and the
    command that reruns it with the first of them (change --policy for the others)."""
    layouts: dict[int, dict] = {}
    for policy, s in by_policy.items():
        for f in s["failing"]:
            row = layouts.setdefault(
                f["run"], {"run": f["run"], "seed": f["seed"], "failed": {}, "command": None}
            )
            row["failed"][policy] = f["outcome"]
            row["command"] = row["command"] or f["command"]
    return [layouts[k] for k in sorted(layouts)]


def summarise_records(records: list[dict], jobs: list[Job]) -> dict:
    """Per family and policy: success with its Wilson interval, collisions, clearance, taxonomy.

    A layout with an ``unreachable`` record (the reachability check is the same for every
    policy) is left out of every policy; a record with outcome ``error`` is a failed run of its
    policy, counted in ``runs`` and ``errors``.
    """
    job_of = {job.key: job for job in jobs}
    planned: dict[str, dict[str, int]] = {}  # family -> policy -> runs planned
    for job in jobs:
        fam = planned.setdefault(job.settings["family"], {})
        fam[job.policy] = fam.get(job.policy, 0) + 1
    families: dict[str, dict] = {}
    for family in planned:
        mine = [r for r in records if r["settings"]["family"] == family]
        out = sorted({r["settings"]["run"] for r in mine if r["outcome"] == "unreachable"})
        recorded: dict[int, set] = {}
        for r in mine:
            recorded.setdefault(r["settings"]["run"], set()).add(r["policy"])
        every = set(planned[family])
        by_policy = {}
        for policy in planned[family]:
            done = [r for r in mine if r["policy"] == policy and r["settings"]["run"] not in out]
            wins = sum(r["outcome"] == "success" for r in done)
            clear = [c for c in map(_clearance, done) if c is not None]
            steps = [r["metrics"]["steps"] for r in done if "steps" in r["metrics"]]
            hits: dict[str, int] = {}
            for r in done:
                if r["outcome"] == "collision":
                    for name in r["metrics"]["collided_with"]:
                        hits[name] = hits.get(name, 0) + 1
            by_policy[policy] = {
                "runs_planned": planned[family][policy],
                "runs": len(done),
                "successes": wins,
                "success_rate": wins / len(done) if done else None,
                "success_rate_ci95": list(wilson_interval(wins, len(done))),
                "collisions": sum(r["outcome"] == "collision" for r in done),
                "errors": sum(r["outcome"] == "error" for r in done),
                "outcomes": {o: sum(r["outcome"] == o for r in done) for o in OUTCOMES},
                "collided_with": dict(sorted(hits.items())),
                "min_clearance_m": {
                    "smallest": min(clear) if clear else None,
                    "median": float(np.median(clear)) if clear else None,
                },
                "steps": {
                    "mean": float(np.mean(steps)) if steps else None,
                    "max": max(steps) if steps else None,
                },
                "failing": [
                    {
                        "run": r["settings"]["run"],
                        "seed": r["seed"],
                        "outcome": r["outcome"],
                        "error": r["error"],
                        "command": reproduce_command(job_of[r["key"]]),
                    }
                    for r in done
                    if r["outcome"] != "success"
                ],
            }
        families[family] = {
            "layouts_planned": max(planned[family].values()),
            # layouts with a record of every policy (unreachable ones included)
            "layouts_done": sum(every <= got for got in recorded.values()),
            "unreachable_layouts": out,
            "policies": by_policy,
            "failing_layouts": _failing_layouts(by_policy),
            "targets": _targets(by_policy),
        }
    versions: dict[str, int] = {}
    for r in records:
        versions[r.get("code_version")] = versions.get(r.get("code_version"), 0) + 1
    summary: dict = {
        "complete": len(records) == len(jobs),
        "jobs_planned": len(jobs),
        "jobs_done": len(records),
        "families": families,
        "code_versions": versions,
    }
    gap = families.get("gap", {}).get("policies", {})
    if "detector" in gap:
        main = gap["detector"]
        summary.update(
            {
                "runs": main["runs"],
                "success_rate": main["success_rate"],
                "success_rate_ci95": main["success_rate_ci95"],
                "collisions": main["collisions"],
                "errors": main["errors"],
                "baselines": {p: gap[p] for p in gap if p != "detector"},
                "unreachable_layouts": families["gap"]["unreachable_layouts"],
            }
        )
    return summary


_NAMES = {"detector": "detector", "dis": "DIS", "straight": "straight", "oracle": "oracle"}
_COLOURS = {
    "detector": "tab:green",
    "dis": "tab:orange",
    "straight": "tab:grey",
    "oracle": "tab:blue",
}


def _figure(summary: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = list(summary["families"])
    policies = list(dict.fromkeys(p for f in families for p in summary["families"][f]["policies"]))
    fig, (ax1, ax2) = plt.subplots(
        2, 1, figsize=(max(7, 1.8 * len(families) * max(1, len(policies)) / 2), 8)
    )
    width = 0.8 / max(1, len(policies))
    for j, policy in enumerate(policies):
        for i, family in enumerate(families):
            s = summary["families"][family]["policies"].get(policy)
            if s is None or not s["runs"]:
                continue
            x = i + (j - (len(policies) - 1) / 2) * width
            rate = s["success_rate"]
            lo, hi = s["success_rate_ci95"]
            ax1.bar(
                x,
                rate,
                width,
                color=_COLOURS.get(policy, "k"),
                label=_NAMES.get(policy) if i == 0 else None,
            )
            ax1.errorbar(x, rate, yerr=[[rate - lo], [hi - rate]], color="k", capsize=3, lw=1)
            bottom = 0.0
            for k, outcome in enumerate(OUTCOMES[1:]):
                share = s["outcomes"][outcome] / s["runs"]
                ax2.bar(x, share, width, bottom=bottom, color=plt.cm.tab10(k + 3),
                        label=outcome if (i == 0 and j == 0) else None)  # fmt: skip
                bottom += share
    labels = [
        f"{f}\n({summary['families'][f]['policies'][policies[0]]['runs']} layouts)"
        for f in families
    ]
    for ax in (ax1, ax2):
        ax.set_xticks(range(len(families)), labels)
        ax.grid(axis="y", alpha=0.3)
    ax1.set_ylim(0, 1.05)
    ax1.set_ylabel("success rate (Wilson 95 % interval)")
    ax1.legend(ncol=len(policies), fontsize=8, loc="lower left")
    ax1.set_title("gap sweep: success per layout family and policy")
    ax2.set_ylabel("share of runs that failed, by cause")
    ax2.set_title(f"failures (bars in the order {', '.join(_NAMES.get(p, p) for p in policies)})")
    ax2.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    return fig


def _log_part(out: Path, **event) -> None:
    with (out / PARTS_FILE).open("a") as handle:
        handle.write(json.dumps(event) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def sweep_parts(out: Path) -> list[dict]:
    """Every invocation that wrote to OUT: command, start, wall time, runs it added, whether it
    ended or was stopped part-way (then its time runs to its last recorded run)."""
    path = out / PARTS_FILE
    events = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    stamps = sorted(r.get("appended_utc") or 0.0 for r in read_runs(out / RUNS_FILE, repair=False))
    starts = [e for e in events if e["event"] == "start"]
    parts = []
    for i, e in enumerate(events):
        if e["event"] != "start":
            continue
        k = starts.index(e)
        until = starts[k + 1]["at"] if k + 1 < len(starts) else math.inf
        end = events[i + 1] if i + 1 < len(events) and events[i + 1]["event"] == "end" else None
        mine = [t for t in stamps if e["at"] <= t < until]
        last = end["at"] if end else (max(mine) if mine else e["at"])
        parts.append(
            {
                "command": e["command"],
                "started_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(e["at"])),
                "wall_s": last - e["at"],
                "new_runs": len(mine),
                "ended": end is not None,
                "where": e["scheduler"] or f"{e['workers']} local workers",
            }
        )
    return parts


def readme(summary: dict, out: Path) -> str:
    """OUT/README.md: the commands and time of every part, the table per family and policy."""
    parts = sweep_parts(out)
    wall = sum(p["wall_s"] for p in parts)
    fams = summary["families"]
    done = ", ".join(f"{k} {f['layouts_done']}" for k, f in fams.items())
    planned = max(f["layouts_planned"] for f in fams.values())
    if summary["complete"]:
        status = [f"Complete: all {planned} layouts of every family, every policy."]
    else:
        status = [
            f"**Partial**: {summary['jobs_done']} of {summary['jobs_planned']} runs. Layouts done "
            f"so far, of {planned} per family (every policy run on each): {done}. The rates below "
            "are over the layouts done; their intervals say how little that many can tell.",
            "",
            "The sweep resumes where it stopped with the same command (every run already in "
            f"runs.jsonl is skipped): `{summary['resume_command']}`",
        ]
    lines = [
        "# Gap sweep: " + ", ".join(fams),
        "",
        *status,
        "",
        f"Made in {len(parts)} part(s), {wall / 60:.1f} min wall time in all "
        f"({summary['job_seconds'] / 3600:.2f} h of run time summed over jobs):",
        "",
    ]
    for p in parts:
        lines.append(
            f"- `{p['command']}`: {p['started_utc']}, {p['wall_s'] / 60:.1f} min, "
            f"{p['new_runs']} new runs, {p['where']}"
            + (
                ""
                if p["ended"]
                else " (no end recorded: stopped part-way, or still running; timed to its last run)"
            )
        )
    lines += [
        "",
        "| family | policy | runs (of planned) | success | 95 % interval | collision | stuck "
        "| left workspace "
        "| missed gap | error | min clearance median [m] | mean steps |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for family, f in summary["families"].items():
        for policy, s in f["policies"].items():
            lo, hi = s["success_rate_ci95"]
            o = s["outcomes"]
            clear = s["min_clearance_m"]["median"]
            steps = s["steps"]["mean"]
            lines.append(
                f"| {family} | {policy} | {s['runs']} ({s['runs_planned']}) | {s['successes']} | "
                f"{lo:.2f}-{hi:.2f} | "
                f"{o['collision']} | {o['stuck']} | {o['left_workspace']} | {o['missed_gap']} | "
                f"{o['error']} | {'-' if clear is None else f'{clear:.3f}'} | "
                f"{'-' if steps is None else f'{steps:.1f}'} |"
            )
    versions = summary["code_versions"]
    lines += [
        "",
        "Runs by code version (SHA-256 of the sources, experiments._sweep.code_version): "
        f"{versions}"
        + ("" if len(versions) == 1 else " (more than one: parts made by different code)"),
    ]
    lines += ["", "Layouts the arm cannot reach (left out for every policy):", ""]
    lines += [f"- {k}: {len(f['unreachable_layouts'])}" for k, f in summary["families"].items()]
    lines += ["", "## Failing layouts", ""]
    lines += [
        "Per family, every layout some policy failed on: its seed, the policies that failed and "
        "how, and the command that reruns it (with the first failing policy; change `--policy` "
        "for the others). Every failing run, with its own command, is also in summary.json "
        '("failing" per family and policy); every run is in runs.jsonl.',
    ]
    for family, f in fams.items():
        rows = f["failing_layouts"]
        lines += ["", f"### {family}: {len(rows)} of {f['layouts_done']} layouts", ""]
        for row in rows:
            how = ", ".join(f"{p} {o}" for p, o in row["failed"].items())
            lines.append(f"- seed {row['seed']} (layout {row['run']}): {how}: `{row['command']}`")
    lines += ["", "![summary](summary.png)", ""]
    return "\n".join(lines)


def _parse_list(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    if text == "all":
        return allowed
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in items if t not in allowed]
    if not items or bad:
        raise ValueError(
            f"{what} must be 'all' or a comma list of {', '.join(allowed)}, got {text!r}"
        )
    return tuple(dict.fromkeys(items))


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.gap_sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--runs", type=int, default=20, help="layouts per family (default: %(default)s)"
    )
    ap.add_argument(
        "--seed", type=int, default=0, help="seed of the layouts (default: %(default)s)"
    )
    ap.add_argument(
        "--family",
        default="gap",
        help=f"layout families, 'all' or a comma list of {', '.join(FAMILIES)} "
        "(default: %(default)s)",
    )
    ap.add_argument(
        "--policies",
        default="all",
        help=f"'all' or a comma list of {', '.join(POLICIES)} (default: %(default)s)",
    )
    ap.add_argument(
        "--max-steps",
        type=int,
        default=GapSettings().max_steps,
        help="step limit per run (default: %(default)s)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        help="output folder "
        "(default: results/gap_sweep for --family gap, else results/gap_sweep_full)",
    )
    add_resume_flags(ap, summary="the summary, figure and README")
    add_engine_flags(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        families = _parse_list(args.family, FAMILIES, "--family")
        policies = _parse_list(args.policies, POLICIES, "--policies")
        engine = engine_from_args(args)
        check_resume_flags(args)
        jobs = sweep_jobs(families, args.runs, args.seed, policies, max_steps=args.max_steps)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = args.out or Path(
        "results/gap_sweep" if families == ("gap",) else "results/gap_sweep_full"
    )
    if args.summary_only:
        write_summary(out, jobs, recorded_runs(out, jobs), args, engine)
        return 0
    if args.restart:
        (out / RUNS_FILE).unlink(missing_ok=True)
        (out / PARTS_FILE).unlink(missing_ok=True)
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    command = ["python -m experiments.gap_sweep", *(argv if argv is not None else sys.argv[1:])]
    _log_part(
        out,
        event="start",
        command=" ".join(command),
        at=time.time(),
        workers=None if engine.scheduler else engine.workers,
        scheduler=engine.scheduler,
    )
    try:
        records = run_jobs(gap_job, jobs, out, engine=engine, desc="gap sweep", group=layout_of)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    _log_part(out, event="end", at=time.time(), wall_s=time.perf_counter() - started)
    write_summary(out, jobs, records, args, engine)
    return 0


def write_summary(out: Path, jobs: list[Job], records: list[dict], args, engine) -> dict:
    """OUT/summary.json, OUT/summary.png and OUT/README.md for ``records`` (all or part of
    ``jobs``); prints one line per family."""
    summary = summarise_records(records, jobs)
    summary["settings"] = {
        "runs": args.runs,
        "seed": args.seed,
        "families": list(dict.fromkeys(j.settings["family"] for j in jobs)),
        "policies": list(dict.fromkeys(j.policy for j in jobs)),
        "max_steps": args.max_steps,
        "engine": {k: (str(v) if v is not None else None) for k, v in asdict(engine).items()},
        "gap_ranges": asdict(LayoutRanges()),
    }
    summary["sweep_seconds"] = sum(p["wall_s"] for p in sweep_parts(out))
    summary["job_seconds"] = sum(r["duration_s"] for r in records)
    summary["resume_command"] = resume_command(args)
    import matplotlib.pyplot as plt

    fig = _figure(summary)
    write_figure(out / "summary.png", fig)
    plt.close(fig)
    write_json(out / "summary.json", summary)
    _replace_atomically(out / "README.md", readme(summary, out).encode())
    for family, f in summary["families"].items():
        cells = []
        for policy, s in f["policies"].items():
            lo, hi = s["success_rate_ci95"]
            cells.append(f"{policy} {s['successes']}/{s['runs']} ({lo:.2f}-{hi:.2f})")
        print(f"{family}: " + ", ".join(cells) + f"; unreachable {len(f['unreachable_layouts'])}")
    return summary


def resume_command(args) -> str:
    """The command that runs (or resumes) this sweep: its flags as given, less --summary-only
    and --restart."""
    parts = ["python -m experiments.gap_sweep", "--runs", str(args.runs), "--family", args.family]
    parts += ["--policies", args.policies, "--seed", str(args.seed)]
    if args.max_steps != GapSettings().max_steps:
        parts += ["--max-steps", str(args.max_steps)]
    if args.out is not None:
        parts += ["--out", str(args.out)]
    if args.scheduler:
        parts += ["--scheduler", args.scheduler]
    else:
        parts += ["--workers", str(args.workers)]
    return " ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
