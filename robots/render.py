"""Render what the camera sees: RGB, grey, metric depth and per-obstacle segmentation.

:class:`Renderer` draws a ``world_T_camera`` pose with PyBullet, using projection and view matrices
built from the intrinsics (``robots.camera``), so a known point lands on its predicted pixel.

Anti-aliasing: with ``supersample = s`` the scene is rendered at ``s`` times the resolution with
``Intrinsics.scaled(s)`` and every ``s x s`` block is averaged down (a box filter), which is the
area average of the image over the low-resolution pixel. Per output pixel:

- ``rgb``: block mean, rounded to uint8; ``grey``: block mean of ``0.299 R + 0.587 G + 0.114 B``
  as float32 (no second quantisation);
- ``depth_m`` and ``segmentation`` of the scene's bodies: exact ray casting of the ray through
  the output pixel centre against the scene's boxes (float64; the boxes are read back from
  PyBullet's collision shapes, which match the meshes). This is what the block mean of 1/Z would
  give on a plane (1/Z is affine in pixel coordinates, so its block mean is its value at the
  centre), without the depth buffer's quantisation: EGL's is 16-bit here (1.1 mm at 1.5 m).
  Labels: 0 the background wall, ``i + 1`` obstacle ``i``, -1 nothing (empty space).
- bodies outside the scene (the robot): where a block contains any of their samples, depth is
  ``1 / mean(1 / Z_zbuffer)`` over the block, with ``Z = far near / (far - (far - near) d)``;
  the label is -1 where they are the majority of the block.

Scene bodies are static: their boxes are read once, when the Renderer is made.

Backends: ``"egl"`` (the EGL plugin on Mesa llvmpipe, filtered texture sampling; the default) and
``"tiny"`` (PyBullet's CPU TinyRenderer, nearest-neighbour texture sampling, which flickers under
sub-pixel motion). The renderer is fixed when the client opens (:func:`connect`): the EGL plugin
draws only bodies created after it is loaded. An EGL start-up failure kills the process, so
``"auto"`` first probes EGL in a subprocess (once per process) and falls back to Tiny.
See docs/rendering.md for the measured costs, the flicker measure and the choice.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robots._egl_shadows import set_shadow_map
from robots._output import captured
from robots._render_kernels import block_mean_rgb_grey, slab_hits
from robots.camera import (
    Intrinsics,
    check_pose,
    depth_from_zbuffer,
    opengl_projection_matrix,
    opengl_view_matrix,
)
from robots.scene import SceneBodies

BACKENDS: tuple[str, ...] = ("auto", "tiny", "egl")


@dataclass(frozen=True)
class Frame:
    """One rendered view. Shapes are the intrinsics' ``(H, W)``."""

    rgb: np.ndarray  # (H, W, 3) uint8
    grey: np.ndarray  # (H, W) float32, grey levels 0..255 (kept float: no extra quantisation)
    depth_m: np.ndarray  # (H, W) float32, metres along the optical axis (far plane where empty)
    segmentation: (
        np.ndarray
    )  # (H, W) int32: 0 wall, i + 1 obstacle i, -1 anything else (robot, empty)


# Clients with the EGL plugin loaded (client id -> plugin id). The plugin renders only bodies
# created after it was loaded, and once loaded it renders every image of that client, so the
# choice of renderer belongs to the connection.
_EGL_CLIENTS: dict[int, int] = {}


@contextlib.contextmanager
def connect(*, renderer: str = "auto") -> Iterator[int]:
    """A fresh ``p.DIRECT`` PyBullet client id, always disconnected on exit.

    renderer: ``"tiny"`` (no plugin), ``"egl"`` (load the EGL plugin now, before any body is
    created; RuntimeError if EGL does not start here) or ``"auto"`` (EGL if it starts, else Tiny).
    Only one EGL client can be open in a process at a time (RuntimeError otherwise); Tiny clients
    have no such limit. Parallel workers should be processes, one client each.
    """
    if renderer not in BACKENDS:
        raise ValueError(f"renderer must be one of {', '.join(BACKENDS)}, got {renderer!r}")
    use_egl = renderer == "egl" or (renderer == "auto" and egl_available())
    if renderer == "egl" and not egl_available():
        raise RuntimeError("the EGL renderer does not start on this machine; use renderer='tiny'")
    if use_egl and _EGL_CLIENTS:
        # Measured: a second EGL client in one process corrupts the first one's images (its
        # textures come out wrong). Refuse rather than render wrong frames, or silently switch
        # the renderer that "auto" promised.
        raise RuntimeError(
            f"an EGL client is already open in this process (client {next(iter(_EGL_CLIENTS))}); "
            "only one at a time works: close it first, or open this one with renderer='tiny'"
        )
    import pybullet as p

    client_id = p.connect(p.DIRECT)
    if client_id < 0:
        raise RuntimeError("could not open a PyBullet DIRECT client")
    try:
        if use_egl:
            with captured():
                _EGL_CLIENTS[client_id] = _load_egl(client_id)
        yield client_id
    finally:
        _EGL_CLIENTS.pop(client_id, None)
        with captured():
            p.disconnect(physicsClientId=client_id)


def client_backend(client_id: int) -> str:
    """``"egl"`` if :func:`connect` opened the client with the EGL plugin, else ``"tiny"``."""
    return "egl" if client_id in _EGL_CLIENTS else "tiny"


_EGL_PROBE = """
import importlib.util, pybullet as p
cid = p.connect(p.DIRECT)
plugin = p.loadPlugin(importlib.util.find_spec("eglRenderer").origin, "_eglRendererPlugin",
                      physicsClientId=cid)
assert plugin >= 0
out = p.getCameraImage(8, 8, renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=cid)
assert out[0] == 8 and out[1] == 8
p.disconnect(cid)
print("EGL-OK")
"""


@functools.cache
def egl_available() -> bool:
    """Whether the EGL renderer plugin starts here (probed in a subprocess, remembered).

    The answer is passed to child processes (environment variable ``RIG_EGL``), and a positive
    one is kept in the user cache (:func:`_probe_record`), keyed by this machine, the Python
    executable and the files of PyBullet, its EGL plugin and the system's libEGL (path and
    modification time), so a changed installation is probed again. A negative answer is never
    kept: the next process probes again.
    """
    remembered = os.environ.get(_EGL_ENV)
    if remembered in ("0", "1"):
        return remembered == "1"
    record = _probe_record()
    if record is not None and record.is_file():
        ok = True
    else:
        ok = _probe_egl()
        if ok and record is not None:
            with contextlib.suppress(OSError):
                record.parent.mkdir(parents=True, exist_ok=True)
                record.write_text("EGL-OK\n")
    os.environ[_EGL_ENV] = "1" if ok else "0"
    return ok


_EGL_ENV = "RIG_EGL"


def _probe_egl() -> bool:
    try:
        result = subprocess.run(
            [sys.executable, "-c", _EGL_PROBE],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0 and "EGL-OK" in result.stdout


def _probe_record() -> Path | None:
    """Where a positive probe is remembered, or None if the files it depends on are not found."""
    import ctypes.util
    import hashlib
    import importlib.util
    import platform

    from robots._output import log_path

    parts = [platform.node(), sys.executable]
    libegl = ctypes.util.find_library("EGL")
    candidates = [importlib.util.find_spec(name) for name in ("pybullet", "eglRenderer")]
    files = [spec.origin for spec in candidates if spec is not None and spec.origin]
    if libegl is None or len(files) != 2:
        return None
    for folder in ("/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib"):
        if (Path(folder) / libegl).exists():
            files.append(str(Path(folder) / libegl))
            break
    for name in files:
        try:
            stat = os.stat(name)
        except OSError:
            return None
        parts.append(f"{os.path.realpath(name)}:{stat.st_mtime_ns}:{stat.st_size}")
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:20]
    return log_path().parent / f"egl-probe-{key}.ok"


def _load_egl(client_id: int) -> int:
    import importlib.util

    import pybullet as p

    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or spec.origin is None:
        raise RuntimeError("the eglRenderer module of PyBullet is missing")
    plugin = p.loadPlugin(
        spec.origin,
        "_eglRendererPlugin",
        physicsClientId=client_id,
    )
    if plugin < 0:
        raise RuntimeError("PyBullet could not load the EGL renderer plugin")
    # Its shadow-map pass was most of a frame's cost and drew only artefacts (robots._egl_shadows).
    set_shadow_map(spec.origin, False)
    return int(plugin)


def resolve_backend(backend: str, client_id: int) -> str:
    """``"tiny"`` or ``"egl"``: the client's renderer; a request that contradicts it raises."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    actual = client_backend(client_id)
    if backend not in ("auto", actual):
        raise ValueError(
            f"backend {backend!r} requested, but client {client_id} renders with {actual!r}: "
            f"open it with robots.render.connect(renderer={backend!r}) before building the scene"
        )
    return actual


def _block_mean(array: np.ndarray, s: int) -> np.ndarray:
    """(H*s, W*s, ...) -> (H, W, ...): the mean of each s x s block."""
    # s * s strided slices added in a fixed order: much faster than a reduction over axes (1, 3).
    total = np.zeros((array.shape[0] // s, array.shape[1] // s, *array.shape[2:]), array.dtype)
    for i in range(s):
        for j in range(s):
            total += array[i::s, j::s]
    return total / (s * s)


def _pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(3, H*W) camera-frame rays through the pixel centres, row-major, with z = 1."""
    vv, uu = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    return np.stack(
        [
            (uu.ravel() - intrinsics.cx) / intrinsics.fx,
            (vv.ravel() - intrinsics.cy) / intrinsics.fy,
            np.ones(uu.size),
        ]
    )


@dataclass(frozen=True)
class _Box:
    box_T_world: np.ndarray  # (4, 4)
    half_extents_m: np.ndarray  # (3,)
    label: int


def _scene_boxes(client_id: int, scene_bodies: SceneBodies) -> list[_Box]:
    """The scene's boxes (static), read back from PyBullet's collision shapes."""
    import pybullet as p

    labelled = [(scene_bodies.background_body_id, 0)] + [
        (body, i + 1) for i, body in enumerate(scene_bodies.obstacle_body_ids)
    ]
    boxes = []
    for body, label in labelled:
        shapes = p.getCollisionShapeData(body, -1, physicsClientId=client_id)
        if len(shapes) != 1 or shapes[0][2] != p.GEOM_BOX:
            raise ValueError(f"scene body {body} must have exactly one box collision shape")
        _, _, _, extents, _, local_pos, local_xyzw = shapes[0]
        base_pos, base_xyzw = p.getBasePositionAndOrientation(body, physicsClientId=client_id)
        pos, xyzw = p.multiplyTransforms(base_pos, base_xyzw, local_pos, local_xyzw)
        world_T_box = np.eye(4)
        world_T_box[:3, :3] = np.reshape(p.getMatrixFromQuaternion(xyzw), (3, 3))
        world_T_box[:3, 3] = pos
        boxes.append(_Box(np.linalg.inv(world_T_box), np.asarray(extents) / 2.0, label))
    return boxes


def _cast_rays(
    boxes: list[_Box], world_T_camera: np.ndarray, intrinsics: Intrinsics, rays_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depth Z (float64, far plane where nothing is hit) and label at every pixel centre.

    ``rays_camera`` (3, H*W) from :func:`_pixel_rays`: their camera z component is 1, so the ray
    parameter is the depth Z. Each box is intersected by the slab method; the nearest entry at or
    beyond the near plane wins. A ray parallel to a slab (direction 0, inverse inf) gets t = -inf
    and +inf if it lies inside the slab, or two infinities of one sign (a miss) if not. The
    per-ray test is compiled (``robots._render_kernels.slab_hits``); the rays are turned into each
    box's frame here, by numpy's matrix product.
    """
    h, w = intrinsics.height, intrinsics.width
    n = rays_camera.shape[1]
    if not boxes:
        return np.full((h, w), intrinsics.far_m), np.full((h, w), -1, dtype=np.int32)
    origins = np.empty((len(boxes), 3))
    directions = np.empty((len(boxes), 3, n))
    for k, box in enumerate(boxes):
        box_T_camera = box.box_T_world @ world_T_camera
        origins[k] = box_T_camera[:3, 3]
        directions[k] = box_T_camera[:3, :3] @ rays_camera
    depth, labels = slab_hits(
        origins,
        directions,
        np.array([box.half_extents_m for box in boxes]),
        np.array([box.label for box in boxes], dtype=np.int32),
        intrinsics.near_m,
        intrinsics.far_m,
    )
    return depth.reshape(h, w), labels.reshape(h, w)


class Renderer:
    """Renders camera poses of one PyBullet client's scene.

    client_id: the PyBullet client holding the scene. intrinsics: the output image's camera.
    scene_bodies: from ``robots.scene.build_scene`` (segmentation ids follow it).
    supersample: integer factor of the anti-aliasing box filter (1 = none); 2 is the measured
    choice (docs/rendering.md).
    backend: ``"auto"`` takes the renderer the client was opened with (:func:`connect`);
    ``"tiny"`` or ``"egl"`` must match it (ValueError otherwise).
    """

    def __init__(
        self,
        client_id: int,
        intrinsics: Intrinsics,
        scene_bodies: SceneBodies,
        *,
        supersample: int = 2,
        backend: str = "auto",
    ) -> None:
        if not isinstance(intrinsics, Intrinsics):
            raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
        if not isinstance(scene_bodies, SceneBodies):
            raise ValueError(
                f"scene_bodies must be a SceneBodies, got {type(scene_bodies).__name__}"
            )
        if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)):
            raise ValueError(f"supersample must be a positive integer, got {supersample!r}")
        if not 1 <= supersample <= 8:
            raise ValueError(f"supersample must be between 1 and 8, got {supersample!r}")
        import pybullet as p

        if not p.isConnected(physicsClientId=client_id):
            raise ValueError(f"PyBullet client {client_id} is not connected")
        self.client_id = int(client_id)
        self.intrinsics = intrinsics
        self.scene_bodies = scene_bodies
        self.supersample = int(supersample)
        self.backend = resolve_backend(backend, self.client_id)
        self._render_intrinsics = intrinsics.scaled(self.supersample)
        projection_intrinsics = self._render_intrinsics
        if self.backend == "tiny":
            # TinyRenderer samples each pixel at its corner, not its centre: its images come out
            # half a pixel right and up (measured with markers, tests/test_render.py). Shift the
            # principal point to compensate.
            projection_intrinsics = dataclasses.replace(
                projection_intrinsics,
                cx=projection_intrinsics.cx - 0.5,
                cy=projection_intrinsics.cy + 0.5,
            )
        self._projection = opengl_projection_matrix(projection_intrinsics)
        self._renderer_flag = (
            p.ER_BULLET_HARDWARE_OPENGL if self.backend == "egl" else p.ER_TINY_RENDERER
        )
        self._scene_ids = np.array(
            [scene_bodies.background_body_id, *scene_bodies.obstacle_body_ids], dtype=np.int64
        )
        self._boxes = _scene_boxes(self.client_id, scene_bodies)
        self._rays_camera = _pixel_rays(intrinsics)
        # Lookup: raw segmentation id -> is it a scene body? (ids of bodies made later: no)
        self._is_scene_id = np.zeros(int(self._scene_ids.max()) + 1, dtype=bool)
        self._is_scene_id[self._scene_ids] = True
        # Seconds spent per stage of render(), summed over frames (python -m robots.capture
        # --profile prints them).
        self.stage_seconds: collections.Counter[str] = collections.Counter()
        self.frames_rendered = 0

    def depth(self, world_T_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth ``(H, W)`` float32 [m] and labels ``(H, W)`` int32 of the scene, without drawing.

        The ray cast of :meth:`render`: for a pose in which no body other than the scene's may be
        in view (``others_in_view=False``), ``render(pose).depth_m`` and ``.segmentation`` are
        these arrays, bit for bit (tested); for the analytic ground truth of runs that never look
        at the images.
        """
        pose = check_pose(world_T_camera)
        depth, labels = _cast_rays(self._boxes, pose, self.intrinsics, self._rays_camera)
        return depth.astype(np.float32), labels.astype(np.int32)

    def render(self, world_T_camera: np.ndarray, *, others_in_view: bool = True) -> Frame:
        """Render the pose ``world_T_camera`` (4 x 4, metres) into a :class:`Frame`.

        others_in_view: whether a body that is not part of the scene (the robot, a marker) may be
        in view. If False, the caller guarantees none is (``robots.capture`` proves it with a
        frustum test of the arm's bounding boxes), depth and labels come from the ray cast alone,
        and the renderer skips its segmentation pass (the image is the same; tested).
        """
        import pybullet as p

        pose = check_pose(world_T_camera)
        fine = self._render_intrinsics
        kwargs = {}
        if self.backend == "tiny":
            # Flat, view-independent shading: the image is the texture (brightness constancy).
            kwargs = dict(
                shadow=0, lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0, lightSpecularCoeff=0.0
            )
        if not others_in_view:
            kwargs["flags"] = p.ER_NO_SEGMENTATION_MASK
        clock = time.perf_counter
        t0 = clock()
        with captured(stderr=False):
            _, _, rgba, zbuffer, raw_seg = p.getCameraImage(
                fine.width,
                fine.height,
                viewMatrix=opengl_view_matrix(pose),
                projectionMatrix=self._projection,
                renderer=self._renderer_flag,
                physicsClientId=self.client_id,
                **kwargs,
            )
        t1 = clock()
        s = self.supersample
        rgb, grey = block_mean_rgb_grey(
            np.asarray(rgba, dtype=np.uint8).reshape(fine.height, fine.width, 4), s
        )
        t2 = clock()
        depth, labels = _cast_rays(self._boxes, pose, self.intrinsics, self._rays_camera)
        t3 = clock()
        if others_in_view:
            # Bodies outside the scene (the robot, markers) are known only to the renderer's
            # buffers: where a block sees one, depth is the block's mean inverse z-buffer depth,
            # and the label is -1 if such samples are the majority of the block.
            raw_fine = np.asarray(raw_seg, dtype=np.int64).reshape(fine.height, fine.width)
            known = raw_fine < self._is_scene_id.size
            other = (raw_fine >= 0) & ~(known & self._is_scene_id[np.where(known, raw_fine, 0)])
            if other.any():
                other_fraction = _block_mean(other.astype(np.float32), s)
                z_fine = depth_from_zbuffer(
                    np.asarray(zbuffer, dtype=np.float64).reshape(fine.height, fine.width), fine
                )
                zbuffer_depth = 1.0 / _block_mean(1.0 / z_fine, s)
                depth = np.where(other_fraction > 0, zbuffer_depth, depth)
                labels = np.where(other_fraction > 0.5, -1, labels).astype(np.int32)
        frame = Frame(
            rgb=rgb,
            grey=grey,
            depth_m=depth.astype(np.float32),
            segmentation=labels.astype(np.int32),
        )
        t4 = clock()
        stages = self.stage_seconds
        stages["getCameraImage (EGL draw and readback)"] += t1 - t0
        stages["block means, rgb and grey"] += t2 - t1
        stages["ray cast (depth, labels)"] += t3 - t2
        stages["segmentation of other bodies, output"] += t4 - t3
        self.frames_rendered += 1
        return frame
