"""Scene descriptions: placement from the start pose, validation, and the meshes' geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots.camera import Intrinsics, look_along_x_pose, project
from robots.scene import (
    Background,
    Obstacle,
    Scene,
    TextureSettings,
    _box_obj,
    build_scene,
    fig2_scene,
    gap_scene,
)

START = look_along_x_pose((0.1, -0.2, 0.5))


def _yawed_start(yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    pose = START.copy()
    pose[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ START[:3, :3]
    return pose


@pytest.mark.parametrize("yaw_deg", [0.0, 20.0])
def test_fig2_obstacle_is_on_the_optical_axis_at_the_given_distance(yaw_deg):
    pose = _yawed_start(yaw_deg)
    scene = fig2_scene(camera_start_world_T_camera=pose, obstacle_distance_m=0.4)
    (bark,) = scene.obstacles
    axis = pose[:3, 2]
    offset = np.asarray(bark.center_m) - pose[:3, 3]
    # Centre on the axis, front face 0.4 m ahead, facing the camera (yaw = the axis's heading).
    assert np.linalg.norm(np.cross(offset, axis)) == pytest.approx(0.0, abs=1e-12)
    assert offset @ axis == pytest.approx(0.4 + bark.size_m[2] / 2)
    assert bark.yaw_rad == pytest.approx(math.radians(yaw_deg))
    assert bark.texture == "bark" and scene.background.texture != "bark"
    assert scene.background.distance_x_m == pytest.approx(pose[0, 3] + 1.5)


def test_fig2_bark_shows_with_background_around_it():
    k = Intrinsics.default()
    scene = fig2_scene(camera_start_world_T_camera=START)
    width_px = scene.obstacles[0].size_m[0] * k.fx / 0.35
    assert 0.3 * k.width < width_px < 0.7 * k.width  # not the whole view


def test_background_fills_the_view_of_turned_cameras():
    k = Intrinsics.default()
    scene = fig2_scene(camera_start_world_T_camera=START)
    bg = scene.background
    for yaw_deg, pitch_deg in ((25, 0), (-25, 0), (0, 20), (0, -20)):
        # The outermost image corner rays of a camera panned / tilted at the start position.
        half_h = math.radians(k.hfov_deg / 2 + abs(yaw_deg))
        half_v = math.radians(k.vfov_deg / 2 + abs(pitch_deg))
        distance = bg.distance_x_m - START[0, 3]
        assert distance * math.tan(half_h) < bg.width_m / 2
        assert distance * math.tan(half_v) / math.cos(half_h) < bg.height_m / 2


def test_gap_is_centred_to_the_left_by_the_offset():
    scene = gap_scene(camera_start_world_T_camera=START, gap_width_m=0.1, gap_offset_m=0.05)
    left, right = scene.obstacles
    y_left_inner = left.center_m[1] - left.size_m[0] / 2
    y_right_inner = right.center_m[1] + right.size_m[0] / 2
    # Camera left is world +y when looking along +x.
    assert y_left_inner - y_right_inner == pytest.approx(0.1)
    assert (y_left_inner + y_right_inner) / 2 == pytest.approx(START[1, 3] + 0.05)
    assert left.center_m[0] == right.center_m[0] == pytest.approx(START[0, 3] + 0.45 + 0.015)
    assert left.seed != right.seed


def test_scene_descriptions_validate():
    with pytest.raises(
        ValueError, match=r"unknown texture .marble.; expected a family \(bark, brick"
    ):
        Obstacle(name="a", center_m=(0, 0, 0), size_m=(1, 1, 1), texture="marble")
    with pytest.raises(ValueError, match="size_m"):
        Obstacle(name="a", center_m=(0, 0, 0), size_m=(1, 0, 1))
    with pytest.raises(ValueError, match="center_m"):
        Obstacle(name="a", center_m=(0, 0), size_m=(1, 1, 1))
    with pytest.raises(ValueError, match="width_m"):
        Background(distance_x_m=1.0, width_m=-1.0, height_m=1.0, center_yz_m=(0, 0))
    with pytest.raises(ValueError, match="unique"):
        o = Obstacle(name="a", center_m=(0, 0, 0), size_m=(1, 1, 1))
        Scene(obstacles=(o, o), background=Background(1.0, 1.0, 1.0, (0.0, 0.0)))
    with pytest.raises(ValueError, match=r"\+x"):
        fig2_scene(camera_start_world_T_camera=_yawed_start(120.0))
    with pytest.raises(ValueError, match="background"):
        fig2_scene(camera_start_world_T_camera=START, background_distance_m=0.3)
    with pytest.raises(ValueError, match="gap_width_m"):
        gap_scene(camera_start_world_T_camera=START, gap_width_m=0.0)


def test_too_fine_a_texture_is_refused_before_anything_is_built(client, tmp_path):
    import pybullet as p

    scene = fig2_scene(camera_start_world_T_camera=START)
    with pytest.raises(ValueError, match="max_texels"):
        build_scene(
            client, scene, asset_dir=tmp_path, textures=TextureSettings(obstacle_texel_m=1e-5)
        )
    assert p.getNumBodies(physicsClientId=client) == 0
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="asset_dir"):
        build_scene(client, scene, asset_dir=tmp_path / "missing")


def test_box_mesh_faces_point_outwards_and_map_texture_at_one_density():
    size = np.array([0.03, 0.12, 0.10])  # thickness (x), width (y), height (z)
    text = _box_obj(size, (0.12, 0.10))
    v = np.array(
        [
            [float(x) for x in line.split()[1:]]
            for line in text.splitlines()
            if line.startswith("v ")
        ]
    )
    vt = np.array(
        [
            [float(x) for x in line.split()[1:]]
            for line in text.splitlines()
            if line.startswith("vt ")
        ]
    )
    faces = [line.split()[1:] for line in text.splitlines() if line.startswith("f ")]
    assert len(faces) == 12
    np.testing.assert_allclose(np.abs(v).max(axis=0), size / 2)
    for face in faces:
        idx = [int(f.split("/")[0]) - 1 for f in face]
        a, b, c = v[idx]
        normal = np.cross(b - a, c - a)
        centroid = (a + b + c) / 3
        assert normal @ centroid > 0  # counter-clockwise seen from outside
        # Texture coordinates scale with metres by the same factor on every face (one density).
        uv = vt[idx]
        area_3d = np.linalg.norm(normal) / 2
        d1, d2 = uv[1] - uv[0], uv[2] - uv[0]
        area_uv = abs(d1[0] * d2[1] - d1[1] * d2[0]) / 2
        assert area_uv * 0.12 * 0.10 == pytest.approx(area_3d)


def test_front_face_projects_as_predicted(client, tmp_path):
    # The built obstacle occupies the pixels its corners project to (mesh placed and turned right).
    from robots.render import Renderer

    pose = _yawed_start(10.0)
    scene = fig2_scene(camera_start_world_T_camera=pose, obstacle_distance_m=0.6)
    bodies = build_scene(client, scene, asset_dir=tmp_path)
    k = Intrinsics.default()
    frame = Renderer(client, k, bodies).render(pose)
    bark = scene.obstacles[0]
    w, h, t = bark.size_m
    yaw = bark.yaw_rad
    normal = np.array([-math.cos(yaw), -math.sin(yaw), 0.0])
    along = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    front = np.asarray(bark.center_m) + normal * t / 2
    corners = np.array(
        [
            front + sa * w / 2 * along + sz * np.array([0, 0, h / 2])
            for sa in (-1, 1)
            for sz in (-1, 1)
        ]
    )
    camera_T_world = np.linalg.inv(pose)
    uv = project(k, (camera_T_world[:3, :3] @ corners.T).T + camera_T_world[:3, 3])
    rows = np.nonzero((frame.segmentation == 1).any(axis=1))[0]
    cols = np.nonzero((frame.segmentation == 1).any(axis=0))[0]
    assert cols.min() == pytest.approx(uv[:, 0].min(), abs=1.0)
    assert cols.max() == pytest.approx(uv[:, 0].max(), abs=1.0)
    assert rows.min() == pytest.approx(uv[:, 1].min(), abs=1.0)
    assert rows.max() == pytest.approx(uv[:, 1].max(), abs=1.0)
    np.testing.assert_allclose(frame.depth_m[104, 159], 0.6, atol=1e-3)


def _turned(position_m: tuple[float, float, float], yaw_deg: float, pitch_deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = look_along_x_pose(position_m)
    pose[:3, :3] = (
        Rotation.from_euler("zy", [yaw_deg, -pitch_deg], degrees=True).as_matrix() @ pose[:3, :3]
    )
    return pose


@pytest.mark.parametrize("kind", ["fig2", "gap"])
def test_every_pixel_of_the_experiments_views_sees_the_scene(client, tmp_path, kind):
    # Rendered, not reasoned: no pixel is empty (-1) for the poses the experiments reach.
    from robots.render import Renderer

    start = look_along_x_pose((0.0, 0.0, 0.5))
    coarse = TextureSettings(obstacle_texel_m=2e-3, background_texel_m=8e-3)
    if kind == "fig2":
        scene = fig2_scene(camera_start_world_T_camera=start)
        poses = [
            _turned((x, 0.0, 0.5), yaw, pitch)
            for x in (0.0, 0.25)
            for yaw, pitch in ((25, 0), (-25, 0), (0, 20), (0, -20))
        ]
        poses += [look_along_x_pose((0.0, dy, 0.5)) for dy in (-0.3, 0.3)]  # parallel motion
    else:
        scene = gap_scene(camera_start_world_T_camera=start)
        poses = [_turned((0.0, dy, 0.5), yaw, 0) for dy in (-0.15, 0.15) for yaw in (-30, 30)]
        poses += [_turned((0.6, 0.0, 0.5), yaw, 0) for yaw in (-30, 30)]  # through the gap
    bodies = build_scene(client, scene, asset_dir=tmp_path, textures=coarse)
    renderer = Renderer(client, Intrinsics.default(), bodies)
    for pose in poses:
        assert (renderer.render(pose).segmentation >= 0).all(), pose[:3, 3]
