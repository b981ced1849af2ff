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
