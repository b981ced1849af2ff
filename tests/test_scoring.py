"""Hazard-map scores count what they say, on hand-built maps with known answers."""

import math

import numpy as np
import pytest

from divergence.hazard import Hazard
from divergence.scoring import agreement, interior, score_hazard_map


def _masks(shape):
    obstacle = np.zeros(shape, bool)
    obstacle[2:6, 2:6] = True
    band = np.zeros(shape, bool)
    band[1:7, 1:7] = True
    band[2:6, 2:6] = False
    band[3:5, 3:5] = False
    background = ~(obstacle | band)
    return obstacle, background, band


def test_scores_count_known_pixels():
    shape = (10, 10)
    obstacle, background, band = _masks(shape)
    labels = np.full(shape, Hazard.SAFE, np.uint8)
    labels[2:6, 2:4] = Hazard.DANGER  # 8 of the 16 obstacle pixels
    labels[9, :5] = Hazard.CAUTION  # 5 background pixels
    labels[0, 0] = Hazard.DANGER  # 1 background pixel
    s = score_hazard_map(
        labels, obstacle_interior=obstacle, background_interior=background, boundary_band=band
    )
    assert s["danger_fraction"] == pytest.approx(9 / 100)
    assert s["caution_fraction"] == pytest.approx(5 / 100)
    assert s["obstacle_danger_recall"] == pytest.approx(8 / 16)
    assert s["background_danger_rate"] == pytest.approx(1 / background.sum())
    flagged_in_band = ((labels != Hazard.SAFE) & band).sum()
    assert s["boundary_flag_rate"] == pytest.approx(flagged_in_band / band.sum())
    assert s["interior_flag_rate"] == pytest.approx(
        ((labels != Hazard.SAFE) & ~band).sum() / (~band).sum()
    )


def test_perfect_agreement_and_no_information_counts_as_safe():
    reference = np.array(
        [[Hazard.DANGER, Hazard.CAUTION, Hazard.SAFE, Hazard.NO_INFORMATION]], np.uint8
    )
    labels = np.array(
        [[Hazard.DANGER, Hazard.CAUTION, Hazard.NO_INFORMATION, Hazard.DANGER]], np.uint8
    )
    a = agreement(labels, reference)
    for name in ("danger", "caution", "safe"):
        assert a[name]["precision"] == 1.0
        assert a[name]["recall"] == 1.0
        assert a[name]["support"] == 1


def test_empty_masks_give_none_not_a_number():
    labels = np.full((4, 4), Hazard.SAFE, np.uint8)
    empty = np.zeros((4, 4), bool)
    s = score_hazard_map(
        labels, obstacle_interior=empty, background_interior=empty, boundary_band=empty
    )
    assert s["obstacle_danger_recall"] is None
    assert s["boundary_flag_rate"] is None
    assert s["interior_flag_rate"] == 0.0


def test_mask_shape_is_checked():
    labels = np.full((4, 4), Hazard.SAFE, np.uint8)
    ok = np.zeros((4, 4), bool)
    with pytest.raises(ValueError, match="boundary_band"):
        score_hazard_map(labels, obstacle_interior=ok, background_interior=ok, boundary_band=ok[:3])


@pytest.mark.parametrize("margin", [0, 1, 3, 5])
def test_interior_keeps_pixels_at_least_the_margin_from_the_outside(margin):
    # One outside pixel in the middle: along the row and column the interior starts exactly
    # margin + 1 px from it, along the diagonal past margin / sqrt(2); the image border is no
    # boundary, so the corners stay.
    mask = np.ones((31, 41), bool)
    mask[15, 20] = False
    inside = interior(mask, margin)
    for d in range(1, 12):
        assert inside[15, 20 + d] == (d > margin) and inside[15 - d, 20] == (d > margin)
    assert not inside[15, 20]
    assert inside[0, 0] and inside[-1, -1]
    diagonal = [d for d in range(1, 12) if not inside[15 + d, 20 + d]]
    assert max(diagonal, default=0) <= math.ceil(margin / math.sqrt(2))


def test_interior_of_an_empty_or_full_mask():
    assert not interior(np.zeros((8, 8), bool), 2).any()
    assert interior(np.ones((8, 8), bool), 2).all()
    with pytest.raises(ValueError, match="margin_px"):
        interior(np.ones((8, 8), bool), -1)
