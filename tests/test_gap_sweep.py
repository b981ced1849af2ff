"""The gap sweep's failure accounting: unreachable layouts are left out, every other error counts."""

from __future__ import annotations

import pytest

from experiments import gap_sweep
from experiments.gap_run import GapSettings, LayoutUnreachable, check_reachable
from experiments.gap_sweep import summarise


def _layout(run: int) -> dict:
    return {
        "run": run,
        "seed": 7,
        "gap_offset_m": 0.0,
        "gap_width_m": 0.12,
        "obstacle_distance_m": 0.4,
        "texture": "bark",
    }


def test_reachability_check_raises_its_own_exception():
    from control import trajectories
    from experiments.gap_run import build_scene

    start = trajectories.default_start_pose()
    scene = build_scene(GapSettings(obstacle_distance_m=1.2), start)
    with pytest.raises(LayoutUnreachable, match="cannot carry the camera"):
        check_reachable(scene, start)
    # A reachable layout passes the same check.
    check_reachable(build_scene(GapSettings(), start), start)


def test_unreachable_layout_is_left_out_and_any_other_error_is_a_failed_run(monkeypatch):
    def fake_run(settings):
        if settings.seed == 1:
            raise LayoutUnreachable("the arm cannot carry the camera through this gap layout")
        if settings.policy == "detector":
            raise ValueError("image motion too fast")
        return {
            "success": True,
            "collided": False,
            "steps": 3,
            "min_clearance_m": 0.02,
            "path": [[0.0, 0.0, 0.45]],
            "headings_deg": [0.0],
        }

    monkeypatch.setattr(gap_sweep, "run", fake_run)
    layouts = [{**_layout(0), "seed": 0}, {**_layout(1), "seed": 1}]
    records = [gap_sweep._one((lay, p)) for lay in layouts for p in ("detector", "dis", "straight")]
    by = {(r["run"], r["policy"]): r for r in records}
    assert "unreachable" in by[(1, "detector")] and "unreachable" in by[(1, "dis")]
    assert by[(0, "detector")]["error"] == "ValueError: image motion too fast"
    assert by[(0, "detector")]["success"] is False
    s = summarise(records)
    # Layout 1 is out for every policy; the detector's error on layout 0 is a counted failure.
    assert s["unreachable_layouts"] == [1]
    assert s["runs"] == 1 and s["success_rate"] == 0.0 and s["errors"] == 1
    assert s["baselines"]["dis"]["runs"] == 1 and s["baselines"]["dis"]["success_rate"] == 1.0
    assert s["baselines"]["dis"]["errors"] == 0


def test_a_bug_is_a_failed_run_not_an_unreachable_layout(monkeypatch):
    def broken(settings):
        raise KeyError("oops")

    monkeypatch.setattr(gap_sweep, "run", broken)
    records = [gap_sweep._one((_layout(0), p)) for p in ("detector", "dis", "straight")]
    s = summarise(records)
    assert s["unreachable_layouts"] == []
    assert s["runs"] == 1 and s["success_rate"] == 0.0 and s["errors"] == 1
    for policy in ("dis", "straight"):
        assert s["baselines"][policy]["errors"] == 1
        assert s["baselines"][policy]["success_rate"] == 0.0
