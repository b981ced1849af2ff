"""Rendering: points land on their pixels, depth is metric, labels are right, frames repeat."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from robots.camera import Intrinsics, look_along_x_pose, project
from robots.flicker import subpixel_flicker, translate_subpixel
from robots.render import Frame, Renderer, client_backend, connect, egl_available
from robots.scene import (
    Background,
    Obstacle,
    Scene,
    TextureSettings,
    _box_obj,
    _cached_texture,
    build_scene,
    fig2_scene,
    gap_scene,
)

START = look_along_x_pose((0.0, 0.0, 0.5))
# Coarse texels for tests of geometry, where the texture does not matter: quick to generate.
COARSE = TextureSettings(obstacle_texel_m=1e-3, background_texel_m=6e-3)


def _wall(distance_m: float = 1.5, **kw) -> Background:
    return Background(
        distance_x_m=distance_m, width_m=3.0, height_m=2.0, center_yz_m=(0.0, 0.5), **kw
    )


def _marker(
    client_id: int,
    world_T_camera: np.ndarray,
    point_world: np.ndarray,
    half_m: float,
    asset_dir: Path,
) -> int:
    """A thin square mesh centred on ``point_world``, parallel to the image plane; not a scene body.

    A mesh, not ``GEOM_BOX``: the EGL renderer draws rotated primitive boxes in the wrong place.
    """
    # Box axes: x along the optical axis (thin), y along camera x, z along camera y.
    camera_R_box = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    world_R_box = world_T_camera[:3, :3] @ camera_R_box
    obj = asset_dir / f"marker_{half_m:.6f}.obj"
    obj.write_text(_box_obj(np.array([2e-5, 2 * half_m, 2 * half_m]), (2 * half_m, 2 * half_m)))
    visual = p.createVisualShape(
        p.GEOM_MESH, fileName=str(obj), rgbaColor=[1, 0, 0, 1], physicsClientId=client_id
    )
    return p.createMultiBody(
        baseMass=0.0,
        baseVisualShapeIndex=visual,
        basePosition=point_world.tolist(),
        baseOrientation=Rotation.from_matrix(world_R_box).as_quat().tolist(),  # (x, y, z, w)
        physicsClientId=client_id,
    )


@pytest.mark.parametrize(
    "intrinsics",
    [
        Intrinsics.default(),
        Intrinsics(width=200, height=150, fx=230.0, fy=210.0, cx=80.3, cy=90.6),
    ],
    ids=["default", "off-centre"],
)
def test_known_points_land_on_their_predicted_pixels(any_client, tmp_path, intrinsics):
    client = any_client
    wall_m = 1.5
    bodies = build_scene(
        client, Scene(obstacles=(), background=_wall(wall_m)), asset_dir=tmp_path, textures=COARSE
    )
    z_m = 0.5
    half_m = 5.0 * z_m / intrinsics.fx  # a square about 10 px across
    # Pixels to aim at: centre, near the corners, and off-grid positions.
    w, h = intrinsics.width, intrinsics.height
    targets = np.array(
        [
            [0.5 * w, 0.5 * h],
            [0.2 * w + 0.3, 0.25 * h],
            [0.8 * w, 0.7 * h + 0.4],
            [0.15 * w, 0.85 * h],
        ]
    )
    k_inv = np.linalg.inv(intrinsics.K)
    points_camera = (k_inv @ np.column_stack([targets, np.ones(len(targets))]).T).T * z_m
    points_world = (START[:3, :3] @ points_camera.T).T + START[:3, 3]
    for pw in points_world:
        _marker(client, START, pw, half_m, tmp_path)
    frame = Renderer(client, intrinsics, bodies).render(START)
    # Coverage of each pixel by a marker, from the block-mean inverse depth (exact for two planes).
    rho = 1.0 / frame.depth_m.astype(np.float64)
    coverage = np.clip((rho - 1 / wall_m) / (1 / z_m - 1 / wall_m), 0.0, 1.0)
    predicted = project(intrinsics, points_camera)
    vv, uu = np.mgrid[0:h, 0:w]
    errors = []
    for u_p, v_p in predicted:
        near = (np.abs(uu - u_p) < 12) & (np.abs(vv - v_p) < 12)
        c = np.where(near, coverage, 0.0)
        centroid = np.array([(c * uu).sum(), (c * vv).sum()]) / c.sum()
        assert np.hypot(*(centroid - [u_p, v_p])) < 0.5, (centroid, (u_p, v_p))
        errors.append(centroid - [u_p, v_p])
        # And the marker's area is (2 half f / Z)^2 px^2 (measured within 1.5 %).
        area = (2 * half_m * intrinsics.fx / z_m) * (2 * half_m * intrinsics.fy / z_m)
        assert c.sum() == pytest.approx(area, rel=0.03)
    # No systematic offset either (sampling a 10 px square at supersample 2 leaves up to 0.25 px).
    assert np.hypot(*np.mean(errors, axis=0)) < 0.15


@pytest.mark.parametrize("distance_m", [0.03, 0.35, 1.5])
def test_depth_of_a_fronto_parallel_plane_is_metric(any_client, tmp_path, distance_m):
    client = any_client
    # A plane (the wall) at a known distance along the optical axis: a few cm up to the far wall.
    scene = Scene(obstacles=(), background=_wall(0.5 + distance_m - 0.5))
    start = look_along_x_pose((0.0, 0.0, 0.5))
    bodies = build_scene(client, scene, asset_dir=tmp_path, textures=COARSE)
    frame = Renderer(client, Intrinsics.default(), bodies).render(start)
    np.testing.assert_allclose(frame.depth_m, distance_m, atol=1e-3)
    assert (frame.segmentation == 0).all()


def test_depth_of_a_slanted_plane_matches_the_ray_geometry(any_client, tmp_path):
    client = any_client
    # Camera turned 20 degrees (yaw) and 5 (pitch) towards a wall at x = 1.0: Z(u, v) from rays.
    intrinsics = Intrinsics.default()
    bodies = build_scene(
        client, Scene(obstacles=(), background=_wall(1.0)), asset_dir=tmp_path, textures=COARSE
    )
    pose = START.copy()
    pose[:3, :3] = Rotation.from_euler("zy", [20, -5], degrees=True).as_matrix() @ START[:3, :3]
    frame = Renderer(client, intrinsics, bodies).render(pose)
    vv, uu = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    rays_camera = np.linalg.inv(intrinsics.K) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    rays_world = pose[:3, :3] @ rays_camera  # Z = 1 along each ray
    z_expected = ((1.0 - pose[0, 3]) / rays_world[0]).reshape(uu.shape)
    np.testing.assert_allclose(frame.depth_m, z_expected, atol=1e-3)


def test_segmentation_labels_obstacle_pixels_with_their_ids(any_client, tmp_path):
    client = any_client
    intrinsics = Intrinsics.default()
    scene = gap_scene(camera_start_world_T_camera=START, obstacle_distance_m=1.0, gap_width_m=0.2)
    bodies = build_scene(client, scene, asset_dir=tmp_path, textures=COARSE)
    frame = Renderer(client, intrinsics, bodies).render(START)
    world_T_start_inv = np.linalg.inv(START)
    vv, uu = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    for i, obstacle in enumerate(scene.obstacles):
        width, height, thickness = obstacle.size_m
        c = np.asarray(obstacle.center_m)
        corners_world = np.array(
            [
                c + np.array([-thickness / 2, sy * width / 2, sz * height / 2])
                for sy in (-1, 1)
                for sz in (-1, 1)
            ]
        )
        corners_cam = (world_T_start_inv[:3, :3] @ corners_world.T).T + world_T_start_inv[:3, 3]
        uv = project(intrinsics, corners_cam)
        inside = (
            (uu > uv[:, 0].min() + 1)
            & (uu < uv[:, 0].max() - 1)
            & (vv > uv[:, 1].min() + 1)
            & (vv < uv[:, 1].max() - 1)
        )
        assert inside.sum() > 500
        assert (frame.segmentation[inside] == i + 1).all()
    # The gap shows the wall, id 0; the left slab is on the image's left.
    gap_u = round(intrinsics.cx)
    assert frame.segmentation[round(intrinsics.cy), gap_u] == 0
    assert frame.segmentation[round(intrinsics.cy), 5] == 1
    assert frame.segmentation[round(intrinsics.cy), intrinsics.width - 5] == 2
    assert set(np.unique(frame.segmentation)) == {0, 1, 2}


def test_empty_space_and_other_bodies_are_minus_one(any_client, tmp_path):
    client = any_client
    scene = Scene(
        obstacles=(),
        background=Background(distance_x_m=1.0, width_m=0.2, height_m=0.2, center_yz_m=(0.0, 0.5)),
    )
    bodies = build_scene(client, scene, asset_dir=tmp_path, textures=COARSE)
    _marker(client, START, np.array([0.5, 0.0, 0.5]), 0.01, tmp_path)
    frame = Renderer(client, Intrinsics.default(), bodies).render(START)
    assert frame.segmentation[0, 0] == -1  # empty: beyond the small wall
    assert frame.depth_m[0, 0] == pytest.approx(Intrinsics.default().far_m, rel=1e-4)
    assert frame.segmentation[104, 159] == -1  # the marker, not a scene body
    assert frame.segmentation[104, 135] == 0


def _render_bark(tmp_path, seed: int, renderer: str = "auto") -> Frame:
    """Fig. 2's bark (seed-derived textures) before a wall small enough to generate quickly."""
    fig2 = fig2_scene(camera_start_world_T_camera=START, seed=seed)
    scene = Scene(
        obstacles=fig2.obstacles,
        background=Background(
            1.0, 0.7, 0.5, (0.0, 0.5), texture="stone", seed=fig2.background.seed
        ),
    )
    with connect(renderer=renderer) as client_id:
        bodies = build_scene(client_id, scene, asset_dir=tmp_path)
        return Renderer(client_id, Intrinsics.default(), bodies).render(START)


def test_same_seed_gives_bit_identical_frames_and_another_seed_does_not(tmp_path):
    a = _render_bark(tmp_path / "a", seed=3) if (tmp_path / "a").mkdir() is None else None
    _cached_texture.cache_clear()  # regenerate the textures too
    b = _render_bark(tmp_path / "b", seed=3) if (tmp_path / "b").mkdir() is None else None
    c = _render_bark(tmp_path / "c", seed=4) if (tmp_path / "c").mkdir() is None else None
    for name in ("rgb", "grey", "depth_m", "segmentation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (
        a.grey.dtype == np.float32 and a.rgb.dtype == np.uint8 and a.segmentation.dtype == np.int32
    )
    assert a.depth_m.dtype == np.float32 and a.rgb.shape == (210, 320, 3)
    np.testing.assert_array_equal(a.segmentation, c.segmentation)  # same geometry
    differs = np.abs(a.grey - c.grey)[a.segmentation >= 0]
    assert np.mean(differs > 10) > 0.5


def test_grey_is_the_luma_of_the_block_mean(client, tmp_path):
    bodies = build_scene(client, fig2_scene(camera_start_world_T_camera=START), asset_dir=tmp_path)
    frame = Renderer(client, Intrinsics.default(), bodies, supersample=2).render(START)
    luma = frame.rgb.astype(np.float64) @ [0.299, 0.587, 0.114]
    # rgb is rounded to uint8, grey is not: they agree to within the rounding.
    assert np.abs(frame.grey - luma).max() <= 0.5 + 1e-4
    assert not np.array_equal(frame.grey, np.round(frame.grey))


def test_renderer_rejects_bad_arguments(client, tmp_path):
    bodies = build_scene(
        client, Scene(obstacles=(), background=_wall()), asset_dir=tmp_path, textures=COARSE
    )
    with pytest.raises(ValueError, match="supersample"):
        Renderer(client, Intrinsics.default(), bodies, supersample=0)
    with pytest.raises(ValueError, match="backend"):
        Renderer(client, Intrinsics.default(), bodies, backend="vulkan")
    with connect(renderer="tiny") as tiny_client:
        tiny_bodies = build_scene(
            tiny_client, Scene(obstacles=(), background=_wall()), asset_dir=tmp_path
        )
        with pytest.raises(ValueError, match="egl"):
            Renderer(tiny_client, Intrinsics.default(), tiny_bodies, backend="egl")
    with pytest.raises(ValueError, match="world_T_camera"):
        Renderer(client, Intrinsics.default(), bodies).render(np.eye(3))
    with pytest.raises(ValueError, match="renderer"):
        with connect(renderer="opengl"):
            pass


def test_obstacle_within_a_few_centimetres_is_rendered(any_client, tmp_path):
    client = any_client
    # Front face 2 cm ahead: inside the near plane (1 cm), so visible, at the right depth.
    scene = Scene(
        obstacles=(
            Obstacle(name="bark", center_m=(0.02 + 0.015, 0.0, 0.5), size_m=(0.12, 0.10, 0.03)),
        ),
        background=_wall(),
    )
    bodies = build_scene(
        client, scene, asset_dir=tmp_path, textures=TextureSettings(background_texel_m=6e-3)
    )
    frame = Renderer(client, Intrinsics.default(), bodies).render(START)
    assert (frame.segmentation == 1).all()
    np.testing.assert_allclose(frame.depth_m, 0.02, atol=1e-3)
    assert frame.grey.std() > 10.0


# --- sub-pixel motion: no aliasing flicker -------------------------------------------------------


def test_translate_subpixel_matches_an_analytic_shift():
    vv, uu = np.mgrid[0:60, 0:200].astype(np.float64)
    wave = lambda u: np.cos(2 * np.pi * 0.07 * u + 0.3 * vv)  # noqa: E731
    shifted = translate_subpixel(wave(uu), 0.25)
    np.testing.assert_allclose(shifted[:, 16:-16], wave(uu + 0.25)[:, 16:-16], atol=5e-3)


def test_flicker_measure_is_zero_for_a_translation_and_large_for_jumps():
    vv, uu = np.mgrid[0:120, 0:200].astype(np.float64)
    rng = np.random.default_rng(1)
    waves = [
        (rng.uniform(0, 1 / 6), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)) for _ in range(40)
    ]

    def scene(shift: float) -> np.ndarray:
        return 128 + sum(
            10 * np.cos(2 * np.pi * f * (np.cos(a) * (uu + shift) + np.sin(a) * vv) + p0)
            for f, a, p0 in waves
        )

    before, after = scene(0.0), scene(0.25)
    # The reference translation itself is good to a few per cent near the mirrored borders.
    assert subpixel_flicker(before, after, 0.25) < 0.03
    # The same mean motion made of jumps: a quarter of the pixels move a whole pixel, the rest
    # stay (what nearest-neighbour texels do). The measure sees it.
    jumped = np.where(rng.random(before.shape) < 0.25, scene(1.0), before)
    assert subpixel_flicker(before, jumped, 0.25) > 0.5
    with pytest.raises(ValueError, match="shift_px"):
        subpixel_flicker(before, after, 0.0)


def _lateral(pose: np.ndarray, shift_px: float, depth_m: float, fx: float) -> np.ndarray:
    """The pose moved along camera x so a plane at depth_m shifts by shift_px in the image."""
    moved = pose.copy()
    moved[:3, 3] += moved[:3, 0] * shift_px * depth_m / fx
    return moved


CENTRE = (slice(40, 170), slice(80, 240))


@pytest.mark.parametrize(
    ("name", "position_m", "depth_m"),
    [
        ("bark at 0.35 m", (0.0, 0.0, 0.5), 0.35),
        ("bark at 0.10 m", (0.25, 0.0, 0.5), 0.10),
        ("wall at 1.5 m", (0.0, 0.4, 0.5), 1.5),
    ],
)
def test_default_rendering_moves_smoothly_under_a_quarter_pixel_shift(
    client, tmp_path, name, position_m, depth_m
):
    k = Intrinsics.default()
    bodies = build_scene(client, fig2_scene(camera_start_world_T_camera=START), asset_dir=tmp_path)
    renderer = Renderer(client, k, bodies)
    pose = look_along_x_pose(position_m)
    before = renderer.render(pose)
    after = renderer.render(_lateral(pose, 0.25, depth_m, k.fx))
    expected_label = 0 if name.startswith("wall") else 1
    assert (before.segmentation[CENTRE] == expected_label).all()
    # Measured: 0.05-0.09 with EGL at supersample 2 (docs/rendering.md).
    flicker = subpixel_flicker(before.grey, after.grey, 0.25, region=CENTRE)
    assert flicker < 0.15, f"{renderer.backend} renderer: flicker {flicker:.3f} (EGL needed)"


def test_textures_are_present_in_rendered_frames(client, tmp_path):
    k = Intrinsics.default()
    bodies = build_scene(client, fig2_scene(camera_start_world_T_camera=START), asset_dir=tmp_path)
    renderer = Renderer(client, k, bodies)
    for position_m in ((0.0, 0.0, 0.5), (0.25, 0.0, 0.5), (0.0, 0.4, 0.5)):
        grey = renderer.render(look_along_x_pose(position_m)).grey[CENTRE].astype(np.float64)
        gy, gx = np.gradient(grey)
        # RMS contrast over 0.2, and an RMS gradient of over 5 grey levels per pixel: more than
        # fifteen times the 8-bit rounding noise (0.29 levels RMS) the detector's floor must clear.
        # Measured (EGL, supersample 2): about 300 at 0.35 m, 50 at 0.10 m (texture magnified).
        assert grey.std() / grey.mean() > 0.2, position_m
        assert np.mean(gx**2 + gy**2) > 25.0, position_m


def test_an_aliased_setup_fails_the_flicker_measure(tmp_path):
    # Texels 0.07 px across, no low-pass, one sample per pixel, nearest-neighbour TinyRenderer.
    k = Intrinsics.default()
    scene = Scene(
        obstacles=(Obstacle(name="fine", center_m=(0.365, 0.0, 0.5), size_m=(0.06, 0.06, 0.03)),),
        background=_wall(),
    )
    region = (slice(80, 130), slice(135, 185))
    with connect(renderer="tiny") as client_id:
        bodies = build_scene(
            client_id,
            scene,
            asset_dir=tmp_path,
            textures=TextureSettings(
                obstacle_texel_m=0.04e-3, band_limit_texels=0.0, background_texel_m=6e-3
            ),
        )
        renderer = Renderer(client_id, k, bodies, supersample=1)
        before = renderer.render(START)
        after = renderer.render(_lateral(START, 0.25, 0.35, k.fx))
    assert (before.segmentation[region] == 1).all()
    assert subpixel_flicker(before.grey, after.grey, 0.25, region=region) > 0.5


def test_connect_disconnects_even_when_the_body_raises():
    with pytest.raises(RuntimeError, match="boom"):
        with connect(renderer="tiny") as client_id:
            assert p.isConnected(physicsClientId=client_id)
            raise RuntimeError("boom")
    assert not p.isConnected(physicsClientId=client_id)


def test_a_second_egl_client_is_refused_and_the_first_keeps_rendering(client, tmp_path):
    if client_backend(client) != "egl":
        pytest.skip("the EGL renderer does not start on this machine")
    bodies = build_scene(
        client, Scene(obstacles=(), background=_wall()), asset_dir=tmp_path, textures=COARSE
    )
    renderer = Renderer(client, Intrinsics.default(), bodies)
    first = renderer.render(START)
    with pytest.raises(RuntimeError, match="only one at a time"):
        with connect(renderer="egl"):
            pass
    with pytest.raises(RuntimeError, match="only one at a time"):
        with connect():
            pass
    with connect(renderer="tiny"):  # Tiny clients alongside are fine
        pass
    np.testing.assert_array_equal(renderer.render(START).grey, first.grey)


def test_the_egl_answer_is_passed_on_and_a_positive_probe_remembered(monkeypatch, tmp_path):
    from robots import render

    monkeypatch.setenv("RIG_LOG", str(tmp_path / "log" / "pybullet.log"))
    try:
        # A parent's answer, in the environment, is taken as it is: no probe.
        monkeypatch.setattr(render, "_probe_egl", lambda: pytest.fail("probed"))
        monkeypatch.setenv("RIG_EGL", "0")
        render.egl_available.cache_clear()
        assert render.egl_available() is False
        # Without it: probed once, a positive answer kept beside the log, and passed on.
        monkeypatch.delenv("RIG_EGL")
        calls = []
        monkeypatch.setattr(render, "_probe_egl", lambda: calls.append(1) or True)
        render.egl_available.cache_clear()
        record = render._probe_record()
        assert record is None or not record.exists()
        assert render.egl_available() is True
        assert calls == [1]
        import os

        assert os.environ["RIG_EGL"] == "1"
        if record is not None:
            assert record.parent == tmp_path / "log" and record.is_file()
            monkeypatch.delenv("RIG_EGL")
            render.egl_available.cache_clear()
            assert render.egl_available() is True
            assert calls == [1]  # remembered, not probed again
        # A negative probe is not remembered.
        if record is not None:
            record.unlink()
        monkeypatch.delenv("RIG_EGL", raising=False)
        monkeypatch.setattr(render, "_probe_egl", lambda: calls.append(0) or False)
        render.egl_available.cache_clear()
        assert render.egl_available() is False
        assert record is None or not record.exists()
    finally:
        render.egl_available.cache_clear()


def _egl_plugin_path() -> str:
    import importlib.util

    return importlib.util.find_spec("eglRenderer").origin


def test_egl_shadow_pass_is_off_so_a_client_s_first_image_is_its_steady_image(tmp_path):
    """The EGL plugin's shadow-map pass is off after connect (robots._egl_shadows), and every
    image of a view is the same from a client's first one on. Switched on, the pass darkens the
    obstacle's edges, and only from the third image after the switch (its map lags), so a view's
    image would depend on the images made before it; switched off, the images are back."""
    if not egl_available():
        pytest.skip("the EGL renderer does not start on this machine")
    from robots._egl_shadows import set_shadow_map, shadow_map_enabled

    plugin = _egl_plugin_path()
    with connect(renderer="egl") as client_id:
        assert shadow_map_enabled(plugin) is False
        bodies = build_scene(
            client_id,
            fig2_scene(camera_start_world_T_camera=START),
            asset_dir=tmp_path,
            textures=COARSE,
        )
        renderer = Renderer(client_id, Intrinsics.default(), bodies)
        first, second, off = (renderer.render(START) for _ in range(3))
        try:
            assert set_shadow_map(plugin, True) and shadow_map_enabled(plugin) is True
            on = [renderer.render(START).rgb for _ in range(4)]
        finally:
            assert set_shadow_map(plugin, False)
        again = renderer.render(START).rgb
    assert shadow_map_enabled(plugin) is False
    for early in (first, second):
        np.testing.assert_array_equal(early.rgb, off.rgb)
        np.testing.assert_array_equal(early.grey, off.grey)
    np.testing.assert_array_equal(on[0], off.rgb)
    np.testing.assert_array_equal(on[1], off.rgb)
    np.testing.assert_array_equal(on[2], on[3])
    changed = np.abs(on[3].astype(int) - off.rgb).max(axis=-1) > 0
    assert changed.sum() > 100
    np.testing.assert_array_equal(again, off.rgb)


def test_the_shadow_flag_lookup_finds_nothing_in_files_that_lack_it(tmp_path):
    """Not an ELF file, or an ELF file without the symbol: no offset, so nothing is ever written
    (the right offset in the plugin is proven by the switch test above changing its images)."""
    import sys

    from robots._egl_shadows import _symbol_offset

    junk = tmp_path / "junk.so"
    junk.write_bytes(b"\x7fELF\x02\x01" + bytes(58))  # a 64-bit ELF header, no section table
    text = tmp_path / "text.so"
    text.write_bytes(b"not an ELF file at all")
    assert _symbol_offset(str(junk)) is None
    assert _symbol_offset(str(text)) is None
    assert _symbol_offset(sys.executable) is None


def test_the_shadow_flag_lookup_survives_a_profiler_that_keeps_its_frames():
    """A sampling profiler (a Dask worker's) keeps references to the frames it sees, and so to
    the lookup's arrays after it returns: over a memory map of the plugin that made closing the
    map raise BufferError (a sweep's first job on a worker failed so). The lookup reads the
    file's bytes and gives the same offset with every frame kept."""
    import importlib.util
    import sys

    from robots._egl_shadows import _symbol_offset

    plugin = importlib.util.find_spec("eglRenderer").origin
    plain = _symbol_offset.__wrapped__(plugin)
    kept = []

    def keep(frame, event, arg):
        if event == "call":
            kept.append(frame)

    sys.setprofile(keep)
    try:
        profiled = _symbol_offset.__wrapped__(plugin)
    finally:
        sys.setprofile(None)
    assert any(frame.f_code.co_name == "_find_flag" for frame in kept)  # its arrays kept alive
    assert profiled == plain
    assert plain is not None
