"""The gap run (Figs. 7-9) end to end: the rule finds the gap, and the collision checker works."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.gap_run import GapSettings, run, write_outputs


def _net_turn_deg(result) -> float:
    return result.headings_deg[-1]


@pytest.mark.slow
def test_default_gap_run_succeeds_and_writes_its_figures(tmp_path):
    result = run(GapSettings())
    assert result.success, result.left_workspace
    assert not result.collided
    assert result.min_clearance_m > 0
    write_outputs(result, tmp_path)
    for name in ("path.png", "steps.png", "step4_scene.png", "step4_hazard.png"):
        assert (tmp_path / name).stat().st_size > 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for key in (
        "success",
        "collided",
        "min_clearance_m",
        "steps",
        "path",
        "headings_deg",
        "settings",
        "passed",
    ):
        assert key in metrics
    assert metrics["passed"] is True
    assert len(metrics["path"]) > metrics["steps"]


@pytest.mark.slow
@pytest.mark.parametrize(("offset_m", "sign"), [(0.07, +1), (-0.07, -1)], ids=["left", "right"])
def test_gap_to_one_side_is_found_by_turning_that_way(offset_m, sign):
    result = run(GapSettings(gap_offset_m=offset_m, seed=3))
    assert result.success
    # The first decision already turns towards the gap (positive yaw is left), so does the net turn.
    assert sign * result.headings_deg[1] > 0
    assert sign * _net_turn_deg(result) > 0
    # The camera ends inside the gap: on the gap's side of the start heading.
    assert sign * result.path[-1][1] > 0


@pytest.mark.slow
def test_driving_straight_into_an_obstacle_is_a_collision():
    # The gap is far to the left: straight ahead is the right slab's face.
    result = run(GapSettings(gap_offset_m=0.12, policy="straight"))
    assert result.collided
    assert not result.success
    # The checker stopped the run at the slab's front face, not past it.
    assert result.path[-1][0] < result.layout["far_x_m"] + 0.01
    # Without the camera's views (as the sweep runs it) the run is the same but for the views.
    blind = run(GapSettings(gap_offset_m=0.12, policy="straight"), views=False)
    for key in ("collided", "contact_pairs", "min_clearance_m", "steps", "path", "headings_deg"):
        assert getattr(blind, key) == getattr(result, key), key
    assert all(step.view is None for step in blind.steps_detail)


def test_the_oracle_decides_the_same_without_the_camera_views():
    # The oracle needs depth alone: without views its forward captures are ray cast, not drawn,
    # and the run must be the same run.
    settings = GapSettings(gap_offset_m=0.06, policy="oracle", max_steps=3)
    seen, blind = run(settings), run(settings, views=False)
    for key in ("success", "collided", "min_clearance_m", "steps", "path", "headings_deg"):
        assert getattr(blind, key) == getattr(seen, key), key
    for a, b in zip(seen.steps_detail, blind.steps_detail, strict=True):
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.view is not None and b.view is None


def test_bad_layouts_are_rejected_before_the_run():
    with pytest.raises(ValueError, match="gap width"):
        GapSettings(gap_width_m=0.0)
    with pytest.raises(ValueError, match="in front of the camera"):
        GapSettings(obstacle_distance_m=-0.1)
    with pytest.raises(ValueError, match="texture"):
        GapSettings(texture="tartan")
    with pytest.raises(ValueError, match="cannot carry the camera"):
        run(GapSettings(obstacle_distance_m=1.2))
