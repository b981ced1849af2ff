"""Regression: the experiments reproduce the paper's patterns (docs/design.md §6) end to end.

Each experiment runs with the rig, the detector and the ground truth exactly as its script does,
with fewer frames where the checks still hold, for the default scene and for another seed and
texture family. The assertions are the paper's expected patterns, computed in metrics.json.
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from experiments import forward, pan, pan_forward, parallel, roll, tilt
from experiments._harness import (
    Settings,
    check_settings,
    main,
    parse_size,
    run,
    write_outputs,
)

SCENES = {
    "default": Settings(),
    "other": Settings(seed=7, texture="brick", obstacle_distance_m=0.40),
}


def _run(module, scene: str, tmp_path, frames: int = 24) -> dict:
    """The run's metrics, its outputs written into ``tmp_path / <experiment>``."""
    experiment = module.EXPERIMENT
    settings = replace(SCENES[scene], speed=experiment.speed_default, frames=frames)
    result = run(experiment, settings)
    write_outputs(result, tmp_path / experiment.name)
    return result.metrics


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("module", [pan, tilt, roll], ids=["pan", "tilt", "roll"])
def test_rotation_gives_a_near_empty_hazard_map(module, scene, tmp_path):
    metrics = _run(module, scene, tmp_path)
    assert metrics["danger_fraction"] <= 0.01
    assert metrics["caution_fraction"] <= 0.03
    assert metrics["passed"]


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("module", [forward, pan_forward], ids=["forward", "pan_forward"])
def test_an_approached_obstacle_stands_out(module, scene, tmp_path):
    metrics = _run(module, scene, tmp_path)
    assert metrics["obstacle_danger_recall"] >= 0.8
    assert metrics["background_danger_rate"] <= 0.05
    assert metrics["passed"]


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_parallel_motion_lights_up_the_boundaries(scene, tmp_path):
    metrics = _run(parallel, scene, tmp_path)
    assert metrics["boundary_flag_rate"] >= 3 * metrics["interior_flag_rate"]
    assert metrics["interior_danger_rate"] <= 0.05
    assert metrics["passed"]


def test_outputs_and_metrics_keys(tmp_path):
    metrics = _run(roll, "default", tmp_path, frames=8)
    out = tmp_path / "roll"
    for name in (
        "scene.png",
        "hazard.png",
        "ground_truth_hazard.png",
        "baseline_hazard.png",
        "figure.png",
        "divergence.png",
    ):
        assert (out / name).stat().st_size > 0
    on_disk = json.loads((out / "metrics.json").read_text())
    for key in (
        "experiment",
        "settings",
        "danger_fraction",
        "caution_fraction",
        "obstacle_danger_recall",
        "background_danger_rate",
        "boundary_flag_rate",
        "interior_flag_rate",
        "agreement_with_ground_truth",
        "baseline",
        "expected",
        "passed",
    ):
        assert key in on_disk
    assert on_disk["settings"]["frames"] == 8 == metrics["settings"]["frames"]
    assert not list(out.glob(".*.tmp"))  # nothing half-written left behind


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"texture": "plaid"}, "unknown texture"),
        ({"obstacle_distance_m": -0.2}, "in front of the camera"),
        ({"speed": 0.0}, "speed"),
        ({"frames": 2}, "frames"),
        ({"noise_sigma_grey": -1.0}, "noise"),
    ],
)
def test_bad_settings_are_rejected_before_rendering(change, message):
    with pytest.raises(ValueError, match=message):
        check_settings(replace(Settings(), **change))


@pytest.mark.parametrize("text", ["320", "320x", "axb", "10x10", "320*210"])
def test_malformed_size_is_rejected(text):
    with pytest.raises(ValueError, match="size"):
        parse_size(text)


def test_unreachable_distance_and_too_fast_motion_fail_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "forward"
    with pytest.raises(ValueError, match="within"):
        run(forward.EXPERIMENT, replace(Settings(), obstacle_distance_m=0.08, frames=24))
    with pytest.raises(ValueError, match="px per frame"):
        run(pan.EXPERIMENT, replace(Settings(), speed=1.5))
    # The command line reports the same errors and writes nothing.
    assert main(forward.EXPERIMENT, "", ["--out", str(out), "--obstacle-distance", "0.08"]) == 2
    assert main(pan.EXPERIMENT, "", ["--out", str(out), "--speed", "1.5"]) == 2
    err = capsys.readouterr().err
    assert "within" in err and "px per frame" in err
    assert not out.exists()
