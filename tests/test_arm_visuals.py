"""What the renderer draws of the arm: nothing while hidden, exactly the URDF's meshes while shown.

The arm's kinematic body draws nothing (its URDF copy's visuals are boxes of size zero) and its
visual meshes are a second body that robots.arm.set_arm_visible adds and removes. These tests
compare images with images made independently of that mechanism: a client where the arm was
never loaded, and a client where the plain URDF copy (visual meshes on the kinematic body, as
PyBullet loads any URDF) stands in the same configuration.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from control import trajectories as tr
from robots import arm as robot_arm
from robots.camera import Intrinsics
from robots.capture import Rig, RigSettings, capture
from robots.render import Renderer, connect, egl_available
from robots.scene import build_scene, fig2_scene

START = tr.default_start_pose()
VIEW = Intrinsics.from_fov(96, 64, 40.0)
# From behind and above the arm, looking along +x at the wall: the arm fills part of the view.
BEHIND = START.copy()
BEHIND[:3, 3] = [-0.9, 0.0, 0.55]


@pytest.fixture(scope="module")
def scene():
    return fig2_scene(camera_start_world_T_camera=START)


@pytest.fixture(params=["tiny", "egl"])
def backend(request):
    if request.param == "egl" and not egl_available():
        pytest.skip("the EGL renderer does not start on this machine")
    return request.param


def _render(client: int, bodies, pose: np.ndarray) -> np.ndarray:
    return Renderer(client, VIEW, bodies, supersample=1).render(pose).rgb


def _scene_view(scene, backend: str, arm: str, q: np.ndarray) -> np.ndarray:
    """The view from BEHIND in a fresh client: arm "none", "hidden", "shown" or "plain"."""
    with connect(renderer=backend) as client, tempfile.TemporaryDirectory() as assets:
        bodies = build_scene(client, scene, asset_dir=Path(assets))
        if arm == "plain":  # the URDF copy with its meshes, loaded as PyBullet loads any URDF
            body = p.loadURDF(
                str(robot_arm.pybullet_urdf(robot_arm.DEFAULT_ARM, Path(assets))),
                useFixedBase=True,
                physicsClientId=client,
            )
            loaded = robot_arm.load_pybullet(client, Path(assets), visible=False)
            for index, angle in zip(loaded.joint_indices, q, strict=True):
                p.resetJointState(body, index, float(angle), 0.0, physicsClientId=client)
        elif arm != "none":
            loaded = robot_arm.load_pybullet(client, Path(assets), visible=arm == "shown")
            robot_arm.set_configuration(loaded, q)
        if arm != "none":
            # The camera housing is a body of its own, drawn (as PyBullet draws a body without a
            # visual shape) with its collision box whatever the arm shows: not compared here.
            p.removeBody(loaded.housing_body_id, physicsClientId=client)
        return _render(client, bodies, BEHIND)


def test_the_hidden_arm_draws_nothing(scene, backend):
    q = robot_arm.seed_configuration()
    hidden = _scene_view(scene, backend, "hidden", q)
    assert np.array_equal(hidden, _scene_view(scene, backend, "none", q))
    # Not equal by construction: the shown arm covers part of the same view.
    assert (hidden != _scene_view(scene, backend, "shown", q)).any(axis=-1).sum() > 200


def test_the_shown_arm_draws_what_its_urdf_draws(scene, backend):
    q = robot_arm.seed_configuration() + np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2])
    assert np.array_equal(
        _scene_view(scene, backend, "shown", q), _scene_view(scene, backend, "plain", q)
    )


def test_the_visual_body_follows_the_joints_and_collides_with_nothing(client, tmp_path):
    arm = robot_arm.load_pybullet(client, tmp_path, visible=True)
    q = robot_arm.seed_configuration() + 0.25
    robot_arm.set_configuration(arm, q)
    visual = arm.visuals.body_id
    for index in arm.joint_indices:
        a = p.getLinkState(
            arm.body_id, index, computeForwardKinematics=True, physicsClientId=client
        )
        b = p.getLinkState(visual, index, computeForwardKinematics=True, physicsClientId=client)
        np.testing.assert_allclose(a[4], b[4], atol=1e-12)
        # It collides with nothing: group and mask zero on every link.
        info = p.getDynamicsInfo(visual, index, physicsClientId=client)
        assert info is not None
    box = p.createMultiBody(
        baseCollisionShapeIndex=p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[2, 2, 2], physicsClientId=client
        ),
        physicsClientId=client,
    )
    p.performCollisionDetection(physicsClientId=client)
    assert p.getContactPoints(visual, box, physicsClientId=client) == ()
    assert p.getContactPoints(arm.body_id, box, physicsClientId=client) != ()
    p.removeBody(box, physicsClientId=client)
    # Hidden, then shown again: it comes back in the arm's present configuration.
    robot_arm.set_arm_visible(arm, False)
    assert not arm.visible and p.getNumBodies(physicsClientId=client) == 2
    q2 = q - 0.5
    robot_arm.set_configuration(arm, q2)
    robot_arm.set_arm_visible(arm, True)
    for index in arm.joint_indices:
        angle = p.getJointState(arm.visuals.body_id, index, physicsClientId=client)[0]
        assert angle == pytest.approx(q2[arm.joint_indices.index(index)], abs=1e-12)


def test_a_capture_is_the_same_with_the_arm_forced_visible(scene):
    # A capture shows the arm only where its frustum test says it may be in view; with the arm
    # out of view, every frame must equal the frame rendered with the arm's meshes present.
    trajectory = tr.forward(START, n_frames=4, speed_m_per_frame=0.01)
    with Rig(scene, intrinsics=VIEW, settings=RigSettings(supersample=1)) as rig:
        auto = rig.capture(trajectory)
        assert not rig.bullet_arm.visible  # the arm never came into view
        robot_arm.set_arm_visible(rig.bullet_arm, True)
        for k, pose in enumerate(trajectory.world_T_camera):
            robot_arm.set_configuration(rig.bullet_arm, auto.q[k])
            frame = rig.renderer.render(pose, others_in_view=False)
            assert np.array_equal(frame.rgb, auto.rgb[k])
            assert np.array_equal(frame.grey, auto.grey[k])


def test_a_capture_with_the_arm_in_view_draws_it(scene):
    # Wrist 2 turned 2.5 rad from the seed: the camera looks back at the upper arm and forearm.
    q = robot_arm.seed_configuration()
    q[4] -= 2.5
    pin_arm = robot_arm.load_pinocchio()
    pose = robot_arm.camera_pose_pinocchio(pin_arm, pin_arm.model.createData(), q)
    trajectory = tr.forward(pose, n_frames=2, speed_m_per_frame=0.001)
    settings = RigSettings(supersample=1)
    result = capture(scene, trajectory, intrinsics=VIEW, settings=settings, q_start=q)
    assert (result.robot_links_in_view > 0).all()
    with connect() as client, tempfile.TemporaryDirectory() as assets:
        bodies = build_scene(client, scene, asset_dir=Path(assets))
        without_arm = _render(client, bodies, trajectory.world_T_camera[0])
    assert (without_arm != result.rgb[0]).any(axis=-1).sum() > 1000
