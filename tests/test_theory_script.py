"""experiments.theory writes its figure and metrics, and the metrics show the theory holding."""

import json

from experiments import theory


def test_theory_script_writes_figure_and_metrics_with_exact_residuals(tmp_path):
    assert theory.main(["--out", str(tmp_path)]) == 0
    assert (tmp_path / "theory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left
    residuals = metrics["max_abs_residual_per_frame"]
    settings = metrics["settings"]
    for title, value in residuals.items():
        if "perspective vs paper (sphere)" in title:
            continue  # the one row that compares two projections, not a computation with its truth
        if "reprojected" in title:  # finite differences: second order in 1 px / R_s
            assert value < 10 * settings["rotation_rad_per_frame"] / settings["focal_px"] ** 2
        else:
            assert value < 1e-12, title
    # The perspective pan residual reaches, and never exceeds, 2 |omega| r / f.
    assert 0.99 < metrics["perspective_pan"]["max_ratio_to_bound_2_omega_r_over_f"] <= 1.0 + 1e-12
    assert metrics["field_vs_moved_points_max_abs_px_per_frame"] < 1e-6
    assert metrics["z_min_bound"]["violations"] == 0
    assert metrics["z_min_bound"]["scenes"] > 300
