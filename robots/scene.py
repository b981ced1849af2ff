"""Scenes of the paper's experiments: textured obstacles in front of a distant textured wall.

A scene is plain data (frozen dataclasses); :func:`build_scene` turns it into PyBullet bodies.
World frame: z up, metres. At the start of every experiment the camera looks along world +x.

Geometry of an :class:`Obstacle`: a box with its own frame at ``center_m``, axes x (thickness,
the front face's normal is -x), y (width along the face), z (height, world up), turned by
``yaw_rad`` about world z. With yaw 0 the front face looks towards a camera looking along +x.

Rendering (docs/design.md §7): every box is a mesh of textured triangles written to an OBJ file with
``vt`` coordinates (``GEOM_BOX`` maps textures wrongly), wound counter-clockwise seen from outside
(TinyRenderer culls back faces), with a box collision shape of the same size so contact queries
work. The texture is mapped at one texel density on every face, so a texel has the same size in
metres everywhere: ``TextureSettings.obstacle_texel_m`` on obstacles, ``background_texel_m`` on the
wall. Textures and meshes are written to the caller's ``asset_dir``; nothing is downloaded.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robots.camera import check_pose
from robots.textures import TEXTURE_FAMILIES, check_texture, texture_png, texture_rgb


@dataclass(frozen=True)
class Obstacle:
    """A textured box obstacle (static)."""

    name: str
    center_m: tuple[float, float, float]  # [m] box centre, world frame
    size_m: tuple[float, float, float]  # [m] (width along its face, height, thickness)
    yaw_rad: float = 0.0  # [rad] about world z; 0: front face normal points to -x
    texture: str = "bark"  # family, named photograph or image file: robots.textures.check_texture
    seed: int = 0  # texture seed

    def __post_init__(self) -> None:
        _check_vector(self.center_m, 3, f"Obstacle {self.name!r} center_m")
        size = _check_vector(self.size_m, 3, f"Obstacle {self.name!r} size_m")
        if not np.all(size > 0):
            raise ValueError(f"Obstacle {self.name!r} size_m must be positive, got {self.size_m!r}")
        if not np.isfinite(self.yaw_rad):
            raise ValueError(f"Obstacle {self.name!r} yaw_rad must be finite, got {self.yaw_rad!r}")
        check_texture(self.texture)
        _check_seed(self.seed)


@dataclass(frozen=True)
class Background:
    """A distant textured wall facing -x (towards the camera)."""

    distance_x_m: float  # [m] world x of the wall plane
    width_m: float  # [m] extent along world y
    height_m: float  # [m] extent along world z
    center_yz_m: tuple[float, float]  # [m] world (y, z) of the wall's centre
    texture: str = "stone"  # family, named photograph or image file
    seed: int = 1  # texture seed

    def __post_init__(self) -> None:
        if not np.isfinite(self.distance_x_m):
            raise ValueError(f"Background distance_x_m must be finite, got {self.distance_x_m!r}")
        for name in ("width_m", "height_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"Background {name} must be positive, got {value!r}")
        _check_vector(self.center_yz_m, 2, "Background center_yz_m")
        check_texture(self.texture)
        _check_seed(self.seed)


@dataclass(frozen=True)
class Scene:
    """Obstacles (order defines their segmentation ids 1, 2, ...) and the background wall (id 0)."""

    obstacles: tuple[Obstacle, ...]
    background: Background

    def __post_init__(self) -> None:
        if not isinstance(self.obstacles, tuple) or not all(
            isinstance(o, Obstacle) for o in self.obstacles
        ):
            raise ValueError(f"Scene obstacles must be a tuple of Obstacle, got {self.obstacles!r}")
        if not isinstance(self.background, Background):
            raise ValueError(f"Scene background must be a Background, got {self.background!r}")
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError(f"obstacle names must be unique, got {names}")


@dataclass(frozen=True)
class SceneBodies:
    """PyBullet body ids of a built scene."""

    obstacle_body_ids: tuple[int, ...]  # same order as Scene.obstacles
    background_body_id: int


@dataclass(frozen=True)
class TextureSettings:
    """How finely textures are sampled on the surfaces (see docs/rendering.md)."""

    obstacle_texel_m: float = (
        0.25e-3  # [m] texel edge on obstacles (0.43 px at 0.35 m, default camera)
    )
    background_texel_m: float = 1.5e-3  # [m] texel edge on the wall (0.6 px at 1.5 m)
    band_limit_texels: float = 1.5  # [texel] sigma of the textures' Gaussian low-pass
    max_texels: int = 8192  # [texel] largest texture side; a finer request raises ValueError

    def __post_init__(self) -> None:
        for name in ("obstacle_texel_m", "background_texel_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive length in metres, got {value!r}")
        if not np.isfinite(self.band_limit_texels) or self.band_limit_texels < 0:
            raise ValueError(f"band_limit_texels must be >= 0, got {self.band_limit_texels!r}")
        if self.max_texels < 16:
            raise ValueError(f"max_texels must be at least 16, got {self.max_texels!r}")


def _check_vector(value: object, n: int, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}") from None
    if array.shape != (n,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return array


def _check_seed(seed: object) -> None:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


def _start_axis(world_T_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and horizontal unit optical axis; the axis must point roughly along +x."""
    pose = check_pose(world_T_camera, "camera_start_world_T_camera")
    axis = pose[:3, 2].copy()
    axis[2] = 0.0
    norm = np.linalg.norm(axis)
    if norm < 0.5 or axis[0] / norm < 0.5:
        raise ValueError(
            "camera_start_world_T_camera must look roughly along world +x (the background wall "
            f"faces -x), got optical axis {pose[:3, 2].round(3).tolist()}"
        )
    return pose[:3, 3].copy(), axis / norm


def _derived_seed(seed: int, k: int) -> int:
    _check_seed(seed)
    return int(np.random.SeedSequence([int(seed), k]).generate_state(1)[0])


def _background_for(
    position: np.ndarray, distance_m: float, texture: str, seed: int, half_angles_deg: tuple
) -> Background:
    """A wall ``distance_m`` ahead, wide enough for views turned up to the given half-angles."""
    half_w = distance_m * math.tan(math.radians(half_angles_deg[0]))
    half_h = distance_m * math.tan(math.radians(half_angles_deg[1]))
    return Background(
        distance_x_m=float(position[0] + distance_m),
        width_m=2.0 * half_w + 0.6,
        height_m=2.0 * half_h + 0.3,
        center_yz_m=(float(position[1]), float(position[2])),
        texture=texture,
        seed=seed,
    )


def _background_texture(texture: str, background_texture: str | None) -> str:
    """The wall's texture: as given, else stone (brick behind a stone obstacle)."""
    check_texture(texture)
    if background_texture is not None:
        return check_texture(background_texture)
    return "stone" if texture != "stone" else "brick"


def _obstacle_name(texture: str) -> str:
    return texture if texture in TEXTURE_FAMILIES else "image"


def fig2_scene(
    *,
    camera_start_world_T_camera: np.ndarray,
    obstacle_distance_m: float = 0.35,
    background_distance_m: float = 1.5,
    obstacle_size_m: tuple[float, float, float] = (0.12, 0.10, 0.03),
    texture: str = "bark",
    seed: int = 0,
    background_texture: str | None = None,
) -> Scene:
    """The paper's Fig. 2: a piece of bark in front of a distant textured background.

    The obstacle's front face is ``obstacle_distance_m`` ahead of the start pose on its
    (horizontal) optical axis, facing the camera. The wall is ``background_distance_m`` ahead, in
    ``background_texture`` (default: another family, stone, or brick for stone obstacles), wide
    and tall enough to fill the view of pans and tilts of up to 25 degrees past the default
    30 x 20 degree field of view. Textures are families, named photographs or image files
    (:func:`robots.textures.check_texture`); seeds are derived from ``seed``.
    """
    position, axis = _start_axis(camera_start_world_T_camera)
    size = _check_vector(obstacle_size_m, 3, "obstacle_size_m")
    if not obstacle_distance_m > 0 or not background_distance_m > obstacle_distance_m + size[2]:
        raise ValueError(
            "need 0 < obstacle_distance_m and the background behind the obstacle, got "
            f"obstacle_distance_m={obstacle_distance_m!r}, background_distance_m="
            f"{background_distance_m!r}, thickness {size[2]!r}"
        )
    center = position + axis * (obstacle_distance_m + size[2] / 2.0)
    obstacle = Obstacle(
        name=_obstacle_name(texture),
        center_m=tuple(float(c) for c in center),
        size_m=tuple(float(s) for s in size),
        yaw_rad=float(math.atan2(axis[1], axis[0])),
        texture=texture,
        seed=_derived_seed(seed, 0),
    )
    background = _background_for(
        position,
        background_distance_m,
        _background_texture(texture, background_texture),
        _derived_seed(seed, 1),
        (40.0, 30.0),
    )
    return Scene(obstacles=(obstacle,), background=background)


def gap_scene(
    *,
    camera_start_world_T_camera: np.ndarray,
    obstacle_distance_m: float = 0.45,
    gap_width_m: float = 0.10,
    gap_offset_m: float = 0.0,
    obstacle_size_m: tuple[float, float, float] = (0.35, 0.40, 0.03),
    background_distance_m: float = 1.5,
    texture: str = "bark",
    seed: int = 0,
    background_texture: str | None = None,
) -> Scene:
    """The paper's Fig. 7: two large slabs side by side with a gap between them.

    Both slabs' front faces are ``obstacle_distance_m`` ahead of the start pose, facing it; the gap
    of ``gap_width_m`` is centred ``gap_offset_m`` to the camera's LEFT (positive) of the start
    optical axis. Obstacle 0 is the left slab, obstacle 1 the right one. The wall behind is wide
    enough for a run that turns up to 30 degrees either way plus the half field of view.
    """
    position, axis = _start_axis(camera_start_world_T_camera)
    size = _check_vector(obstacle_size_m, 3, "obstacle_size_m")
    if not gap_width_m > 0:
        raise ValueError(f"gap_width_m must be positive, got {gap_width_m!r}")
    if not np.isfinite(gap_offset_m):
        raise ValueError(f"gap_offset_m must be finite, got {gap_offset_m!r}")
    if not obstacle_distance_m > 0 or not background_distance_m > obstacle_distance_m + size[2]:
        raise ValueError(
            "need 0 < obstacle_distance_m and the background behind the slabs, got "
            f"obstacle_distance_m={obstacle_distance_m!r}, background_distance_m="
            f"{background_distance_m!r}"
        )
    left = np.array([-axis[1], axis[0], 0.0])  # the camera's left, horizontal
    yaw = float(math.atan2(axis[1], axis[0]))
    front = position + axis * (obstacle_distance_m + size[2] / 2.0)
    gap_center = front + left * gap_offset_m
    half_spacing = gap_width_m / 2.0 + size[0] / 2.0
    slabs = []
    for k, (name, side) in enumerate((("left_slab", 1.0), ("right_slab", -1.0))):
        center = gap_center + left * side * half_spacing
        slabs.append(
            Obstacle(
                name=name,
                center_m=tuple(float(c) for c in center),
                size_m=tuple(float(s) for s in size),
                yaw_rad=yaw,
                texture=texture,
                seed=_derived_seed(seed, k),
            )
        )
    background = _background_for(
        position,
        background_distance_m,
        _background_texture(texture, background_texture),
        _derived_seed(seed, 9),
        (50.0, 25.0),
    )
    return Scene(obstacles=tuple(slabs), background=background)


# --- building PyBullet bodies -------------------------------------------------------------------


def _box_obj(size_xyz: np.ndarray, face_wh_m: tuple[float, float]) -> str:
    """OBJ text of a box centred at the origin, half sizes ``size_xyz / 2``, textured per face.

    The texture spans ``face_wh_m`` = (width along y, height along z) metres, so the -x and +x
    faces show all of it and the narrow faces a strip, all at the same texel density.
    """
    hx, hy, hz = size_xyz / 2.0
    tex_w, tex_h = face_wh_m
    lines = ["# textured box written by robots.scene"]
    vts: list[tuple[float, float]] = []
    verts: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int, int]] = []  # three vertex indices (1-based) and the normal
    normals: list[tuple[float, float, float]] = []
    # Each face: outward normal, the face's right and up axes as seen from outside (unit vectors),
    # and its half extents along them.
    specs = [
        ((-1, 0, 0), (0, -1, 0), (0, 0, 1), hy, hz),  # front, towards the camera
        ((1, 0, 0), (0, 1, 0), (0, 0, 1), hy, hz),  # back
        ((0, 1, 0), (-1, 0, 0), (0, 0, 1), hx, hz),  # +y side
        ((0, -1, 0), (1, 0, 0), (0, 0, 1), hx, hz),  # -y side
        ((0, 0, 1), (0, -1, 0), (1, 0, 0), hy, hx),  # top
        ((0, 0, -1), (0, -1, 0), (-1, 0, 0), hy, hx),  # bottom
    ]
    for normal, right, up, half_r, half_u in specs:
        n, r, u = (np.array(a, dtype=np.float64) for a in (normal, right, up))
        center = n * np.array([hx, hy, hz])
        base = len(verts)
        for sr, su in ((-1, -1), (1, -1), (1, 1), (-1, 1)):  # counter-clockwise seen from outside
            p = center + sr * half_r * r + su * half_u * u
            verts.append(tuple(p))
            vts.append(((sr * half_r + half_r) / tex_w, (su * half_u + half_u) / tex_h))
        normals.append(tuple(n))
        k = len(normals)
        faces.append((base + 1, base + 2, base + 3, k))
        faces.append((base + 1, base + 3, base + 4, k))
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in verts]
    lines += [f"vt {s:.9f} {t:.9f}" for s, t in vts]
    lines += [f"vn {x:.1f} {y:.1f} {z:.1f}" for x, y, z in normals]
    lines += [f"f {a}/{a}/{n} {b}/{b}/{n} {c}/{c}/{n}" for a, b, c, n in faces]
    return "\n".join(lines) + "\n"


def _texture_shape(
    width_m: float, height_m: float, texel_m: float, max_texels: int
) -> tuple[int, int]:
    # Widths are multiples of 4 texels: OpenGL's default 4-byte row alignment shears RGB
    # textures whose rows are not (the EGL renderer uploads them as they are).
    shape = (max(16, round(height_m / texel_m)), 4 * max(4, round(width_m / texel_m / 4)))
    if max(shape) > max_texels:
        raise ValueError(
            f"a {width_m:.3f} x {height_m:.3f} m face at {texel_m * 1e3:.3f} mm per texel needs a "
            f"{shape[1]} x {shape[0]} texture, more than max_texels={max_texels}"
        )
    return shape


@functools.lru_cache(maxsize=8)
def _cached_texture(
    texture: str, seed: int, shape: tuple[int, int], band_limit_texels: float
) -> np.ndarray:
    """The texture's array, remembered (tests and figures read textures; they are pure)."""
    rgb = texture_rgb(texture, seed, shape, band_limit_texels=band_limit_texels)
    rgb.setflags(write=False)
    return rgb


def _textured_box(
    client_id: int,
    *,
    name: str,
    center_m: np.ndarray,
    yaw_rad: float,
    size_xyz_m: np.ndarray,
    face_wh_m: tuple[float, float],
    family: str,
    seed: int,
    texel_m: float,
    settings: TextureSettings,
    asset_dir: Path,
) -> int:
    import pybullet as p  # local: scene descriptions are usable without PyBullet

    shape = _texture_shape(face_wh_m[0], face_wh_m[1], texel_m, settings.max_texels)
    # From the content-keyed texture cache (robots.textures), or written to asset_dir without it.
    tex_path = texture_png(
        family, seed, shape, band_limit_texels=settings.band_limit_texels, fallback_dir=asset_dir
    )
    obj_path = asset_dir / f"box_{name}_{abs(hash((tuple(size_xyz_m), face_wh_m))) % 10**12}.obj"
    obj_path.write_text(_box_obj(size_xyz_m, face_wh_m))
    visual = p.createVisualShape(
        p.GEOM_MESH,
        fileName=str(obj_path),
        meshScale=[1.0, 1.0, 1.0],
        rgbaColor=[1.0, 1.0, 1.0, 1.0],
        physicsClientId=client_id,
    )
    collision = p.createCollisionShape(
        p.GEOM_BOX, halfExtents=[float(s) / 2.0 for s in size_xyz_m], physicsClientId=client_id
    )
    quaternion_xyzw = [0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0)]
    body = p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=collision,
        baseVisualShapeIndex=visual,
        basePosition=[float(c) for c in center_m],
        baseOrientation=quaternion_xyzw,
        physicsClientId=client_id,
    )
    texture_id = p.loadTexture(str(tex_path), physicsClientId=client_id)
    if texture_id < 0:
        raise RuntimeError(f"PyBullet could not load texture {tex_path}")
    p.changeVisualShape(
        body, -1, textureUniqueId=texture_id, rgbaColor=[1, 1, 1, 1], physicsClientId=client_id
    )
    return int(body)


def build_scene(
    client_id: int,
    scene: Scene,
    *,
    asset_dir: Path,
    textures: TextureSettings = TextureSettings(),
) -> SceneBodies:
    """Create the scene's static bodies in PyBullet client ``client_id``.

    Writes textures (PNG, file names hashed from family, seed and size) and OBJ meshes to
    ``asset_dir`` (must exist; the caller owns it). Returns the body ids.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
    asset_dir = Path(asset_dir)
    if not asset_dir.is_dir():
        raise ValueError(f"asset_dir must be an existing directory, got {asset_dir}")
    # Validate every texture size before creating anything.
    for o in scene.obstacles:
        _texture_shape(o.size_m[0], o.size_m[1], textures.obstacle_texel_m, textures.max_texels)
    bg = scene.background
    _texture_shape(bg.width_m, bg.height_m, textures.background_texel_m, textures.max_texels)

    obstacle_ids = []
    for i, o in enumerate(scene.obstacles):
        width, height, thickness = o.size_m
        obstacle_ids.append(
            _textured_box(
                client_id,
                name=f"obstacle{i}",
                center_m=np.asarray(o.center_m),
                yaw_rad=o.yaw_rad,
                size_xyz_m=np.array([thickness, width, height]),
                face_wh_m=(width, height),
                family=o.texture,
                seed=o.seed,
                texel_m=textures.obstacle_texel_m,
                settings=textures,
                asset_dir=asset_dir,
            )
        )
    wall_thickness = 0.01
    background_id = _textured_box(
        client_id,
        name="background",
        center_m=np.array(
            [bg.distance_x_m + wall_thickness / 2.0, bg.center_yz_m[0], bg.center_yz_m[1]]
        ),
        yaw_rad=0.0,
        size_xyz_m=np.array([wall_thickness, bg.width_m, bg.height_m]),
        face_wh_m=(bg.width_m, bg.height_m),
        family=bg.texture,
        seed=bg.seed,
        texel_m=textures.background_texel_m,
        settings=textures,
        asset_dir=asset_dir,
    )
    return SceneBodies(obstacle_body_ids=tuple(obstacle_ids), background_body_id=background_id)
