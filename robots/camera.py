"""Pinhole camera: intrinsics, projection, and the OpenGL matrices PyBullet renders with.

Conventions (docs/design.md §2): camera frame OpenCV (x right, y down, z forward); pixel (u, v) is
(column, row) with the origin at the centre of the top-left pixel, so pixel u covers
``[u - 0.5, u + 0.5)``. A camera point ``P = (X, Y, Z)`` lands on ``u = fx X / Z + cx``,
``v = fy Y / Z + cy``. Poses are 4 x 4 ``world_T_camera`` matrices, metres.

PyBullet takes a view and a projection matrix as column-major 16-lists (OpenGL layout). They are
built here from fx, fy, cx, cy, near and far directly: ``computeProjectionMatrixFOV`` only knows a
vertical field of view and a centred principal point (docs/design.md §7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from divergence.poses import check_pose as _check_pose

# OpenGL's camera frame is x right, y up, z backward: the OpenCV frame turned pi about x.
_OPENGL_T_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, plus the clipping planes the renderer needs."""

    width: int  # [px] image columns
    height: int  # [px] image rows
    fx: float  # [px] focal length along u
    fy: float  # [px] focal length along v
    cx: float  # [px] principal point column (pixel-centre convention)
    cy: float  # [px] principal point row (pixel-centre convention)
    near_m: float = 0.01  # [m] near clipping plane, along the optical axis
    far_m: float = 20.0  # [m] far clipping plane, along the optical axis

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer pixel count, got {value!r}")
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(
                    f"{name} must be a positive finite focal length in px, got {value!r}"
                )
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (
            np.isfinite(self.near_m) and np.isfinite(self.far_m) and 0 < self.near_m < self.far_m
        ):
            raise ValueError(
                f"clipping planes must satisfy 0 < near_m < far_m (finite), got "
                f"near_m={self.near_m!r}, far_m={self.far_m!r}"
            )

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (float64, px)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def shape(self) -> tuple[int, int]:
        """Image array shape ``(height, width)``."""
        return (self.height, self.width)

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view (degrees) of a centred principal point."""
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view (degrees) of a centred principal point."""
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    @classmethod
    def from_fov(
        cls,
        width: int = 320,
        height: int = 210,
        hfov_deg: float = 30.0,
        *,
        near_m: float = 0.01,
        far_m: float = 20.0,
    ) -> Intrinsics:
        """Square pixels, horizontal field of view ``hfov_deg`` across the full image width.

        The principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres).
        """
        if not np.isfinite(hfov_deg) or not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be in (0, 180) degrees, got {hfov_deg!r}")
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer pixel count, got {value!r}")
        f = width / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        return cls(
            width=int(width),
            height=int(height),
            fx=f,
            fy=f,
            cx=(width - 1) / 2.0,
            cy=(height - 1) / 2.0,
            near_m=near_m,
            far_m=far_m,
        )

    @classmethod
    def default(cls) -> Intrinsics:
        """The paper's camera (Sec. II): 320 x 210 px, 30 degrees horizontal (about 20 vertical)."""
        return cls.from_fov(320, 210, 30.0)

    def scaled(self, factor: int) -> Intrinsics:
        """The same camera sampled ``factor`` times finer in each direction (for supersampling).

        Pixel centres of the fine image map to the coarse image by ``u = (u_fine + 0.5) / factor
        - 0.5``, so a block of ``factor x factor`` fine pixels covers exactly one coarse pixel.
        """
        if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
            raise ValueError(f"factor must be a positive integer, got {factor!r}")
        s = int(factor)
        return Intrinsics(
            width=self.width * s,
            height=self.height * s,
            fx=self.fx * s,
            fy=self.fy * s,
            cx=(self.cx + 0.5) * s - 0.5,
            cy=(self.cy + 0.5) * s - 0.5,
            near_m=self.near_m,
            far_m=self.far_m,
        )


def project(intrinsics: Intrinsics, camera_points: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` as (u, v) of camera-frame points ``(N, 3)`` in metres (Z > 0)."""
    points = np.asarray(camera_points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"camera_points must have shape (N, 3), got {points.shape}")
    if not np.all(points[:, 2] > 0):
        raise ValueError("camera_points must all lie in front of the camera (Z > 0)")
    z = points[:, 2]
    u = intrinsics.fx * points[:, 0] / z + intrinsics.cx
    v = intrinsics.fy * points[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=1)


def check_pose(world_T_camera: np.ndarray, name: str = "world_T_camera") -> np.ndarray:
    """Return the pose as a float64 4 x 4 array, or raise ValueError if it is not a rigid transform.

    The one pose check of the project: :func:`divergence.poses.check_pose`.
    """
    return _check_pose(world_T_camera, name)


def opengl_projection_matrix(intrinsics: Intrinsics) -> list[float]:
    """PyBullet ``projectionMatrix`` (column-major 16-list) for these intrinsics.

    Maps OpenGL camera coordinates to clip space so that a point lands on the pixel
    ``(fx X / Z + cx, fy Y / Z + cy)`` of an image whose row 0 is the top row, and so that the
    depth buffer value d satisfies ``Z = far near / (far - (far - near) d)``.
    Normalised device x of pixel centre u is ``2 (u + 0.5) / W - 1``; y of row v is
    ``1 - 2 (v + 0.5) / H``.
    """
    w, h = intrinsics.width, intrinsics.height
    n, f = intrinsics.near_m, intrinsics.far_m
    m = np.zeros((4, 4))
    m[0, 0] = 2.0 * intrinsics.fx / w
    m[0, 2] = 1.0 - 2.0 * (intrinsics.cx + 0.5) / w
    m[1, 1] = 2.0 * intrinsics.fy / h
    m[1, 2] = 2.0 * (intrinsics.cy + 0.5) / h - 1.0
    m[2, 2] = -(f + n) / (f - n)
    m[2, 3] = -2.0 * f * n / (f - n)
    m[3, 2] = -1.0
    return [float(x) for x in m.T.ravel()]


def opengl_view_matrix(world_T_camera: np.ndarray) -> list[float]:
    """PyBullet ``viewMatrix`` (column-major 16-list): world to OpenGL camera coordinates."""
    pose = check_pose(world_T_camera)
    camera_T_world = np.linalg.inv(pose)
    view = _OPENGL_T_OPENCV @ camera_T_world
    return [float(x) for x in view.T.ravel()]


def depth_from_zbuffer(zbuffer: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Metric depth along the optical axis from PyBullet's depth buffer d in [0, 1].

    The conversion is in docs/design.md §2.
    """
    d = np.asarray(zbuffer, dtype=np.float64)
    n, f = intrinsics.near_m, intrinsics.far_m
    return f * n / (f - (f - n) * d)


def look_along_x_pose(position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """``world_T_camera`` of a camera at ``position_m`` looking along world +x, image-up = world +z.

    Camera x (right) is world -y, camera y (down) is world -z, camera z (forward) is world +x.
    """
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pose[:3, 3] = np.asarray(position_m, dtype=np.float64)
    return pose
