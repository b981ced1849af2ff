"""The renderer's compiled passes equal their numpy definitions bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robots._render_kernels import GREY_WEIGHTS, block_mean_rgb_grey, slab_hits


def _block_mean_oracle(rgba: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """The definition: float32 block sums of s * s slices, divided, rounded; grey in float64."""
    rgb = rgba[..., :3].astype(np.float32)
    total = np.zeros((rgb.shape[0] // s, rgb.shape[1] // s, 3), np.float32)
    for i in range(s):
        for j in range(s):
            total += rgb[i::s, j::s]
    mean = (total / (s * s)).astype(np.float64)
    return np.round(mean).astype(np.uint8), (mean @ GREY_WEIGHTS).astype(np.float32)


@pytest.mark.parametrize("s", [1, 2, 3])
def test_block_means_equal_the_definition(s):
    rng = np.random.default_rng(s)
    rgba = rng.integers(0, 256, (21 * s, 32 * s, 4), dtype=np.uint8)
    rgb, grey = block_mean_rgb_grey(rgba, s)
    rgb_ref, grey_ref = _block_mean_oracle(rgba, s)
    np.testing.assert_array_equal(rgb, rgb_ref)
    np.testing.assert_array_equal(grey, grey_ref)


def test_block_means_round_exact_halves_to_even():
    # Blocks of 2 x 2 whose means are 0.5, 1.5, 2.5 (per channel): half to even gives 0, 2, 2.
    rgba = np.zeros((2, 6, 4), np.uint8)
    rgba[0, 0:2, :3] = 1  # two of four samples are 1: mean 0.5
    rgba[:, 2, :3], rgba[:, 3, :3] = 1, 2  # mean 1.5
    rgba[:, 4, :3], rgba[:, 5, :3] = 2, 3  # mean 2.5
    rgb, grey = block_mean_rgb_grey(rgba, 2)
    np.testing.assert_array_equal(rgb[0, :, 0], [0, 2, 2])
    np.testing.assert_allclose(grey[0], [0.5, 1.5, 2.5], rtol=1e-6)


def test_block_means_reject_a_flat_array():
    with pytest.raises(ValueError, match="rgba_fine must be"):
        block_mean_rgb_grey(np.zeros((4, 4), np.uint8), 2)


def _slab_oracle(origins, directions, half, labels_of_box, near, far):
    """The slab method in numpy, box after box (the renderer's definition)."""
    n = directions.shape[2]
    depth = np.full(n, far)
    labels = np.full(n, -1, dtype=np.int32)
    for origin, direction, h, label in zip(origins, directions, half, labels_of_box, strict=True):
        with np.errstate(divide="ignore", invalid="ignore"):
            inverse = 1.0 / direction
            t1 = (-h[:, None] - origin[:, None]) * inverse
            t2 = (h[:, None] - origin[:, None]) * inverse
        t_enter = np.minimum(t1, t2).max(axis=0)
        t_exit = np.maximum(t1, t2).min(axis=0)
        hit = (t_enter <= t_exit) & (t_enter >= near) & (t_enter < depth)
        depth = np.where(hit, t_enter, depth)
        labels = np.where(hit, label, labels)
    return depth, labels


def test_slab_hits_equal_the_numpy_slab_method():
    rng = np.random.default_rng(5)
    n_boxes, n = 4, 5000
    origins = rng.normal(0.0, 1.0, (n_boxes, 3)) - [0.0, 0.0, 2.0]
    rays = np.vstack([rng.uniform(-0.4, 0.4, (2, n)), np.ones((1, n))])
    # Some rays exactly parallel to a slab (direction component 0), some starting on a face.
    rays[0, :50] = 0.0
    directions = np.stack([Rotation.random(random_state=k).as_matrix() @ rays for k in range(4)])
    directions[1, 1, 100:150] = 0.0
    half = rng.uniform(0.2, 1.0, (n_boxes, 3))
    origins[2, 0] = half[2, 0]  # on the +x face of box 2
    labels_of_box = np.arange(n_boxes, dtype=np.int32)
    depth, labels = slab_hits(origins, directions, half, labels_of_box, 0.01, 20.0)
    depth_ref, labels_ref = _slab_oracle(origins, directions, half, labels_of_box, 0.01, 20.0)
    np.testing.assert_array_equal(depth, depth_ref)
    np.testing.assert_array_equal(labels, labels_ref)
    assert 0.05 < np.mean(labels >= 0) < 0.95  # both hits and misses were tested


def test_slab_hit_of_a_unit_cube_is_its_face():
    # A ray along +z from z = -3 meets the cube [-1, 1]^3 at t = 2, whatever the x, y inside.
    directions = np.array([[[0.0, 0.5], [0.0, -0.25], [1.0, 1.0]]])
    depth, labels = slab_hits(
        np.array([[0.0, 0.0, -3.0]]), directions, np.ones((1, 3)), np.array([7]), 0.01, 20.0
    )
    np.testing.assert_array_equal(depth, [2.0, 2.0])
    np.testing.assert_array_equal(labels, [7, 7])
