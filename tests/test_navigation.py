"""The navigation rule picks the paper's section on synthetic hazard maps, ties included."""

import numpy as np
import pytest

from control.navigation import NavigationParams, choose_section, hazard_indices, heading_change_rad
from divergence.hazard import Hazard

K = np.array([[600.0, 0, 149.5], [0, 600.0, 104.5], [0, 0, 1]])


def _map(h=210, w=300):
    return np.full((h, w), Hazard.SAFE, np.uint8)


def test_index_is_danger_plus_a_tenth_of_caution():
    labels = _map()
    labels[0:10, 0:10] = Hazard.DANGER  # 100 danger in section (0, 0)
    labels[80:90, 120:140] = Hazard.CAUTION  # 200 caution in the centre section
    labels[100:101, 250:260] = Hazard.NO_INFORMATION  # counts as nothing
    index = hazard_indices(labels)
    expected = np.zeros((3, 3))
    expected[0, 0] = 100
    expected[1, 1] = 20
    np.testing.assert_array_equal(index, expected)


def test_obstacle_on_the_right_turns_left_by_the_section_centre_angle():
    labels = _map()
    labels[:, 100:] = Hazard.DANGER  # centre and right columns
    yaw, (row, col), _ = heading_change_rad(labels, K)
    assert col == 0 and row == 1
    assert yaw == pytest.approx(np.arctan((149.5 - 49.5) / 600.0))
    assert yaw > 0


def test_obstacle_on_the_left_turns_right():
    labels = _map()
    labels[:, :200] = Hazard.CAUTION
    yaw, (_, col), _ = heading_change_rad(labels, K)
    assert col == 2 and yaw < 0


def test_empty_map_goes_straight():
    yaw, section, _ = heading_change_rad(_map(), K)
    assert section == (1, 1)
    assert yaw == pytest.approx(0.0, abs=1e-12)


def test_ties_prefer_the_centre_then_the_left():
    index = np.array([[5.0, 1, 5], [1, 9, 1], [5, 1, 5]])
    assert choose_section(index) == (0, 1)  # centre column beats the side columns
    index = np.array([[5.0, 9, 5], [1, 9, 1], [5, 9, 5]])
    assert choose_section(index) == (1, 0)  # left/right tie goes left


def test_turn_is_clipped():
    params = NavigationParams(max_turn_rad=0.05)
    labels = _map()
    labels[:, 100:] = Hazard.DANGER
    yaw, _, _ = heading_change_rad(labels, K, params)
    assert yaw == pytest.approx(0.05)


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="frames_per_step"):
        NavigationParams(frames_per_step=2)
    with pytest.raises(ValueError, match="step_length_m"):
        NavigationParams(step_length_m=0.0)
    with pytest.raises(ValueError, match="hazard map"):
        hazard_indices(np.zeros(5, np.uint8))


def test_yaw_turns_a_level_camera_left_about_world_up():
    from control.navigation import yawed

    pose = np.eye(4)
    pose[:3, :3] = np.array(
        [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    )  # looking along +x
    pose[:3, 3] = (0.5, 0.1, 0.4)
    turned = yawed(pose, np.pi / 2)
    np.testing.assert_allclose(
        turned[:3, 2], [0.0, 1.0, 0.0], atol=1e-15
    )  # now looking along +y (left)
    np.testing.assert_array_equal(turned[:3, 3], pose[:3, 3])
    np.testing.assert_allclose(yawed(turned, -np.pi / 2), pose, atol=1e-15)
