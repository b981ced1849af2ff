"""The gap sweep: its layouts, failure accounting, taxonomy and summary, and one real slice."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from experiments import _sweep, gap_sweep
from experiments.gap_run import GapResult, GapSettings, LayoutUnreachable, check_reachable
from experiments.gap_sweep import (
    draw_layouts,
    outcome_of,
    summarise_records,
    sweep_jobs,
    wilson_interval,
)

POLICIES = ("detector", "dis", "straight")


def test_reachability_check_raises_its_own_exception():
    from control import trajectories
    from experiments.gap_run import build_scene

    start = trajectories.default_start_pose()
    scene = build_scene(GapSettings(obstacle_distance_m=1.2), start)
    with pytest.raises(LayoutUnreachable, match="cannot carry the camera"):
        check_reachable(scene, start)
    # A reachable layout passes the same check.
    check_reachable(build_scene(GapSettings(), start), start)


def _fake_result(success: bool) -> GapResult:
    return GapResult(
        success=success,
        collided=False,
        contact_pairs=[],
        left_workspace=None,
        past_obstacles=success,
        inside_gap=success,
        min_clearance_m=0.02,
        steps=3,
        path=[[0.0, 0.0, 0.45]],
        headings_deg=[0.0],
        layout={},
        settings={},
        steps_detail=(),
        scene=None,
    )


def test_unreachable_layout_is_left_out_and_any_other_error_is_a_failed_run(monkeypatch):
    jobs = sweep_jobs(("gap",), 2, 0, POLICIES)
    unreachable_seed = jobs[3].seed  # layout 1

    def fake_run(settings, **_):
        if settings.seed == unreachable_seed:
            raise LayoutUnreachable("the arm cannot carry the camera through this gap layout")
        if settings.policy == "detector":
            raise ValueError("image motion too fast")
        return _fake_result(True)

    monkeypatch.setattr(gap_sweep, "run", fake_run)
    records = [_sweep.execute(gap_sweep.gap_job, job) for job in jobs]
    by = {r["key"]: r for r in records}
    assert by["gap/0001/dis"]["outcome"] == "unreachable"
    assert by["gap/0000/detector"]["outcome"] == "error"
    assert by["gap/0000/detector"]["error"] == "ValueError: image motion too fast"
    s = summarise_records(records, jobs)
    gap = s["families"]["gap"]
    # Layout 1 is out for every policy; the detector's error on layout 0 is a counted failure.
    assert gap["unreachable_layouts"] == [1]
    assert s["runs"] == 1 and s["success_rate"] == 0.0 and s["errors"] == 1
    assert gap["policies"]["detector"]["outcomes"]["error"] == 1
    assert s["baselines"]["dis"]["runs"] == 1 and s["baselines"]["dis"]["success_rate"] == 1.0
    assert s["baselines"]["dis"]["errors"] == 0
    assert gap["targets"] == {
        "success_at_least_0.95": False,
        "ci_low_above_dis": False,
        "within_0.03_of_oracle": None,
    }
    failing = gap["policies"]["detector"]["failing"]
    assert [f["run"] for f in failing] == [0]
    assert failing[0]["command"].startswith(f"python -m experiments.gap_run --seed {jobs[0].seed} ")


def test_a_bug_is_a_failed_run_not_an_unreachable_layout(monkeypatch):
    def broken(settings, **_):
        raise KeyError("oops")

    monkeypatch.setattr(gap_sweep, "run", broken)
    jobs = sweep_jobs(("gap",), 1, 0, POLICIES)
    s = summarise_records([_sweep.execute(gap_sweep.gap_job, j) for j in jobs], jobs)
    assert s["unreachable_layouts"] == []
    assert s["runs"] == 1 and s["success_rate"] == 0.0 and s["errors"] == 1
    for policy in ("dis", "straight"):
        assert s["baselines"][policy]["errors"] == 1
        assert s["baselines"][policy]["success_rate"] == 0.0


def test_gap_layouts_are_seeded_in_range_and_the_ones_drawn_before():
    a, b = draw_layouts(10, seed=4), draw_layouts(10, seed=4)
    assert a == b
    assert a != draw_layouts(10, seed=5)
    assert all(-0.08 <= x["gap_offset_m"] <= 0.08 for x in a)
    assert all(0.10 <= x["gap_width_m"] <= 0.16 for x in a)
    # The first layout of seed 0, as the committed 20-layout sweep drew it.
    first = draw_layouts(20, seed=0)[0]
    assert first == {
        "run": 0,
        "seed": 1826701614,
        "gap_offset_m": -0.03683412579778075,
        "gap_width_m": 0.10245841143617168,
        "obstacle_distance_m": 0.3516527635528529,
        "texture": "brick",
    }
    # Drawn in sequence: more runs keep the first ones.
    assert draw_layouts(30, seed=0)[:20] == draw_layouts(20, seed=0)


def test_jobs_of_drawn_families_keep_their_seeds_when_the_sweep_grows():
    small = sweep_jobs(("clutter", "narrow"), 3, 0, ("oracle",))
    big = sweep_jobs(("clutter", "narrow"), 5, 0, ("oracle",))
    assert small == [j for j in big if int(j.key.split("/")[1]) < 3]
    assert len({j.seed for j in big}) == len(big)
    assert [j.key for j in small[:3]] == [
        "clutter/0000/oracle",
        "narrow/0000/oracle",
        "clutter/0001/oracle",
    ]
    with pytest.raises(ValueError, match="--runs"):
        sweep_jobs(("gap",), 0, 0, POLICIES)


def test_wilson_interval_matches_the_closed_form():
    # 8 of 10: the Wilson 95 % interval is (0.4902, 0.9433) (standard tables).
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4)
    assert hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 5)[0] == 0.0
    assert wilson_interval(5, 5)[1] == 1.0
    # At no success the lower end is exactly 0, at all successes the upper end exactly 1, and the
    # rate always lies inside (0 of 100 gave a lower end of 3.5e-18 by rounding, above the rate).
    for n in range(1, 301):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert lo <= k / n <= hi
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def test_failure_taxonomy():
    ok = _fake_result(True)
    assert outcome_of(ok) == "success"
    assert outcome_of(replace(ok, success=False, collided=True)) == "collision"
    assert outcome_of(replace(ok, success=False, left_workspace="IK")) == "left_workspace"
    assert outcome_of(replace(ok, success=False, past_obstacles=False)) == "stuck"
    assert outcome_of(replace(ok, success=False, inside_gap=False)) == "missed_gap"


@pytest.mark.slow
def test_a_collision_names_the_obstacle_hit():
    # The gap far to the left: driving straight ahead hits the right slab's face.
    job = _sweep.Job(
        key="gap/0000/straight",
        seed=0,
        policy="straight",
        settings={
            "run": 0,
            "family": "gap",
            "gap_offset_m": 0.12,
            "gap_width_m": 0.12,
            "obstacle_distance_m": 0.40,
            "texture": "bark",
            "max_steps": 16,
            "noise_sigma_grey": 1.0,
        },
    )
    record = _sweep.execute(gap_sweep.gap_job, job)
    assert record["outcome"] == "collision"
    assert record["metrics"]["collided_with"] == ["right_slab"]
    assert record["metrics"]["contact_pairs"]
    assert all(p.endswith(":right_slab") for p in record["metrics"]["contact_pairs"])


@pytest.mark.slow
def test_a_real_slice_is_identical_on_one_and_two_workers_and_resumes(tmp_path):
    flags = ["--runs", "1", "--family", "second-obstacle", "--policies", "straight,oracle"]
    flags += ["--max-steps", "1"]
    assert gap_sweep.main([*flags, "--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert gap_sweep.main([*flags, "--workers", "2", "--out", str(tmp_path / "two")]) == 0

    def runs(folder):
        lines = (folder / "runs.jsonl").read_text().splitlines()
        records = [json.loads(x) for x in lines]
        return sorted(
            (r["key"], json.dumps(_sweep.summary_key(r), sort_keys=True)) for r in records
        )

    one, two = runs(tmp_path / "one"), runs(tmp_path / "two")
    assert one == two and len(one) == 2
    records = [json.loads(v) for _, v in one]
    assert {r["outcome"] for r in records} <= {*gap_sweep.OUTCOMES, "unreachable"}
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    family = summary["families"]["second-obstacle"]
    assert set(family["policies"]) == {"straight", "oracle"}
    # Run again: everything is read back, nothing is run or appended.
    assert gap_sweep.main([*flags, "--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert runs(tmp_path / "one") == one
    assert (tmp_path / "one" / "summary.png").stat().st_size > 0
    parts = gap_sweep.sweep_parts(tmp_path / "one")
    assert [(p["new_runs"], p["ended"]) for p in parts] == [(2, True), (0, True)]
    assert parts[0]["command"].startswith("python -m experiments.gap_sweep --runs 1 ")
    assert parts[0]["wall_s"] > 0
    text = (tmp_path / "one" / "README.md").read_text()
    assert "Made in 2 part(s)" in text and "| second-obstacle | oracle | " in text


@pytest.mark.slow
def test_the_oracle_finds_a_gap_to_the_left_by_turning_left():
    from experiments.gap_run import run

    result = run(GapSettings(policy="oracle", gap_offset_m=0.07, seed=3))
    assert result.success and not result.collided
    assert result.headings_deg[1] > 0  # the first decision turns left, towards the gap
    assert result.path[-1][1] > 0


def test_parts_stopped_part_way_are_timed_to_their_last_run(tmp_path):
    events = [
        {"event": "start", "command": "a", "at": 100.0, "workers": 2, "scheduler": None},
        {"event": "start", "command": "b", "at": 200.0, "workers": None, "scheduler": "tcp://h:1"},
        {"event": "end", "at": 215.0, "wall_s": 15.0},
    ]
    (tmp_path / "parts.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    stamps = (110.0, 120.0, 130.0, 210.0)
    runs = [{"key": f"k{i}", "appended_utc": t} for i, t in enumerate(stamps)]
    (tmp_path / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in runs))
    first, second = gap_sweep.sweep_parts(tmp_path)
    assert (first["wall_s"], first["new_runs"], first["ended"]) == (30.0, 3, False)
    assert first["where"] == "2 local workers"
    assert (second["wall_s"], second["new_runs"], second["ended"]) == (15.0, 1, True)
    assert second["where"] == "tcp://h:1"


def test_a_partial_sweep_says_what_is_done_and_how_to_resume(tmp_path, monkeypatch):
    # Two families, 3 layouts each planned; the runs of layout 0 of both and of layout 1 of gap
    # only are recorded (a sweep stopped part-way). Layout 1 of narrow fails for the detector.
    jobs = sweep_jobs(("gap", "narrow"), 3, 0, POLICIES)
    ran = [j for j in jobs if j.key.split("/")[1] == "0000"]
    ran += [j for j in jobs if j.key.startswith("gap/0001/")]
    ran += [j for j in jobs if j.key == "narrow/0001/detector"]  # its layout is not done

    def fake_run(settings, **_):
        return _fake_result(not (settings.family == "narrow" and settings.policy == "detector"))

    monkeypatch.setattr(gap_sweep, "run", fake_run)
    out = tmp_path / "gap_sweep_full"
    out.mkdir()
    lines = [json.dumps(_sweep.execute(gap_sweep.gap_job, j)) + "\n" for j in ran]
    # ... and a last line cut short by the kill: ignored, and the file is left as it is.
    text = "".join(lines) + '{"key": "narrow/0002/dis", "se'
    (out / "runs.jsonl").write_text(text)
    argv = ["--runs", "3", "--family", "gap,narrow", "--policies", ",".join(POLICIES)]
    assert gap_sweep.main([*argv, "--out", str(out), "--summary-only"]) == 0
    assert (out / "runs.jsonl").read_text() == text  # only read
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False
    assert (s["jobs_done"], s["jobs_planned"]) == (len(ran), len(jobs))
    gap, narrow = s["families"]["gap"], s["families"]["narrow"]
    assert (gap["layouts_done"], gap["layouts_planned"]) == (2, 3)
    assert (narrow["layouts_done"], narrow["layouts_planned"]) == (1, 3)
    assert narrow["policies"]["detector"]["runs"] == 2
    assert narrow["policies"]["dis"]["runs"] == 1
    assert narrow["policies"]["dis"]["runs_planned"] == 3
    seeds = [jobs[i].seed for i, j in enumerate(jobs) if j.key.startswith("narrow/000")][::3]
    assert [(f["run"], f["seed"]) for f in narrow["failing_layouts"]] == [
        (0, seeds[0]),
        (1, seeds[1]),
    ]
    assert narrow["failing_layouts"][0]["failed"] == {"detector": "stuck"}
    command = narrow["failing_layouts"][0]["command"]
    assert command.startswith(f"python -m experiments.gap_run --seed {seeds[0]} --family narrow")
    assert gap["failing_layouts"] == []
    readme = (out / "README.md").read_text()
    assert "**Partial**" in readme and "gap 2, narrow 1" in readme
    resume = f"python -m experiments.gap_sweep {' '.join(argv)} --seed 0 --out {out} --workers"
    assert resume in readme and resume in s["resume_command"]
    assert f"seed {seeds[0]} (layout 0): detector stuck: `{command}`" in readme
    # results/README.md's section says the same.
    from experiments._report import _gap_sweep_full_section

    section = "\n".join(_gap_sweep_full_section(tmp_path))
    assert f"**Partial**: {len(ran)} of {len(jobs)} runs" in section
    assert "| narrow | 1 of 3 | 0/2 (0.00-0.66) | 1/1 (0.21-1.00) | 1/1 (0.21-1.00) |" in section
    assert "| gap | 2 of 3 | 2/2 (0.34-1.00) |" in section
