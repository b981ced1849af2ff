"""The capture benchmark runs, checks that both ways render the same frames, and writes JSON."""

from __future__ import annotations

import json

import pytest

from robots import capture_benchmark


def test_the_benchmark_compares_both_ways_on_identical_frames(tmp_path):
    out = tmp_path / "bench.json"
    assert capture_benchmark.main(["--frames", "3", "--rounds", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["frames_identical"] is True
    for way in ("always", "on_demand"):
        assert result[f"{way}_cpu_ms_per_frame"] > 0
        assert (
            "getCameraImage (EGL draw and readback)"
            in result[f"{way}_render_stages_wall_ms_per_frame"]
        )
    ratio = result["always_cpu_ms_per_frame"] / result["on_demand_cpu_ms_per_frame"]
    assert result["ratio_cpu_always_to_on_demand"] == pytest.approx(ratio)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="frames >= 2"):
        capture_benchmark.measure(frames=1)
    assert capture_benchmark.main(["--rounds", "0"]) == 2
