"""results/README.md is written from the metrics on disk: the other-textures table."""

from __future__ import annotations

import json

from experiments import _report


def _metrics(value: float, passed: bool) -> dict:
    return {
        "passed": passed,
        "expected": [
            {"metric": "danger_fraction", "comparison": "<=", "threshold": 0.01, "value": value}
        ],
    }


def test_the_other_textures_table_shows_each_texture_beside_the_bark(tmp_path):
    (tmp_path / "roll").mkdir()
    (tmp_path / "roll" / "metrics.json").write_text(json.dumps(_metrics(0.001, True)))
    wall = _report.texture_results(tmp_path, "wall", "roll")
    wall.mkdir(parents=True)
    (wall / "metrics.json").write_text(json.dumps(_metrics(0.25, False)))
    lines = _report._texture_section(tmp_path)
    row = next(line for line in lines if line.startswith("| roll |"))
    assert row == "| roll | danger_fraction | <= 0.01 | 0.001 (yes) | 0.250 (no) | (not run) |"
    # Nothing run: no section at all.
    assert _report._texture_section(tmp_path / "empty") == []


def test_the_calibration_section_counts_the_cells_that_miss(tmp_path):
    good = {
        "texture": "bark",
        "motion": "roll 0.3",
        "noise_grey": 1.0,
        "coverage_3": 0.999,
        "coverage_2": 0.98,
        "danger_fraction": 0.0,
        "caution_fraction": 0.001,
    }
    bad = {**good, "texture": "portrait", "coverage_3": 0.95}
    targets = {
        "coverage_3": 0.99,
        "coverage_2": 0.95,
        "danger_fraction": 0.005,
        "caution_fraction": 0.02,
    }
    (tmp_path / "calibration").mkdir()
    (tmp_path / "calibration" / "calibration.json").write_text(
        json.dumps({"cells": [good, bad], "settings": {"targets": targets, "command": "cmd"}})
    )
    lines = _report._calibration_section(tmp_path)
    assert any("2 cells, 1 meet every target" in line for line in lines)
    assert any(
        line.startswith("| portrait | roll 0.3 |") and "coverage_3" in line for line in lines
    )


def test_the_run_gifs_are_shown_where_they_exist(tmp_path):
    assert _report._videos(tmp_path) == []
    (tmp_path / "gap_run").mkdir()
    (tmp_path / "gap_run" / "run.gif").write_bytes(b"GIF89a")
    lines = _report._videos(tmp_path)
    assert "![gap_run run](gap_run/run.gif)" in lines
    assert not any("forward/run.gif" in line for line in lines)
