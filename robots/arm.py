"""The arm: a UR10 from example-robot-data, loaded from one URDF into Pinocchio and PyBullet.

One URDF, one loader per backend with the same arguments, so both see the same robot
(the robot_descriptions pattern):

- :func:`urdf_path` locates the URDF in example-robot-data 6.x, which ships no Python module: its
  data sits under ``cmeel.prefix/share/example-robot-data`` of the installed distribution.
- :func:`load_pinocchio` builds the kinematic model from that file and adds the camera as an
  operational frame (``model.addFrame``), then makes a new ``Data`` (docs/design.md §7).
- :func:`load_pybullet` loads a copy of the same file whose ``package://`` prefixes are rewritten to
  absolute paths (PyBullet's search path does not resolve them for a copied URDF), maps joints by
  NAME (PyBullet joint 0 is the fixed world joint), and adds a collision-only box for the camera
  housing so that contact checks see the camera too.

What the renderer draws of the arm (:func:`set_arm_visible`): the arm's visual meshes are about
9 MB of COLLADA, and the software OpenGL renderer (Mesa llvmpipe) transforms every one of their
vertices at every frame, in view or not: with them, a 640 x 420 frame of a gap scene took 33 ms,
without them 18 ms (median over a gap run's frames, one core). So the URDF multibody that
kinematics and contacts use draws nothing (each ``<visual>`` of its URDF copy is a box of size
zero, far out of view: a link without a visual element would be drawn with its collision
mesh), and the visual
meshes are a second body, joints set with the first and its collisions off, present only while
:func:`set_arm_visible` says so. ``robots.capture`` shows it for a capture in which the arm's
frustum test says it may be in view and hides it otherwise; a frame without the arm in view is
the same image, bit for bit, either way (tested). Re-adding the visual body is cheap (PyBullet's
cached graphics shapes: about 0.5 ms).

The camera mount (:class:`CameraMount`): the optical centre sits ``offset_m`` ahead of the tool
flange (URDF link ``tool0``) along the flange normal, tool z, and the camera frame has the flange's
axes: camera z (OpenCV optical axis) = tool z, camera x = tool x, camera y = tool y. So
``flange_T_camera`` is a pure translation ``(0, 0, offset_m)``. The same 4 x 4 is used by both
backends: Pinocchio's frame placement and PyBullet's ``getLinkState(...)[4:6]`` composed with it.

The arm base is fixed at the world origin, z up (the URDF root link ``world``). Why the UR10 and
not the UR5, and where the camera starts: docs/rig.md (the reach was checked numerically).
Configurations ``q`` are in Pinocchio's joint order (:data:`JOINT_NAMES`), radians.
"""

from __future__ import annotations

import importlib.metadata
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as p

ARM_NAMES = ("ur5", "ur10")
DEFAULT_ARM = "ur10"
JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
CAMERA_FRAME_NAME = "camera_optical"

# Elbow-up, wrist-above, wrist-behind-camera configurations [rad] that put the camera at
# control.trajectories.default_start_pose(): seeds that choose the IK branch (docs/rig.md).
SEED_CONFIGURATIONS_RAD: dict[str, tuple[float, ...]] = {
    "ur5": (-0.3014, -0.1636, -1.5820, 1.7456, 1.2694, -3.1416),
    "ur10": (-0.4760, -1.9748, 2.1938, -0.2190, 1.0948, 3.1416),
}
_PACKAGE_PREFIX = "package://example-robot-data/"


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the tool flange (frame ``tool0``, z = flange normal)."""

    flange_link: str = "tool0"  # URDF link the camera is bolted to
    offset_m: float = 0.15  # [m] optical centre ahead of the flange along tool z
    housing_width_m: float = 0.04  # [m] side of the square camera housing (collision box)

    def __post_init__(self) -> None:
        for name in ("offset_m", "housing_width_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(
                    f"CameraMount.{name} must be a positive length in m, got {value!r}"
                )

    @property
    def flange_T_camera(self) -> np.ndarray:
        """(4, 4) camera pose in the flange frame: a translation along tool z, same axes."""
        flange_T_camera = np.eye(4)
        flange_T_camera[2, 3] = self.offset_m
        return flange_T_camera

    @property
    def flange_T_housing(self) -> np.ndarray:
        """(4, 4) centre of the housing box, which spans the flange to the optical centre."""
        flange_T_housing = np.eye(4)
        flange_T_housing[2, 3] = 0.5 * self.offset_m
        return flange_T_housing


def example_robot_data_share() -> Path:
    """The ``share/example-robot-data`` folder of the installed example-robot-data distribution."""
    share = Path(
        importlib.metadata.distribution("example-robot-data").locate_file(
            "cmeel.prefix/share/example-robot-data"
        )
    )
    if not share.is_dir():
        raise FileNotFoundError(f"example-robot-data has no data folder at {share}")
    return share


def _check_arm_name(arm_name: str) -> str:
    if arm_name not in ARM_NAMES:
        raise ValueError(f"arm_name must be one of {ARM_NAMES}, got {arm_name!r}")
    return arm_name


def urdf_path(arm_name: str = DEFAULT_ARM) -> Path:
    """The example-robot-data URDF of the arm (with ``package://`` mesh paths), "ur5" or "ur10"."""
    path = (
        example_robot_data_share()
        / "robots"
        / "ur_description"
        / "urdf"
        / f"{_check_arm_name(arm_name)}_robot.urdf"
    )
    if not path.is_file():
        raise FileNotFoundError(f"no URDF for {arm_name!r} at {path}")
    return path


def pybullet_urdf(arm_name: str, out_dir: Path) -> Path:
    """Write a copy of the arm's URDF into ``out_dir`` with ``package://`` made absolute.

    Returns the path of the copy. Its kinematics are byte-for-byte those of :func:`urdf_path`.
    """
    source = urdf_path(arm_name)
    text = source.read_text()
    text = text.replace(_PACKAGE_PREFIX, example_robot_data_share().as_posix() + "/")
    if "package://" in text:
        raise ValueError(f"{source} has package:// paths outside example-robot-data")
    out = Path(out_dir) / f"{arm_name}_absolute_paths.urdf"
    out.write_text(text)
    return out


# Every <visual> element of the URDF, whatever it holds, and every link element's opening tag.
_VISUAL_ELEMENT = re.compile(r"<visual>.*?</visual>", flags=re.DOTALL)
_LINK_OPEN = re.compile(r'<link name="([^"]+)"\s*(/?)>')
# What every link gets in the copy that draws nothing: PyBullet draws a link that has no visual
# element with its collision shapes (the UR URDFs' ``ee_link``, a 1 cm box), so each link keeps a
# visual: a box of size zero 1 km away, beyond the far plane of every view (measured: a box of
# size zero at the link itself still lit a few pixels in the EGL renderer, a sphere of radius zero
# in both renderers).
_NO_VISUAL = '<visual><origin xyz="0 0 -1000"/><geometry><box size="0 0 0"/></geometry></visual>'


def collision_only_urdf(arm_name: str, out_dir: Path) -> Path:
    """Write the copy of :func:`pybullet_urdf` in which no link draws anything.

    Every link's visual elements are replaced by one box of size zero; links, joints, inertias
    and collision shapes are the same text.
    """
    text = pybullet_urdf(arm_name, out_dir).read_text()
    text = _VISUAL_ELEMENT.sub("", text)

    def no_visual(match: re.Match) -> str:
        name, closed = match.groups()
        return f'<link name="{name}">{_NO_VISUAL}' + ("</link>" if closed else "")

    text, n_links = _LINK_OPEN.subn(no_visual, text)
    if n_links == 0:
        raise ValueError(f"found no <link> elements in the URDF of {arm_name!r}")
    out = Path(out_dir) / f"{arm_name}_collision_only.urdf"
    out.write_text(text)
    return out


# --------------------------------------------------------------------------------------------
# Pinocchio


@dataclass(frozen=True)
class PinocchioArm:
    """The Pinocchio model of the arm with the camera frame added (make ``model.createData()``)."""

    model: pin.Model
    camera_frame_id: int  # Pinocchio frame index of the camera (OpenCV axes)
    flange_frame_id: int  # Pinocchio frame index of the flange (tool0)
    mount: CameraMount
    arm_name: str
    q_seed: tuple[float, ...]  # [rad] (nq,) the IK seed: :func:`seed_configuration`


def load_pinocchio(
    arm_name: str = DEFAULT_ARM, *, mount: CameraMount | None = None
) -> PinocchioArm:
    """Build the kinematic model from :func:`urdf_path` and add the camera operational frame.

    Only kinematics are loaded (no meshes), so no ``package_dirs`` are needed here; a geometry model
    would take ``package_dirs=[example_robot_data_share().parent]``.
    """
    mount = CameraMount() if mount is None else mount
    model = pin.buildModelFromUrdf(str(urdf_path(arm_name)))
    names = tuple(model.names)[1:]
    if names != JOINT_NAMES:
        raise ValueError(f"expected the UR joints {JOINT_NAMES}, the URDF has {names}")
    if not model.existFrame(mount.flange_link):
        raise ValueError(f"the URDF has no frame {mount.flange_link!r} to mount the camera on")
    flange_frame_id = model.getFrameId(mount.flange_link)
    flange = model.frames[flange_frame_id]
    joint_T_camera = flange.placement * pin.SE3(mount.flange_T_camera)
    camera_frame_id = model.addFrame(
        pin.Frame(
            CAMERA_FRAME_NAME,
            flange.parentJoint,
            flange_frame_id,
            joint_T_camera,
            pin.FrameType.OP_FRAME,
        ),
        False,
    )
    return PinocchioArm(
        model=model,
        camera_frame_id=camera_frame_id,
        flange_frame_id=flange_frame_id,
        mount=mount,
        arm_name=arm_name,
        q_seed=tuple(seed_configuration(arm_name)),
    )


def seed_configuration(arm_name: str = DEFAULT_ARM) -> np.ndarray:
    """(nq,) rad: the arm's IK seed (elbow up, wrist above and behind the camera)."""
    return np.array(SEED_CONFIGURATIONS_RAD[_check_arm_name(arm_name)])


def camera_pose_pinocchio(arm: PinocchioArm, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """(4, 4) ``world_T_camera`` by Pinocchio forward kinematics at ``q`` (nq,) radians."""
    pin.framesForwardKinematics(arm.model, data, np.asarray(q, dtype=float))
    return data.oMf[arm.camera_frame_id].homogeneous.copy()


# --------------------------------------------------------------------------------------------
# PyBullet


@dataclass
class _ArmVisuals:
    """The body with the arm's visual meshes, when present (see :func:`set_arm_visible`)."""

    urdf: Path  # the full URDF copy (visual meshes); loaded without collision shapes
    body_id: int | None = None  # None: not in the client, nothing of the arm is drawn


@dataclass(frozen=True)
class PyBulletArm:
    """The arm in one PyBullet client: body ids and joint indices mapped by name.

    ``body_id`` is the URDF multibody of kinematics and contacts; it draws nothing. The arm's
    visual meshes are another body, present while :func:`set_arm_visible` says so.
    """

    client_id: int
    body_id: int  # the URDF multibody
    joint_indices: tuple[int, ...]  # PyBullet joint index of each of JOINT_NAMES, Pinocchio order
    flange_link_index: int  # PyBullet link index of the flange (tool0)
    link_indices: tuple[int, ...]  # every link of body_id with a collision shape (-1 = base)
    housing_body_id: int  # box of the camera housing: a collision shape, no visual shape
    mount: CameraMount
    arm_name: str
    visuals: _ArmVisuals = field(compare=False, repr=False, kw_only=True)

    @property
    def body_ids(self) -> tuple[int, ...]:
        """The robot's bodies that are always there: the multibody and the camera housing."""
        return (self.body_id, self.housing_body_id)

    @property
    def visible(self) -> bool:
        """Whether the arm's visual meshes are in the client (drawn by the renderer)."""
        return self.visuals.body_id is not None


def load_pybullet(
    client_id: int,
    asset_dir: Path,
    arm_name: str = DEFAULT_ARM,
    *,
    mount: CameraMount | None = None,
    visible: bool = True,
) -> PyBulletArm:
    """Load the same URDF (package paths rewritten into ``asset_dir``) into client ``client_id``.

    The base is fixed at the world origin. Joints are found by name. The camera housing is a
    separate collision-only body that :func:`set_configuration` moves with the flange.
    ``visible``: whether the arm's visual meshes are drawn from the start (:func:`set_arm_visible`).
    """
    mount = CameraMount() if mount is None else mount
    _check_arm_name(arm_name)
    path = collision_only_urdf(arm_name, Path(asset_dir))
    body_id = p.loadURDF(
        str(path),
        basePosition=(0.0, 0.0, 0.0),
        baseOrientation=(0.0, 0.0, 0.0, 1.0),
        useFixedBase=True,
        physicsClientId=client_id,
    )
    by_joint_name: dict[str, int] = {}
    by_link_name: dict[str, int] = {}
    for index in range(p.getNumJoints(body_id, physicsClientId=client_id)):
        info = p.getJointInfo(body_id, index, physicsClientId=client_id)
        by_joint_name[info[1].decode()] = index
        by_link_name[info[12].decode()] = index
    missing = [name for name in JOINT_NAMES if name not in by_joint_name]
    if missing:
        raise ValueError(f"PyBullet found no joints named {missing} in {path}")
    if mount.flange_link not in by_link_name:
        raise ValueError(f"PyBullet found no link {mount.flange_link!r} in {path}")
    links_with_collision = sorted(
        {shape[1] for shape in p.getCollisionShapeData(body_id, -1, physicsClientId=client_id)}
        | {
            shape[1]
            for index in range(p.getNumJoints(body_id, physicsClientId=client_id))
            for shape in p.getCollisionShapeData(body_id, index, physicsClientId=client_id)
        }
    )
    half = 0.5 * np.array([mount.housing_width_m, mount.housing_width_m, mount.offset_m])
    housing_shape = p.createCollisionShape(
        p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=client_id
    )
    housing_body_id = p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=housing_shape,
        baseVisualShapeIndex=-1,
        physicsClientId=client_id,
    )
    arm = PyBulletArm(
        client_id=client_id,
        body_id=body_id,
        joint_indices=tuple(by_joint_name[name] for name in JOINT_NAMES),
        flange_link_index=by_link_name[mount.flange_link],
        link_indices=tuple(links_with_collision),
        housing_body_id=housing_body_id,
        mount=mount,
        arm_name=arm_name,
        visuals=_ArmVisuals(urdf=pybullet_urdf(arm_name, Path(asset_dir))),
    )
    set_configuration(arm, np.zeros(len(JOINT_NAMES)))
    set_arm_visible(arm, visible)
    return arm


def set_arm_visible(arm: PyBulletArm, visible: bool) -> None:
    """Add the arm's visual meshes to the client (``True``) or take them out (``False``).

    The visual body is the plain URDF copy, joints set to the arm's present configuration (and
    kept there by :func:`set_configuration`), its collisions turned off; contact checks and the
    analytic ray casts never look at it. It is the client's last body while present: take it out
    (``False``) before bodies are removed or added (robots.worker does), so that they get the ids
    a fresh client gives them.
    """
    visuals = arm.visuals
    if bool(visible) == arm.visible:
        return
    if not visible:
        p.removeBody(visuals.body_id, physicsClientId=arm.client_id)
        visuals.body_id = None
        return
    visuals.body_id = p.loadURDF(
        str(visuals.urdf),
        basePosition=(0.0, 0.0, 0.0),
        baseOrientation=(0.0, 0.0, 0.0, 1.0),
        useFixedBase=True,
        flags=p.URDF_ENABLE_CACHED_GRAPHICS_SHAPES,
        physicsClientId=arm.client_id,
    )
    # Loaded as PyBullet loads any URDF, so it draws what the URDF draws (a link without a visual
    # element is drawn with its collision shape); its collision shapes never collide.
    for link in range(-1, p.getNumJoints(visuals.body_id, physicsClientId=arm.client_id)):
        p.setCollisionFilterGroupMask(visuals.body_id, link, 0, 0, physicsClientId=arm.client_id)
    for index in arm.joint_indices:
        angle = p.getJointState(arm.body_id, index, physicsClientId=arm.client_id)[0]
        p.resetJointState(visuals.body_id, index, angle, 0.0, physicsClientId=arm.client_id)


def set_configuration(arm: PyBulletArm, q: np.ndarray) -> None:
    """Reset the joints to ``q`` (nq,) radians (no dynamics) and move the camera housing along."""
    q = np.asarray(q, dtype=float)
    if q.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(q)):
        raise ValueError(f"q must be {len(JOINT_NAMES)} finite joint angles in rad, got {q!r}")
    bodies = (arm.body_id,) if arm.visuals.body_id is None else (arm.body_id, arm.visuals.body_id)
    for body in bodies:
        for index, angle in zip(arm.joint_indices, q, strict=True):
            p.resetJointState(body, index, float(angle), 0.0, physicsClientId=arm.client_id)
    world_T_housing = flange_pose_pybullet(arm) @ arm.mount.flange_T_housing
    position, orientation = matrix_to_pose(world_T_housing)
    p.resetBasePositionAndOrientation(
        arm.housing_body_id, position, orientation, physicsClientId=arm.client_id
    )


def flange_pose_pybullet(arm: PyBulletArm) -> np.ndarray:
    """(4, 4) ``world_T_flange`` as PyBullet reports it: the URDF link frame, ``[4:6]``."""
    state = p.getLinkState(
        arm.body_id,
        arm.flange_link_index,
        computeForwardKinematics=True,
        physicsClientId=arm.client_id,
    )
    return pose_to_matrix(state[4], state[5])


def camera_pose_pybullet(arm: PyBulletArm) -> np.ndarray:
    """(4, 4) ``world_T_camera`` from PyBullet: the flange link state composed with the mount."""
    return flange_pose_pybullet(arm) @ arm.mount.flange_T_camera


def pose_to_matrix(position: tuple[float, ...], quaternion_xyzw: tuple[float, ...]) -> np.ndarray:
    """(4, 4) from a PyBullet position and (x, y, z, w) quaternion."""
    matrix = np.eye(4)
    matrix[:3, :3] = np.reshape(p.getMatrixFromQuaternion(quaternion_xyzw), (3, 3))
    matrix[:3, 3] = position
    return matrix


def matrix_to_pose(matrix: np.ndarray) -> tuple[list[float], list[float]]:
    """PyBullet (position, (x, y, z, w) quaternion) of a (4, 4) rigid transform."""
    quaternion = pin.Quaternion(np.asarray(matrix[:3, :3], dtype=float))
    quaternion.normalize()
    return matrix[:3, 3].tolist(), [quaternion.x, quaternion.y, quaternion.z, quaternion.w]
