"""The shared labelling rule: thresholds are speed / distance, labels follow max |D_phi|."""

import warnings

import numpy as np
import pytest

from divergence.hazard import Hazard, HazardLevels, hazard_image, hazard_score, label_hazard


def test_thresholds_are_speed_over_distance():
    levels = HazardLevels(danger_distance_m=0.4, caution_distance_m=0.8)
    d_danger, d_caution = levels.thresholds_per_frame(0.004)
    assert d_danger == pytest.approx(0.004 / 0.4)
    assert d_caution == pytest.approx(0.004 / 0.8)
    assert levels.tau_frames(0.004) == pytest.approx((100.0, 200.0))


def test_approach_labels_follow_time_to_contact():
    # D = v / Z for approach (paper Sec. II): a plane at Z labels by Z against the distances.
    speed = 0.005
    depths = np.array([[0.3, 0.45, 0.6, 0.9, 1.5, 3.0]])
    d = np.repeat((speed / depths)[None], 4, axis=0)
    labels = label_hazard(d, speed_m_per_frame=speed)
    expected = [
        Hazard.DANGER,
        Hazard.DANGER,
        Hazard.CAUTION,
        Hazard.CAUTION,
        Hazard.SAFE,
        Hazard.SAFE,
    ]
    assert labels[0].tolist() == [int(e) for e in expected]


def test_sign_does_not_matter_and_one_direction_suffices():
    d = np.zeros((4, 1, 2))
    d[2, 0, 0] = -0.02  # receding: still something near
    d[1, 0, 1] = 0.02
    labels = label_hazard(d, speed_m_per_frame=0.005)
    assert (labels == Hazard.DANGER).all()


def test_no_information_is_distinct_and_drawn_black():
    d = np.full((4, 1, 3), 0.05)
    informative = np.ones_like(d, dtype=bool)
    informative[:, 0, 0] = False
    d[:, 0, 1] = np.nan
    labels = label_hazard(d, speed_m_per_frame=0.005, informative=informative)
    assert labels[0].tolist() == [Hazard.NO_INFORMATION, Hazard.NO_INFORMATION, Hazard.DANGER]
    assert hazard_image(labels)[0].tolist() == [0, 0, 255]


@pytest.mark.parametrize("speed", [0.0, -1.0, float("nan")])
def test_bad_speed_is_rejected(speed):
    with pytest.raises(ValueError, match="speed_m_per_frame"):
        label_hazard(np.zeros((4, 2, 2)), speed_m_per_frame=speed)


def test_levels_are_validated():
    with pytest.raises(ValueError, match="caution_distance_m"):
        HazardLevels(danger_distance_m=1.0, caution_distance_m=0.5)
    with pytest.raises(ValueError, match="danger_distance_m"):
        HazardLevels(danger_distance_m=0.0)


def test_hazard_score_is_the_largest_informative_finite_magnitude():
    rng = np.random.default_rng(5)
    d = rng.normal(0.0, 0.01, (4, 13, 17))
    d[0, 0, :5] = [np.nan, np.inf, -np.inf, np.nan, np.nan]
    d[:, 1, 1] = np.nan  # no finite direction: NaN
    informative = rng.random(d.shape) > 0.3
    informative[:, 2, 2] = False  # no informative direction: NaN
    got = hazard_score(d, informative)
    want = np.full(d.shape[1:], np.nan)
    for r in range(d.shape[1]):
        for c in range(d.shape[2]):
            values = [
                abs(v)
                for v, ok in zip(d[:, r, c], informative[:, r, c], strict=True)
                if ok and np.isfinite(v)
            ]
            if values:
                want[r, c] = max(values)
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[1, 1]) and np.isnan(got[2, 2])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the all-NaN pixel
        every_finite = np.nanmax(np.where(np.isfinite(d), np.abs(d), np.nan), axis=0)
    np.testing.assert_array_equal(hazard_score(d), every_finite)
    with pytest.raises(ValueError, match="informative mask must have"):
        hazard_score(d, informative[:2])
