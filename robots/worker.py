"""A warm worker: one PyBullet client and the arm kept across runs, scenes swapped in and out.

Opening a client with the EGL renderer, loading the arm's URDF and meshes, importing and
compiling the detector's kernels cost about a second and a half per run; a :class:`Worker` pays
them once per process. Each run asks it for a scene (:meth:`Worker.load`); the worker removes the
previous scene's bodies and builds the new ones in the same client, and the arm stays.

The rule that keeps a warm run bit-identical to the same run in a fresh process (tested): the
bodies get the same ids, in the same order, as a fresh :class:`robots.capture.Rig` gives them
(scene bodies first, then the arm and its camera housing), and nothing is loaded into a client
after a body that came before it was removed. Measured: PyBullet hands out the ids of removed
bodies again, last removed first; a scene rebuilt under other ids renders with another body's
texture or other shading, and textures loaded after the arm was removed and loaded again come
out blank. So the worker removes a scene's bodies last-created first, and the next scene, if it
has the same geometry (as many boxes, of the same sizes: :func:`_geometry`), takes back their
ids while the arm stays; a scene of another geometry gets a new client (0.5 s; the Pinocchio
model, imports and compiled kernels stay warm). Measured: a box of another size built in place
of a removed one renders with the removed box's mesh (PyBullet reports the old mesh file for
the new body), so only the bodies' poses and textures may change in a swap.
Every swap is checked: ids that differ from a fresh client's raise RuntimeError rather than
render differently.

A scene equal to the one loaded is kept as it is (its bodies are static; a Rig sets the arm at
every frame). Usage (one worker per process; only one EGL client can be open in a process)::

    with Worker() as worker:
        for settings in jobs:
            result = experiments.gap_run.run(settings, worker=worker)

``Rig(scene, worker=worker)`` and ``capture(..., worker=worker)`` use it directly.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import pybullet as p

from robots._closing import ClosedOnExit
from robots.arm import (
    DEFAULT_ARM,
    CameraMount,
    PinocchioArm,
    PyBulletArm,
    load_pinocchio,
    load_pybullet,
    set_arm_visible,
)
from robots.render import _EGL_CLIENTS, connect
from robots.scene import Scene, SceneBodies, TextureSettings, build_scene


@dataclass(frozen=True)
class WorkerKey:
    """What a worker's client is made for: a Rig must ask for the same."""

    arm_name: str  # example-robot-data UR arm
    mount: CameraMount  # camera on the flange
    backend: str  # renderer requested at connect: "auto", "tiny" or "egl"


def _geometry(scene: Scene) -> tuple:
    """What a scene's meshes and collision shapes are made of: the boxes' sizes, in order.

    Two scenes with the same geometry differ only in where their bodies stand and in their
    textures, which a swap in the same client renders exactly as a fresh client does.
    """
    background = scene.background
    return (
        tuple(tuple(o.size_m) for o in scene.obstacles),
        (background.width_m, background.height_m),
    )


class Worker(ClosedOnExit):
    """One PyBullet client with the arm loaded, reused for scene after scene.

    Use as a context manager (or call :meth:`close`). ``backend``, ``arm_name`` and ``mount`` are
    fixed for the worker's life; a :class:`robots.capture.Rig` given this worker must ask for the
    same (ValueError otherwise). PyBullet keeps every texture a client has loaded (removing a body
    does not free it; a gap scene's are about 40 MB): once a scene would take the client past
    ``max_textures`` distinct (texture, seed) pairs, the worker opens a new client for it.
    """

    def __init__(
        self,
        *,
        backend: str = "auto",
        arm_name: str = DEFAULT_ARM,
        mount: CameraMount | None = None,
        max_textures: int = 24,
    ) -> None:
        if isinstance(max_textures, bool) or not isinstance(max_textures, int) or max_textures < 1:
            raise ValueError(f"max_textures must be a positive integer, got {max_textures!r}")
        self.key = WorkerKey(
            arm_name=arm_name, mount=CameraMount() if mount is None else mount, backend=backend
        )
        self._connection = connect(renderer=backend)
        self.client_id: int | None = self._connection.__enter__()
        self._assets = tempfile.TemporaryDirectory(prefix="worker-")
        self.asset_dir = Path(self._assets.name)
        self.pin_arm: PinocchioArm = load_pinocchio(arm_name, mount=self.key.mount)
        self._scene: Scene | None = None
        self._scene_bodies: SceneBodies | None = None
        self._arm: PyBulletArm | None = None
        self._geometry: tuple | None = None  # _geometry() of the scene the client was made for
        self._textures: set[tuple[str, int]] = set()  # (texture, seed) loaded in this client
        self.max_textures = max_textures
        self._texture_settings: TextureSettings | None = None
        self.runs = 0  # scenes asked for so far
        self.reuses = 0  # of which the scene already loaded, kept as it was
        self.reconnects = 0  # new clients opened for a scene with another number of bodies

    @property
    def backend(self) -> str:
        """The renderer of the worker's client, ``"egl"`` or ``"tiny"``."""
        return "egl" if self.client_id in _EGL_CLIENTS else "tiny"

    def __enter__(self) -> Worker:
        return self

    def close(self) -> None:
        """Disconnect the client and remove the assets (idempotent)."""
        if self.client_id is not None:
            self.client_id = None
            self._connection.__exit__(None, None, None)
            self._assets.cleanup()

    def load(
        self, scene: Scene, *, textures: TextureSettings | None = None
    ) -> tuple[SceneBodies, PyBulletArm]:
        """Make ``scene`` the client's scene, with the arm; returns the scene's bodies and the arm.

        The arm's joints are wherever the last run left them: a Rig sets them at every frame.
        """
        if self.client_id is None:
            raise RuntimeError("the worker is closed")
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a robots.scene.Scene, got {type(scene).__name__}")
        n_bodies = len(scene.obstacles) + 1
        textures = TextureSettings() if textures is None else textures
        if (
            self._scene == scene
            and self._texture_settings == textures
            and self._scene_bodies is not None
            and self._arm is not None
        ):
            # The same static scene again (the sweep runs every policy on one layout): keep it.
            self.runs += 1
            self.reuses += 1
            return self._scene_bodies, self._arm
        wanted = {(o.texture, o.seed) for o in scene.obstacles}
        wanted.add((scene.background.texture, scene.background.seed))
        if self._arm is not None and (
            self._geometry != _geometry(scene) or len(self._textures | wanted) > self.max_textures
        ):
            self._reconnect()
        if self._arm is not None:
            set_arm_visible(self._arm, False)  # bodies change: the visual arm is not the last
        self._remove_scene()
        try:
            bodies = build_scene(
                self.client_id,
                scene,
                asset_dir=self.asset_dir,
                textures=textures,
            )
            if self._arm is None:
                self._arm = load_pybullet(
                    self.client_id,
                    self.asset_dir,
                    self.key.arm_name,
                    mount=self.key.mount,
                    visible=False,  # as a fresh Rig's: each capture shows it when needed
                )
        except BaseException:
            self._reconnect()  # nothing half-built is kept
            raise
        self._geometry = _geometry(scene)
        self._texture_settings = textures
        self._textures |= wanted
        assert self._arm is not None
        self._scene, self._scene_bodies = scene, bodies
        fresh = tuple(range(n_bodies + 2))
        got = (*bodies.obstacle_body_ids, bodies.background_body_id, *self._arm.body_ids)
        if got != fresh:
            raise RuntimeError(
                f"the worker's bodies got ids {got}, a fresh client gives {fresh}: "
                "its images would differ from a fresh run's"
            )
        self.runs += 1
        return bodies, self._arm

    def _remove_scene(self) -> None:
        """Remove the scene's bodies, last created first, so the next scene gets their ids."""
        if self._scene_bodies is not None:
            ids = [*self._scene_bodies.obstacle_body_ids, self._scene_bodies.background_body_id]
            for body in sorted(ids, reverse=True):
                p.removeBody(body, physicsClientId=self.client_id)
        self._scene = self._scene_bodies = None

    def _reconnect(self) -> None:
        """A new client in place of the old one (the arm is loaded again with the next scene)."""
        self._connection.__exit__(None, None, None)
        self.client_id = None
        self._scene = self._scene_bodies = self._arm = None
        self._textures = set()
        self._connection = connect(renderer=self.key.backend)
        self.client_id = self._connection.__enter__()
        self.reconnects += 1
