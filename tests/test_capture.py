"""Capture end to end: IK before rendering, what the frames and arrays hold, the CLI's files."""

from __future__ import annotations

import json

import numpy as np
import pybullet as p
import pytest

from control import trajectories as tr
from control.ik import POSITION_LIMIT_M, IKError
from robots import capture as capture_module
from robots.arm import (
    camera_pose_pinocchio,
    seed_configuration,
    set_arm_visible,
    set_configuration,
)
from robots.camera import Intrinsics
from robots.capture import Rig, RigSettings, capture, count_robot_pixels, links_in_view
from robots.scene import fig2_scene

START = tr.default_start_pose()
SMALL = Intrinsics.from_fov(96, 64, 30.0)
TINY = RigSettings(backend="tiny", supersample=1)


@pytest.fixture(scope="module")
def scene():
    return fig2_scene(camera_start_world_T_camera=START)


def _assert_no_client_left():
    assert not any(p.isConnected(physicsClientId=i) for i in range(16))


def test_forward_capture_end_to_end(scene):
    v = 0.01
    trajectory = tr.forward(START, n_frames=4, speed_m_per_frame=v)
    result = capture(scene, trajectory, intrinsics=SMALL, settings=TINY)
    _assert_no_client_left()
    n, h, w = 4, SMALL.height, SMALL.width
    assert result.grey.shape == (n, h, w) and result.grey.dtype == np.float32
    assert result.rgb.shape == (n, h, w, 3) and result.rgb.dtype == np.uint8
    assert result.depth_m.shape == (n, h, w) and result.depth_m.dtype == np.float32
    assert result.segmentation.shape == (n, h, w) and result.segmentation.dtype == np.int32
    assert result.world_T_camera.shape == (n, 4, 4)
    assert result.q.shape == (n, 6)
    for name in (
        "ik_position_error_m",
        "ik_orientation_error_deg",
        "fk_disagreement_m",
        "contacts",
        "min_clearance_m",
        "robot_pixels",
        "robot_links_in_view",
    ):
        assert getattr(result, name).shape == (n,), name
    # The camera is where it was asked to be, and both simulators agree on where that is.
    assert result.ik_position_error_m.max() < POSITION_LIMIT_M
    assert result.fk_disagreement_m.max() < 1e-6
    np.testing.assert_allclose(result.twists, np.tile([0, 0, v, 0, 0, 0], (n - 1, 1)), atol=1e-12)
    # The arm never in its own view, never touching the bark; the clearance shrinks as it nears.
    assert np.all(result.robot_pixels == 0)
    assert np.all(result.robot_links_in_view == 0)
    assert np.all(result.contacts == 0)
    assert np.all(np.diff(result.min_clearance_m) < 0)
    # The bark's front face is 0.35 m ahead at the start (fig2_scene), on the optical axis: the
    # central pixel sees it at depth 0.35 - k v, with segmentation id 1.
    centre = result.depth_m[:, h // 2, w // 2]
    np.testing.assert_allclose(centre, 0.35 - v * np.arange(n), atol=1e-3)
    assert np.all(result.segmentation[:, h // 2, w // 2] == 1)
    assert result.grey.std() > 10  # textured, not blank


def test_same_inputs_give_bit_identical_captures(scene):
    trajectory = tr.parallel(START, n_frames=2, speed_m_per_frame=0.005)
    a = capture(scene, trajectory, intrinsics=SMALL, settings=TINY)
    b = capture(scene, trajectory, intrinsics=SMALL, settings=TINY)
    for name in ("grey", "rgb", "depth_m", "segmentation", "q", "twists", "min_clearance_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_capture_without_rendering_has_the_same_motion_contacts_and_clearance(scene):
    trajectory = tr.forward(START, n_frames=4, speed_m_per_frame=0.01)
    with Rig(scene, intrinsics=SMALL, settings=TINY) as rig:
        rendered = rig.capture(trajectory)
    with Rig(scene, intrinsics=SMALL, settings=TINY) as rig:
        blind = rig.capture(trajectory, render=False)
    for name in ("q", "twists", "world_T_camera", "contacts", "min_clearance_m"):
        np.testing.assert_array_equal(getattr(blind, name), getattr(rendered, name), err_msg=name)
    assert blind.grey is None and blind.rgb is None and blind.depth_m is None
    assert blind.segmentation is None and blind.render_ms_per_frame is None
    assert rendered.grey.shape == (4, SMALL.height, SMALL.width)


def test_a_depth_only_capture_has_the_rendered_depth_and_labels(scene):
    # render="depth" ray casts the frames in which the arm cannot be seen and renders the others
    # in full: depth and labels must be the rendered capture's, bit for bit, in both cases.
    trajectory = tr.forward(START, n_frames=3, speed_m_per_frame=0.01)
    q_back = seed_configuration()
    q_back[4] -= 2.5  # the camera looks back at the arm (tests/test_arm_visuals.py)
    with Rig(scene, intrinsics=SMALL) as rig:
        pose_back = camera_pose_pinocchio(rig.pin_arm, rig.pin_arm.model.createData(), q_back)
        back = tr.forward(pose_back, n_frames=2, speed_m_per_frame=0.001)
        rendered = [rig.capture(trajectory)]
        rig.q = q_back
        rendered.append(rig.capture(back))
    with Rig(scene, intrinsics=SMALL) as rig:
        depth_only = [rig.capture(trajectory, render="depth")]
        rig.q = q_back
        depth_only.append(rig.capture(back, render="depth"))
    assert (rendered[0].robot_links_in_view == 0).all() and (rendered[1].robot_pixels > 0).all()
    for full, blind in zip(rendered, depth_only, strict=True):
        for name in ("depth_m", "segmentation", "robot_pixels", "q", "contacts"):
            np.testing.assert_array_equal(getattr(blind, name), getattr(full, name), err_msg=name)
        assert blind.grey is None and blind.rgb is None
    with Rig(scene, intrinsics=SMALL) as rig, pytest.raises(ValueError, match="render must be"):
        rig.capture(trajectory, render="grey")


def test_ik_failure_raises_before_anything_is_rendered(scene, monkeypatch):
    rendered = []
    original = capture_module.Renderer.render

    def counting_render(self, world_T_camera):
        rendered.append(1)
        return original(self, world_T_camera)

    monkeypatch.setattr(capture_module.Renderer, "render", counting_render)
    built = []
    original_build = capture_module.build_scene

    def counting_build(*args, **kwargs):
        built.append(1)
        return original_build(*args, **kwargs)

    monkeypatch.setattr(capture_module, "build_scene", counting_build)
    poses = np.array(tr.forward(START, n_frames=5, speed_m_per_frame=0.01).world_T_camera)
    poses[4, :3, 3] = [4.0, 0.0, 0.45]
    trajectory = tr.CameraTrajectory(world_T_camera=poses, kind="forward")
    with pytest.raises(IKError, match="frame 4 of 5"):
        capture(scene, trajectory, intrinsics=SMALL, settings=TINY)
    assert rendered == [] and built == []
    # In a Rig (scene already built), the failure still comes before any rendering.
    with (
        Rig(scene, intrinsics=SMALL, settings=TINY) as rig,
        pytest.raises(IKError, match="frame 4"),
    ):
        rig.capture(trajectory)
    assert rendered == []
    _assert_no_client_left()


def test_rig_carries_the_arm_from_one_capture_to_the_next(scene):
    first = tr.forward(START, n_frames=3, speed_m_per_frame=0.01)
    with Rig(scene, intrinsics=SMALL, settings=TINY) as rig:
        a = rig.capture(first)
        turn = tr.compose(
            first.world_T_camera[-1], n_frames=3, forward_m_per_frame=0.01, pan_rad_per_frame=0.02
        )
        b = rig.capture(turn)
        client = rig.client_id
        assert p.isConnected(physicsClientId=client)
    assert not p.isConnected(physicsClientId=client)
    # The second capture starts where the first ended: same pose, same joint angles.
    np.testing.assert_array_equal(rig.world_T_camera, turn.world_T_camera[-1])
    np.testing.assert_allclose(b.world_T_camera[0], a.world_T_camera[-1], atol=1e-15)
    np.testing.assert_allclose(b.q[0], a.q[-1], atol=1e-9)
    np.testing.assert_allclose(b.twists[:, 4], -0.02, atol=1e-12)  # pan left: Omega_y < 0


def test_robot_pixel_count_sees_the_arm_when_it_is_in_view(scene):
    # From behind the arm, looking along +x at the wall, the arm covers part of the view; with
    # the arm moved away the wall fills it. So the count is not zero by construction.
    behind = START.copy()
    behind[:3, 3] = [-0.9, 0.0, 0.55]
    with Rig(scene, intrinsics=SMALL, settings=TINY) as rig:
        set_arm_visible(rig.bullet_arm, True)  # a direct render: show the arm's meshes
        set_configuration(rig.bullet_arm, seed_configuration())
        seen = count_robot_pixels(rig.renderer.render(behind).segmentation)[0]
        links_seen = links_in_view(rig.bullet_arm, behind, SMALL)
        for body in (rig.bullet_arm.body_id, rig.bullet_arm.visuals.body_id):
            p.resetBasePositionAndOrientation(
                body, (0, 0, -50), (0, 0, 0, 1), physicsClientId=rig.client_id
            )
        set_configuration(rig.bullet_arm, seed_configuration())  # refreshes the link poses
        gone = count_robot_pixels(rig.renderer.render(behind).segmentation)[0]
    assert seen > 50
    assert gone == 0
    # The frustum test sees the big links too (upper arm, forearm: PyBullet links 2 and 3).
    assert {2, 3} <= set(links_seen)


def test_gap_run_envelope_keeps_the_arm_out_of_view(scene):
    # The gap run's extreme: turn 30 degrees, then 0.5 m straight ahead; the arm must stay behind.
    for sign in (1.0, -1.0):
        turn = tr.compose(START, n_frames=7, pan_rad_per_frame=sign * np.radians(5.0))
        ahead = tr.forward(turn.world_T_camera[-1], n_frames=11, speed_m_per_frame=0.05)
        trajectory = tr.concatenate(turn, ahead)
        result = capture(
            fig2_scene(camera_start_world_T_camera=START, obstacle_distance_m=1.2),
            trajectory,
            intrinsics=Intrinsics.from_fov(64, 42, 30.0),
            settings=TINY,
        )
        assert np.all(result.robot_pixels == 0)
        assert np.all(result.robot_links_in_view == 0)  # proven out of view, not just unseen
        assert result.ik_position_error_m.max() < POSITION_LIMIT_M


def test_capture_rejects_what_is_not_a_trajectory(scene):
    with pytest.raises(ValueError, match="CameraTrajectory"):
        capture(scene, START)
    with pytest.raises(ValueError, match="Scene"):
        capture("fig2", tr.forward(START, n_frames=2, speed_m_per_frame=0.01))


def test_cli_writes_frames_arrays_and_json(tmp_path, capsys):
    out = tmp_path / "pan"
    assert capture_module.main(["--motion", "pan", "--frames", "3", "--out", str(out)]) == 0
    _assert_no_client_left()
    assert sorted(path.name for path in out.iterdir()) == [
        "capture.json",
        "capture.npz",
        "frame_000.png",
        "frame_001.png",
        "frame_002.png",
    ]
    metrics = json.loads((out / "capture.json").read_text())
    for key in (
        "frames",
        "ik_max_position_error_m",
        "ik_max_orientation_error_deg",
        "fk_max_disagreement_m",
        "render_ms_per_frame",
        "contacts",
        "settings",
    ):
        assert key in metrics, key
    assert metrics["frames"] == 3
    assert metrics["contacts"] == 0 and metrics["robot_pixels"] == 0
    assert metrics["robot_links_in_view"] == 0
    assert metrics["settings"]["speed"] == capture_module.DEFAULT_SPEED_DEG_PER_FRAME
    assert metrics["settings"]["speed_unit"] == "deg/frame"
    arrays = np.load(out / "capture.npz")
    assert arrays["grey"].shape == (3, 210, 320)
    np.testing.assert_allclose(
        arrays["twists"][:, 4], -np.radians(capture_module.DEFAULT_SPEED_DEG_PER_FRAME), atol=1e-12
    )
    # Nothing but the output folder: no staging folder left behind.
    assert [path.name for path in tmp_path.iterdir()] == ["pan"]
    assert json.loads(capsys.readouterr().out)["frames"] == 3


def test_cli_replaces_an_old_output_folder(tmp_path):
    out = tmp_path / "roll"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    args = ["--motion", "roll", "--frames", "2", "--backend", "tiny", "--out", str(out)]
    assert capture_module.main(args) == 0
    assert not (out / "stale.txt").exists()
    assert (out / "frame_001.png").is_file()
    assert [path.name for path in tmp_path.iterdir()] == ["roll"]


@pytest.mark.parametrize(
    "bad",
    [
        ["--frames", "1"],
        ["--speed", "-0.5"],
        ["--speed", "nan"],
        ["--texture", "marble"],
        ["--seed", "-2"],
        ["--frames", "400"],  # 2 m ahead: out of the arm's reach, refused before rendering
    ],
)
def test_cli_rejects_bad_arguments_before_writing(tmp_path, bad):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as raised:
        capture_module.main(["--motion", "forward", "--out", str(out), *bad])
    assert raised.value.code == 2
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
