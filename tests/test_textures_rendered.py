"""Rendered textures move smoothly: the flicker measure on the man-made families and a photograph.

The same measure and limit as the bark in tests/test_render.py (docs/rendering.md): a quarter-pixel
shift of the obstacle plane must look like a quarter-pixel shift after the detector's smoothing,
not like texels jumping.
"""

from __future__ import annotations

import pytest

from robots.camera import Intrinsics, look_along_x_pose
from robots.flicker import subpixel_flicker
from robots.render import Renderer
from robots.scene import build_scene, fig2_scene

START = look_along_x_pose((0.0, 0.0, 0.5))
CENTRE = (slice(40, 170), slice(80, 240))


def _moved(pose, shift_px: float, depth_m: float, fx: float, axis: int):
    moved = pose.copy()
    moved[:3, 3] += moved[:3, axis] * shift_px * depth_m / fx
    return moved


@pytest.mark.parametrize("texture", ["wall", "planks", "portrait"])
@pytest.mark.parametrize(
    ("position_m", "depth_m"), [((0.0, 0.0, 0.5), 0.35), ((0.25, 0.0, 0.5), 0.10)]
)
def test_textures_move_smoothly_under_a_quarter_pixel_shift(
    client, tmp_path, texture, position_m, depth_m
):
    k = Intrinsics.default()
    scene = fig2_scene(camera_start_world_T_camera=START, texture=texture)
    renderer = Renderer(client, k, build_scene(client, scene, asset_dir=tmp_path))
    pose = look_along_x_pose(position_m)
    before = renderer.render(pose)
    assert (before.segmentation[CENTRE] == 1).all()
    # Shift along the camera's y axis (image rows): planks' grain runs along x, so a shift along
    # x changes almost nothing there, and the measure needs a change to compare.
    after = renderer.render(_moved(pose, 0.25, depth_m, k.fy, axis=1))
    flicker = subpixel_flicker(before.grey.T, after.grey.T, 0.25, region=CENTRE[::-1])
    print(f"{texture} at {depth_m} m: flicker {flicker:.3f}")
    assert flicker < 0.15, f"{renderer.backend} renderer: flicker {flicker:.3f} (EGL needed)"
