"""The arm in both backends: same robot, same camera frame, contacts seen by PyBullet."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from robots import arm as robot_arm
from robots.contacts import ContactSettings, check_contacts


@pytest.fixture(params=robot_arm.ARM_NAMES)
def arm_name(request):
    return request.param


def test_pybullet_urdf_has_absolute_mesh_paths(tmp_path, arm_name):
    path = robot_arm.pybullet_urdf(arm_name, tmp_path)
    text = path.read_text()
    assert "package://" not in text
    meshes = [part.split('"')[0] for part in text.split('<mesh filename="')[1:]]
    assert len(meshes) >= 14  # visual and collision mesh of every link
    assert all(robot_arm.Path(mesh).is_file() for mesh in meshes)


def test_joints_are_mapped_by_name(client, tmp_path, arm_name):
    arm = robot_arm.load_pybullet(client, tmp_path, arm_name)
    names = [
        p.getJointInfo(arm.body_id, index, physicsClientId=client)[1].decode()
        for index in arm.joint_indices
    ]
    assert tuple(names) == robot_arm.JOINT_NAMES
    # PyBullet's joint 0 is the fixed world joint: indices are shifted, not equal to positions.
    assert arm.joint_indices[0] != 0
    assert p.getJointInfo(arm.body_id, 0, physicsClientId=client)[2] == p.JOINT_FIXED


def test_pybullet_and_pinocchio_agree_on_the_camera_frame(client, tmp_path, arm_name):
    pin_arm = robot_arm.load_pinocchio(arm_name)
    data = pin_arm.model.createData()
    bullet_arm = robot_arm.load_pybullet(client, tmp_path, arm_name)
    rng = np.random.default_rng(20261213)
    lower, upper = pin_arm.model.lowerPositionLimit, pin_arm.model.upperPositionLimit
    for _ in range(25):
        q = rng.uniform(lower, upper)
        robot_arm.set_configuration(bullet_arm, q)
        bullet = robot_arm.camera_pose_pybullet(bullet_arm)
        pinocchio = robot_arm.camera_pose_pinocchio(pin_arm, data, q)
        assert np.linalg.norm(bullet[:3, 3] - pinocchio[:3, 3]) < 1e-6
        assert np.abs(bullet[:3, :3] - pinocchio[:3, :3]).max() < 1e-6


def test_camera_sits_on_the_flange_normal(arm_name):
    # Turning the last joint (whose axis is the flange normal) must spin the camera about its own
    # optical axis and nothing else: the twist per radian in the camera frame is (0, 0, 0, 0, 0, 1).
    pin_arm = robot_arm.load_pinocchio(arm_name)
    data = pin_arm.model.createData()
    q = robot_arm.seed_configuration(arm_name)
    step = 1e-6
    before = robot_arm.camera_pose_pinocchio(pin_arm, data, q)
    after = robot_arm.camera_pose_pinocchio(pin_arm, data, q + step * np.eye(6)[5])
    twist_per_rad = pin.log6(pin.SE3(before).actInv(pin.SE3(after))).vector / step
    np.testing.assert_allclose(twist_per_rad, [0, 0, 0, 0, 0, 1], atol=1e-6)
    # And the optical centre is offset_m ahead of the flange, along the flange normal.
    flange = data.oMf[pin_arm.flange_frame_id].homogeneous
    offset = before[:3, 3] - flange[:3, 3]
    np.testing.assert_allclose(offset, pin_arm.mount.offset_m * flange[:3, 2], atol=1e-12)


def test_seed_puts_the_arm_behind_the_camera():
    from control import ik
    from control.trajectories import default_start_pose

    pin_arm = robot_arm.load_pinocchio()
    data = pin_arm.model.createData()
    start = default_start_pose()
    q = ik.initial_configuration(pin_arm, start)
    pin.framesForwardKinematics(pin_arm.model, data, q)
    joints = np.array([data.oMi[j].translation for j in range(1, pin_arm.model.njoints)])
    depth_along_axis = (joints - start[:3, 3]) @ start[:3, 2]
    assert depth_along_axis.max() < -0.05  # every joint at least 5 cm behind the camera
    shoulder, elbow = joints[1], joints[2]
    assert elbow[2] > shoulder[2] + 0.3  # elbow up


def _box(client, center, half_extents):
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client)
    return p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=shape,
        basePosition=center,
        physicsClientId=client,
    )


def test_contact_checker_sees_a_link_in_an_obstacle(client, tmp_path):
    arm = robot_arm.load_pybullet(client, tmp_path)
    pin_arm = robot_arm.load_pinocchio()
    q = robot_arm.seed_configuration()
    robot_arm.set_configuration(arm, q)
    data = pin_arm.model.createData()
    pin.framesForwardKinematics(pin_arm.model, data, q)
    elbow = data.oMi[3].translation
    camera = robot_arm.camera_pose_pybullet(arm)

    # A box around the elbow: the forearm or upper arm is inside it.
    around_elbow = _box(client, elbow.tolist(), [0.05, 0.05, 0.05])
    report = check_contacts(arm, (around_elbow,))
    assert report.count >= 1
    assert {name for name, _ in report.pairs} & {"upper_arm_link", "forearm_link"}
    assert report.min_clearance_m < 0

    # A box 20 cm ahead of the camera, 5 cm thick: clear, and its clearance is about 20 cm minus
    # half its thickness (the housing front is the camera centre).
    ahead = camera[:3, 3] + 0.20 * camera[:3, 2]
    in_front = _box(client, ahead.tolist(), [0.025, 0.025, 0.025])
    report = check_contacts(arm, (in_front,))
    assert report.count == 0
    assert report.min_clearance_m == pytest.approx(0.175, abs=2e-3)

    # The camera housing counts as robot: a small thin plate 1 cm ahead of the flange, across
    # the flange normal (world x at the seed), is inside the housing only.
    flange = robot_arm.flange_pose_pybullet(arm)
    np.testing.assert_allclose(flange[:3, 2], [1, 0, 0], atol=1e-3)
    plate_center = flange[:3, 3] + 0.01 * flange[:3, 2]
    plate = _box(client, plate_center.tolist(), [0.001, 0.01, 0.01])
    report = check_contacts(arm, (plate,), settings=ContactSettings(contact_margin_m=0.0))
    assert report.pairs == (("camera_housing", plate),)


def test_contact_settings_reject_bad_values():
    with pytest.raises(ValueError, match="contact_margin_m"):
        ContactSettings(contact_margin_m=-0.01)
    with pytest.raises(ValueError, match="clearance_search_m"):
        ContactSettings(clearance_search_m=float("nan"))


def test_mount_and_arm_name_are_validated():
    with pytest.raises(ValueError, match="offset_m"):
        robot_arm.CameraMount(offset_m=0.0)
    with pytest.raises(ValueError, match="ur5"):
        robot_arm.urdf_path("ur7")


def test_straight_through_the_gap_only_the_housing_comes_near(client, tmp_path):
    # Default gap_scene: a 0.10 m gap on the start axis, slabs' front faces 0.45 m ahead and 3 cm
    # thick. Going straight until the camera is past the far face (0.555 m), the nearest robot
    # part must be the 4 cm housing inside the gap, at 0.05 - 0.02 = 0.030 m from the slabs: the
    # wrist (15 cm behind the camera) never reaches the front faces.
    from control import ik
    from control import trajectories as tr
    from robots.scene import gap_scene

    start = tr.default_start_pose()
    scene = gap_scene(camera_start_world_T_camera=start)
    # Collision boxes straight from the scene description (robots.scene's box convention: x is
    # the thickness, y the width, z the height, turned by yaw); textures are not needed here.
    slabs = []
    for obstacle in scene.obstacles:
        width, height, thickness = obstacle.size_m
        shape = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=[thickness / 2, width / 2, height / 2],
            physicsClientId=client,
        )
        slabs.append(
            p.createMultiBody(
                baseMass=0.0,
                baseCollisionShapeIndex=shape,
                basePosition=obstacle.center_m,
                baseOrientation=p.getQuaternionFromEuler([0.0, 0.0, obstacle.yaw_rad]),
                physicsClientId=client,
            )
        )
    arm = robot_arm.load_pybullet(client, tmp_path)
    pin_arm = robot_arm.load_pinocchio()
    trajectory = tr.forward(start, n_frames=112, speed_m_per_frame=0.005)
    solution = ik.solve_trajectory(
        pin_arm.model,
        pin_arm.camera_frame_id,
        trajectory.world_T_camera,
        ik.initial_configuration(pin_arm, start),
    )
    clearances = []
    for q in solution.q:
        robot_arm.set_configuration(arm, q)
        report = check_contacts(arm, tuple(slabs))
        assert report.count == 0
        clearances.append(report.min_clearance_m)
    housing_half_width = 0.5 * arm.mount.housing_width_m
    assert min(clearances) == pytest.approx(0.05 - housing_half_width, abs=1e-3)
    # At the start the nearest points are the housing's front edge (2 cm off axis) and the slabs'
    # inner edges (5 cm off axis), 0.45 m ahead.
    assert clearances[0] == pytest.approx(np.hypot(0.45, 0.05 - housing_half_width), abs=1e-3)
